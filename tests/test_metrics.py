"""Metrics against hand-computed values on tiny arrays (docs/DESIGN.md §4)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from effiscene.metrics import (
    DepthAccumulator,
    FlowAccumulator,
    PoseAccumulator,
    SegAccumulator,
    ate_5frame,
    rotation_angle_deg,
    snippet_ate,
)


def _flow_image1():
    """2×3 (H≠W) flow image with hand-known per-pixel EPE.

    EPE map (row, col):   [[0, 5, 2],
                           [4, 1, X]]   X = not valid
    (0,1): 5 px on |gt| = 10 → outlier. (1,0): 4 px on |gt| = 100 → > 3 px but
    < 5 % → not an outlier. (1,1) is occluded (valid in occ, not in noc).
    """
    gt = np.zeros((2, 3, 2))
    gt[..., 0] = 10.0
    gt[1, 0] = (100.0, 0.0)
    pred = gt.copy()
    pred[0, 1] += (3.0, 4.0)
    pred[0, 2] += (0.0, 2.0)
    pred[1, 0] += (4.0, 0.0)
    pred[1, 1] += (-1.0, 0.0)
    pred[1, 2] += (500.0, 500.0)  # invalid pixel: must be ignored
    valid_occ = np.array([[1, 1, 1], [1, 1, 0]], bool)
    valid_noc = np.array([[1, 1, 1], [1, 0, 0]], bool)
    gt_noc = np.where(valid_noc[..., None], gt, 0.0)
    obj = np.array([[0, 1, 0], [0, 2, 0]], np.uint8)
    return pred, gt, valid_occ, gt_noc, valid_noc, obj


def test_flow_single_image_hand_values():
    acc = FlowAccumulator()
    acc.add(*_flow_image1())
    r = acc.result()
    assert r["epe_all"] == pytest.approx(12 / 5)
    assert r["epe_noc"] == pytest.approx(11 / 4)
    assert r["epe_occ"] == pytest.approx(1.0)
    assert r["epe_move"] == pytest.approx(3.0)
    assert r["epe_static"] == pytest.approx(2.0)
    assert r["fl_all"] == pytest.approx(20.0)
    assert r["fl_all_per_image"] == pytest.approx(20.0)


def test_flow_per_image_mean_vs_pooled():
    acc = FlowAccumulator()
    acc.add(*_flow_image1())
    # 1×4 image: GT zero flow, EPE [10, 10, 0, 0] → 2 outliers (|gt| = 0), all noc.
    gt = np.zeros((1, 4, 2))
    pred = gt.copy()
    pred[0, 0] = (6.0, 8.0)
    pred[0, 1] = (0.0, -10.0)
    v = np.ones((1, 4), bool)
    acc.add(pred, gt, v, gt, v)  # no obj_map
    r = acc.result()
    assert r["epe_all"] == pytest.approx((12 / 5 + 5) / 2)  # per-image mean, then mean
    assert r["epe_noc"] == pytest.approx((11 / 4 + 5) / 2)
    assert r["epe_occ"] == pytest.approx(1.0)  # image 2 has no occluded pixel
    assert r["epe_move"] == pytest.approx(3.0)
    assert r["fl_all"] == pytest.approx(100 * 3 / 9)  # pooled over 9 valid pixels
    assert r["fl_all_per_image"] == pytest.approx((20 + 50) / 2)


def test_flow_empty_sets_are_none_and_json_safe():
    acc = FlowAccumulator()
    gt = np.ones((2, 3, 2))
    v = np.ones((2, 3), bool)
    acc.add(gt, gt, v, gt, v)
    r = acc.result()
    assert r["epe_all"] == 0.0 and r["fl_all"] == 0.0
    assert r["epe_occ"] is None and r["epe_move"] is None and r["epe_static"] is None
    json.dumps(r, allow_nan=False)
    assert FlowAccumulator().result()["fl_all"] is None


def test_flow_rejects_bad_shapes():
    acc = FlowAccumulator()
    gt = np.zeros((2, 3, 2))
    v = np.ones((2, 3), bool)
    with pytest.raises(ValueError, match=r"\(3, 2, 2\)"):
        acc.add(np.zeros((3, 2, 2)), gt, v, gt, v)
    with pytest.raises(ValueError, match=r"\(2, 3, 3\)"):
        acc.add(np.zeros((2, 3, 3)), gt, v, gt, v)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        acc.add(gt, gt, v.T, gt, v)


def test_depth_hand_values_and_d1():
    # 2×3 image, 4 valid pixels; the invalid ones hold garbage.
    gt = np.array([[10.0, 20.0, 40.0], [5.0, 0.0, 7.0]])
    pred = np.array([[12.0, 20.0, 30.0], [5.0, 3.0, -1.0]])
    valid = np.array([[1, 1, 1], [1, 1, 0]], bool)  # gt = 0 is not valid either
    gd = np.array([[10.0, 100.0, 50.0], [2.0, 0.0, 9.0]])
    pd = np.array([[14.0, 104.0, 50.0], [2.5, 7.0, 99.0]])
    acc = DepthAccumulator()
    acc.add(pred, gt, valid, pd, gd)
    r = acc.result()
    assert r["abs_rel"] == pytest.approx((0.2 + 0.25) / 4)
    assert r["sq_rel"] == pytest.approx((4 / 10 + 100 / 40) / 4)
    assert r["rmse"] == pytest.approx(math.sqrt(104 / 4))
    assert r["rmse_log"] == pytest.approx(math.sqrt((math.log(1.2) ** 2 + math.log(0.75) ** 2) / 4))
    assert r["a1"] == pytest.approx(0.75)  # ratio 4/3 fails 1.25
    assert r["a2"] == pytest.approx(1.0) and r["a3"] == pytest.approx(1.0)
    # 14 vs 10: 4 px > 3 and > 5 % → outlier; 104 vs 100: 4 px < 5 % → not.
    assert r["d1_all"] == pytest.approx(25.0)


def test_depth_clamp_and_per_image_average():
    acc = DepthAccumulator()
    # pred 100 m and GT 90 m both clamp to 80 m → zero error; no disparities.
    acc.add(np.array([[100.0, 10.0]]), np.array([[90.0, 10.0]]), np.ones((1, 2), bool))
    # second image: AbsRel 1.0 (pred 2× GT)
    acc.add(np.array([[20.0]]), np.array([[10.0]]), np.ones((1, 1), bool))
    r = acc.result()
    assert r["abs_rel"] == pytest.approx(0.5)  # (0 + 1) / 2 images, not pooled (1/3)
    assert r["a1"] == pytest.approx(0.5)
    assert r["d1_all"] is None
    # a zero / non-finite prediction counts as 1e-3 m, never NaN
    acc2 = DepthAccumulator()
    acc2.add(np.array([[0.0, np.nan]]), np.array([[1.0, 1.0]]), np.ones((1, 2), bool))
    assert acc2.result()["abs_rel"] == pytest.approx(1 - 1e-3)


def test_depth_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        DepthAccumulator().add(np.ones((2, 3)), np.ones((3, 2)), np.ones((2, 3), bool))


def test_seg_iou_2x2():
    gt = np.array([[1, 0], [0, 0]], bool)
    pred = np.array([[1, 1], [0, 0]], bool)
    acc = SegAccumulator()
    acc.add(pred, gt)
    r = acc.result()
    assert r["pixel_acc"] == pytest.approx(3 / 4)
    assert r["mean_acc"] == pytest.approx((2 / 3 + 1) / 2)
    assert r["mean_iou"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert r["fw_iou"] == pytest.approx(3 / 4 * 2 / 3 + 1 / 4 * 1 / 2)


def test_seg_only_gt_classes_and_valid_mask():
    acc = SegAccumulator()
    gt = np.zeros((2, 3), bool)
    pred = np.zeros((2, 3), bool)
    pred[0, 2] = True
    acc.add(pred, gt)  # only the static class is in the GT
    r = acc.result()
    assert r["pixel_acc"] == pytest.approx(5 / 6)
    assert r["mean_acc"] == pytest.approx(5 / 6)
    assert r["mean_iou"] == pytest.approx(5 / 6)
    assert r["fw_iou"] == pytest.approx(5 / 6)
    acc2 = SegAccumulator()
    valid = np.ones((2, 3), bool)
    valid[0, 2] = False  # masking the one error away gives a perfect score
    acc2.add(pred, gt, valid)
    assert acc2.result() == {"pixel_acc": 1.0, "mean_acc": 1.0, "mean_iou": 1.0, "fw_iou": 1.0}
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        acc2.add(pred, gt.T)


def _rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_pose_errors():
    acc = PoseAccumulator()
    acc.add(_T(_rot_y(13.0), [0.1, 0.0, 1.0]), _T(_rot_y(10.0), [0.0, 0.0, 1.0]))
    acc.add(_T(_rot_y(0.001), [0.0, 0.0, 2.5]), _T(np.eye(3), [0.0, 0.0, 2.0]))
    r = acc.result()
    assert r["rot_err_deg"] == pytest.approx((3.0 + 0.001) / 2, rel=1e-9)
    assert r["trans_err_m"] == pytest.approx((0.1 + 0.5) / 2)
    assert r["trans_err_rel"] == pytest.approx((0.1 + 0.25) / 2)
    assert rotation_angle_deg(_rot_y(179.0)) == pytest.approx(179.0)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        acc.add(np.eye(3), np.eye(4))


def _trajectory(n=7):
    """Camera-to-world poses turning and moving forward (non-trivial rotations)."""
    poses = []
    for k in range(n):
        poses.append(_T(_rot_y(4.0 * k) @ np.array([[1, 0, 0], [0, math.cos(0.01 * k), -math.sin(0.01 * k)], [0, math.sin(0.01 * k), math.cos(0.01 * k)]]),
                        [0.3 * k, 0.02 * k * k, 1.1 * k]))
    return np.stack(poses)


def test_ate_zero_scale_invariant_and_world_invariant():
    gt = _trajectory()
    mean, std = ate_5frame(gt, gt)
    assert mean == pytest.approx(0.0, abs=1e-12) and std == pytest.approx(0.0, abs=1e-12)
    pred = gt.copy()
    pred[:, :3, 3] *= 2.0  # twice the scale: removed by the least-squares scale
    assert ate_5frame(pred, gt)[0] == pytest.approx(0.0, abs=1e-12)
    # a different world frame for the prediction changes nothing
    W = _T(_rot_y(33.0), [5.0, -2.0, 7.0])
    noisy = pred.copy()
    noisy[3, :3, 3] += [0.2, -0.1, 0.05]
    a = ate_5frame(noisy, gt)
    b = ate_5frame(W[None] @ noisy, gt)
    assert a[0] > 0.01
    assert b[0] == pytest.approx(a[0]) and b[1] == pytest.approx(a[1])


def test_ate_hand_value():
    # One snippet, identity rotations, GT along x: 0..4 m; prediction has a 1 m
    # y-offset on the middle frame. s = 30/31, Σ‖s·p − g‖² = (30 + 900)/961.
    gt = np.stack([_T(np.eye(3), [k, 0.0, 0.0]) for k in range(5)])
    pred = gt.copy()
    pred[2, 1, 3] = 1.0
    mean, std = ate_5frame(pred, gt)
    assert mean == pytest.approx(math.sqrt(930 / 961) / 5)
    assert std == 0.0
    # same value with the snippet expressed from a shifted start
    assert snippet_ate(pred[:, :3, 3] + 3.0, gt[:, :3, 3]) == pytest.approx(mean)
    # two snippets (6 frames): mean and population std over snippets
    gt6 = np.stack([_T(np.eye(3), [k, 0.0, 0.0]) for k in range(6)])
    pred6 = gt6.copy()
    pred6[5, 1, 3] = 1.0  # only the second snippet sees it
    e2 = snippet_ate(pred6[1:, :3, 3] - pred6[1, :3, 3], gt6[1:, :3, 3] - gt6[1, :3, 3])
    m6, s6 = ate_5frame(pred6, gt6)
    assert e2 > 0
    assert m6 == pytest.approx(e2 / 2) and s6 == pytest.approx(e2 / 2)
    with pytest.raises(ValueError, match=r"\(4, 4, 4\)"):
        ate_5frame(gt[:4], gt[:4])


def test_interpolate_background_like_kitti_devkit():
    from effiscene.metrics import interpolate_background

    d = np.array(
        [
            [9, 9, 9, 9, 9, 9],  # all invalid: extrapolated from the row below
            [0, 5, 0, 0, 3, 0],  # border copies, interior run = min(5, 3)
            [9, 9, 9, 9, 9, 9],  # all invalid between rows: column min of neighbours
            [2, 2, 2, 7, 7, 7],
        ],
        np.float32,
    )
    valid = np.array([[0] * 6, [0, 1, 0, 0, 1, 0], [0] * 6, [1] * 6], bool)
    out = interpolate_background(d, valid)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[0], [5, 5, 3, 3, 3, 3])
    np.testing.assert_array_equal(out[1], [5, 5, 3, 3, 3, 3])
    np.testing.assert_array_equal(out[2], [2, 2, 2, 3, 3, 3])
    np.testing.assert_array_equal(out[3], d[3])
    # flow: per-component minimum of the two neighbours of an interior run
    f = np.zeros((1, 4, 2), np.float32)
    f[0, 0] = (1.0, 5.0)
    f[0, 3] = (4.0, 2.0)
    fv = np.array([[1, 0, 0, 1]], bool)
    np.testing.assert_array_equal(interpolate_background(f, fv)[0, 1:3], [[1.0, 2.0], [1.0, 2.0]])
    assert not interpolate_background(d, np.zeros_like(valid)).any()
    with pytest.raises(ValueError, match=r"\(6, 4\)"):
        interpolate_background(d, valid.T)

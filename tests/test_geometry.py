"""numpy geometry: cameras, poses, rigid flow, warping, forward-backward check."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from effiscene.geometry import (
    backproject,
    bilinear_sample,
    compose,
    depth_to_disp,
    disp_to_depth,
    exp_so3,
    fb_consistency,
    from_rt,
    inside_image,
    invert,
    log_so3,
    pixel_grid,
    pose_error,
    project,
    resize_intrinsics,
    rigid_flow,
    rotation_angle_deg,
    scale_intrinsics,
    transform_points,
    warp_backward,
)
from effiscene.geometry.flow import remap_backward

# Asymmetric on purpose: fx != fy, cx != cy, H != W, so a swapped index fails.
K = np.array([[720.0, 0.0, 41.3], [0.0, 655.0, 17.8], [0.0, 0.0, 1.0]])
H, W = 36, 80


def random_pose(rng, rot=0.05, trans=0.5):
    return from_rt(exp_so3(rng.uniform(-rot, rot, 3)), rng.uniform(-trans, trans, 3))


# ---------------------------------------------------------------- camera


def test_pixel_grid_layout():
    g = pixel_grid(3, 5)
    assert g.shape == (3, 5, 2)
    assert tuple(g[2, 4]) == (4.0, 2.0)  # (x = column, y = row)
    assert tuple(g[1, 0]) == (0.0, 1.0)


def test_backproject_hand_value():
    depth = np.zeros((H, W))
    depth[5, 70] = 4.0
    P = backproject(depth, K)
    assert P.shape == (H, W, 3)
    np.testing.assert_allclose(P[5, 70], [(70 - 41.3) / 720 * 4, (5 - 17.8) / 655 * 4, 4.0], rtol=1e-12)
    assert np.all(P[0, 0] == 0)


def test_backproject_project_round_trip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 60.0, (H, W))
    pix, z = project(backproject(depth, K), K)
    np.testing.assert_allclose(pix, pixel_grid(H, W), atol=1e-9)
    np.testing.assert_allclose(z, depth, rtol=1e-12)


def test_project_hand_value_and_shapes():
    pix, z = project(np.array([[1.0, -2.0, 10.0]]), K)
    np.testing.assert_allclose(pix, [[720 * 0.1 + 41.3, 655 * -0.2 + 17.8]])
    np.testing.assert_allclose(z, [10.0])
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        project(np.zeros((4, 2)), K)
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        project(np.zeros((4, 3)), np.zeros((3, 4)))


def test_disp_depth_round_trip_and_zeros():
    disp = np.array([[0.0, 10.0, -1.0], [50.0, 1.0, 2.5]], dtype=np.float32)
    depth = disp_to_depth(disp, fx=720.0, baseline=0.54)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, [[0, 38.88, 0], [7.776, 388.8, 155.52]], rtol=1e-6)
    back = depth_to_disp(depth, 720.0, 0.54)
    np.testing.assert_allclose(back, np.where(disp > 0, disp, 0), rtol=1e-6)


def test_scale_intrinsics_linear():
    K2 = scale_intrinsics(K, 0.5, 2.0)
    np.testing.assert_allclose(K2, [[360, 0, 20.65], [0, 1310, 35.6], [0, 0, 1]])


def test_resize_intrinsics_formula():
    K2 = resize_intrinsics(K, (H, W), (2 * H, W // 2))
    sx, sy = 0.5, 2.0
    np.testing.assert_allclose(
        K2, [[sx * 720, 0, sx * (41.3 + 0.5) - 0.5], [0, sy * 655, sy * (17.8 + 0.5) - 0.5], [0, 0, 1]]
    )
    with pytest.raises(ValueError):
        resize_intrinsics(K, (0, W), (H, W))


def _blob_image(h, w, cx, cy, sigma):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img):
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    m = img.astype(np.float64)
    return (m * xs).sum() / m.sum(), (m * ys).sum() / m.sum()


@pytest.mark.parametrize("dst_hw", [(45, 120), (90, 60)])
def test_resize_intrinsics_matches_cv2_resize(dst_hw):
    # A 3-D point projected with K at (60, 90) is drawn as a smooth blob; the
    # blob is resized with cv2.resize and its centroid must land where the
    # point projects with resize_intrinsics(K). The naive K scaling misses it
    # by 0.5·(s − 1) px (0.17 / 0.125 / 0.25 px here).
    src_hw = (60, 90)
    Ks = np.array([[300.0, 0.0, 44.2], [0.0, 250.0, 29.1], [0.0, 0.0, 1.0]])
    P = np.array([0.05, -0.04, 5.0])
    (px, py), _ = project(P, Ks)
    img = _blob_image(*src_hw, px, py, sigma=5.0)
    out = cv2.resize(img, (dst_hw[1], dst_hw[0]), interpolation=cv2.INTER_LINEAR)
    cx, cy = _centroid(out)
    (qx, qy), _ = project(P, resize_intrinsics(Ks, src_hw, dst_hw))
    assert abs(cx - qx) < 0.03 and abs(cy - qy) < 0.03, (cx, qx, cy, qy)
    sx, sy = dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0]
    (nx, ny), _ = project(P, scale_intrinsics(Ks, sx, sy))
    assert abs(cx - nx) > 0.1 and abs(cy - ny) > 0.1


# ---------------------------------------------------------------- pose


def test_compose_invert():
    rng = np.random.default_rng(1)
    T_ab, T_bc = random_pose(rng, 0.5, 2), random_pose(rng, 0.5, 2)
    pts = rng.normal(size=(7, 3))
    np.testing.assert_allclose(
        transform_points(compose(T_ab, T_bc), pts), transform_points(T_ab, transform_points(T_bc, pts)), atol=1e-12
    )
    np.testing.assert_allclose(compose(T_ab, invert(T_ab)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert(invert(T_ab)), T_ab, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        invert(np.zeros((3, 4)))


def test_exp_so3_matches_rodrigues_and_log():
    rng = np.random.default_rng(2)
    for _ in range(5):
        w = rng.normal(size=3)
        R = exp_so3(w)
        np.testing.assert_allclose(R, cv2.Rodrigues(w)[0], atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        wl = log_so3(R)
        np.testing.assert_allclose(exp_so3(wl), R, atol=1e-10)
    np.testing.assert_allclose(exp_so3(np.zeros(3)), np.eye(3))


def test_rotation_angle_tiny_and_large():
    assert rotation_angle_deg(exp_so3(np.array([0.0, 0.0, np.deg2rad(1e-5)]))) == pytest.approx(1e-5, rel=1e-6)
    assert rotation_angle_deg(exp_so3(np.array([0.3, -0.4, 0.0]))) == pytest.approx(np.degrees(0.5))
    assert rotation_angle_deg(exp_so3(np.array([np.pi, 0, 0]))) == pytest.approx(180.0)


def test_pose_error_hand_value():
    T_gt = from_rt(np.eye(3), [0.0, 0.0, 1.0])
    T_pred = from_rt(exp_so3(np.array([0.0, np.deg2rad(2.0), 0.0])), [0.03, 0.0, 0.96])
    rot, tr, rel = pose_error(T_pred, T_gt)
    assert rot == pytest.approx(2.0)
    assert tr == pytest.approx(0.05)
    assert rel == pytest.approx(0.05)


# ---------------------------------------------------------------- rigid flow


def test_rigid_flow_identity_is_zero():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1, 50, (H, W)).astype(np.float32)
    flow, valid = rigid_flow(depth, np.eye(4), K)
    assert flow.shape == (H, W, 2) and flow.dtype == np.float32
    assert valid.all()
    assert np.abs(flow).max() < 1e-4


def test_rigid_flow_pure_translation_fronto_parallel():
    Z = 8.0
    depth = np.full((H, W), Z, np.float32)
    flow, valid = rigid_flow(depth, from_rt(np.eye(3), [0.4, 0.0, 0.0]), K)
    assert valid.all()
    np.testing.assert_allclose(flow[..., 0], 720 * 0.4 / Z, atol=1e-4)  # fx·tx/Z = 36 px
    np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-4)
    flow, _ = rigid_flow(depth, from_rt(np.eye(3), [0.0, -0.2, 0.0]), K)
    np.testing.assert_allclose(flow[..., 1], 655 * -0.2 / Z, atol=1e-4)  # fy·ty/Z
    np.testing.assert_allclose(flow[..., 0], 0.0, atol=1e-4)


def test_rigid_flow_matches_per_pixel_formula_and_validity():
    rng = np.random.default_rng(4)
    depth = rng.uniform(2, 30, (H, W))
    depth[3, 7] = 0.0  # unknown depth
    depth[10, 11] = np.nan
    T = random_pose(rng)
    T[2, 3] = -1.5  # points come 1.5 m closer; depth >= 2 keeps them in front
    flow, valid = rigid_flow(depth, T, K)
    assert not valid[3, 7] and not valid[10, 11]
    assert np.all(flow[3, 7] == 0)
    for i, j in [(0, 0), (35, 79), (20, 5), (1, 60)]:
        P = depth[i, j] * np.linalg.inv(K) @ np.array([j, i, 1.0])
        q = K @ (T[:3, :3] @ P + T[:3, 3])
        np.testing.assert_allclose(flow[i, j], q[:2] / q[2] - [j, i], atol=1e-4)
        assert valid[i, j]
    # Target behind camera t+1 → invalid.
    back = from_rt(np.eye(3), [0.0, 0.0, -100.0])
    _, v = rigid_flow(np.full((H, W), 5.0), back, K)
    assert not v.any()


def test_rigid_flow_shape_errors():
    with pytest.raises(ValueError, match=r"\(36, 80, 1\)"):
        rigid_flow(np.ones((H, W, 1)), np.eye(4), K)
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        rigid_flow(np.ones((H, W)), np.eye(4)[:3], K)


# ---------------------------------------------------------------- warping


def test_warp_backward_integer_shift():
    rng = np.random.default_rng(5)
    img = rng.random((H, W, 3)).astype(np.float32)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    warped, inside = warp_backward(img, flow)
    np.testing.assert_allclose(warped[2:, : W - 3], img[:-2, 3:], atol=1e-6)
    assert inside[2:, : W - 3].all()
    assert not inside[:2].any() and not inside[:, W - 3 :].any()
    assert np.all(warped[:, W - 2 :] == 0)  # fully outside → zero padding


def test_warp_backward_subpixel_linear_is_exact():
    # Bilinear interpolation reproduces a linear image exactly.
    g = pixel_grid(H, W)
    img = (0.3 * g[..., 0] - 0.7 * g[..., 1] + 2.0)
    rng = np.random.default_rng(6)
    flow = rng.uniform(-3, 3, (H, W, 2))
    warped, inside = warp_backward(img, flow)
    expect = 0.3 * (g[..., 0] + flow[..., 0]) - 0.7 * (g[..., 1] + flow[..., 1]) + 2.0
    np.testing.assert_allclose(warped[inside], expect[inside], atol=1e-9)
    np.testing.assert_array_equal(inside, inside_image(flow))


def test_bilinear_sample_border_zero_padding():
    img = np.ones((4, 5))
    v = bilinear_sample(img, np.array([-0.5, 4.25, 2.0, np.nan]), np.array([1.0, 1.0, 3.5, 0.0]))
    np.testing.assert_allclose(v, [0.5, 0.75, 0.5, 0.0])


def test_warp_backward_shape_errors():
    with pytest.raises(ValueError, match=r"\(36, 80, 3\)"):
        warp_backward(np.zeros((H, W)), np.zeros((H, W, 3)))
    with pytest.raises(ValueError, match=r"\(10, 80, 3\)"):
        warp_backward(np.zeros((10, W, 3)), np.zeros((H, W, 2)))


def test_remap_backward_matches_warp_backward_and_its_grid():
    """cv2.remap's warp: grid_sample's numbers up to its 1/32-px weights, the inside test of
    the float32 target, a constant border, and on a strided grid the full warp's pixels."""
    rng = np.random.default_rng(7)
    img = rng.random((H, W, 3)).astype(np.float32)
    flow = rng.uniform(-4, 4, (H, W, 2)).astype(np.float32)
    flow[0, 0] = [-50.0, 0.0]  # far outside
    warped, inside = remap_backward(img, flow)
    ref, ref_inside = warp_backward(img, flow)
    assert warped.shape == img.shape and warped.dtype == np.float32
    np.testing.assert_array_equal(inside, ref_inside)
    np.testing.assert_allclose(warped[inside], ref[inside], atol=1 / 32 + 1e-6)
    assert np.all(warped[0, 0] == 0)
    w7, none = remap_backward(img[..., 0], flow, border=7.0, with_inside=False)
    assert none is None and w7[0, 0] == 7.0 and w7.shape == (H, W)
    for step in (2, 3, 8):
        o = step // 2
        ws, ins = remap_backward(img, flow, step=step)
        np.testing.assert_array_equal(ws, warped[o::step, o::step])
        np.testing.assert_array_equal(ins, inside[o::step, o::step])
    with pytest.raises(ValueError, match="img"):
        remap_backward(img[:-1], flow)


def test_fb_consistency():
    fw = np.zeros((H, W, 2), np.float32)
    fw[..., 0], fw[..., 1] = 4.0, 1.0
    bw = -fw
    noc = fb_consistency(fw, bw)
    np.testing.assert_array_equal(noc, inside_image(fw))
    assert noc.sum() == (H - 1) * (W - 4)
    # Backward flow zero: |fw|² = 17 > 0.01·17 + 0.5 → all occluded.
    assert not fb_consistency(fw, np.zeros_like(fw)).any()
    # Small disagreement within the 0.5 px² slack stays consistent.
    assert fb_consistency(fw, bw + 0.4)[5:20, 5:40].all()
    # Occluded region: backward flow disagrees in a block of frame t+1.
    bw2 = bw.copy()
    bw2[10:20, 30:40] = 0.0
    noc2 = fb_consistency(fw, bw2)
    assert not noc2[10 - 1 : 20 - 1, 30 - 4 : 40 - 4].any()
    assert noc2[25 : H - 1, : W - 4].all()


# ---------------------------------------------------------------- against the synthetic renderer


def test_rigid_flow_matches_synthetic_ground_truth():
    # The renderer computes its flow independently (moving each surface point
    # with its object); on static, non-occluded pixels eq. 2 must reproduce it.
    render = pytest.importorskip("effiscene.synth.render")
    epes = []
    for idx in range(3):
        p = render.render_pair(idx, 0, size=(96, 320))
        fr, valid = rigid_flow(p.depth_t, p.T_t1_t, p.K)
        static = (p.obj_map == 0) & p.valid_noc & valid
        assert static.mean() > 0.5
        epes.append(np.linalg.norm(fr - p.flow, axis=-1)[static].mean())
    assert max(epes) < 0.05, epes

"""Tests of effiscene.data: readers on small fake KITTI layouts, resizing consistency."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.data import (
    FrameSample,
    Kitti2015,
    KittiOdometry,
    KittiRaw,
    fit_size,
    resize_sample,
    resize_sparse,
)
from effiscene.errors import FormatError, InputError
from effiscene.io import (
    write_calib_cam_to_cam,
    write_calib_txt,
    write_disp_png,
    write_flow_png,
    write_image,
    write_pose_3x4,
    write_poses,
)

H, W = 12, 20  # H != W
FX, FY, CX, CY, B = 50.0, 45.0, 9.25, 5.75, 0.54  # fx != fy, cx != cy


def _P(tx: float) -> np.ndarray:
    return np.array([[FX, 0, CX, -FX * tx], [0, FY, CY, 0], [0, 0, 1, 0]])


P2, P3 = _P(-0.06), _P(B - 0.06)  # baseline between cams 2 and 3 = B


def _img(seed: int, hw=(H, W)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, hw + (3,), dtype=np.uint8)


def _kitti2015(root, n=3, with_gt=True):
    base = root / "training"
    gts = {}
    for i in range(n):
        name = f"{i:06d}"
        write_image(base / "image_2" / f"{name}_10.png", _img(3 * i))
        write_image(base / "image_2" / f"{name}_11.png", _img(3 * i + 1))
        write_image(base / "image_3" / f"{name}_10.png", _img(3 * i + 2))
        write_calib_cam_to_cam(base / "calib_cam_to_cam" / f"{name}.txt", P2, P3, image_hw=(H, W))
        if with_gt:
            rng = np.random.default_rng(100 + i)
            flow = (rng.integers(-640, 640, (H, W, 2)) / 64).astype(np.float32)
            valid = rng.random((H, W)) > 0.2
            noc = valid & (rng.random((H, W)) > 0.3)
            disp = (rng.integers(1, 4000, (H, W)) / 256).astype(np.float32)
            obj = np.zeros((H, W), np.uint8)
            obj[2:5, 11:17] = 1
            T = np.eye(4)
            T[:3, 3] = (0.1 * i, 0.0, -1.0)
            write_flow_png(base / "flow_occ" / f"{name}_10.png", flow, valid)
            write_flow_png(base / "flow_noc" / f"{name}_10.png", flow, noc)
            write_disp_png(base / "disp_occ_0" / f"{name}_10.png", disp)
            write_image(base / "obj_map" / f"{name}_10.png", obj)
            write_pose_3x4(base / "pose" / f"{name}.txt", T)
            gts[name] = (flow, valid, noc, disp, obj, T)
    return gts


# ---------------------------------------------------------------- Kitti2015
def test_kitti2015_layout_with_gt(tmp_path):
    gts = _kitti2015(tmp_path)
    ds = Kitti2015(tmp_path)
    assert len(ds) == 3 and ds.names == ["000000", "000001", "000002"]
    s = ds[1]
    assert isinstance(s, FrameSample) and s.name == "000001"
    assert s.left_t.shape == (H, W, 3) and s.left_t.dtype == np.float32
    # RGB order: file written from an RGB uint8 array
    np.testing.assert_allclose(s.left_t1 * 255, _img(4), atol=1e-3)
    np.testing.assert_allclose(s.right_t * 255, _img(5), atol=1e-3)
    np.testing.assert_allclose(s.K, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    assert s.baseline == pytest.approx(B, abs=1e-12)
    flow, valid, noc, disp, obj, T = gts["000001"]
    np.testing.assert_array_equal(s.valid_occ, valid)
    np.testing.assert_array_equal(s.flow_occ[valid], flow[valid])
    np.testing.assert_array_equal(s.valid_noc, noc)
    np.testing.assert_array_equal(s.disp, disp)
    assert s.valid_disp.all()
    np.testing.assert_array_equal(s.obj_map, obj)
    np.testing.assert_array_equal(s.T_t1_t, T)
    assert ds[-1].name == "000002"
    with pytest.raises(IndexError):
        ds[3]
    lean = Kitti2015(tmp_path / "training", load_gt=False)[0]  # split folder given directly
    assert lean.flow_occ is None and lean.T_t1_t is None and not lean.has_gt


def test_kitti2015_testing_split_without_gt(tmp_path):
    base = tmp_path / "testing"
    write_image(base / "image_2" / "000004_10.png", _img(0))
    write_image(base / "image_2" / "000004_11.png", _img(1))
    write_image(base / "image_3" / "000004_10.png", _img(2))
    write_calib_cam_to_cam(base / "calib_cam_to_cam" / "000004.txt", P2, P3)
    s = Kitti2015(tmp_path, split="testing")[0]
    assert s.name == "000004" and s.flow_occ is None and s.disp is None and s.obj_map is None


def test_kitti2012_layout(tmp_path):
    base = tmp_path / "training"
    write_image(base / "colored_0" / "000000_10.png", _img(0))
    write_image(base / "colored_0" / "000000_11.png", _img(1))
    write_image(base / "colored_1" / "000000_10.png", _img(2))
    P0 = np.hstack([P2[:, :3], np.zeros((3, 1))])
    write_calib_txt(base / "calib" / "000000.txt", P0, P0, P2, P3)
    d = np.full((H, W), 7.5, np.float32)
    d[0, :] = 0  # invalid row
    write_disp_png(base / "disp_occ" / "000000_10.png", d)
    flow = np.full((H, W, 2), 0.5, np.float32)
    write_flow_png(base / "flow_occ" / "000000_10.png", flow)
    s = Kitti2015(tmp_path)[0]
    assert s.baseline == pytest.approx(B, abs=1e-12)
    assert s.K[1, 1] == FY and s.K[0, 2] == CX
    assert not s.valid_disp[0].any() and s.valid_disp[1:].all() and s.disp[3, 4] == 7.5
    assert s.valid_occ.all() and s.flow_noc is None


def test_kitti2015_errors(tmp_path):
    with pytest.raises(InputError, match="image_2/NNNNNN_10.png"):
        Kitti2015(tmp_path)
    base = tmp_path / "training"
    write_image(base / "image_2" / "000000_10.png", _img(0))
    write_image(base / "image_2" / "000000_11.png", _img(1))
    with pytest.raises(InputError, match="image_3"):
        Kitti2015(tmp_path)
    write_image(base / "image_3" / "000000_10.png", _img(2, (H, W + 2)))
    with pytest.raises(InputError, match="calib_cam_to_cam/"):
        Kitti2015(tmp_path)
    write_calib_cam_to_cam(base / "calib_cam_to_cam" / "000000.txt", P2, P3)
    with pytest.raises(FormatError, match="000000_10.png: right image is 22×12"):
        Kitti2015(tmp_path)[0]
    write_image(base / "image_3" / "000000_10.png", _img(2))
    (base / "flow_occ").mkdir()
    (base / "flow_occ" / "000000_10.png").write_bytes(b"garbage")
    with pytest.raises(FormatError, match="flow_occ.000000_10.png"):
        Kitti2015(tmp_path)[0]


# ---------------------------------------------------------------- odometry
def _rot(axis, deg):
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _odometry(root, n=4, seq="09", hw=(H, W)):
    sdir = root / "sequences" / seq
    for i in range(n):
        write_image(sdir / "image_2" / f"{i:06d}.png", _img(i, hw))
        write_image(sdir / "image_3" / f"{i:06d}.png", _img(50 + i, hw))
    P0 = np.hstack([P2[:, :3], np.zeros((3, 1))])
    write_calib_txt(sdir / "calib.txt", P0, _P(B), P2, P3, Tr=np.hstack([np.eye(3), np.zeros((3, 1))]))
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        poses[i, :3, :3] = _rot("y", 2.0 * i) @ _rot("z", 0.5 * i)
        poses[i, :3, 3] = (0.3 * i, -0.05 * i, 1.0 * i)
    write_poses(root / "poses" / f"{seq}.txt", poses)
    return poses


def test_odometry_relative_pose(tmp_path):
    poses = _odometry(tmp_path)
    ds = KittiOdometry(tmp_path, 9)
    assert len(ds) == 4 and ds.n_pairs == 3 and ds.seq == "09"
    assert ds.calib.baseline == pytest.approx(B, abs=1e-12)
    np.testing.assert_array_equal(ds.gt_poses, poses)
    s = ds.pair(2)
    assert s.name == "09/000002"
    np.testing.assert_allclose(s.left_t1 * 255, _img(3), atol=1e-3)
    np.testing.assert_allclose(s.right_t * 255, _img(52), atol=1e-3)
    np.testing.assert_allclose(s.T_t1_t, np.linalg.inv(poses[3]) @ poses[2], atol=1e-12)
    # A world point seen from camera t and camera t+1 agrees through T_t1_t.
    p_w = np.array([1.0, -0.5, 8.0, 1.0])
    p_t = np.linalg.inv(poses[2]) @ p_w
    p_t1 = np.linalg.inv(poses[3]) @ p_w
    np.testing.assert_allclose(s.T_t1_t @ p_t, p_t1, atol=1e-12)
    with pytest.raises(IndexError):
        ds.pair(3)
    same = KittiOdometry(tmp_path / "sequences" / "09")  # the sequence folder itself
    np.testing.assert_allclose(same.pair(2).T_t1_t, s.T_t1_t)


def test_odometry_forward_motion_hand_value(tmp_path):
    sdir = tmp_path / "sequences" / "00"
    for i in range(2):
        write_image(sdir / "image_2" / f"{i:06d}.png", _img(i))
        write_image(sdir / "image_3" / f"{i:06d}.png", _img(i))
    write_calib_txt(sdir / "calib.txt", P2, P2, P2, P3)
    T1 = np.eye(4)
    T1[2, 3] = 1.0  # the camera drove 1 m forward
    write_poses(tmp_path / "poses" / "00.txt", np.stack([np.eye(4), T1]))
    T = KittiOdometry(tmp_path, "00").pair(0).T_t1_t
    np.testing.assert_allclose(T[:3, 3], [0, 0, -1.0])  # points come 1 m closer
    np.testing.assert_allclose(T[:3, :3], np.eye(3))


def test_odometry_errors(tmp_path):
    with pytest.raises(InputError, match="sequences/05/image_2"):
        KittiOdometry(tmp_path, 5)
    _odometry(tmp_path, n=3)
    write_poses(tmp_path / "poses" / "09.txt", np.tile(np.eye(4), (5, 1, 1)))
    with pytest.raises(FormatError, match="09.txt: has 5 poses for 3 frames"):
        KittiOdometry(tmp_path, "09")
    (tmp_path / "poses" / "09.txt").unlink()
    ds = KittiOdometry(tmp_path, "09")
    assert ds.gt_poses is None and ds.pair(0).T_t1_t is None


# ---------------------------------------------------------------- raw
def test_kitti_raw_pairs(tmp_path):
    date = tmp_path / "2011_09_26"
    write_calib_cam_to_cam(date / "calib_cam_to_cam.txt", P2, P3, image_hw=(H, W))
    for drive, frames in (("0001", [0, 1, 2, 3]), ("0002", [0, 1, 3])):  # 0002 has a gap
        d = date / f"2011_09_26_drive_{drive}_sync"
        for f in frames:
            write_image(d / "image_02" / "data" / f"{f:010d}.png", _img(f))
            write_image(d / "image_03" / "data" / f"{f:010d}.png", _img(20 + f))
    (date / "not_a_drive").mkdir()
    ds = KittiRaw(tmp_path)
    assert len(ds) == 3 + 1
    assert ds.names[0] == "2011_09_26/2011_09_26_drive_0001_sync/0000000000"
    assert ds.names[-1] == "2011_09_26/2011_09_26_drive_0002_sync/0000000000"
    s = ds[2]
    np.testing.assert_allclose(s.left_t * 255, _img(2), atol=1e-3)
    np.testing.assert_allclose(s.left_t1 * 255, _img(3), atol=1e-3)
    np.testing.assert_allclose(s.right_t * 255, _img(22), atol=1e-3)
    assert s.baseline == pytest.approx(B) and s.K[0, 0] == FX and not s.has_gt
    assert len(KittiRaw(date, drives=["2011_09_26_drive_0002_sync"])) == 1
    with pytest.raises(InputError, match="image_02/data"):
        KittiRaw(tmp_path / "2011_09_26" / "not_a_drive")


# ---------------------------------------------------------------- resizing
def _sample(hw=(H, W), **gt):
    K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    imgs = [_img(i, hw).astype(np.float32) / 255 for i in range(3)]
    return FrameSample("x", *imgs, K=K, baseline=B, **gt)


def test_resize_sample_exact_indices_and_scaling():
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = np.arange(W)[None, :]  # u = column index
    flow[..., 1] = 100 + np.arange(H)[:, None]  # v = 100 + row index
    disp = np.tile(np.arange(W, dtype=np.float32) + 1, (H, 1))
    obj = np.zeros((H, W), np.uint8)
    obj[:, 14:] = 3  # source column 14 is the 4th output column's nearest
    T = np.eye(4)
    T[0, 3] = 0.2
    s = _sample(flow_occ=flow, valid_occ=np.ones((H, W), bool), disp=disp, valid_disp=np.ones((H, W), bool),
                obj_map=obj, T_t1_t=T)
    r = resize_sample(s, (4, 5))  # sy = 1/3, sx = 1/4
    sx, sy = 5 / W, 4 / H
    assert r.left_t.shape == (4, 5, 3) and r.left_t.dtype == np.float32
    np.testing.assert_allclose(r.K, [[sx * FX, 0, sx * (CX + 0.5) - 0.5], [0, sy * FY, sy * (CY + 0.5) - 0.5], [0, 0, 1]])
    # nearest source pixel of output (i', j') is (floor((i'+.5)*3), floor((j'+.5)*4)) = (1+3i', 2+4j')
    cols = 2 + 4 * np.arange(5)
    rows = 1 + 3 * np.arange(4)
    np.testing.assert_allclose(r.flow_occ[..., 0], np.tile(cols * sx, (4, 1)), rtol=1e-6)
    np.testing.assert_allclose(r.flow_occ[..., 1], np.tile(((100 + rows) * sy)[:, None], (1, 5)), rtol=1e-6)
    np.testing.assert_allclose(r.disp, np.tile((cols + 1) * sx, (4, 1)), rtol=1e-6)
    assert r.valid_occ.all() and r.valid_disp.all()
    np.testing.assert_array_equal(r.obj_map[0], [0, 0, 0, 3, 3])
    np.testing.assert_array_equal(r.T_t1_t, T)
    assert r.baseline == B and s.left_t.shape == (H, W, 3)  # input untouched


def test_resize_sample_flow_consistent_with_K():
    # Camera moving forward by tz towards a fronto-parallel plane at depth Z:
    # x_{t+1} - c = (x - c)·Z/(Z - tz), so flow = (x - c)·k, with c = (cx, cy) of the resolution.
    Z, tz = 10.0, 1.0
    k = Z / (Z - tz) - 1
    hw2 = (8, 30)  # upsample x (sx = 1.5), downsample y (sy = 2/3)
    src = _sample()
    g = np.stack(np.meshgrid(np.arange(W), np.arange(H)), axis=-1).astype(np.float64)
    flow = ((g - [CX, CY]) * k).astype(np.float32)
    r = resize_sample(_sample(flow_occ=flow, valid_occ=np.ones((H, W), bool)), hw2)
    K2 = r.K
    g2 = np.stack(np.meshgrid(np.arange(hw2[1]), np.arange(hw2[0])), axis=-1).astype(np.float64)
    expect = (g2 - [K2[0, 2], K2[1, 2]]) * k
    # nearest sampling moves a pixel by at most half a source pixel: |k|·s·0.5 px of flow
    tol = np.array([1.5, 2 / 3]) * 0.5 * k + 1e-5
    assert (np.abs(r.flow_occ - expect) <= tol).all()
    assert src.K[0, 0] == FX


def test_resize_sparse_never_blends_invalid():
    vals = np.full((H, W, 2), 999.0, np.float32)  # garbage at invalid pixels
    valid = np.zeros((H, W), bool)
    valid[0::2, 0::2] = True  # one valid pixel per 2x2 block (top-left)
    vals[valid] = (1.0, 2.0)
    valid[0:2, 0:2] = False  # block (0, 0) has no valid pixel
    out, ok = resize_sparse(vals, valid, (H // 2, W // 2))
    assert not ok[0, 0] and (out[0, 0] == 0).all()
    assert ok.sum() == (H // 2) * (W // 2) - 1
    assert (out[ok] == (1.0, 2.0)).all()
    s = _sample(flow_noc=vals, valid_noc=valid)
    r = resize_sample(s, (H // 2, W // 2))
    assert (r.flow_noc[r.valid_noc] == (0.5, 1.0)).all() and r.flow_occ is None


def test_fit_size_and_sample_shape_errors():
    assert fit_size(375, 1242) == (256, 832)
    assert fit_size(370, 1226) == (256, 832)
    assert fit_size(240, 480, target_hw=(128, 256), divisor=32) == (128, 256)
    assert fit_size(1000, 500, target_hw=(256, 832), divisor=64) == (640, 320)
    with pytest.raises(ValueError, match=r"\(12, 20, 2\).*\(12, 19, 2\)"):
        _sample(flow_occ=np.zeros((H, W - 1, 2), np.float32))
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        FrameSample("x", *[np.zeros((H, W, 3), np.float32)] * 3, K=np.zeros((3, 4)), baseline=1.0)
    with pytest.raises(ValueError, match="hw"):
        resize_sample(_sample(), (0, 5))


def test_image_2_naming_with_calib_txt_and_no_torch(tmp_path):
    base = tmp_path / "training"
    write_image(base / "image_2" / "000003_10.png", _img(0))
    write_image(base / "image_2" / "000003_11.png", _img(1))
    write_image(base / "image_3" / "000003_10.png", _img(2))
    write_calib_txt(base / "calib" / "000003.txt", P2, P2, P2, P3)
    s = Kitti2015(tmp_path)[0]
    assert s.name == "000003" and s.baseline == pytest.approx(B)

    import subprocess
    import sys

    code = "import sys, effiscene.io, effiscene.data; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0

"""Unit tests of the synthetic-scene generator (effiscene.synth)."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.geometry.flow import warp_backward
from effiscene.synth import kitti_intrinsics, parse_size, render_pair, write_odometry
from effiscene.synth.render import cast
from effiscene.synth.scene import (
    KITTI_K,
    Box,
    FaceLook,
    Plane,
    Scene,
    SceneObject,
    make_T,
    rot_xyz,
)
from effiscene.synth.textures import TEXTURE_FILES, _fold, _mirror_pow2, load_bank

SIZE = (96, 320)  # H != W; aspect != KITTI's so fx != fy


@pytest.fixture(scope="module")
def pair():
    return render_pair(2, 0, SIZE)


# --- intrinsics and options --------------------------------------------------
def test_kitti_intrinsics_scale_with_size():
    np.testing.assert_allclose(kitti_intrinsics((375, 1242)), KITTI_K)
    K = kitti_intrinsics((256, 832))
    sx, sy = 832 / 1242, 256 / 375
    assert K[0, 0] == pytest.approx(721.5377 * sx)
    assert K[1, 1] == pytest.approx(721.5377 * sy)
    assert K[0, 2] == pytest.approx(sx * (609.5593 + 0.5) - 0.5)
    assert K[1, 2] == pytest.approx(sy * (172.854 + 0.5) - 0.5)
    assert K[0, 0] != pytest.approx(K[1, 1])


def test_kitti_intrinsics_match_geometry_resize():
    from effiscene.geometry.camera import resize_intrinsics

    np.testing.assert_allclose(kitti_intrinsics(SIZE), resize_intrinsics(KITTI_K, (375, 1242), SIZE))


def test_parse_size():
    assert parse_size("256x832") == (256, 832)
    assert parse_size("128X416") == (128, 416)
    for bad in ("256", "axb", "8x8", "256x832x3", "0x100"):
        with pytest.raises(ValueError):
            parse_size(bad)


# --- textures -----------------------------------------------------------------
def test_mirror_pow2_hand_values():
    i = np.arange(-3, 10, dtype=np.int32)
    got = _mirror_pow2(i, np.full(i.shape, 2, np.int32))  # n = 4, period 8
    np.testing.assert_array_equal(got, [2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0, 0, 1])


def test_fold_hand_values():
    # n = 4: reflect about -0.5 and 3.5, period 8.
    x = np.array([-1.0, -0.5, 0.0, 1.25, 3.5, 4.0, 5.0, 7.0, 8.0, 9.0, -9.0], np.float32)
    np.testing.assert_allclose(_fold(x, np.float32(4.0)),
                               [0.0, -0.5, 0.0, 1.25, 3.5, 3.0, 2.0, 0.0, 0.0, 1.0, 0.0], atol=1e-5)


def test_atlas_sampling_matches_numpy_reference():
    bank = load_bank()
    rng = np.random.default_rng(0)
    n = 5000
    tex = rng.integers(0, len(bank.names), n)
    s = rng.uniform(-3000, 3000, n).astype(np.float32)
    t = rng.uniform(-3000, 3000, n).astype(np.float32)
    fp = np.exp2(rng.uniform(-1, 6, n)).astype(np.float32)
    a = bank.sample(tex, s, t, fp)
    b = bank.sample_reference(tex, s, t, fp)
    assert a.shape == (n, 3) and a.dtype == np.float32
    assert np.abs(a - b).max() < 1.0 / 255  # OpenCV's 1/32-texel weights + 8-bit per level
    with pytest.raises(ValueError, match=r"\(5000,\)"):
        bank.sample(tex, s[:10], t, fp)


def test_texture_bank_is_natural_and_excludes_motorcycle():
    bank = load_bank()
    assert bank.natural
    assert not any("motorcycle" in n for n in bank.names)
    assert set(bank.names) <= set(TEXTURE_FILES)
    assert len(bank.names) >= 10


def test_texture_sample_at_texel_centres_and_between():
    bank = load_bank()
    tex = 3
    w = int(bank.width[tex, 0])
    off = int(bank.offset[tex, 0])
    texel = bank.packed[off:off + 4 * w].view(np.uint8).reshape(-1, 4)[:, :3].astype(np.float32) / 255
    texel = texel.reshape(4, w, 3)
    one = np.ones(3, np.float32)  # footprint 1 texel → level 0
    s = np.array([5.0, 7.0, 5.5], np.float32)
    t = np.array([2.0, 1.0, 2.0], np.float32)
    got = bank.sample(np.full(3, tex), s, t, one)
    np.testing.assert_allclose(got[0], texel[2, 5], atol=1e-6)
    np.testing.assert_allclose(got[1], texel[1, 7], atol=1e-6)
    np.testing.assert_allclose(got[2], (texel[2, 5] + texel[2, 6]) / 2, atol=0.51 / 255)
    # Mirrored repetition: column -1 is column 0, column 2w is column 2w-1 → w-1... period 2w.
    got = bank.sample(np.full(2, tex), np.array([-1.0, 2 * w + 3.0], np.float32),
                      np.array([1.0, 1.0], np.float32), np.ones(2, np.float32))
    np.testing.assert_allclose(got[0], texel[1, 0], atol=1e-6)
    np.testing.assert_allclose(got[1], texel[1, 3], atol=1e-6)


def test_texture_mip_level_is_box_average():
    bank = load_bank()
    tex = 0
    w0 = int(bank.width[tex, 0])
    off0 = int(bank.offset[tex, 0])
    base = bank.flat[off0:off0 + 2 * w0].reshape(2, w0, 3)
    # Level-1 texel (0, 0) covers level-0 texels (0..1, 0..1), centred at s = t = 0.5.
    got = bank.sample(np.array([tex]), np.array([0.5], np.float32), np.array([0.5], np.float32),
                      np.array([2.0], np.float32))
    np.testing.assert_allclose(got[0], base[:2, :2].mean(axis=(0, 1)), atol=2.5 / 255)


# --- ray casting on a hand-made scene ------------------------------------------
def _look() -> FaceLook:
    return FaceLook(tex=0, texel_m=0.01, offset=(0.0, 0.0), gain=np.ones(3), bias=np.zeros(3))


def _hand_scene(box_T: np.ndarray, half) -> Scene:
    ex, ey, ez = np.eye(3)
    ground = Plane(n=ey, c=0.0, axes=(ex, ez), kind="ground", looks=[_look(), _look(), _look()])
    end = Plane(n=ez, c=20.0, axes=(ex, ey), kind="end", looks=[_look()])
    box = Box(obj=1, T_ob=np.eye(4), half=np.asarray(half, float), looks=[_look()] * 6)
    return Scene([ground, end], [box], [SceneObject(), SceneObject(box_T, np.eye(4))],
                 road=(0.0, 3.0, 5.0, 3.0))


def test_cast_planes_and_box_depths_hand_computed():
    K = np.array([[200.0, 0, 150.3], [0, 180.0, 40.7], [0, 0, 1]])  # fx≠fy, cx≠cy
    H, W = 90, 300
    h = 1.5
    T_wc = make_T(np.eye(3), np.array([0.0, -h, 0.0]))
    # Box centred 6 m ahead, 2 m to the right, bottom 0.2 m above the ground.
    scene = _hand_scene(make_T(np.eye(3), np.array([2.0, -0.7, 6.0])), [0.5, 0.5, 0.5])
    depth, face, _ = cast(scene, 0, T_wc, K, (H, W))
    assert depth.shape == (H, W) and face.shape == (H, W)
    # Column far left, rows below the horizon: ground at z = h·fy/(v − cy) (or the end wall).
    for v in (50, 70, 89):
        z_ground = h * 180.0 / (v - 40.7)
        assert depth[v, 5] == pytest.approx(min(20.0, z_ground), rel=1e-5)
        x = (5 - 150.3) / 200.0 * z_ground  # road |x| < 3, sidewalk < 5, verge beyond
        want = 3 if z_ground > 20.0 else (0 if abs(x) < 3 else 1 if abs(x) < 5 else 2)
        assert face[v, 5] == want
    # Above the horizon at the far left: the end wall, z = 20.
    assert depth[10, 5] == pytest.approx(20.0, rel=1e-6)
    assert face[10, 5] == 3
    # Pixel through the centre of the box's front face (z = 5.5): x = 2, y = -0.7 - (-1.5) = 0.8.
    u = 150.3 + 200.0 * 2.0 / 5.5
    v = 40.7 + 180.0 * 0.8 / 5.5
    d, f, _ = cast(scene, 0, T_wc, K, (H, W), np.array([u], np.float32), np.array([v], np.float32))
    assert d[0] == pytest.approx(5.5, rel=1e-5)
    assert f[0] == 4 + 2 * 2 + 0  # 4 plane faces, then box face "−z" (axis 2, − side)


def test_cast_rotated_box_hits_its_edge():
    K = np.array([[210.0, 0, 100.4], [0, 190.0, 60.2], [0, 0, 1]])
    T_wc = make_T(np.eye(3), np.array([0.0, -1.0, 0.0]))
    # A 2 m cube yawed by 45° 8 m ahead at camera height: the central ray meets its vertical
    # edge at z = 8 − √2.
    scene = _hand_scene(make_T(rot_xyz(0.0, np.pi / 4, 0.0), np.array([0.0, -1.0, 8.0])),
                        [1.0, 1.0, 1.0])
    d, f, _ = cast(scene, 0, T_wc, K, (120, 200), np.array([100.4], np.float32),
                   np.array([60.2], np.float32))
    assert d[0] == pytest.approx(8.0 - np.sqrt(2.0), rel=1e-5)
    assert f[0] >= 4


# --- a rendered pair -------------------------------------------------------------
def test_pair_shapes_and_invariants(pair):
    H, W = SIZE
    p = pair
    for img in (p.left_t, p.left_t1, p.right_t, p.right_t1):
        assert img.shape == (H, W, 3) and img.dtype == np.float32
        np.testing.assert_allclose(img * 255, np.round(img * 255), atol=1e-3)  # 8-bit levels
    assert p.flow.shape == (H, W, 2) and p.flow.dtype == np.float32
    assert p.depth_t.shape == (H, W)
    assert (p.depth_t > 0).all() and (p.depth_t <= 80.0).all()
    assert p.valid_occ.all()
    assert not (p.valid_noc & ~p.valid_occ).any()
    assert not (p.valid_disp_noc & ~p.valid_disp_occ).any()
    np.testing.assert_allclose(p.disp[p.valid_disp_occ],
                               (p.K[0, 0] * p.baseline / p.depth_t)[p.valid_disp_occ], rtol=1e-5)
    assert p.obj_map.dtype == np.uint8
    assert set(np.unique(p.obj_map)) <= set(range(p.n_moving + 1))
    assert p.baseline == 0.54
    np.testing.assert_allclose(p.K, kitti_intrinsics(SIZE))
    R, t = p.T_t1_t[:3, :3], p.T_t1_t[:3, 3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    # Camera t+1 in camera t's frame: forward 0.5–1.5 m, rotation ≤ ~3°.
    c1 = -R.T @ t
    assert 0.5 <= c1[2] <= 1.5
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) < 3.0


def test_pair_is_deterministic_and_index_dependent(pair):
    again = render_pair(2, 0, SIZE)
    for name in ("left_t", "right_t1", "flow", "valid_noc", "obj_map"):
        np.testing.assert_array_equal(getattr(again, name), getattr(pair, name))
    other = render_pair(3, 0, SIZE)
    assert not np.array_equal(other.left_t, pair.left_t)


def test_textures_move_with_surfaces(pair):
    """Left t+1 warped by the GT flow reproduces left t where visible (noise-level error)."""
    p = pair
    warped, inside = warp_backward(p.left_t1, p.flow)
    noc = p.valid_noc & inside
    err = np.abs(warped - p.left_t).mean(-1)
    assert err[noc].mean() < 0.03
    occluded = p.valid_occ & ~p.valid_noc & inside
    assert occluded.sum() > 50
    assert err[occluded].mean() > 3 * err[noc].mean()  # occlusion mask is where warping fails


def test_right_view_consistent_with_disparity(pair):
    p = pair
    flow = np.stack([-p.disp, np.zeros_like(p.disp)], -1)
    warped, inside = warp_backward(p.right_t, flow)
    noc = p.valid_disp_noc & inside
    assert noc.mean() > 0.8
    assert np.abs(warped - p.left_t).mean(-1)[noc].mean() < 0.03


# --- odometry ------------------------------------------------------------------------
def test_odometry_sequence_layout_and_poses(tmp_path):
    from effiscene.data import KittiOdometry

    info = write_odometry(tmp_path, 5, seed=3, size=(48, 160))
    assert info["frames"] == 5
    ds = KittiOdometry(tmp_path, "00")
    assert len(ds) == 5
    assert ds.calib.baseline == pytest.approx(0.54)
    np.testing.assert_allclose(ds.calib.K, kitti_intrinsics((48, 160)), atol=1e-9)
    poses = ds.gt_poses
    np.testing.assert_array_equal(poses[0], np.eye(4))
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert ((steps > 0.5) & (steps < 1.6)).all()
    pair = ds.pair(1)
    assert pair.left_t.shape == (48, 160, 3)
    assert not np.array_equal(pair.left_t, pair.left_t1)

"""The layered scene family (effiscene.synth.layers): exact, self-consistent ground truth.

The same consistency checks as the street family's (tests/test_synth.py,
tests/test_groundtruth_consistency.py), on layered scenes rendered at 128×416
(H ≠ W, fx ≠ fy) from seed 0, scenes 0–11: warping by the GT flow / disparity
reproduces the images where the GT says "visible", the rigid flow of GT depth +
GT pose is the GT flow exactly on static pixels and departs from it exactly
where obj_map marks a moving layer, PnP on GT flow + depth recovers GT pose.
Plus what is particular to this family: close range (disparity > 0.15·W in
some scenes, never above the cap), independently moving layers, curved
sheets without cracks, training photographs only, determinism and the CLI.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from effiscene.cli.main import app
from effiscene.data import Kitti2015
from effiscene.geometry.flow import rigid_flow, warp_backward
from effiscene.geometry.pnp import pnp_from_flow
from effiscene.geometry.pose import pose_error
from effiscene.synth import kitti_intrinsics, render_layers, render_pair
from effiscene.synth.layers import (
    MAX_DISP_FRACTION,
    _Layout,
    _parts,
    layer_bank,
    near_depth,
    training_photos,
)
from effiscene.synth.render import DISP_LIMIT

SIZE = (128, 416)
SEED = 0
INDICES = range(12)


@pytest.fixture(scope="module")
def scenes():
    return {i: render_layers(i, SEED, SIZE) for i in INDICES}


def _epe(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a.astype(np.float64) - b, axis=-1)


def _movers(scenes) -> list[int]:
    return [i for i, p in scenes.items() if ((p.obj_map > 0) & p.valid_noc).sum() > 100]


# --- invariants ----------------------------------------------------------------------
def test_pair_shapes_and_invariants(scenes):
    H, W = SIZE
    for p in scenes.values():
        for img in (p.left_t, p.left_t1, p.right_t, p.right_t1):
            assert img.shape == (H, W, 3) and img.dtype == np.float32
            np.testing.assert_allclose(img * 255, np.round(img * 255), atol=1e-3)
        assert np.isfinite(p.depth_t).all() and (p.depth_t > 0).all()  # the background
        assert not (p.valid_noc & ~p.valid_occ).any()
        assert not (p.valid_disp_noc & ~p.valid_disp_occ).any()
        assert p.valid_occ.mean() > 0.95
        np.testing.assert_allclose(p.disp[p.valid_disp_occ],
                                   (p.K[0, 0] * p.baseline / p.depth_t)[p.valid_disp_occ],
                                   rtol=1e-5)
        assert p.obj_map.dtype == np.uint8
        assert set(np.unique(p.obj_map)) <= set(range(p.n_moving + 1))
        np.testing.assert_allclose(p.K, kitti_intrinsics(SIZE))
        R = p.T_t1_t[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_rig_moves_in_six_dof(scenes):
    """Translations in every direction and rotations about every axis occur."""
    t = np.array([p.T_t1_t[:3, 3] for p in scenes.values()])
    w = np.array([[p.T_t1_t[2, 1], p.T_t1_t[0, 2], p.T_t1_t[1, 0]] for p in scenes.values()])
    for a in range(3):
        assert (t[:, a] > 0).any() and (t[:, a] < 0).any()
        assert np.abs(w[:, a]).max() > np.deg2rad(0.5)
    for p in scenes.values():  # at most 4° about each axis
        assert np.degrees(np.arccos(np.clip((np.trace(p.T_t1_t[:3, :3]) - 1) / 2, -1, 1))) < 7


# --- photometric consistency with the GT ----------------------------------------------
@pytest.mark.parametrize("i", [0, 1, 4, 8, 9])
def test_textures_move_with_surfaces(scenes, i):
    """Left t+1 warped by the GT flow reproduces left t where the GT says visible."""
    p = scenes[i]
    warped, inside = warp_backward(p.left_t1, p.flow)
    noc = p.valid_noc & inside
    assert noc.mean() > 0.6
    err = np.abs(warped - p.left_t).mean(-1)
    assert err[noc].mean() < 0.03
    occluded = p.valid_occ & ~p.valid_noc & inside
    if occluded.sum() > 50:
        assert err[occluded].mean() > 2 * err[noc].mean()  # occlusion is where warping fails


@pytest.mark.parametrize("i", [0, 1, 4, 8, 9])
def test_right_view_consistent_with_disparity(scenes, i):
    p = scenes[i]
    flow = np.stack([-p.disp, np.zeros_like(p.disp)], -1)
    warped, inside = warp_backward(p.right_t, flow)
    noc = p.valid_disp_noc & inside
    assert noc.mean() > 0.6
    assert np.abs(warped - p.left_t).mean(-1)[noc].mean() < 0.03


# --- geometric consistency -------------------------------------------------------------
@pytest.mark.parametrize("i", list(INDICES))
def test_rigid_flow_from_gt_depth_pose_matches_gt_flow(scenes, i):
    p = scenes[i]
    fr, valid_r = rigid_flow(p.depth_t, p.T_t1_t, p.K)
    static_noc = p.valid_noc & (p.obj_map == 0)
    assert static_noc.mean() > 0.4
    assert valid_r[static_noc].all()
    assert _epe(fr, p.flow)[static_noc].max() < 1e-3


def test_obj_map_is_exactly_where_flow_departs_from_rigid(scenes):
    movers = _movers(scenes)
    assert len(movers) >= 3
    for i in scenes:
        p = scenes[i]
        fr, _ = rigid_flow(p.depth_t, p.T_t1_t, p.K)
        departs = (_epe(fr, p.flow) > 1e-3) & p.valid_occ
        marked = (p.obj_map > 0) & p.valid_occ
        if marked.sum() == 0:
            assert departs.sum() <= 5, i
        else:
            assert (departs & marked).sum() / (departs | marked).sum() > 0.99, i
            assert _epe(fr, p.flow)[marked & p.valid_noc].mean() > 1.0  # a visible motion


def test_some_scenes_static_some_with_several_movers(scenes):
    n = [p.n_moving for p in scenes.values()]
    assert 0 in n
    assert max(n) >= 2


@pytest.mark.parametrize("i", [1, 9])
def test_pnp_on_gt_flow_and_depth_recovers_gt_pose(scenes, i):
    p = scenes[i]
    res = pnp_from_flow(p.flow, p.depth_t, p.K, mask=p.valid_noc, step=2, max_depth=1e3)
    assert res.valid
    rot, trans, _ = pose_error(res.T_t1_t, p.T_t1_t)
    assert rot < 0.02
    assert trans < 2e-3


# --- close range -----------------------------------------------------------------------
def test_close_range_disparities(scenes):
    W = SIZE[1]
    top = [float(p.disp[p.valid_disp_occ].max()) / W for p in scenes.values()]
    assert max(top) > 0.15
    assert max(top) <= MAX_DISP_FRACTION + 1e-3
    assert min(top) < 0.1  # far scenes too
    assert max(float(p.depth_t.max()) for p in scenes.values()) > 50.0


def test_near_depth_caps_disparity():
    K = kitti_intrinsics((256, 832))
    assert K[0, 0] * 0.54 / near_depth((256, 832)) == pytest.approx(0.25 * 832)
    K = kitti_intrinsics((375, 1242))  # a quarter of 1242 px does not fit a disparity PNG
    assert K[0, 0] * 0.54 / near_depth((375, 1242)) < DISP_LIMIT


# --- curved sheets ---------------------------------------------------------------------
def test_curved_sheet_facets_join_without_cracks():
    bank = layer_bank()
    rng = np.random.default_rng(4)
    found = 0
    for _ in range(40):
        lay = _Layout(rng, bank)
        parts = _parts("sheet", rng, lay, 2.0, 1.0)
        if len(parts) < 2:
            continue
        found += 1
        for (Ta, ha, la), (Tb, hb, lb) in zip(parts, parts[1:]):
            # the faces of neighbours meet at the joint: exactly on the outer (convex) side,
            # overlapping by about 2·th·tan(dphi/2) on the inner side (dphi <= 8°)
            d = []
            for z in (-1.0, 1.0):
                ea = Ta[:3, :3] @ np.array([ha[0], 0.0, z * ha[2]]) + Ta[:3, 3]
                eb = Tb[:3, :3] @ np.array([-hb[0], 0.0, z * hb[2]]) + Tb[:3, 3]
                d.append(float(np.linalg.norm(ea - eb)))
            assert min(d) < 1e-9
            assert max(d) < 0.3 * ha[2]
            assert la["tex"] == lb["tex"] and la["off"] == lb["off"]
            # the texture runs on: arc length between facet centres
            r_dtheta = lb["offset_s"] - la["offset_s"]
            assert r_dtheta == pytest.approx(np.linalg.norm(Tb[:3, 3] - Ta[:3, 3]), rel=0.01)
    assert found > 5


# --- photographs -----------------------------------------------------------------------
def test_training_photographs_only():
    from effiscene.data import photos

    paths = training_photos()
    assert paths == photos.photo_paths("train")
    assert len(paths) >= 5
    eval_paths = {Path(p).resolve() for p in photos.photo_paths("eval")}
    assert not eval_paths & {Path(p).resolve() for p in paths}
    bank = layer_bank()
    assert bank.natural
    assert list(bank.names) == [Path(p).name for p in paths]
    assert not any(n.startswith(("aloe", "motorcycle")) for n in bank.names)


def test_load_photo_bank_reads_files_in_order(tmp_path):
    import cv2

    from effiscene.errors import FormatError
    from effiscene.synth.textures import load_photo_bank

    a = np.full((200, 300, 3), 40, np.uint8)
    a[:, 150:] = 200
    b = (np.random.default_rng(0).random((128, 128)) * 255).astype(np.uint8)  # gray
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), b)
    paths = [tmp_path / "b.png", tmp_path / "a.png"]
    bank = load_photo_bank(paths)
    assert bank.names == ("b.png", "a.png") and bank.natural
    assert load_photo_bank(paths) is bank  # once per process
    assert list(bank.width[:, 0]) == [128, 256] and list(bank.height[:, 0]) == [128, 256]
    left = bank.sample(np.array([1]), np.array([60.0], np.float32), np.array([100.0], np.float32),
                       np.ones(1, np.float32))
    right = bank.sample(np.array([1]), np.array([200.0], np.float32),
                        np.array([100.0], np.float32), np.ones(1, np.float32))
    assert (left < right).all()  # the dark half is on the left, in every channel
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(FormatError):
        load_photo_bank([tmp_path / "bad.png"])
    with pytest.raises(ValueError):
        load_photo_bank([])


# --- determinism and the CLI -------------------------------------------------------------
def test_deterministic_and_index_dependent(scenes):
    again = render_layers(2, SEED, SIZE)
    for name in ("left_t", "right_t1", "flow", "valid_noc", "disp", "obj_map", "T_t1_t"):
        np.testing.assert_array_equal(getattr(again, name), getattr(scenes[2], name))
    assert not np.array_equal(scenes[3].left_t, scenes[2].left_t)
    assert not np.array_equal(render_layers(2, SEED + 1, SIZE).left_t, scenes[2].left_t)
    assert not np.array_equal(render_pair(2, SEED, SIZE).left_t, scenes[2].left_t)


def _synth(root: Path, *args: str):
    return CliRunner().invoke(app, ["synth", str(root), *args])


def _digest(root: Path) -> dict[str, str]:
    return {
        str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(root.rglob("*"))
        if f.is_file() and f.suffix in (".png", ".txt")
    }


def test_cli_layers_writes_kitti_layout_that_reads_back(tmp_path):
    root = tmp_path / "ds"
    r = _synth(root, "-n", "2", "--size", "48x160", "--seed", "5", "--family", "layers")
    assert r.exit_code == 0, r.output
    ds = Kitti2015(root)
    assert ds.names == ["000000", "000001"]
    for i in range(2):
        p = render_layers(i, 5, (48, 160))
        s = ds[i]
        np.testing.assert_allclose(s.left_t, p.left_t, atol=1e-6, rtol=0)
        np.testing.assert_allclose(s.right_t, p.right_t, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(s.valid_noc, p.valid_noc)
        assert np.abs(s.flow_noc - p.flow)[p.valid_noc].max() <= 1 / 128 + 1e-6
        np.testing.assert_array_equal(s.valid_disp, p.valid_disp_occ)
        assert np.abs(s.disp - p.disp)[p.valid_disp_occ].max() <= 1 / 512 + 1e-6
        np.testing.assert_array_equal(s.obj_map, p.obj_map)
        np.testing.assert_allclose(s.T_t1_t, p.T_t1_t, atol=1e-12)
    b = tmp_path / "b"
    r = _synth(b, "-n", "2", "--size", "48x160", "--seed", "5", "--family", "layers",
               "--workers", "2")
    assert r.exit_code == 0, r.output
    assert _digest(root) == _digest(b)
    c = tmp_path / "c"
    assert _synth(c, "-n", "2", "--size", "48x160", "--seed", "5").exit_code == 0  # streets
    assert _digest(c)["training/image_2/000000_10.png"] != _digest(b)["training/image_2/000000_10.png"]


def test_cli_unknown_family_fails_and_writes_nothing(tmp_path):
    root = tmp_path / "out"
    r = _synth(root, "-n", "1", "--size", "32x96", "--family", "forest")
    assert r.exit_code == 2
    assert "forest" in r.output
    assert list(tmp_path.iterdir()) == []

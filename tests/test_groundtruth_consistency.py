"""The synthetic ground truth agrees with itself and with the rest of effiscene.

Scenes are rendered at 128×416 (H ≠ W, and fx ≠ fy because the aspect
differs from KITTI's) from seed 0. Scene indices used:

- 0: three moving cars (flow / PnP consistency with many outliers in the scene);
- 0–4: the fixed-boundary (g = 0.5) RfM check and the exact check (residual >
  1e-3 px ⇔ obj_map > 0). C_F = r / (r + s) is normalised by the image's
  median residual (at least 0.5 px), so g = 0.5 means "residual above that
  scale" and must work on every scene, slow movers included
  (docs/DESIGN.md §3).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from effiscene.cli.main import app
from effiscene.data import Kitti2015
from effiscene.geometry.flow import rigid_flow
from effiscene.geometry.pnp import pnp_from_flow
from effiscene.geometry.pose import pose_error
from effiscene.rfm import residual_map, rigid_map
from effiscene.synth import render_pair

SIZE = (128, 416)
SEED = 0


@pytest.fixture(scope="module")
def scenes():
    return {i: render_pair(i, SEED, SIZE) for i in (0, 1, 2, 3, 4)}


def _epe(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a.astype(np.float64) - b, axis=-1)


# (a) --------------------------------------------------------------------------
@pytest.mark.parametrize("i", [0, 1, 4])
def test_rigid_flow_from_gt_depth_pose_matches_gt_flow(scenes, i):
    p = scenes[i]
    fr, valid_r = rigid_flow(p.depth_t, p.T_t1_t, p.K)
    static_noc = p.valid_noc & (p.obj_map == 0)
    assert static_noc.sum() > 0.5 * static_noc.size
    assert valid_r[static_noc].all()
    assert _epe(fr, p.flow)[static_noc].mean() < 0.05
    # ... and it is not trivially true: the moving objects do not follow the rigid flow.
    moving = p.valid_noc & (p.obj_map > 0)
    assert moving.sum() > 100
    assert _epe(fr, p.flow)[moving].mean() > 0.3


# (b) --------------------------------------------------------------------------
@pytest.mark.parametrize("i", [0, 1])
def test_pnp_on_gt_flow_and_depth_recovers_gt_pose(scenes, i):
    p = scenes[i]
    res = pnp_from_flow(p.flow, p.depth_t, p.K, mask=p.valid_noc, step=2)
    assert res.valid
    rot, trans, _ = pose_error(res.T_t1_t, p.T_t1_t)
    assert rot < 0.01
    assert trans < 1e-3


def test_pnp_with_30_percent_outliers(scenes):
    p = scenes[0]
    rng = np.random.default_rng(3)
    flow = p.flow.copy()
    bad = rng.random(flow.shape[:2]) < 0.30
    flow[bad] += rng.uniform(-30.0, 30.0, (int(bad.sum()), 2)).astype(np.float32)
    res = pnp_from_flow(flow, p.depth_t, p.K, mask=p.valid_noc, step=2)
    assert res.valid
    rot, _, rel = pose_error(res.T_t1_t, p.T_t1_t)
    assert rot < 0.1
    assert rel < 0.02
    # The corrupted flow really is corrupted: the uncorrupted solution is exact.
    assert _epe(flow, p.flow)[bad & p.valid_noc].mean() > 5.0


# (c) --------------------------------------------------------------------------
def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.mark.parametrize("i", [0, 1, 2, 3, 4])
def test_rigid_map_from_gt_flows_separates_moving_objects(scenes, i):
    p = scenes[i]
    fr, valid_r = rigid_flow(p.depth_t, p.T_t1_t, p.K)
    C = residual_map(p.flow, fr, valid=p.valid_occ & valid_r)
    M_R = rigid_map(C, 0.5)
    moving_pred = M_R < 0.5
    gt = p.obj_map > 0
    assert gt.sum() > 300
    assert _iou(moving_pred, gt) > 0.9


@pytest.mark.parametrize("i", [0, 1, 2, 3, 4])
def test_obj_map_is_exactly_where_flow_departs_from_rigid(scenes, i):
    p = scenes[i]
    fr, _ = rigid_flow(p.depth_t, p.T_t1_t, p.K)
    departs = (_epe(fr, p.flow) > 1e-3) & p.valid_occ
    assert _iou(departs, (p.obj_map > 0) & p.valid_occ) > 0.99


# (d) --------------------------------------------------------------------------
def _synth(root: Path, *args: str):
    return CliRunner().invoke(app, ["synth", str(root), *args])


def test_written_files_read_back_equal_memory(tmp_path):
    root = tmp_path / "ds"
    r = _synth(root, "-n", "2", "--size", "64x208", "--seed", "5")
    assert r.exit_code == 0, r.output
    ds = Kitti2015(root)
    assert ds.names == ["000000", "000001"]
    for i in range(2):
        p = render_pair(i, 5, (64, 208))
        s = ds[i]
        for a, b in ((s.left_t, p.left_t), (s.left_t1, p.left_t1), (s.right_t, p.right_t)):
            np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(s.valid_occ, p.valid_occ)
        np.testing.assert_array_equal(s.valid_noc, p.valid_noc)
        assert np.abs(s.flow_occ - p.flow)[p.valid_occ].max() <= 1 / 128 + 1e-6
        assert np.abs(s.flow_noc - p.flow)[p.valid_noc].max() <= 1 / 128 + 1e-6
        np.testing.assert_array_equal(s.valid_disp, p.valid_disp_occ)
        assert np.abs(s.disp - p.disp)[p.valid_disp_occ].max() <= 1 / 512 + 1e-6
        np.testing.assert_array_equal(s.obj_map, p.obj_map)
        np.testing.assert_allclose(s.K, p.K, rtol=1e-10, atol=1e-9)
        assert s.baseline == pytest.approx(p.baseline, rel=1e-10)
        np.testing.assert_allclose(s.T_t1_t, p.T_t1_t, atol=1e-12)
    from effiscene.io import read_disp_png

    disp_noc, valid = read_disp_png(root / "training" / "disp_noc_0" / "000001_10.png")
    np.testing.assert_array_equal(valid, render_pair(1, 5, (64, 208)).valid_disp_noc)


# (e) --------------------------------------------------------------------------
def _digest(root: Path) -> dict[str, str]:
    return {
        str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(root.rglob("*"))
        if f.is_file() and f.suffix in (".png", ".txt")
    }


def test_same_seed_same_bytes_any_workers(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert _synth(a, "-n", "2", "--size", "48x160", "--seed", "11").exit_code == 0
    assert _synth(b, "-n", "2", "--size", "48x160", "--seed", "11", "--workers", "2").exit_code == 0
    assert _synth(c, "-n", "2", "--size", "48x160", "--seed", "12").exit_code == 0
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert len(da) == 2 * 11
    assert da == db
    assert da.keys() == dc.keys()
    assert da["training/image_2/000000_10.png"] != dc["training/image_2/000000_10.png"]


@pytest.mark.parametrize(
    "args",
    [["--size", "12x"], ["--size", "8x8"], ["-n", "0"], ["--workers", "0"], ["--seed", "-1"]],
)
def test_cli_bad_option_fails_and_writes_nothing(tmp_path, args):
    root = tmp_path / "out"
    r = _synth(root, "-n", "1", *args) if args[0] != "-n" else _synth(root, *args)
    assert r.exit_code != 0
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []


def test_cli_root_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = _synth(f, "-n", "1", "--size", "32x96")
    assert r.exit_code == 2
    assert "not a directory" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert f.read_text() == "x"


def test_cli_failure_midway_leaves_nothing(tmp_path, monkeypatch):
    import effiscene.synth.writer as writer

    real = writer.render_pair

    def flaky(index, seed, size):
        if index == 1:
            raise RuntimeError("boom")
        return real(index, seed, size)

    monkeypatch.setattr(writer, "render_pair", flaky)
    root = tmp_path / "out"
    r = _synth(root, "-n", "3", "--size", "32x96")
    assert r.exit_code == 1
    assert "boom" in r.output
    assert list(tmp_path.iterdir()) == []

"""`effiscene odometry` through the real CLI on a short synthetic sequence (96×320, 6 frames)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from effiscene.cli.main import app
from effiscene.cli.odometry import draw_trajectory, gt_poses_path
from effiscene.io import read_image, read_poses
from effiscene.runtime import ClassicalPipeline, predict_odometry

runner = CliRunner()
FRAMES = 6


@pytest.fixture(scope="module")
def odo_root(tmp_path_factory) -> Path:
    from effiscene.synth import write_odometry

    root = tmp_path_factory.mktemp("odometry")
    write_odometry(root, FRAMES, seed=0, size=(96, 320), seq=4)
    return root


def test_help_has_example():
    res = runner.invoke(app, ["odometry", "--help"])
    assert res.exit_code == 0 and "Example: effiscene odometry" in res.output


def test_odometry_classical_writes_poses_and_plot(odo_root, tmp_path):
    seq = odo_root / "sequences" / "04"
    out, js = tmp_path / "out", tmp_path / "o.json"
    res = runner.invoke(app, ["odometry", str(seq), "-o", str(out), "--classical", "--threads", "1",
                              "--size", "96x320", "--json", str(js)])
    assert res.exit_code == 0, res.output
    poses = read_poses(out / "poses.txt")
    assert poses.shape == (FRAMES, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    gt = read_poses(odo_root / "poses" / "04.txt")
    # the chained trajectory follows the ground truth (metric stereo: no scale fit)
    err = np.linalg.norm(poses[:, :3, 3] - gt[:, :3, 3], axis=1)
    travelled = np.linalg.norm(gt[-1, :3, 3])
    assert travelled > 2.0 and err[-1] < 0.1 * travelled, (err, travelled)
    pic = read_image(out / "trajectory.png")
    assert pic.shape == (720, 720, 3)
    summary = json.loads(js.read_text())
    assert summary["frames"] == FRAMES and summary["ate_mean"] < 0.5


def test_predict_odometry_matches_chained_pairs(odo_root):
    """predict_odometry == chaining T_t1_t by hand (T_w_t1 = T_w_t @ inv(T_t1_t))."""
    from effiscene.io import read_calib
    from effiscene.io import read_image as rd

    seq = odo_root / "sequences" / "04"
    pl = ClassicalPipeline(threads=1, working_size=(96, 320))
    calls = []
    P = predict_odometry(seq, pl, progress=lambda d, n, name: calls.append((d, n)))
    assert P.shape == (FRAMES, 4, 4) and calls[-1] == (FRAMES - 1, FRAMES - 1)
    c = read_calib(seq / "calib.txt")
    T01 = pl(rd(seq / "image_2" / "000000.png"), rd(seq / "image_2" / "000001.png"),
             rd(seq / "image_3" / "000000.png"), c.K, c.baseline).T_t1_t
    np.testing.assert_allclose(P[1], np.linalg.inv(T01), atol=1e-9)


def test_draw_trajectory_places_points():
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = [0.0, 5.0, 10.0]  # straight ahead: a vertical line, going up the picture
    img = draw_trajectory(poses, size=200)
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    red[:30] = red[-40:] = False  # leave out the title and the legend text
    ys, xs = np.nonzero(red)
    assert xs.max() - xs.min() <= 12  # a vertical stroke (plus the start dot)
    assert ys.max() - ys.min() > 80 and abs(xs.mean() - 100) < 3  # centred
    with pytest.raises(ValueError, match=r"\(3, 3, 4\)"):
        draw_trajectory(poses[:, :3])


def test_gt_poses_path():
    assert gt_poses_path(Path("/data/odo/sequences/09")) == Path("/data/odo/poses/09.txt")


@pytest.mark.parametrize("case", ["missing_dir", "no_calib", "no_right", "one_frame", "no_models", "bad_size"])
def test_bad_sequences(case, odo_root, tmp_path):
    import shutil

    seq = tmp_path / "sequences" / "07"
    src = odo_root / "sequences" / "04"
    needle = "07"
    args_extra = ["--classical"]
    if case != "missing_dir":
        shutil.copytree(src, seq)
    if case == "no_calib":
        (seq / "calib.txt").unlink()
        needle = "calib.txt"
    elif case == "no_right":
        (seq / "image_3" / "000003.png").unlink()
        needle = "000003.png"
    elif case == "one_frame":
        for p in sorted((seq / "image_2").iterdir())[1:]:
            p.unlink()
        needle = "image_2"
    elif case == "no_models":
        args_extra = ["--models", str(tmp_path / "nomodels")]
        needle = "nomodels"
    elif case == "bad_size":
        args_extra = ["--classical", "--size", "64by208"]
        needle = "--size"
    out = tmp_path / "out"
    res = runner.invoke(app, ["odometry", str(seq), "-o", str(out), *args_extra])
    assert res.exit_code == 2, res.output
    assert needle in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not out.exists()
    assert not any(p.name.startswith(".out.partial") for p in tmp_path.iterdir())

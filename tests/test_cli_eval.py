"""`effiscene eval kitti2015|odometry` through the real CLI on tiny trees.

The dataset is a 2-frame KITTI-2015 layout, 12×20 (H≠W) with asymmetric
intrinsics (fx≠fy, cx≠cy), written with the io writers. Predictions equal to
the ground truth must score perfectly; hand-designed perturbations must give
hand-computed scores.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from effiscene.cli.main import app
from effiscene.io import (
    write_calib_cam_to_cam,
    write_disp_png,
    write_flow_png,
    write_image,
    write_pose_3x4,
    write_poses,
)

H, W = 12, 20
FX, FY, CX, CY, BASELINE = 50.0, 45.0, 9.5, 5.5, 0.5
FRAMES = ("000000", "000001")

FLOW_KEYS = {"epe_all", "epe_noc", "epe_occ", "epe_move", "epe_static", "fl_all", "fl_all_per_image"}
DEPTH_KEYS = {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "d1_all"}
SEG_KEYS = {"pixel_acc", "mean_acc", "mean_iou", "fw_iou"}
POSE_KEYS = {"rot_err_deg", "trans_err_m", "trans_err_rel"}

runner = CliRunner()


def _gt(i: int) -> dict:
    """Ground truth of frame i (hand-designed so perturbations have known scores).

    Flow: u = 120 px in the left half (x < 10), 2 px in the right half, v = 1;
    row 0 invalid; noc = occ minus rows 10–11. Disparity: 4 px left half, 8 px
    right half, row 11 invalid. obj_map: a 3×4 moving block (12 px) at a
    frame-dependent place.
    """
    flow = np.zeros((H, W, 2), np.float32)
    flow[:, :10, 0] = 120.0
    flow[:, 10:, 0] = 2.0
    flow[..., 1] = 1.0
    valid_occ = np.ones((H, W), bool)
    valid_occ[0] = False
    valid_noc = valid_occ.copy()
    valid_noc[10:] = False
    disp = np.where(np.arange(W)[None, :] < 10, 4.0, 8.0).repeat(H, axis=0).astype(np.float32)
    valid_disp = np.ones((H, W), bool)
    valid_disp[11] = False
    obj = np.zeros((H, W), np.uint8)
    obj[2 + i : 5 + i, 3 + 2 * i : 7 + 2 * i] = 1
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 1.0 + i)
    return dict(flow=flow, valid_occ=valid_occ, valid_noc=valid_noc, disp=disp, valid_disp=valid_disp,
                obj=obj, T=T)


def _write_dataset(root: Path) -> None:
    tr = root / "training"
    K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    P2 = np.hstack([K, np.zeros((3, 1))])
    P3 = P2.copy()
    P3[0, 3] = -FX * BASELINE
    rng = np.random.default_rng(0)
    for i, f in enumerate(FRAMES):
        g = _gt(i)
        for cam in ("image_2", "image_3"):
            for t in ("10", "11"):
                write_image(tr / cam / f"{f}_{t}.png", rng.random((H, W, 3)).astype(np.float32))
        write_flow_png(tr / "flow_occ" / f"{f}_10.png", g["flow"], g["valid_occ"])
        write_flow_png(tr / "flow_noc" / f"{f}_10.png", g["flow"], g["valid_noc"])
        write_disp_png(tr / "disp_occ_0" / f"{f}_10.png", g["disp"], g["valid_disp"])
        write_disp_png(tr / "disp_noc_0" / f"{f}_10.png", g["disp"], g["valid_disp"])
        (tr / "obj_map").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tr / "obj_map" / f"{f}_10.png"), g["obj"])
        write_calib_cam_to_cam(tr / "calib_cam_to_cam" / f"{f}.txt", P2, P3, image_hw=(H, W))
        write_pose_3x4(tr / "pose" / f"{f}.txt", g["T"])


def _write_pred(pred: Path, *, perturbed: bool = False, kinds=("flow", "flow_optical", "flow_rigid")) -> None:
    for i, f in enumerate(FRAMES):
        g = _gt(i)
        for kind in kinds:
            flow = g["flow"].copy()
            if perturbed and kind == "flow_rigid":
                flow += np.array([3.0, 4.0], np.float32)  # EPE 5 everywhere
            write_flow_png(pred / kind / f"{f}_10.png", flow)
        disp = g["disp"] * (1.5 if perturbed else 1.0)
        write_disp_png(pred / "disp_0" / f"{f}_10.png", disp)
        motion = np.zeros((H, W), np.uint8) if perturbed else (g["obj"] > 0).astype(np.uint8) * 255
        (pred / "motion").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(pred / "motion" / f"{f}_10.png"), motion)
        T = g["T"].copy()
        if perturbed:
            T[0, 3] += 0.1 * (1.0 + i)  # 10 % of |t_gt|
        write_pose_3x4(pred / "pose" / f"{f}.txt", T)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    _write_dataset(root)
    return root


def _run(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def test_eval_kitti2015_gt_as_prediction_is_perfect(dataset, tmp_path):
    pred = tmp_path / "pred"
    _write_pred(pred)
    out = tmp_path / "scores.json"
    res = _run("eval", "kitti2015", dataset, "--pred", pred, "--json", out)
    assert res.exit_code == 0, res.output
    assert "F^o" in res.output and "Abs Rel" in res.output and "Mean IoU" in res.output
    r = json.loads(out.read_text())
    assert set(r) == {"n", "flow", "flow_optical", "flow_rigid", "depth", "seg", "pose"}
    assert r["n"] == 2
    for kind in ("flow", "flow_optical", "flow_rigid"):
        assert set(r[kind]) == FLOW_KEYS
        for k in FLOW_KEYS:
            assert r[kind][k] == pytest.approx(0.0, abs=1e-9), (kind, k)
    assert set(r["depth"]) == DEPTH_KEYS and set(r["seg"]) == SEG_KEYS and set(r["pose"]) == POSE_KEYS
    assert r["depth"]["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert r["depth"]["a1"] == 1.0 and r["depth"]["d1_all"] == 0.0
    assert r["seg"] == {"pixel_acc": 1.0, "mean_acc": 1.0, "mean_iou": 1.0, "fw_iou": 1.0}
    assert r["pose"]["rot_err_deg"] == pytest.approx(0.0, abs=1e-6)
    assert r["pose"]["trans_err_m"] == pytest.approx(0.0, abs=1e-12)


def test_eval_kitti2015_perturbed_hand_values(dataset, tmp_path):
    pred = tmp_path / "pred"
    _write_pred(pred, perturbed=True, kinds=("flow", "flow_rigid"))
    out = tmp_path / "scores.json"
    res = _run("eval", "kitti2015", dataset, "--pred", pred, "--json", out)
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert set(r) == {"n", "flow", "flow_rigid", "depth", "seg", "pose"}  # no flow_optical/ folder
    fr = r["flow_rigid"]
    for k in ("epe_all", "epe_noc", "epe_occ", "epe_move", "epe_static"):
        assert fr[k] == pytest.approx(5.0, abs=1e-6), k
    # EPE 5 is < 5 % of |gt| ≈ 120 in the left half, an outlier on |gt| ≈ 2.2 in the right half
    assert fr["fl_all"] == pytest.approx(50.0) and fr["fl_all_per_image"] == pytest.approx(50.0)
    assert r["flow"]["epe_all"] == pytest.approx(0.0, abs=1e-9)
    d = r["depth"]
    g = np.array([FX * BASELINE / 4, FX * BASELINE / 8])  # GT depths, equal pixel counts
    p = g / 1.5
    assert d["abs_rel"] == pytest.approx(1 - 1 / 1.5)
    assert d["sq_rel"] == pytest.approx(np.mean((p - g) ** 2 / g))
    assert d["rmse"] == pytest.approx(math.sqrt(np.mean((p - g) ** 2)))
    assert d["rmse_log"] == pytest.approx(math.log(1.5))
    assert (d["a1"], d["a2"], d["a3"]) == (0.0, 1.0, 1.0)
    assert d["d1_all"] == pytest.approx(50.0)  # |Δd| = 2 px (no) on 4 px, 4 px (yes) on 8 px
    s = r["seg"]  # all predicted static; 12 of 240 pixels moving
    assert s["pixel_acc"] == pytest.approx(228 / 240)
    assert s["mean_acc"] == pytest.approx(0.5)
    assert s["mean_iou"] == pytest.approx(228 / 240 / 2)
    assert s["fw_iou"] == pytest.approx((228 / 240) ** 2)
    assert r["pose"]["trans_err_m"] == pytest.approx((0.1 + 0.2) / 2)
    assert r["pose"]["trans_err_rel"] == pytest.approx(0.1)
    assert r["pose"]["rot_err_deg"] == pytest.approx(0.0, abs=1e-6)


def test_eval_kitti2015_missing_and_malformed_prediction(dataset, tmp_path):
    pred = tmp_path / "pred"
    _write_pred(pred, kinds=("flow",))
    (pred / "flow" / "000001_10.png").unlink()
    res = _run("eval", "kitti2015", dataset, "--pred", pred)
    assert res.exit_code != 0
    assert "000001_10.png" in res.output
    assert len(res.output.strip().splitlines()) == 1
    (pred / "flow" / "000001_10.png").write_bytes(b"not a png")
    res = _run("eval", "kitti2015", dataset, "--pred", pred)
    assert res.exit_code != 0 and "000001_10.png" in res.output
    # a flow PNG of the wrong size names the file too
    write_flow_png(pred / "flow" / "000001_10.png", np.zeros((W, H, 2), np.float32))
    res = _run("eval", "kitti2015", dataset, "--pred", pred)
    assert res.exit_code != 0 and "000001_10.png" in res.output and "20×12" in res.output


def test_eval_kitti2015_empty_pred_and_missing_models(dataset, tmp_path):
    (tmp_path / "empty").mkdir()
    res = _run("eval", "kitti2015", dataset, "--pred", tmp_path / "empty")
    assert res.exit_code != 0 and "no predictions" in res.output
    res = _run("eval", "kitti2015", dataset, "--models", tmp_path / "nomodels")
    assert res.exit_code != 0 and "nomodels" in res.output
    assert len(res.output.strip().splitlines()) == 1


def _odometry_tree(root: Path, n: int = 6) -> np.ndarray:
    gt = np.stack([np.eye(4) for _ in range(n)])
    gt[:, 0, 3] = np.arange(n)  # 1 m a frame along x
    write_poses(root / "poses" / "09.txt", gt)
    (root / "sequences" / "09").mkdir(parents=True)
    return gt


def test_eval_odometry(tmp_path):
    root = tmp_path / "odo"
    gt = _odometry_tree(root, n=5)
    same = tmp_path / "same.txt"
    write_poses(same, gt)
    out = tmp_path / "ate.json"
    res = _run("eval", "odometry", root, "--seq", "9", "--pred", same, "--json", out)
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert set(r) == {"frames", "ate_mean", "ate_std"}
    assert r["frames"] == 5 and r["ate_mean"] == pytest.approx(0.0, abs=1e-12)
    # twice the scale is free under the least-squares scale
    doubled = gt.copy()
    doubled[:, :3, 3] *= 2
    write_poses(same, doubled)
    res = _run("eval", "odometry", root, "--seq", "09", "--pred", same, "--json", out)
    assert res.exit_code == 0 and json.loads(out.read_text())["ate_mean"] == pytest.approx(0.0, abs=1e-12)
    # 1 m y-offset on the middle frame: s = 30/31, ATE = sqrt(930/961)/5
    off = gt.copy()
    off[2, 1, 3] = 1.0
    write_poses(same, off)
    res = _run("eval", "odometry", root, "--seq", "09", "--pred", same, "--json", out)
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["ate_mean"] == pytest.approx(math.sqrt(930 / 961) / 5) and r["ate_std"] == 0.0
    assert "ATE mean" in res.output


def test_eval_odometry_errors(tmp_path):
    root = tmp_path / "odo"
    gt = _odometry_tree(root, n=6)
    res = _run("eval", "odometry", root, "--seq", "09", "--pred", tmp_path / "nope.txt")
    assert res.exit_code != 0 and "nope.txt" in res.output
    short = tmp_path / "short.txt"
    write_poses(short, gt[:5])
    res = _run("eval", "odometry", root, "--seq", "09", "--pred", short)
    assert res.exit_code != 0 and "short.txt" in res.output and "5 poses" in res.output
    res = _run("eval", "odometry", root, "--seq", "07", "--pred", short)
    assert res.exit_code != 0 and "07.txt" in res.output


def test_eval_help_has_examples():
    for cmd in ("kitti2015", "odometry"):
        res = _run("eval", cmd, "--help")
        assert res.exit_code == 0 and "Example: effiscene eval" in res.output


def test_eval_kitti2015_without_pred_runs_the_runtime(dataset, tmp_path, monkeypatch):
    """Without --pred: Pipeline.from_dir(models, threads) → the dataset runner into a temp folder → score."""
    import effiscene.runtime as rt

    calls = _capture_predict_kitti(monkeypatch)

    def from_dir(models_dir, threads=2, **kw):
        calls["models"] = Path(models_dir)
        calls["threads"] = threads
        return "pipeline"

    monkeypatch.setattr(rt.Pipeline, "from_dir", staticmethod(from_dir))
    models = tmp_path / "models"
    models.mkdir()
    out = tmp_path / "s.json"
    res = _run("eval", "kitti2015", dataset, "--models", models, "--threads", "1", "--json", out)
    assert res.exit_code == 0, res.output
    assert calls["models"] == models and calls["threads"] == 1 and calls["pipeline"] == "pipeline"
    assert not calls["out"].exists()  # the temporary folder is cleaned up
    r = json.loads(out.read_text())
    assert r["flow_rigid"]["fl_all"] == pytest.approx(50.0) and r["flow_optical"]["epe_all"] == 0.0


def test_eval_odometry_without_pred_runs_the_runtime(tmp_path, monkeypatch):
    import effiscene.runtime as rt

    root = tmp_path / "odo"
    gt = _odometry_tree(root, n=5)
    seen = {}

    def predict_odometry(seq_dir, pipeline, progress=None):
        seen["seq_dir"] = Path(seq_dir)
        return gt

    monkeypatch.setattr(rt.Pipeline, "from_dir", staticmethod(lambda models_dir, threads=2, **kw: "p"))
    monkeypatch.setattr(rt, "predict_odometry", predict_odometry)
    (tmp_path / "models").mkdir()
    out = tmp_path / "ate.json"
    res = _run("eval", "odometry", root, "--seq", "09", "--models", tmp_path / "models", "--json", out)
    assert res.exit_code == 0, res.output
    assert seen["seq_dir"] == root / "sequences" / "09"
    assert json.loads(out.read_text()) == {"frames": 5, "ate_mean": 0.0, "ate_std": 0.0}


# ----------------------------------------------------------------------------- pipeline options


def _capture_predict_kitti(monkeypatch) -> dict:
    """Replace eval's dataset run: remember the pipeline eval built and where it predicts, write
    fixed predictions there."""
    import effiscene.cli.eval as eval_mod
    from effiscene.runtime.runner import RunSummary

    seen: dict = {}

    def run_resumable(task, pipe, pipeline, workers=1, overwrite=False):
        seen["pipeline"], seen["out"] = pipeline, Path(task.out)
        _write_pred(Path(task.out), perturbed=True)
        names = task.names()
        return RunSummary(names=names, computed=list(names)), "computed"

    monkeypatch.setattr(eval_mod, "run_resumable", run_resumable)
    return seen


def test_eval_classical_size_and_rfm_options_reach_the_pipeline(dataset, tmp_path, monkeypatch):
    """eval takes infer's options: --classical --size --pnp-mask --no-rfm-evidence build that pipeline."""
    from effiscene.runtime import ClassicalPipeline

    seen = _capture_predict_kitti(monkeypatch)
    out = tmp_path / "s.json"
    res = _run("eval", "kitti2015", dataset, "--classical", "--size", "32x64", "--pnp-mask", "none",
               "--no-rfm-evidence", "--threads", "1", "--models", tmp_path / "nomodels", "--json", out)
    assert res.exit_code == 0, res.output
    p = seen["pipeline"]
    assert isinstance(p, ClassicalPipeline)
    assert p.working_size == (32, 64) and p.pnp_mask == "none" and p.evidence_rule is None
    assert p.backend.threads == 1
    assert json.loads(out.read_text())["flow_rigid"]["fl_all"] == pytest.approx(50.0)
    # the default: the classical peer applies the motion-evidence rule
    _run("eval", "kitti2015", dataset, "--classical", "--size", "32x64")
    assert seen["pipeline"].evidence_rule is not None and seen["pipeline"].pnp_mask == "photometric"
    assert seen["pipeline"].flow_refine == "none" and seen["pipeline"].pnp_refine == "none"
    assert seen["pipeline"].depth_refine == "none"
    _run("eval", "kitti2015", dataset, "--classical", "--size", "32x64", "--flow-refine", "variational",
         "--pnp-refine", "stereo", "--depth-refine", "variational")
    assert seen["pipeline"].flow_refine == "variational" and seen["pipeline"].pnp_refine == "stereo"
    assert seen["pipeline"].depth_refine == "variational"


def test_eval_odometry_classical(tmp_path, monkeypatch):
    import effiscene.runtime as rt
    from effiscene.runtime import ClassicalPipeline

    root = tmp_path / "odo"
    gt = _odometry_tree(root, n=5)
    seen = {}

    def predict_odometry(seq_dir, pipeline, progress=None):
        seen["pipeline"] = pipeline
        return gt

    monkeypatch.setattr(rt, "predict_odometry", predict_odometry)
    res = _run("eval", "odometry", root, "--seq", "09", "--classical", "--size", "32x96")
    assert res.exit_code == 0, res.output
    assert isinstance(seen["pipeline"], ClassicalPipeline) and seen["pipeline"].working_size == (32, 96)


def test_eval_refuses_images_under_32_px(dataset, tmp_path):
    """The 12x20 hand-made dataset is scored with --pred, but not fed to the networks (not upscaled):
    as in `infer --kitti`, every frame fails with the file named, nothing is scored, exit 1."""
    res = _run("eval", "kitti2015", dataset, "--classical", "--threads", "1")
    assert res.exit_code == 1 and "32 px" in res.output and "000000_10.png" in res.output, res.output
    assert "2 of 2 frames failed" in res.output, res.output


def test_eval_classical_end_to_end(tmp_path):
    """No stand-ins: the OpenCV pipeline predicts a small synthetic dataset and every kind is scored."""
    from effiscene.synth.writer import write_kitti2015

    dataset = tmp_path / "synth"
    write_kitti2015(dataset, 2, size=(48, 160))
    out = tmp_path / "s.json"
    res = _run("eval", "kitti2015", dataset, "--classical", "--size", "32x64", "--threads", "1", "--json", out)
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["n"] == 2
    for kind in ("flow", "flow_optical", "flow_rigid"):
        assert FLOW_KEYS <= set(r[kind]) and r[kind]["epe_all"] >= 0
    assert SEG_KEYS <= set(r["seg"]) and POSE_KEYS <= set(r["pose"])


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--size", "big"], "--size"),
        (["--size", "0x64"], "--size"),
        (["--pnp-mask", "bogus"], "--pnp-mask"),
        (["--pnp-refine", "bogus"], "--pnp-refine"),
        (["--flow-refine", "bogus"], "--flow-refine"),
        (["--depth-refine", "bogus"], "--depth-refine"),
        (["--variant", "bogus"], "--variant"),
        (["--classical", "--variant", "dnn"], "--classical"),
    ],
)
def test_eval_bad_pipeline_options(dataset, tmp_path, monkeypatch, args, needle):
    """A bad pipeline option is one line naming it, exit 2, before any prediction."""
    seen = _capture_predict_kitti(monkeypatch)
    res = _run("eval", "kitti2015", dataset, *args)
    assert res.exit_code == 2, res.output
    assert needle in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert "pipeline" not in seen


def test_pipeline_commands_share_the_pipeline_options():
    """infer, odometry, eval kitti2015 and eval odometry accept the same pipeline options."""
    import typer

    root = typer.main.get_command(app)
    wanted = {"--models", "--threads", "--variant", "--classical", "--int8", "--size", "--pnp-mask",
              "--pnp-refine", "--flow-refine", "--depth-refine", "--rfm-evidence", "--no-rfm-evidence"}
    commands = {"infer": root.commands["infer"], "odometry": root.commands["odometry"],
                "eval kitti2015": root.commands["eval"].commands["kitti2015"],
                "eval odometry": root.commands["eval"].commands["odometry"]}
    for name, cmd in commands.items():
        opts = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
        assert wanted <= opts, (name, sorted(wanted - opts))

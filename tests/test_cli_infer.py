"""`effiscene infer` through the real CLI on PNG files of a rendered synthetic pair (120×400, H≠W)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from effiscene.cli.main import app
from effiscene.geometry.pose import pose_error
from effiscene.io import (
    read_disp_png,
    read_flow_png,
    read_image,
    read_pose_3x4,
    write_calib_txt,
    write_image,
)
from effiscene.runtime import RESULT_FILES

runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tiny):
    return tiny.synth_scene(0)


@pytest.fixture(scope="module")
def pair(scene, tmp_path_factory) -> Path:
    """left_t.png, left_t1.png, right_t.png and calib.txt (KITTI odometry format)."""
    d = tmp_path_factory.mktemp("pair")
    write_image(d / "left_t.png", scene.left_t)
    write_image(d / "left_t1.png", scene.left_t1)
    write_image(d / "right_t.png", scene.right_t)
    K = scene.K
    P2 = np.hstack([K, np.zeros((3, 1))])
    P3 = np.hstack([K, np.array([[-K[0, 0] * scene.baseline], [0.0], [0.0]])])
    write_calib_txt(d / "calib.txt", P2, P3, P2, P3)
    return d


@pytest.fixture(scope="module")
def models(tiny, tmp_path_factory) -> Path:
    return tiny.make_tiny_models(tmp_path_factory.mktemp("models"))


def _args(pair: Path, out: Path, *extra: str) -> list[str]:
    return ["infer", str(pair / "left_t.png"), str(pair / "left_t1.png"), str(pair / "right_t.png"),
            "-o", str(out), *extra]


def _no_output_left(out: Path) -> bool:
    return not out.exists() and not any(p.name.startswith(f".{out.name}.partial") for p in out.parent.iterdir())


def _check_outputs(out: Path, H: int, W: int) -> None:
    for name in RESULT_FILES:
        assert (out / name).is_file(), name
    for name in ("flow.png", "flow_optical.png", "flow_rigid.png"):
        assert read_flow_png(out / name)[0].shape == (H, W, 2)
    assert read_disp_png(out / "disp.png")[0].shape == (H, W)
    assert np.load(out / "depth.npy").shape == (H, W)
    assert read_pose_3x4(out / "pose.txt").shape == (4, 4)
    for name in ("motion.png", "rigidity.png"):
        assert cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED).shape == (H, W)
    for name in RESULT_FILES:
        if name.endswith("_vis.png"):
            assert read_image(out / name).shape == (H, W, 3)
    json.loads((out / "report.json").read_text())


def test_help_has_example():
    res = runner.invoke(app, ["infer", "--help"])
    assert res.exit_code == 0 and "Example: effiscene infer" in res.output


def test_classical_without_models(pair, scene, tmp_path):
    out = tmp_path / "out"
    empty = tmp_path / "nomodels"
    empty.mkdir()
    res = runner.invoke(app, _args(pair, out, "--calib", str(pair / "calib.txt"), "--classical",
                                   "--models", str(empty), "--threads", "1"))
    assert res.exit_code == 0, res.output
    H, W = scene.left_t.shape[:2]
    _check_outputs(out, H, W)
    rot, trans, _ = pose_error(read_pose_3x4(out / "pose.txt"), scene.T_t1_t)
    assert rot < 0.5 and trans < 0.05
    rep = json.loads((out / "report.json").read_text())
    assert rep["backend"] == "opencv-classical" and rep["inputs"]["left_t"].endswith("left_t.png")
    assert rep["options"] == {"pnp_mask": "photometric", "pnp_refine": "none", "flow_refine": "none",
                              "depth_refine": "none", "brightness_guard": False, "exposure_match": False,
                              "wide_depth": False}


def test_no_wide_depth_is_recorded(pair, scene, models, tmp_path):
    """``--no-wide-depth`` turns the wide-range depth pass off: the run succeeds and report.json says so."""
    out = tmp_path / "out"
    res = runner.invoke(app, _args(pair, out, "--calib", str(pair / "calib.txt"), "--models", str(models),
                                   "--threads", "1", "--size", "64x208", "--no-wide-depth"))
    assert res.exit_code == 0, res.output
    _check_outputs(out, *scene.left_t.shape[:2])
    rep = json.loads((out / "report.json").read_text())
    assert rep["options"]["wide_depth"] is False and rep["depth_wide_pass"] is False


def test_a_darker_frame_t1_is_brought_back_and_reported(pair, scene, models, tmp_path):
    """Frame t+1 written at 0.7× the exposure: the networks' pipeline reads the ratio through the
    flow, says so on the console, and records it in report.json; --classical does not."""
    d = tmp_path / "dark"
    d.mkdir()
    for name in ("left_t.png", "right_t.png", "calib.txt"):
        (d / name).write_bytes((pair / name).read_bytes())
    write_image(d / "left_t1.png", 0.7 * scene.left_t1)
    res = runner.invoke(app, _args(d, tmp_path / "out", "--calib", str(d / "calib.txt"), "--models", str(models),
                                   "--threads", "1", "--size", "64x208"))
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["exposure_gain"] == pytest.approx(0.7, abs=0.05)
    assert "as bright as frame t" in res.output
    res = runner.invoke(app, _args(d, tmp_path / "cl", "--calib", str(d / "calib.txt"), "--classical", "--threads", "1",
                                   "--size", "64x208"))
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "cl" / "report.json").read_text())["exposure_gain"] == 1.0
    assert "as bright as frame t" not in res.output


def test_flow_refine_dis_is_recorded_and_changes_f_o(pair, scene, models, tmp_path):
    """``--flow-refine dis``, ``dis-fine`` (the default) and ``variational``: each run succeeds,
    report.json names it, and F^o differs between them on the same pair while the pose, which
    reads the variational flow in all three, is the same."""
    runs = {}
    for mode in ("variational", "dis", "dis-fine"):
        out = tmp_path / mode
        res = runner.invoke(app, _args(pair, out, "--calib", str(pair / "calib.txt"), "--models", str(models),
                                       "--threads", "1", "--size", "64x208", "--flow-refine", mode))
        assert res.exit_code == 0, res.output
        _check_outputs(out, *scene.left_t.shape[:2])
        assert json.loads((out / "report.json").read_text())["options"]["flow_refine"] == mode
        runs[mode] = (read_flow_png(out / "flow_optical.png")[0], read_pose_3x4(out / "pose.txt"))
    assert np.abs(runs["dis"][0] - runs["variational"][0]).max() > 0.1
    assert np.abs(runs["dis-fine"][0] - runs["dis"][0]).max() > 0.1
    np.testing.assert_allclose(runs["dis"][1], runs["variational"][1], atol=1e-6)
    np.testing.assert_allclose(runs["dis-fine"][1], runs["variational"][1], atol=1e-6)


def test_onnx_models_with_flag_calibration(pair, scene, models, tmp_path):
    out, js = tmp_path / "out", tmp_path / "r.json"
    K = scene.K
    res = runner.invoke(app, _args(
        pair, out, "--fx", str(K[0, 0]), "--fy", str(K[1, 1]), "--cx", str(K[0, 2]), "--cy", str(K[1, 2]),
        "--baseline", str(scene.baseline), "--models", str(models), "--threads", "1", "--size", "64x208",
        "--json", str(js)))
    assert res.exit_code == 0, res.output
    _check_outputs(out, *scene.left_t.shape[:2])
    rep = json.loads((out / "report.json").read_text())
    assert rep["providers"] == ["CPUExecutionProvider"]
    # the networks' defaults, recorded with the outputs they shaped
    assert rep["options"] == {"pnp_mask": "photometric", "pnp_refine": "stereo", "flow_refine": "dis-fine",
                              "depth_refine": "match+select", "brightness_guard": True, "exposure_match": True,
                              "wide_depth": True}
    assert rep["depth_wide_pass"] is False  # a street-like pair: not a close scene
    assert rep["models"]["flow"]["name"] == "tiny-flow" and rep["models"]["flow"]["version"] == "0.1.0"
    assert rep["working_size"][0] % 16 == 0 and rep["input_size"] == list(scene.left_t.shape[:2])
    np.testing.assert_allclose(rep["K"], K)
    assert json.loads(js.read_text())["timings_ms"] == rep["timings_ms"]


def test_dnn_variant(pair, models, tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(app, _args(pair, out, "--calib", str(pair / "calib.txt"), "--models", str(models),
                                   "--variant", "dnn", "--size", "64x208", "--threads", "1"))
    assert res.exit_code == 0, res.output
    assert json.loads((out / "report.json").read_text())["variant"] == "dnn"


def test_ground_truth_through_the_file_path(tiny, pair, scene, tmp_path, monkeypatch):
    """PNG files → pipeline (GT backend, resized to 64×208-ish and back) → KITTI PNGs → readers ≈ GT."""
    from effiscene.cli._common import PipelineOptions
    from effiscene.runtime import GroundTruthBackend, Pipeline

    def gt_pipeline(self, hint=""):  # exact flow: PnP reads it as it is
        return Pipeline(GroundTruthBackend(scene.flow, scene.disp), working_size=(64, 208), pnp_refine="none")

    monkeypatch.setattr(PipelineOptions, "build", gt_pipeline)
    out = tmp_path / "out"
    res = runner.invoke(app, _args(pair, out, "--calib", str(pair / "calib.txt")))
    assert res.exit_code == 0, res.output
    rot, trans, _ = pose_error(read_pose_3x4(out / "pose.txt"), scene.T_t1_t)
    assert rot < 0.01 and trans < 1e-3
    sm = tiny.smooth_mask(scene)
    st = sm & (scene.obj_map == 0) & scene.valid_noc
    flow, valid = read_flow_png(out / "flow.png")
    assert valid.all()
    e = np.linalg.norm(flow - scene.flow, axis=2)[st]
    assert np.median(e) < 0.02 and np.percentile(e, 99) < 0.1  # 1/64 px PNG quantisation included
    fo, _ = read_flow_png(out / "flow_optical.png")
    assert np.median(np.abs(fo - scene.flow)[sm]) < 0.02
    disp, dv = read_disp_png(out / "disp.png")
    d = np.abs(disp - scene.disp)[sm & dv]
    assert np.median(d) < 4e-3 and np.percentile(d, 99) < 0.1
    depth = np.load(out / "depth.npy")
    near = sm & (scene.depth_t < 30)
    np.testing.assert_allclose(depth[near], scene.depth_t[near], rtol=0.02)
    motion = cv2.imread(str(out / "motion.png"), cv2.IMREAD_UNCHANGED) == 255
    moving = scene.obj_map > 0
    assert motion[moving].mean() > 0.6 and motion[st].mean() < 0.02  # object borders blur at 63×211


def _bad(tiny, kind: str, pair: Path, tmp: Path, models: Path) -> tuple[list[str], str]:
    """CLI args for one bad-input case and the text the error must contain."""
    out = tmp / "out"
    calib = ["--calib", str(pair / "calib.txt")]
    if kind == "missing_file":
        a = _args(pair, out, *calib, "--classical")
        a[1] = str(tmp / "nope.png")
        return a, "nope.png"
    if kind == "unreadable_image":
        (tmp / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
        a = _args(pair, out, *calib, "--classical")
        a[2] = str(tmp / "broken.png")
        return a, "broken.png"
    if kind == "size_mismatch":
        img = read_image(pair / "right_t.png")
        write_image(tmp / "small_right.png", img[:, :-8])
        a = _args(pair, out, *calib, "--classical")
        a[3] = str(tmp / "small_right.png")
        return a, "small_right.png"
    if kind == "no_calibration":
        return _args(pair, out, "--classical"), "calibration"
    if kind == "incomplete_flags":
        return _args(pair, out, "--fx", "100", "--fy", "100", "--classical"), "--cx, --cy, --baseline"
    if kind == "bad_calib_file":
        (tmp / "calib_bad.txt").write_text("P2: 1 2 3\n")
        return _args(pair, out, "--calib", str(tmp / "calib_bad.txt"), "--classical"), "calib_bad.txt"
    if kind in ("wrong_kind", "wrong_version", "not_onnx", "no_models"):
        m = tmp / "models_bad"
        shutil.copytree(models, m)
        if kind == "wrong_kind":
            shutil.copy(models / "depth.onnx", m / "flow.onnx")
        elif kind == "wrong_version":
            tiny.save_tiny(m / "flow.onnx", "flow", tiny.tiny_meta("flow", format_version="9"))
        elif kind == "not_onnx":
            (m / "flow.onnx").write_bytes(b"nope")
        else:
            (m / "depth.onnx").unlink()
        return _args(pair, out, *calib, "--models", str(m)), ("depth.onnx" if kind == "no_models" else "flow.onnx")
    if kind == "both_modes":
        return _args(pair, out, *calib, "--kitti", str(tmp)), "not both"
    if kind == "dnn_classical":
        return _args(pair, out, *calib, "--classical", "--variant", "dnn"), "--classical"
    if kind == "bad_size":
        return _args(pair, out, *calib, "--classical", "--size", "256x"), "--size"
    if kind == "bad_pnp_mask":
        return _args(pair, out, *calib, "--classical", "--pnp-mask", "bogus"), "--pnp-mask"
    if kind == "bad_flow_refine":
        return _args(pair, out, *calib, "--models", str(models), "--flow-refine", "bogus"), "--flow-refine"
    if kind == "bad_depth_size":
        return _args(pair, out, *calib, "--models", str(models), "--depth-size", "16x16"), "--depth-size"
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind",
    ["missing_file", "unreadable_image", "size_mismatch", "no_calibration", "incomplete_flags", "bad_calib_file",
     "wrong_kind", "wrong_version", "not_onnx", "no_models", "both_modes", "dnn_classical", "bad_size",
     "bad_pnp_mask", "bad_flow_refine", "bad_depth_size"],
)
def test_bad_input_one_line_error_and_no_output(tiny, kind, pair, models, tmp_path):
    args, needle = _bad(tiny, kind, pair, tmp_path, models)
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output  # bad input, bad models included
    assert needle in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
    assert _no_output_left(tmp_path / "out")


def test_kitti_layout_with_progress(tiny, scene, tmp_path):
    tiny.write_kitti_layout(tmp_path / "kitti", [scene, scene])
    out, js = tmp_path / "sub", tmp_path / "s.json"
    res = runner.invoke(app, ["infer", "--kitti", str(tmp_path / "kitti"), "-o", str(out), "--classical",
                              "--threads", "1", "--size", "64x208", "--json", str(js)])
    assert res.exit_code == 0, res.output
    for d in ("flow", "disp_0", "flow_optical", "flow_rigid", "motion"):
        assert sorted(p.name for p in (out / d).iterdir()) == ["000000_10.png", "000001_10.png"]
    assert sorted(p.name for p in (out / "pose").iterdir()) == ["000000.txt", "000001.txt"]
    assert json.loads(js.read_text())["n"] == 2


def test_kitti_missing_root(tmp_path):
    res = runner.invoke(app, ["infer", "--kitti", str(tmp_path / "none"), "-o", str(tmp_path / "o"), "--classical"])
    assert res.exit_code != 0 and "none" in res.output and _no_output_left(tmp_path / "o")


def test_rfm_evidence_switch_reaches_the_report(tmp_path):
    """--classical applies the motion-evidence rule by default; --no-rfm-evidence is the paper's layer."""
    ex = Path(__file__).resolve().parents[1] / "examples"
    args = [str(ex / "left_t.png"), str(ex / "left_t1.png"), str(ex / "right_t.png"), "--calib", str(ex / "calib.txt"),
            "--classical", "--size", "128x416"]
    reps = {}
    for flag in ("--rfm-evidence", "--no-rfm-evidence"):
        out = tmp_path / flag.strip("-")
        res = CliRunner().invoke(app, ["infer", *args, flag, "-o", str(out)])
        assert res.exit_code == 0, res.output
        reps[flag] = json.loads((out / "report.json").read_text())
    on, off = reps["--rfm-evidence"], reps["--no-rfm-evidence"]
    assert on["rfm_evidence"]["tau"] == 0.03 and 0.0 < on["rfm_evidence"]["fraction"] < 1.0
    assert off["rfm_evidence"] is None
    assert on["moving_fraction"] < off["moving_fraction"]  # occlusions no longer read as motion


def test_a_missing_command_module_fails_loudly():
    """cli/main.py does not skip a command whose module cannot be imported."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['effiscene.cli.bench'] = None\n"
            "import effiscene.cli.main\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "ModuleNotFoundError" in res.stderr and "effiscene.cli.bench" in res.stderr


def test_depth_refine_full_changes_only_the_written_disparity(tmp_path):
    """``--depth-refine match+select+full`` on the bundled example frames with the OpenCV peer at a
    working size below the input: exit 0, report.json names it, the written disparity differs from
    ``match+select``'s, and the flows and the pose (which read the working size's) are the same."""
    ex = Path(__file__).resolve().parents[1] / "examples"
    args = [str(ex / "left_t.png"), str(ex / "left_t1.png"), str(ex / "right_t.png"), "--calib", str(ex / "calib.txt"),
            "--classical", "--size", "128x416", "--threads", "1"]
    runs = {}
    for mode in ("match+select", "match+select+full"):
        out = tmp_path / mode.replace("+", "_")
        res = CliRunner().invoke(app, ["infer", *args, "--depth-refine", mode, "-o", str(out)])
        assert res.exit_code == 0, res.output
        assert json.loads((out / "report.json").read_text())["options"]["depth_refine"] == mode
        runs[mode] = (read_disp_png(out / "disp.png")[0], read_flow_png(out / "flow.png")[0], read_pose_3x4(out / "pose.txt"))
    (d0, f0, T0), (d1, f1, T1) = runs["match+select"], runs["match+select+full"]
    assert d0.shape == d1.shape == cv2.imread(str(ex / "left_t.png")).shape[:2]
    assert np.mean(np.abs(d1 - d0) > 0.25) > 0.001  # the edges moved
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_array_equal(T1, T0)

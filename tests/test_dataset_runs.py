"""Resumable dataset runs (`infer --kitti`, `odometry`, `eval -o`) and the input checks, through the real CLI.

Small synthetic layouts (64×208) and the tiny ONNX models of test_runtime.py.
The interruption tests run the CLI in a subprocess and send it a real SIGINT
once the first frame is on disk; each frame is slowed by a sleep *after* it is
written (a wrapper around the task's ``run``), so the signal reliably lands
while a frame is in flight. No timed assertions.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from effiscene.cli.main import app
from effiscene.io import read_poses, write_image

runner = CliRunner()
SIZE = (64, 208)
N_FRAMES = 4

#: Runs the CLI with every frame slowed by $EFFISCENE_TEST_DELAY seconds after it is written.
_SLOW_CLI = """
import os, sys, time
from effiscene.runtime import runner
delay = float(os.environ["EFFISCENE_TEST_DELAY"])
for cls in (runner.KittiTask, runner.OdometryTask):
    def slow(self, pipeline, name, _run=cls.run):
        rec = _run(self, pipeline, name)
        time.sleep(delay)
        return rec
    cls.run = slow
from effiscene.cli.main import app
app(sys.argv[1:], prog_name="effiscene")
"""


@pytest.fixture(scope="module")
def scenes(tiny):
    return [tiny.synth_scene(i, size=SIZE) for i in range(N_FRAMES)]


@pytest.fixture(scope="module")
def kitti(tiny, scenes, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    tiny.write_kitti_layout(root, scenes)
    return root


@pytest.fixture(scope="module")
def models(tiny, tmp_path_factory) -> Path:
    return tiny.make_tiny_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def odo(tmp_path_factory) -> Path:
    from effiscene.synth import write_odometry

    root = tmp_path_factory.mktemp("odometry")
    write_odometry(root, N_FRAMES + 1, seed=0, size=SIZE, seq=4)
    return root / "sequences" / "04"


def _infer(kitti: Path, out: Path, models: Path, *extra) -> list[str]:
    return ["infer", "--kitti", str(kitti), "-o", str(out), "--models", str(models), "--threads", "1", *map(str, extra)]


def _odometry(seq: Path, out: Path, models: Path, *extra) -> list[str]:
    return ["odometry", str(seq), "-o", str(out), "--models", str(models), "--threads", "1", *map(str, extra)]


def _files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _mtimes(out: Path) -> dict[str, int]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in sorted(out.rglob("*")) if p.is_file()}


def _no_temp_files(out: Path) -> bool:
    return not [p for p in out.rglob("*") if p.name.startswith(".")]


def _run_interrupted(args: list[str], marker: Path, tmp_path: Path, delay: float = 1.5) -> subprocess.CompletedProcess:
    """Run ``effiscene ARGS`` slowed down; SIGINT it as soon as ``marker`` exists.

    The signal goes to the whole process group, as a terminal's Ctrl-C does (workers included).
    """
    env = dict(os.environ, EFFISCENE_TEST_DELAY=str(delay), COLUMNS="120")
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_CLI, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                out = proc.communicate()[0]
                raise AssertionError(f"no {marker} before the run ended (rc {proc.returncode}):\n{out}")
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        out = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, "")


# ----------------------------------------------------------------------------- interrupt and resume


@pytest.mark.parametrize("workers", [1, 2])
def test_infer_kitti_interrupted_resumes_to_the_uninterrupted_outputs(kitti, models, tmp_path, workers):
    ref = tmp_path / "ref"
    res = runner.invoke(app, _infer(kitti, ref, models))
    assert res.exit_code == 0, res.output

    out = tmp_path / "out"
    p = _run_interrupted(_infer(kitti, out, models, "--workers", workers), out / "frames" / "000000.json", tmp_path)
    assert p.returncode == 130, p.stdout
    assert "finishing the frame(s) in flight" in p.stdout and "not started" in p.stdout, p.stdout  # graceful stop
    done = sorted(q.stem for q in (out / "frames").iterdir())
    assert 1 <= len(done) < N_FRAMES, done  # stopped after the frame in flight
    assert _no_temp_files(out)
    ref_files = _files(ref)
    for rel, data in _files(out).items():  # what is there is complete and final
        assert ref_files[rel] == data, rel
    before = _mtimes(out)

    js = tmp_path / "resume.json"
    res = runner.invoke(app, _infer(kitti, out, models, "--json", js))
    assert res.exit_code == 0, res.output
    summary = json.loads(js.read_text())
    assert summary["resumed"] == done and summary["state"] == "resume"
    assert summary["computed"] == [f"{i:06d}" for i in range(N_FRAMES) if f"{i:06d}" not in done]
    assert _files(out) == ref_files  # byte-identical to the uninterrupted run
    after = _mtimes(out)
    for name in done:  # the finished frames were not written again
        for rel in (f"frames/{name}.json", f"flow/{name}_10.png", f"pose/{name}.txt"):
            assert after[rel] == before[rel], rel


def test_odometry_interrupted_resumes_to_the_uninterrupted_trajectory(odo, models, tmp_path):
    ref = tmp_path / "ref"
    res = runner.invoke(app, _odometry(odo, ref, models))
    assert res.exit_code == 0, res.output

    out = tmp_path / "out"
    p = _run_interrupted(_odometry(odo, out, models), out / "pairs" / "000000.txt", tmp_path)
    assert p.returncode == 130, p.stdout
    assert "finishing the frame(s) in flight" in p.stdout and "not started" in p.stdout, p.stdout
    done = sorted(q.stem for q in (out / "pairs").iterdir())
    assert 1 <= len(done) < N_FRAMES, done
    assert not (out / "poses.txt").exists() and not (out / "trajectory.png").exists()
    assert _no_temp_files(out)
    before = _mtimes(out)

    js = tmp_path / "o.json"
    res = runner.invoke(app, _odometry(odo, out, models, "--json", js))
    assert res.exit_code == 0, res.output
    run = json.loads(js.read_text())["run"]
    assert run["resumed"] == done and len(run["computed"]) == N_FRAMES - len(done)
    assert _files(out) == _files(ref)  # poses.txt and trajectory.png rebuilt from the pair files
    assert read_poses(out / "poses.txt").shape == (N_FRAMES + 1, 4, 4)
    after = _mtimes(out)
    assert all(after[f"pairs/{n}.txt"] == before[f"pairs/{n}.txt"] for n in done)


def test_a_damaged_frame_is_redone_not_trusted(kitti, models, tmp_path):
    out = tmp_path / "out"
    assert runner.invoke(app, _infer(kitti, out, models)).exit_code == 0
    ref = _files(out)
    (out / "flow" / "000002_10.png").write_bytes(b"\x89PNG broken")  # damaged after the run
    (out / "pose" / "000001.txt").unlink()
    js = tmp_path / "s.json"
    res = runner.invoke(app, _infer(kitti, out, models, "--json", js))
    assert res.exit_code == 0, res.output
    s = json.loads(js.read_text())
    assert s["computed"] == ["000001", "000002"] and s["resumed"] == ["000000", "000003"]
    assert _files(out) == ref


# ----------------------------------------------------------------------------- failures


@pytest.mark.parametrize("damage", ["corrupt_image", "missing_calib", "wrong_calib"])
def test_a_bad_frame_is_reported_and_the_others_are_written(tiny, scenes, models, tmp_path, damage):
    root = tmp_path / "kitti"
    tiny.write_kitti_layout(root, scenes)
    t = root / "training"
    if damage == "corrupt_image":
        (t / "image_2" / "000001_11.png").write_bytes(b"not a png at all")
    elif damage == "missing_calib":
        (t / "calib_cam_to_cam" / "000001.txt").unlink()
    else:  # the calibration of the full-resolution camera
        from effiscene.io import write_calib_cam_to_cam
        from effiscene.synth import kitti_intrinsics

        K = kitti_intrinsics((375, 1242))
        P2 = np.hstack([K, np.zeros((3, 1))])
        P3 = np.hstack([K, np.array([[-K[0, 0] * 0.54], [0], [0]])])
        write_calib_cam_to_cam(t / "calib_cam_to_cam" / "000001.txt", P2, P3, image_hw=(375, 1242))
    out, js = tmp_path / "out", tmp_path / "s.json"
    res = runner.invoke(app, _infer(root, out, models, "--json", js))
    assert res.exit_code == 1, res.output
    assert "000001" in res.output and "failed" in res.output
    s = json.loads(js.read_text())
    assert s["computed"] == ["000000", "000002", "000003"]
    assert [f["name"] for f in s["failed"]] == ["000001"]
    assert sorted(p.stem for p in (out / "frames").iterdir()) == ["000000", "000002", "000003"]
    assert not (out / "flow" / "000001_10.png").exists()


def test_odometry_with_a_corrupt_frame_writes_the_other_pairs_and_no_trajectory(odo, models, tmp_path):
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(odo, seq)
    (seq / "image_3" / "000002.png").write_bytes(b"garbage")  # the right image of pair 000002 only
    out, js = tmp_path / "out", tmp_path / "o.json"
    res = runner.invoke(app, _odometry(seq, out, models, "--json", js))
    assert res.exit_code == 1, res.output
    assert "000002" in res.output and "failed" in res.output
    run = json.loads(js.read_text())["run"]
    assert [f["name"] for f in run["failed"]] == ["000002"]
    assert sorted(p.stem for p in (out / "pairs").iterdir()) == ["000000", "000001", "000003"]
    assert not (out / "poses.txt").exists()
    shutil.copy(odo / "image_3" / "000002.png", seq / "image_3" / "000002.png")  # repaired: only it is redone
    res = runner.invoke(app, _odometry(seq, out, models, "--json", js))
    assert res.exit_code == 0, res.output
    assert json.loads(js.read_text())["run"]["computed"] == ["000002"]
    assert read_poses(out / "poses.txt").shape == (N_FRAMES + 1, 4, 4)


# ----------------------------------------------------------------------------- what produced OUT


def test_another_option_set_is_refused_and_overwrite_starts_afresh(kitti, models, tmp_path):
    out = tmp_path / "out"
    assert runner.invoke(app, _infer(kitti, out, models, "--size", "64x208")).exit_code == 0
    before = _files(out)
    res = runner.invoke(app, _infer(kitti, out, models, "--size", "96x320"))
    assert res.exit_code == 2, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
    assert "run.json" in res.output and "working_size" in res.output and "--overwrite" in res.output
    assert _files(out) == before  # nothing touched
    res = runner.invoke(app, _infer(kitti, out, models, "--size", "96x320", "--overwrite"))
    assert res.exit_code == 0, res.output
    assert json.loads((out / "run.json").read_text())["pipeline"]["working_size"] == [96, 320]
    assert _files(out) != before


def test_other_models_are_refused(tiny, kitti, models, tmp_path):

    out = tmp_path / "out"
    assert runner.invoke(app, _infer(kitti, out, models)).exit_code == 0
    other = tiny.make_tiny_models(tmp_path / "other")
    tiny.save_tiny(other / "flow.onnx", "flow", tiny.tiny_meta("flow", version="0.2.0"))
    res = runner.invoke(app, _infer(kitti, out, other))
    assert res.exit_code == 2 and "flow" in res.output and "run.json" in res.output, res.output


def test_outputs_without_a_run_record_are_not_mixed_into(kitti, models, tmp_path):
    out = tmp_path / "out"
    (out / "flow").mkdir(parents=True)
    res = runner.invoke(app, _infer(kitti, out, models))
    assert res.exit_code == 2 and "run.json" in res.output and "--overwrite" in res.output, res.output


# ----------------------------------------------------------------------------- workers and determinism


def test_two_workers_write_the_same_bytes_as_one(kitti, models, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    assert runner.invoke(app, _infer(kitti, one, models, "--threads", "2")).exit_code == 0
    js = tmp_path / "w.json"
    res = runner.invoke(app, _infer(kitti, two, models, "--threads", "2", "--workers", "2", "--json", js))
    assert res.exit_code == 0, res.output
    assert json.loads(js.read_text())["workers"] == 2
    a, b = _files(one), _files(two)
    assert a == b and len(a) == 1 + 7 * N_FRAMES  # run.json + 6 outputs and a record per frame


def test_single_pair_outputs_are_byte_identical_across_runs(scenes, models, tmp_path):
    from effiscene.io import write_calib_txt

    s = scenes[0]
    for name, img in (("l.png", s.left_t), ("l1.png", s.left_t1), ("r.png", s.right_t)):
        write_image(tmp_path / name, img)
    P2 = np.hstack([s.K, np.zeros((3, 1))])
    P3 = np.hstack([s.K, np.array([[-s.K[0, 0] * s.baseline], [0.0], [0.0]])])
    write_calib_txt(tmp_path / "calib.txt", P2, P3, P2, P3)
    outs = []
    for k in range(2):
        out = tmp_path / f"o{k}"
        res = runner.invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "l1.png"), str(tmp_path / "r.png"),
                                  "--calib", str(tmp_path / "calib.txt"), "--models", str(models), "--threads", "1",
                                  "-o", str(out)])
        assert res.exit_code == 0, res.output
        outs.append(_files(out))
    a, b = outs
    assert a.keys() == b.keys()
    for rel in a:
        if rel == "report.json":  # the per-stage milliseconds differ; everything else may not
            ra, rb = json.loads(a[rel]), json.loads(b[rel])
            assert ra.pop("timings_ms").keys() == rb.pop("timings_ms").keys()
            assert ra == rb
        else:
            assert a[rel] == b[rel], rel


# ----------------------------------------------------------------------------- inputs checked before trusted


@pytest.fixture(scope="module")
def pair(scenes, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pair")
    s = scenes[0]
    for name, img in (("l.png", s.left_t), ("l1.png", s.left_t1), ("r.png", s.right_t)):
        write_image(d / name, img)
    for name, img in (("tl.png", s.left_t[:20, :30]), ("tl1.png", s.left_t1[:20, :30]), ("tr.png", s.right_t[:20, :30])):
        write_image(d / name, img)
    return d


def _calib_file(path: Path, fx: float, cx: float, cy: float, fy: float | None = None) -> Path:
    from effiscene.io import write_calib_txt

    K = np.array([[fx, 0, cx], [0, fx if fy is None else fy, cy], [0, 0, 1]])
    P2 = np.hstack([K, np.zeros((3, 1))])
    P3 = np.hstack([K, np.array([[-fx * 0.54], [0.0], [0.0]])])
    return write_calib_txt(path, P2, P3, P2, P3)


def _case(kind: str, pair: Path, tmp: Path):
    imgs = [str(pair / n) for n in ("l.png", "l1.png", "r.png")]
    W = SIZE[1]
    if kind == "kitti_calib_on_small_images":  # KITTI's own calibration, images 64x208
        return imgs + ["--calib", str(_calib_file(tmp / "kitti.txt", 721.5, 609.6, 172.9))], "principal point"
    if kind == "focal_too_long":
        return imgs + ["--calib", str(_calib_file(tmp / "long.txt", 25.0 * W, W / 2, 32.0))], "fx ="
    if kind == "focal_too_short":
        return imgs + ["--calib", str(_calib_file(tmp / "short.txt", 0.05 * W, W / 2, 32.0))], "fx ="
    if kind == "pixel_aspect":
        return imgs + ["--calib", str(_calib_file(tmp / "aspect.txt", 120.0, W / 2, 32.0, fy=400.0))], "fy / fx"
    if kind == "nan_in_calib_file":
        p = _calib_file(tmp / "nan.txt", 120.0, W / 2, 32.0)
        import re

        p.write_text(re.sub(r"^P2: \S+", "P2: nan", p.read_text(), count=1, flags=re.M))
        return imgs + ["--calib", str(p)], "non-finite"
    flags = ["--fx", "120", "--fy", "120", "--cx", "100", "--cy", "30", "--baseline", "0.54"]
    if kind == "nan_flag":
        return imgs + [v if v != "100" else "nan" for v in flags], "--cx"
    if kind == "inf_flag":
        return imgs + [v if v != "0.54" else "inf" for v in flags], "--baseline"
    if kind == "cx_flag_outside":
        return imgs + [v if v != "100" else "500" for v in flags], "--fx/--fy/--cx/--cy/--baseline"
    if kind == "tiny_images":
        return [str(pair / n) for n in ("tl.png", "tl1.png", "tr.png")] + [
            "--fx", "20", "--fy", "20", "--cx", "15", "--cy", "10", "--baseline", "0.5"], "32 px"
    if kind == "tiny_size_option":
        return imgs + flags + ["--size", "16x52"], "--size"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["kitti_calib_on_small_images", "focal_too_long", "focal_too_short", "pixel_aspect",
                                  "nan_in_calib_file", "nan_flag", "inf_flag", "cx_flag_outside", "tiny_images",
                                  "tiny_size_option"])
def test_implausible_inputs_one_line_exit_2_nothing_written(kind, pair, models, tmp_path):
    args, needle = _case(kind, pair, tmp_path)
    out = tmp_path / "out"
    res = runner.invoke(app, ["infer", *args, "--models", str(models), "-o", str(out)])
    assert res.exit_code == 2, res.output
    assert needle in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_odometry_with_the_calibration_of_another_resolution(odo, models, tmp_path):
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(odo, seq)
    _calib_file(seq / "calib.txt", 721.5, 609.6, 172.9)
    out = tmp_path / "out"
    res = runner.invoke(app, _odometry(seq, out, models))
    assert res.exit_code == 2 and "calib.txt" in res.output and "principal point" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not out.exists()


def test_infer_help_tells_the_true_default_working_size():
    res = runner.invoke(app, ["infer", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    text = " ".join(res.output.replace("│", " ").split())  # rich's box, wrapped lines joined
    from effiscene.runtime.models import default_models_dir, load_model, model_path

    shipped = {net: load_model(model_path(default_models_dir(), "flow", flow_net=net), "flow").info.working_size
               for net in (None, "raft")}
    assert "working size the flow model declares (its train_size if none;" in text
    assert f"{shipped[None][0]}x{shipped[None][1]} for the bundled FastFlowCNN" in text
    assert f"{shipped['raft'][0]}x{shipped['raft'][1]} for the RAFT-small of --flow-net raft" in text
    assert "Default 256x832." not in text


def test_bundled_models_declare_the_size_the_help_names():
    from effiscene.runtime.models import default_models_dir, load_model

    d = default_models_dir()
    if not (d / "flow.onnx").is_file():
        pytest.skip("no bundled models")
    assert load_model(d / "flow.onnx", "flow", threads=1).info.working_size == (192, 624)
    assert load_model(d / "flow_raft.onnx", "flow", threads=1).info.train_size == (128, 416)


def test_eval_out_is_resumable_and_shares_the_infer_layout(models, tmp_path):
    from effiscene.synth.writer import write_kitti2015

    kitti = tmp_path / "synth"
    write_kitti2015(kitti, 2, size=SIZE)  # with ground truth
    out = tmp_path / "pred"
    assert runner.invoke(app, _infer(kitti, out, models)).exit_code == 0
    before = _mtimes(out)
    js = tmp_path / "scores.json"
    res = runner.invoke(app, ["eval", "kitti2015", str(kitti), "-o", str(out), "--models", str(models),
                              "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    assert "2 already done" in res.output
    after = _mtimes(out)
    assert all(after[k] == v for k, v in before.items() if k != "run.json")
    assert json.loads(js.read_text())["n"] == 2


def test_eval_out_with_a_failed_frame_exits_1_without_scores(models, tmp_path):
    from effiscene.synth.writer import write_kitti2015

    kitti = tmp_path / "synth"
    write_kitti2015(kitti, 2, size=SIZE)
    (kitti / "training" / "image_3" / "000001_10.png").write_bytes(b"broken")
    js = tmp_path / "scores.json"
    res = runner.invoke(app, ["eval", "kitti2015", str(kitti), "-o", str(tmp_path / "pred"), "--models", str(models),
                              "--threads", "1", "--json", str(js)])
    assert res.exit_code == 1 and "000001" in res.output, res.output
    assert not js.exists() and (tmp_path / "pred" / "frames" / "000000.json").is_file()

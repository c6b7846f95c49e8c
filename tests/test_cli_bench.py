"""``effiscene bench``: JSON contract (docs/DESIGN.md §6), required rows, errors. No timed assertions."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")
from typer.testing import CliRunner  # noqa: E402

from effiscene.cli.main import app  # noqa: E402
from effiscene.runtime.result import TIMING_KEYS  # noqa: E402


ROW_KEYS = {"method", "backend", "runtime_ms", "runtime_ms_min", "runtime_ms_max", "fps", "params_m",
            "seg_params_m", "stages_ms"}
#: Every stage the pipeline times itself (resize included, not the total), then io.
STAGE_KEYS = [k for k in TIMING_KEYS if k != "total"] + ["io"]


@pytest.fixture(scope="module")
def models(exported_models):
    return exported_models


def test_bench_json(models, tmp_path):
    ckpt, out = models
    js = tmp_path / "bench.json"
    res = CliRunner().invoke(app, ["bench", "--fps", "--runs", "2", "--warmup", "1", "--size", "64x192",
                                   "--models", str(out), "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert data["threads"] == 1 and data["size"] == [64, 192] and data["runs"] == 2
    assert isinstance(data["load_avg"], list) and data["providers"] == ["CPUExecutionProvider"]
    rows = {(r["method"], r["backend"]): r for r in data["rows"]}
    for key in [("EffiScene", "onnxruntime"), ("EffiScene (-dnn)", "onnxruntime"), ("EffiScene", "torch"),
                ("EffiScene (-dnn)", "torch"), ("OpenCV (DIS + SGBM)", "opencv")]:
        assert key in rows, sorted(rows)
    assert not any(b == "onnxruntime-int8" for _, b in rows)  # no *.int8.onnx in this folder
    for r in data["rows"]:
        assert ROW_KEYS <= set(r) and list(r["stages_ms"]) == STAGE_KEYS
        assert 0 < r["runtime_ms_min"] <= r["runtime_ms"] <= r["runtime_ms_max"]
        assert r["fps"] == pytest.approx(1000.0 / r["runtime_ms"], rel=0.01)
        assert all(v >= 0 for v in r["stages_ms"].values())
        # stages are parts of the whole call (medians of parts may not add up exactly)
        assert sum(r["stages_ms"].values()) <= 2.0 * r["runtime_ms_max"] + 1.0
        assert r["working_size"] == [64, 192]  # --size is input and working size by default
        # the flow model of each row: its metadata name (none for the classical row)
        assert r["flow_model"] == (None if r["backend"] == "opencv" else "FlowCNN (raft-small)")
    # parameters from the model metadata; the torch rows count the same weights
    ort, tch = rows[("EffiScene", "onnxruntime")], rows[("EffiScene", "torch")]
    assert ort["params_m"] == pytest.approx(tch["params_m"]) and ort["params_m"] > 0.5
    assert rows[("EffiScene (-dnn)", "onnxruntime")]["params_m"] > ort["params_m"]  # + PoseNet
    for r in data["rows"]:
        assert r["seg_params_m"] == pytest.approx(0.0033, abs=1e-4)  # 3,265 RfM parameters
    assert data["reference"][0]["runtime_ms"] == 93.0 and data["reference"][0]["fps"] == 10.74
    assert "FPS" in res.output and "10.74" in res.output and "P40" in res.output


def test_bench_torch_rows_run_depth_and_pose_where_the_onnx_rows_do(models, tmp_path):
    """At a working size below the models' own (64x208), the torch rows still run DepthCNN and
    PoseNet at the sizes their models declare, as the onnxruntime rows do: the same work is timed."""
    ckpt, out = models
    js = tmp_path / "bench.json"
    res = CliRunner().invoke(app, ["bench", "--fps", "--runs", "1", "--warmup", "0", "--size", "64x192",
                                   "--working-size", "48x144", "--models", str(out), "--threads", "1",
                                   "--json", str(js)])
    assert res.exit_code == 0, res.output
    rows = {(r["method"], r["backend"]): r for r in json.loads(js.read_text())["rows"]}
    for method in ("EffiScene", "EffiScene (-dnn)"):
        ort, tch = rows[(method, "onnxruntime")], rows[(method, "torch")]
        assert ort["working_size"] == tch["working_size"]
        assert ort["depth_working_size"] == tch["depth_working_size"] != tch["working_size"]
        assert ort["pose_working_size"] == tch["pose_working_size"]
    dnn = rows[("EffiScene (-dnn)", "torch")]
    assert dnn["pose_working_size"] != dnn["working_size"]
    assert rows[("EffiScene", "torch")]["pose_working_size"] is None


def test_bench_missing_models(tmp_path):
    empty = tmp_path / "nomodels"
    empty.mkdir()
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--warmup", "0", "--size", "64x192",
                                   "--models", str(empty), "--json", str(tmp_path / "b.json")])
    assert res.exit_code != 0
    line = res.output.strip().splitlines()[-1]
    assert "nomodels" in line and "flow.onnx" in line and "--classical-only" in line
    assert not (tmp_path / "b.json").exists()


def test_bench_classical_only(tmp_path):
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--classical-only", "--runs", "1", "--warmup", "0", "--size",
                                   "64x192", "--models", str(tmp_path / "none"), "--json", str(js)])
    assert res.exit_code == 0, res.output
    rows = json.loads(js.read_text())["rows"]
    assert [(r["method"], r["backend"]) for r in rows] == [("OpenCV (DIS + SGBM)", "opencv")]
    assert rows[0]["seg_params_m"] == 0.0  # fixed g: no learned boundary without models


def _bench_with_twin(models, tmp_path, kind: str) -> dict:
    """The JSON of a one-run bench of a copy of the exported folder in which ``kind``'s fp32 file
    stands in for its int8 twin."""
    import shutil

    ckpt, out = models
    folder = tmp_path / "m"
    shutil.copytree(out, folder)
    shutil.copy(folder / f"{kind}.onnx", folder / f"{kind}.int8.onnx")  # stands in for a quantized file
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--warmup", "0", "--size", "64x192", "--no-torch",
                                   "--models", str(folder), "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    return json.loads(js.read_text())


def test_bench_int8_rows(models, tmp_path):
    """With an int8 twin in the folder, int8 rows appear (the runtime picks *.int8.onnx)."""
    rows = _bench_with_twin(models, tmp_path, "flow")["rows"]
    backends = [(r["method"], r["backend"]) for r in rows]
    assert ("EffiScene", "onnxruntime-int8") in backends and ("EffiScene (-dnn)", "onnxruntime-int8") in backends
    assert not any(b == "torch" for _, b in backends)
    int8 = next(r for r in rows if r["backend"] == "onnxruntime-int8")
    assert int8["precision"] == "int8 (flow)" and int8["int8_networks"] == ["flow"]
    assert all(r["int8_networks"] is None for r in rows if r["backend"] != "onnxruntime-int8")


def test_bench_names_the_int8_networks_of_a_partial_int8_row(models, tmp_path):
    """A folder whose only int8 twin is the DepthCNN's gets int8 rows whose table says so
    ("onnxruntime-int8 (depth only)"), not rows that look like an int8 FlowCNN."""
    from rich.console import Console

    from effiscene.runtime.bench import bench_tables

    result = _bench_with_twin(models, tmp_path, "depth")
    int8 = [r for r in result["rows"] if r["backend"] == "onnxruntime-int8"]
    assert int8 and all(r["precision"] == "int8 (depth)" and r["int8_networks"] == ["depth"] for r in int8)
    con = Console(width=300, record=True)
    for t in bench_tables(result):
        con.print(t)
    text = con.export_text()
    assert "onnxruntime-int8 (depth only)" in text and "onnxruntime-int8 │" not in text


def test_bench_gives_no_int8_row_to_a_variant_without_an_int8_network(models, tmp_path):
    """A folder whose only int8 twin is PoseNet's: the -dnn variant gets its int8 row, the PnP
    variant (which runs no PoseNet) none, since it would time the fp32 row again under an int8 label."""
    result = _bench_with_twin(models, tmp_path, "pose")
    int8 = [(r["method"], r["int8_networks"]) for r in result["rows"] if r["backend"] == "onnxruntime-int8"]
    assert int8 == [("EffiScene (-dnn)", ["pose"])], int8
    assert any("no int8 row" in n for n in result.get("notes", [])), result.get("notes")


def test_bench_bad_size():
    res = CliRunner().invoke(app, ["bench", "--size", "big"])
    assert res.exit_code != 0 and "HxW" in res.output
    res = CliRunner().invoke(app, ["bench", "--working-size", "big"])
    assert res.exit_code != 0 and "HxW" in res.output


def test_bench_at_the_models_working_size(models, tmp_path):
    """--working-size model: the EffiScene rows run at the flow model's declared size (64x128)."""
    ckpt, out = models
    js = tmp_path / "bench.json"
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--warmup", "0", "--size", "128x256", "--no-torch",
                                   "--working-size", "model", "--models", str(out), "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    rows = {(r["method"], r["backend"]): r for r in json.loads(js.read_text())["rows"]}
    assert rows[("EffiScene", "onnxruntime")]["working_size"] == [64, 128]
    assert rows[("OpenCV (DIS + SGBM)", "opencv")]["working_size"] == [128, 256]
    assert "networks at 64x128" in res.output


def test_bench_times_depth_refines_side_by_side(models, tmp_path):
    """--depth-refine A,B: one set of EffiScene rows per value, labelled by it, each row reporting the
    refinement it ran (the OpenCV row its own, none); a value not among the pipeline's is a one-line
    error (exit 2) that writes nothing."""
    from effiscene.runtime.bench import run_bench

    ckpt, out = models
    js = tmp_path / "bench.json"
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--warmup", "0", "--size", "128x256", "--no-torch",
                                   "--working-size", "model", "--models", str(out), "--threads", "1",
                                   "--depth-refine", "match+select, match+select+full", "--json", str(js)])
    assert res.exit_code == 0, res.output
    rows = {(r["method"], r["backend"]): r for r in json.loads(js.read_text())["rows"]}
    for refine in ("match+select", "match+select+full"):
        for method in ("EffiScene", "EffiScene (-dnn)"):
            r = rows[(f"{method} (depth {refine})", "onnxruntime")]
            assert r["depth_refine"] == refine and r["working_size"] == [64, 128]
    assert rows[("OpenCV (DIS + SGBM)", "opencv")]["depth_refine"] == "none"
    assert len([k for k in rows if k[1] == "onnxruntime"]) == 4
    assert "depth match+select+full" in res.output
    bad = tmp_path / "bad.json"
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--models", str(out), "--depth-refine", "match+select,sharp",
                                   "--json", str(bad)])
    assert res.exit_code == 2 and "'sharp'" in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not bad.exists()
    with pytest.raises(ValueError, match="depth_refine"):
        run_bench(size=(64, 192), runs=1, warmup=0, classical_only=True, depth_refine="sharp")
    # without the option every EffiScene row runs the networks' own refinement, unlabelled
    plain = run_bench(size=(128, 256), runs=1, warmup=0, threads=1, models_dir=out, torch_rows=False,
                      working_size="model")
    assert {r["method"]: r["depth_refine"] for r in plain["rows"] if r["backend"] == "onnxruntime"} == {
        "EffiScene": "match+select", "EffiScene (-dnn)": "match+select"}


def test_bench_library_without_the_cli(tmp_path, monkeypatch):
    """run_bench and print_bench are library functions (what benchmarks/ scripts import)."""
    import io

    from rich.console import Console

    from effiscene.runtime.bench import STAGES, print_bench, run_bench

    assert list(STAGES) == STAGE_KEYS
    steps = []
    res = run_bench(size=(48, 96), runs=2, warmup=1, threads=1, models_dir=tmp_path / "none",
                    classical_only=True, log=steps.append)
    assert steps == ["warm-up 1/1", "run 1/2", "run 2/2"]
    (row,) = res["rows"]
    assert row["method"] == "OpenCV (DIS + SGBM)" and row["working_size"] == [48, 96]
    assert list(row["stages_ms"]) == STAGE_KEYS and res["runs"] == 2 and res["size"] == [48, 96]
    res["notes"] = ["machine busy: load average 9.00 on 2 CPUs before the run; ...", "a note"]
    out, err = io.StringIO(), io.StringIO()
    print_bench(res, Console(file=out, width=200), Console(file=err, width=200), skip_busy_note=True)
    text = out.getvalue()
    assert "OpenCV (DIS + SGBM)" in text and "EffiScene (paper)" in text and "10.74" in text
    assert all(k in text for k in STAGE_KEYS)
    assert err.getvalue().strip() == "note: a note"


def test_bench_module_needs_no_torch():
    """effiscene.runtime.bench imports (and runs the OpenCV row) with torch made unimportable."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from effiscene.runtime.bench import run_bench\n"
        "r = run_bench(size=(32, 64), runs=1, warmup=0, threads=1, classical_only=True, models_dir='/nonexistent')\n"
        "assert [x['backend'] for x in r['rows']] == ['opencv']\n"
        "assert sys.modules.get('torch') is None\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


# ----------------------------------------------------------------------------- two flow networks, memory


@pytest.fixture(scope="module")
def fast_models(tiny, tmp_path_factory):
    """A models folder exported (64x128) from a checkpoint whose FlowCNN is the fast one (flow_kind
    "fast", 2 refinements) beside a small DepthCNN, with its own weights.pt."""
    root = tmp_path_factory.mktemp("fast-export")
    ckpt = tiny.make_fast_checkpoint(root / "ckpt.pt")
    out = root / "models"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(ckpt), "-o", str(out), "--size", "64x128"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture()
def with_int8(models, tmp_path):
    """A copy of the shared models folder with a stand-in flow.int8.onnx (int8 rows appear)."""
    import shutil

    folder = tmp_path / "raft"
    shutil.copytree(models[1], folder)
    shutil.copy(folder / "flow.onnx", folder / "flow.int8.onnx")
    return folder


def _flow_only(fast_models, folder):
    """A folder holding only the fast flow.onnx (and a stand-in int8 twin)."""
    import shutil

    folder.mkdir()
    shutil.copy(fast_models / "flow.onnx", folder / "flow.onnx")
    shutil.copy(fast_models / "flow.onnx", folder / "flow.int8.onnx")
    return folder


def test_bench_two_flow_models_at_two_working_sizes(with_int8, fast_models, tmp_path):
    """--flow-models with a flow-only folder and --working-size model,HxW: rows for both flow
    networks, fp32 and int8, at both sizes, labelled by each flow model's name, in one run."""
    fast = _flow_only(fast_models, tmp_path / "fastflow")
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--fps", "--runs", "1", "--warmup", "0", "--size", "64x192", "--no-torch",
                                   "--models", str(with_int8), "--flow-models", str(fast),
                                   "--working-size", "model,64x192", "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert data["flow_models"] == [str(with_int8), str(fast)] and "memory" not in data
    raft, fastm = "EffiScene [FlowCNN (raft-small)]", "EffiScene [FastFlowCNN (fast-small)]"
    got: dict = {}
    for r in data["rows"]:
        assert ROW_KEYS | {"working_size", "flow_model", "flow_file"} <= set(r) and list(r["stages_ms"]) == STAGE_KEYS
        assert 0 < r["runtime_ms_min"] <= r["runtime_ms"] <= r["runtime_ms_max"]
        got.setdefault((r["method"], r["backend"]), []).append(r)
    for method, name in ((raft, "FlowCNN (raft-small)"), (fastm, "FastFlowCNN (fast-small)")):
        for backend in ("onnxruntime", "onnxruntime-int8"):
            rows = got[(method, backend)]
            assert sorted(tuple(r["working_size"]) for r in rows)[-1] == (64, 192) and len(rows) == 2
            assert len({tuple(r["working_size"]) for r in rows}) == 2  # the model's size and 64x192
            assert all(r["flow_model"] == name for r in rows)
    assert ("EffiScene (-dnn) [FastFlowCNN (fast-small)]", "onnxruntime") in got  # pose from --models
    assert got[(fastm, "onnxruntime-int8")][0]["flow_file"] == str((fast / "flow.int8.onnx").resolve())
    assert got[(fastm, "onnxruntime")][0]["flow_file"] == str((fast / "flow.onnx").resolve())
    assert got[(raft, "onnxruntime")][0]["flow_file"] == str((with_int8 / "flow.onnx").resolve())
    # the fast net runs with the --models folder's depth: the same depth parameters
    assert got[(fastm, "onnxruntime")][0]["params_m"] != got[(raft, "onnxruntime")][0]["params_m"]
    assert got[("OpenCV (DIS + SGBM)", "opencv")][0]["flow_model"] is None
    assert "FastFlowCNN (fast-small)" in res.output and "Working size" in res.output


def test_bench_full_flow_folder_torch_rows_and_memory(models, fast_models, tmp_path):
    """A complete models folder as --flow-models: its own weights.pt gives its torch rows; --memory
    reports the peak RSS of `effiscene infer` per flow model, a positive number, in the JSON."""
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--warmup", "0", "--size", "64x128", "--models",
                                   str(models[1]), "--flow-models", str(fast_models), "--flow-models", str(models[1]),
                                   "--memory", "--memory-size", "64x192", "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    keys = {(r["method"], r["backend"]) for r in data["rows"]}
    for name in ("FlowCNN (raft-small)", "FastFlowCNN (fast-small)"):
        assert (f"EffiScene [{name}]", "onnxruntime") in keys and (f"EffiScene [{name}]", "torch") in keys
    assert data["flow_models"] == [str(models[1]), str(fast_models)]  # the repeated folder once
    mem = data["memory"]
    assert mem["size"] == [64, 192] and mem["limit_mb"] == 1024.0
    assert [(r["flow_model"], r["backend"]) for r in mem["runs"]] == [
        ("FlowCNN (raft-small)", "onnxruntime"), ("FastFlowCNN (fast-small)", "onnxruntime")]
    for r in mem["runs"]:
        assert r["exit_code"] == 0, r.get("error")
        assert r["peak_rss_kib"] > 10_000 and r["peak_rss_mb"] == pytest.approx(r["peak_rss_kib"] / 1024, abs=0.1)
        assert len(r["working_size"]) == 2 and min(r["working_size"]) > 0  # infer's default: as infer reports
    assert mem["peak_rss_mb"] == max(r["peak_rss_mb"] for r in mem["runs"]) > 0
    assert "peak memory (RSS)" in res.output


def test_bench_memory_only(models, tmp_path):
    """--no-fps --memory: no timed rows, only the memory figure."""
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--no-fps", "--memory", "--memory-size", "48x96", "--models",
                                   str(models[1]), "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert data["rows"] == [] and data["memory"]["peak_rss_mb"] > 0
    (run,) = data["memory"]["runs"]
    assert run["method"] == "EffiScene" and run["flow_model"] == "FlowCNN (raft-small)"


def test_bench_flow_models_errors(models, tmp_path):
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(app, ["bench", "--runs", "1", "--warmup", "0", "--size", "64x192", "--models",
                                   str(models[1]), "--flow-models", str(tmp_path / "empty")])
    assert res.exit_code != 0 and "flow.onnx" in res.output.strip().splitlines()[-1]
    res = CliRunner().invoke(app, ["bench", "--working-size", "model,big"])
    assert res.exit_code != 0 and "HxW" in res.output


def test_flow_source_never_mixes_twins(with_int8, fast_models, tmp_path):
    """A flow-only folder takes the other kinds from the models folder, each kind's fp32 file and int8
    twin from the same folder: the models folder's flow.int8.onnx never stands beside another flow.onnx."""
    from effiscene.runtime.bench import flow_source

    fast = tmp_path / "fast"
    fast.mkdir()
    (fast / "flow.onnx").symlink_to(fast_models / "flow.onnx")
    got = flow_source(fast, with_int8, tmp_path / "tmp")
    names = sorted(p.name for p in got.iterdir())
    assert names == ["depth.onnx", "flow.onnx", "pose.onnx", "rfm_boundary.onnx"]
    assert (got / "flow.onnx").resolve() == (fast_models / "flow.onnx").resolve()
    assert (got / "depth.onnx").resolve() == (with_int8 / "depth.onnx").resolve()
    assert flow_source(fast_models, with_int8, tmp_path / "tmp") == fast_models  # complete: used as it is



def test_bench_on_the_users_own_frames(tmp_path):
    """``--frames`` times every row on the given images with their calibration: the input size is
    theirs, the JSON names them; calibration without frames, frames without calibration, frames with
    --size and a missing file are one-line errors (exit 2) that write nothing."""
    from pathlib import Path

    import numpy as np

    from effiscene.runtime.bench import BENCH_INPUT, run_bench

    ex = Path(__file__).resolve().parents[1] / "examples"
    imgs = [str(ex / f"{n}.png") for n in ("left_t", "left_t1", "right_t")]
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--classical-only", "--runs", "1", "--warmup", "0", "--frames", *imgs,
                                   "--calib", str(ex / "calib.txt"), "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert data["size"] == [256, 832] and data["input"] == ", ".join(imgs)
    assert [r["working_size"] for r in data["rows"]] == [[256, 832]]
    for args, what in (([], "missing calibration"), (["--calib", str(ex / "calib.txt"), "--size", "64x192"], "drop --size")):
        bad = tmp_path / "bad.json"
        res = CliRunner().invoke(app, ["bench", "--classical-only", "--runs", "1", "--frames", *imgs, *args,
                                       "--json", str(bad)])
        assert res.exit_code == 2 and what in res.output and len(res.output.strip().splitlines()) == 1, res.output
        assert not bad.exists()
    res = CliRunner().invoke(app, ["bench", "--classical-only", "--runs", "1", "--calib", str(ex / "calib.txt")])
    assert res.exit_code == 2 and "give the frames too" in res.output
    res = CliRunner().invoke(app, ["bench", "--classical-only", "--runs", "1", "--frames", imgs[0],
                                   str(tmp_path / "nope.png"), imgs[2], "--calib", str(ex / "calib.txt")])
    assert res.exit_code == 2 and "nope.png" in res.output
    # the library: frames of another size than the one asked for are refused; without frames the
    # bench's own scene is named
    z = np.zeros((32, 96, 3), np.float32)
    with pytest.raises(ValueError, match="frames must be 64x192"):
        run_bench(size=(64, 192), runs=1, warmup=0, classical_only=True, frames=(z, z, z, np.eye(3), 0.5))
    assert run_bench(size=(64, 192), runs=1, warmup=0, classical_only=True, models_dir=tmp_path)["input"] == BENCH_INPUT

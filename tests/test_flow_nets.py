"""Other flow networks in one models folder (``flow_NAME.onnx``, ``--flow-net NAME``).

The folder's ``flow.onnx`` stays the default; ``effiscene export --flow-net NAME``
writes another FlowCNN beside it without touching the rest, with the working
size it should run at in its metadata; ``infer``/``eval`` take it with
``--flow-net``; ``bench`` times every flow network of the folder in one run.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
from typer.testing import CliRunner  # noqa: E402

from effiscene.cli.main import app  # noqa: E402
from effiscene.errors import ModelError  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


# ----------------------------------------------------------------------------- runtime, tiny models


def test_flow_nets_lists_named_flow_files_only(tiny, tmp_path):
    from effiscene.runtime.models import flow_nets, model_path

    tiny.make_tiny_models(tmp_path)
    for name in ("flow_fast.onnx", "flow_fast.int8.onnx", "flow_b-2.onnx", "flow_Bad.onnx", "flow_.onnx"):
        tiny.save_tiny(tmp_path / name, "flow")
    assert flow_nets(tmp_path) == ["b-2", "fast"]  # no twins, no names the CLI could not take
    assert flow_nets(tmp_path / "missing") == []
    assert model_path(tmp_path, "flow", flow_net="fast").name == "flow_fast.onnx"
    assert model_path(tmp_path, "flow", int8=True, flow_net="fast").name == "flow_fast.int8.onnx"
    assert model_path(tmp_path, "depth", flow_net="fast").name == "depth.onnx"  # shared by every flow net
    with pytest.raises(ValueError, match="lower-case"):
        model_path(tmp_path, "flow", flow_net="../flow")


def test_pipeline_takes_the_named_flow_net_and_its_declared_working_size(tiny, tmp_path):
    """flow_alt.onnx declares working_size 48x160: the pipeline runs it there by default, never with
    the default network's int8 twin, while flow.onnx keeps its train_size 64x208."""
    from effiscene.runtime import Pipeline

    tiny.make_tiny_models(tmp_path)
    tiny.save_tiny(tmp_path / "flow_alt.onnx", "flow", tiny.tiny_meta("flow", name="alt", working_size="48x160"))
    tiny.save_tiny(tmp_path / "flow.int8.onnx", "flow")  # the default network's twin only
    base = Pipeline.from_dir(tmp_path, threads=1)
    assert base.working_size == (64, 208) and base.backend.flow_model.info.path.name == "flow.onnx"
    alt = Pipeline.from_dir(tmp_path, threads=1, flow_net="alt")
    assert alt.backend.flow_model.info.name == "alt" and alt.working_size == (48, 160)
    assert alt.depth_working_size == (64, 208)  # DepthCNN at its own train size, whatever the flow net
    assert Pipeline.from_dir(tmp_path, threads=1, flow_net="alt", working_size=(32, 96)).working_size == (32, 96)
    q = Pipeline.from_dir(tmp_path, threads=1, flow_net="alt", int8=True)
    assert q.backend.flow_model.info.path.name == "flow_alt.onnx"
    tiny.save_tiny(tmp_path / "flow_alt.int8.onnx", "flow", tiny.tiny_meta("flow", name="alt-q"))
    q = Pipeline.from_dir(tmp_path, threads=1, flow_net="alt", int8=True)
    assert q.backend.flow_model.info.path.name == "flow_alt.int8.onnx"
    with pytest.raises(ModelError, match=r"no flow network 'nope'.*flow_nope\.onnx.*: alt"):
        Pipeline.from_dir(tmp_path, threads=1, flow_net="nope")


def test_a_malformed_working_size_falls_back_to_the_train_size(tiny, tmp_path):
    from effiscene.runtime.models import parse_metadata

    meta = {f"effiscene.{k}": v for k, v in tiny.tiny_meta("flow", working_size="wide").items()}
    assert parse_metadata(tmp_path / "f.onnx", meta).working_size == (64, 208)
    meta["effiscene.working_size"] = "96x320"
    assert parse_metadata(tmp_path / "f.onnx", meta).working_size == (96, 320)


# ----------------------------------------------------------------------------- export, infer, bench


@pytest.fixture(scope="module")
def two_nets(exported_models, tiny, tmp_path_factory):
    """(models folder, fast checkpoint): the shared RAFT-small export with a fast FlowCNN (3 refinements,
    working size 48x144) exported beside it by `effiscene export --flow-net fast`."""
    root = tmp_path_factory.mktemp("two-nets")
    ckpt = tiny.make_fast_checkpoint(root / "fast.pt", seed=1, head_gain=10.0)
    folder = root / "models"
    shutil.copytree(exported_models[1], folder)
    shutil.copy(folder / "flow.onnx", folder / "flow.int8.onnx")  # a stand-in twin of the default net
    (folder / "flow_fast.int8.onnx").write_bytes(b"left from an older export")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    js = root / "export.json"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(ckpt), "-o", str(folder), "--size", "64x128",
                                   "--flow-net", "fast", "--flow-iters", "3", "--working-size", "48x144",
                                   "--json", str(js)])
    assert res.exit_code == 0, res.output
    report = json.loads(js.read_text())
    assert report["files"] == {"flow": "flow_fast.onnx"} and report["verify"]["flow"]["ok"]
    after = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert set(after) == set(before) - {"flow_fast.int8.onnx"} | {"flow_fast.onnx"}  # the stale twin went
    assert all(after[n] == before[n] for n in after if n != "flow_fast.onnx")  # the rest untouched
    assert "removed flow_fast.int8.onnx" in " ".join(res.output.split())
    return folder, ckpt


def test_exported_flow_net_is_the_fast_net_with_its_metadata(two_nets):
    """flow_fast.onnx is the checkpoint's FastFlowCNN with the exported refinements (torch parity on
    a size that is no multiple of 16), and declares the working size it was given."""
    from effiscene.export.metadata import read_metadata
    from effiscene.export.torch_bench import TorchBackend
    from effiscene.runtime.backends import OnnxBackend
    from effiscene.train.checkpoint import load_nets_and_config

    folder, ckpt = two_nets
    meta = read_metadata(folder / "flow_fast.onnx")
    assert meta["effiscene.name"] == "FastFlowCNN (fast-small)" and meta["effiscene.iters"] == "3"
    assert meta["effiscene.working_size"] == "48x144" and meta["effiscene.train_size"] == "64x128"
    assert "effiscene.working_size" not in read_metadata(folder / "flow.onnx")
    _, nets = load_nets_and_config(ckpt, flow_iters=3)
    rng = np.random.default_rng(5)
    a, b = (rng.random((72, 104, 3), dtype=np.float32) for _ in range(2))
    got = OnnxBackend.from_dir(folder, threads=1, flow_net="fast").flow(a, b)
    ref = TorchBackend(nets, threads=1).flow(a, b)
    assert np.abs(ref).max() > 0.1
    np.testing.assert_allclose(got, ref, atol=1e-3)
    raft = OnnxBackend.from_dir(folder, threads=1).flow(a, b)
    assert np.abs(raft - got).max() > 0.1  # flow.onnx is still the other network


def test_flow_only_export_replaces_the_default_flow_net_and_keeps_the_rest(two_nets, tmp_path):
    """`export --flow-only` makes a checkpoint's FlowCNN the folder's default flow.onnx: the old
    flow.int8.onnx (another network's twin) goes, every other file stays byte for byte, no weights.pt
    is written, and the runtime's default pipeline then runs the new network at its declared size."""
    from effiscene.export.metadata import read_metadata
    from effiscene.runtime import Pipeline

    src, ckpt = two_nets
    folder = tmp_path / "models"
    shutil.copytree(src, folder)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert "flow.int8.onnx" in before and "weights.pt" in before
    res = CliRunner().invoke(app, ["export", "--ckpt", str(ckpt), "-o", str(folder), "--size", "64x128",
                                   "--flow-only", "--flow-iters", "3", "--working-size", "48x144"])
    assert res.exit_code == 0, res.output
    after = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert set(after) == set(before) - {"flow.int8.onnx"}
    assert after["flow.onnx"] != before["flow.onnx"]
    assert all(after[n] == before[n] for n in after if n != "flow.onnx")
    assert "removed flow.int8.onnx" in " ".join(res.output.split())
    meta = read_metadata(folder / "flow.onnx")
    assert meta["effiscene.name"] == "FastFlowCNN (fast-small)" and meta["effiscene.working_size"] == "48x144"
    p = Pipeline.from_dir(folder, threads=1)
    assert p.working_size == (48, 144) and p.backend.depth_model.info.path.name == "depth.onnx"
    rng = np.random.default_rng(2)
    a, b = (rng.random((72, 104, 3), dtype=np.float32) for _ in range(2))
    np.testing.assert_allclose(p.backend.flow(a, b), Pipeline.from_dir(src, threads=1, flow_net="fast").backend.flow(a, b),
                               atol=1e-5)


def test_infer_with_flow_net_on_the_example_files(two_nets, tmp_path):
    from effiscene.io.images import read_image
    from effiscene.runtime import Pipeline

    folder, _ = two_nets
    ex = [str(EXAMPLES / n) for n in ("left_t.png", "left_t1.png", "right_t.png")]
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["infer", *ex, "--calib", str(EXAMPLES / "calib.txt"), "--models", str(folder),
                                   "--flow-net", "fast", "--threads", "1", "-o", str(out)])
    assert res.exit_code == 0, res.output
    report = json.loads((out / "report.json").read_text())
    assert report["models"]["flow"]["file"] == "flow_fast.onnx"
    assert report["models"]["depth"]["file"] == "depth.onnx"
    h, w = read_image(ex[0]).shape[:2]
    want = Pipeline.from_dir(folder, threads=1, flow_net="fast").working_size_for(h, w)
    assert tuple(report["working_size"]) == want and want[0] <= 48  # about the declared 48x144's area
    bad = tmp_path / "bad"
    res = CliRunner().invoke(app, ["infer", *ex, "--calib", str(EXAMPLES / "calib.txt"), "--models", str(folder),
                                   "--flow-net", "slow", "-o", str(bad)])
    line = res.output.strip().splitlines()[-1]
    assert res.exit_code != 0 and "flow_slow.onnx" in line and str(folder) in line and "fast" in line
    assert not bad.exists()
    res = CliRunner().invoke(app, ["infer", *ex, "--calib", str(EXAMPLES / "calib.txt"), "--classical",
                                   "--flow-net", "fast", "-o", str(bad)])
    assert res.exit_code == 2 and "--classical" in res.output and not bad.exists()


def test_bench_times_every_flow_net_of_the_folder(two_nets, tmp_path):
    """A models folder with flow_fast.onnx: both networks' rows in one run, labelled by name, the fast
    one at its declared working size, never with the default network's int8 twin; the same network
    exported with other refinements (--flow-models) is told apart by its refinement count."""
    folder, ckpt = two_nets
    other = tmp_path / "fast2"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(ckpt), "-o", str(other), "--size", "64x128",
                                   "--flow-net", "x"])
    assert res.exit_code == 0, res.output
    (other / "flow_x.onnx").rename(other / "flow.onnx")  # a flow-only folder, the checkpoint's 2 refinements
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--fps", "--runs", "1", "--warmup", "0", "--size", "64x192",
                                   "--working-size", "model", "--no-torch", "--models", str(folder),
                                   "--flow-models", str(other), "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert data["flow_models"] == [str(folder), str(folder / "flow_fast.onnx"), str(other)]
    rows = {(r["method"], r["backend"]): r for r in data["rows"]}
    assert ("EffiScene [FastFlowCNN (fast-small), 2 iters]", "onnxruntime") in rows
    fast = rows[("EffiScene [FastFlowCNN (fast-small), 3 iters]", "onnxruntime")]
    raft = rows[("EffiScene [FlowCNN (raft-small)]", "onnxruntime")]
    from effiscene.runtime import Pipeline

    own = [list(Pipeline.from_dir(folder, threads=1, flow_net=n).working_size_for(64, 192)) for n in ("fast", None)]
    assert [fast["working_size"], raft["working_size"]] == own and own[0] != own[1]  # each at its own size
    assert fast["flow_file"] == str((folder / "flow_fast.onnx").resolve())
    assert raft["flow_file"] == str((folder / "flow.onnx").resolve())
    assert ("EffiScene (-dnn) [FastFlowCNN (fast-small), 3 iters]", "onnxruntime") in rows  # pose.onnx shared
    assert rows[("EffiScene [FlowCNN (raft-small)]", "onnxruntime-int8")]["int8_networks"] == ["flow"]
    q = rows.get(("EffiScene [FastFlowCNN (fast-small), 3 iters]", "onnxruntime-int8"))
    assert q is None or "flow" not in q["int8_networks"]
    assert ("OpenCV (DIS + SGBM)", "opencv") in rows


# ----------------------------------------------------------------------------- the shipped fast network


def _shifted_real_pair(dx: int, dy: int) -> tuple[np.ndarray, np.ndarray]:
    """A 192x624 crop of a real photograph and the same crop moved by (dx, dy) px."""
    from skimage import data as skdata

    img = skdata.astronaut().astype(np.float32) / 255.0  # 512x512, not a reserved photograph
    wide = np.concatenate([img, img[:, ::-1]], axis=1)  # 512x1024, so that a 192x624 crop fits
    y0, x0 = 160, 200
    a = np.ascontiguousarray(wide[y0:y0 + 192, x0:x0 + 624])
    b = np.ascontiguousarray(wide[y0 - dy:y0 - dy + 192, x0 - dx:x0 - dx + 624])
    return a, b


SHIPPED_NETS = {  # flow_net -> (weights file, metadata name's start, declared working size)
    None: ("fast_flow.pt", "FastFlowCNN", "192x624"),
    "raft": ("weights.pt", "FlowCNN (raft-small)", None),
}


@pytest.mark.parametrize("flow_net", list(SHIPPED_NETS), ids=lambda n: n or "default")
def test_shipped_flow_nets_are_their_kept_weights_and_track_a_real_shift(flow_net):
    """models/flow.onnx (the default) is models/fast_flow.pt and models/flow_raft.onnx (``--flow-net
    raft``) the FlowCNN of models/weights.pt, each exported with the refinements and working size its
    metadata declares (torch parity on a real photograph), and each recovers a known shift of it."""
    from effiscene.export.metadata import read_metadata
    from effiscene.export.torch_bench import TorchBackend
    from effiscene.runtime.backends import OnnxBackend
    from effiscene.runtime.models import model_path
    from effiscene.train.checkpoint import load_nets_and_config

    models = Path(__file__).resolve().parents[1] / "models"
    weights, name, working = SHIPPED_NETS[flow_net]
    meta = read_metadata(model_path(models, "flow", flow_net=flow_net))
    assert meta["effiscene.name"].startswith(name) and meta.get("effiscene.working_size") == working
    _, nets = load_nets_and_config(models / weights, flow_iters=int(meta["effiscene.iters"]))
    dx, dy = 5, -3
    a, b = _shifted_real_pair(dx, dy)
    got = OnnxBackend.from_dir(models, threads=2, flow_net=flow_net).flow(a, b)
    ref = TorchBackend(nets, threads=2).flow(a, b)
    np.testing.assert_allclose(got, ref, atol=1e-2)
    inner = got[16:-16, 16:-16]
    # the medians are right to about half a pixel here (2026-12-22: v -3.45 and -3.50 for the FastFlowCNN's
    # working-size and textureless fine-tunes); mean EPE 0.61 / 0.63 px (FastFlowCNN), 1.26 px
    # (RAFT-small), against 5.8 px for zero flow
    assert abs(float(np.median(inner[..., 0])) - dx) < 0.6 and abs(float(np.median(inner[..., 1])) - dy) < 0.6
    assert float(np.linalg.norm(inner - np.array([dx, dy], np.float32), axis=-1).mean()) < 1.5


def test_shipped_folder_keeps_the_paper_network_one_flag_away():
    """The bundled folder: the FastFlowCNN is flow.onnx and DepthCNN depth.onnx, neither with an int8
    twin (their int8 errors are above the exporter's bar), RAFT-small is flow_raft.onnx with its twin,
    and --int8 never pairs a twin with another network."""
    from effiscene.runtime import Pipeline
    from effiscene.runtime.models import flow_nets

    models = Path(__file__).resolve().parents[1] / "models"
    assert flow_nets(models) == ["raft"] and not (models / "flow.int8.onnx").exists()
    fast = Pipeline.from_dir(models, threads=1, int8=True)
    raft = Pipeline.from_dir(models, threads=1, int8=True, flow_net="raft")
    assert fast.backend.flow_model.info.path.name == "flow.onnx" and fast.working_size == (192, 624)
    assert raft.backend.flow_model.info.path.name == "flow_raft.int8.onnx" and raft.working_size == (128, 416)
    assert not (models / "depth.int8.onnx").exists()
    assert fast.backend.depth_model.info.path.name == raft.backend.depth_model.info.path.name == "depth.onnx"


def test_bench_gives_no_torch_rows_for_weights_of_another_flow_network(two_nets, tmp_path):
    """A folder whose flow.onnx is the fast net beside a weights.pt holding RAFT-small: the torch rows
    would time another network under the same label, so there are none, and the notes say why."""
    folder, _ = two_nets
    swapped = tmp_path / "swapped"
    shutil.copytree(folder, swapped)
    (swapped / "flow.int8.onnx").unlink()
    shutil.copy(swapped / "flow_fast.onnx", swapped / "flow.onnx")
    (swapped / "flow_fast.onnx").unlink()
    js = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--fps", "--runs", "1", "--warmup", "0", "--size", "64x192",
                                   "--models", str(swapped), "--threads", "1", "--json", str(js)])
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    assert not [r for r in data["rows"] if r["backend"] == "torch"]
    assert any("no torch rows" in n and "parameters" in n for n in data["notes"]), data["notes"]
    assert ("EffiScene", "onnxruntime") in {(r["method"], r["backend"]) for r in data["rows"]}

"""ONNX export: files, metadata, ONNX-vs-torch parity on a second size, refusal, int8.

Tiny random-weight networks (small presets, 2 RAFT iterations, PoseNet) are
saved in the trainer's checkpoint format and exported once at 64x128 through
``effiscene export``; every test reads that folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
from typer.testing import CliRunner  # noqa: E402

from effiscene.cli.main import app  # noqa: E402

EXPORT_SIZE = (64, 128)


@pytest.fixture(scope="module")
def exported(exported_models):
    return exported_models


@pytest.fixture(scope="module")
def nets(exported):
    from effiscene.train.checkpoint import load_nets

    return load_nets(exported[0])


def test_files_and_report(exported):
    ckpt, out = exported
    names = sorted(p.name for p in out.iterdir())
    assert names == ["depth.onnx", "flow.onnx", "pose.onnx", "rfm_boundary.onnx", "weights.pt"]
    assert not list(out.parent.glob(".*partial*"))
    report = json.loads((out.parent / "export.json").read_text())
    for kind in ("flow", "depth", "rfm_boundary", "pose"):
        v = report["verify"][kind]
        assert v["ok"] and v["max_abs"] <= v["tol_max_abs"]
        if kind != "rfm_boundary":  # verified on a size other than the trace size
            assert tuple(v["size"]) != EXPORT_SIZE and v["size"][0] != v["size"][1]


def test_metadata_read_back(exported, nets):
    from effiscene.export.metadata import read_metadata
    from effiscene.runtime.models import load_model, model_path

    _, out = exported
    counts = {
        "flow": sum(p.numel() for p in nets["flow"].parameters()),
        "depth": sum(p.numel() for p in nets["depth"].parameters()),
        "rfm_boundary": 3265,
        "pose": sum(p.numel() for p in nets["pose"].parameters()),
    }
    for kind, n in counts.items():
        meta = read_metadata(model_path(out, kind))
        assert meta["effiscene.kind"] == kind
        assert meta["effiscene.format_version"] == "1"
        assert meta["effiscene.version"] == __import__("effiscene").__version__
        assert meta["effiscene.params"] == str(n)
        assert meta["effiscene.train_size"] == "64x128"
        assert "tests-synthetic" in meta["effiscene.train_data"]
        assert meta["effiscene.normalisation"]
        # the runtime accepts the file as the right kind and finds its tensors
        info = load_model(model_path(out, kind), kind, threads=1).info
        assert info.kind == kind
    flow = read_metadata(model_path(out, "flow"))
    assert flow["effiscene.iters"] == "2" and flow["effiscene.size_divisor"] == "8"
    assert flow["effiscene.upsample"] == "bilinear"
    depth = read_metadata(model_path(out, "depth"))
    assert depth["effiscene.size_divisor"] == str(nets["depth"].size_divisor)
    from effiscene.rfm import constants as C

    rfm = read_metadata(model_path(out, "rfm_boundary"))
    assert float(rfm["effiscene.alpha"]) == C.ALPHA == 20.0
    assert float(rfm["effiscene.residual_q"]) == C.RESIDUAL_Q and float(rfm["effiscene.floor_px"]) == C.FLOOR_PX
    assert float(rfm["effiscene.evidence_tau"]) == 0.0  # the checkpoint's rule: off
    assert float(rfm["effiscene.evidence_delta"]) == C.EVIDENCE_DELTA
    # opset and dynamic axes
    m = onnx.load(str(model_path(out, "flow")), load_external_data=False)
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= 17
    dims = [d.dim_param or d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    assert dims[0] == "batch" and dims[2] == "height" and dims[3] == "width"


@pytest.mark.parametrize("kind,size", [("flow", (80, 112)), ("depth", (96, 160)), ("pose", (96, 160)),
                                       ("rfm_boundary", None)])
def test_parity_on_another_size(exported, nets, kind, size):
    """ORT (the written file) vs torch (the checkpoint) on a size never used by the export."""
    from effiscene.export.onnx_export import wrap_network
    from effiscene.export.verify import TOLERANCES, make_inputs, run_onnx, run_torch
    from effiscene.runtime.models import model_path

    _, out = exported
    net = nets["rfm" if kind == "rfm_boundary" else kind]
    feeds = make_inputs(kind, size or (0, 0), seed=5)
    got = run_onnx(model_path(out, kind), feeds)
    ref = run_torch(wrap_network(kind, net), kind, feeds)
    assert got.shape == ref.shape
    expect = {"flow": (1, 2) + size, "depth": (1, 1) + size, "pose": (1, 4, 4)} if size else {}
    if kind in expect:
        assert got.shape == expect[kind]
    tol = TOLERANCES[kind]
    assert np.abs(got - ref).max() <= tol.max_abs
    assert np.abs(got - ref).mean() <= tol.mean_abs
    assert np.abs(ref).max() > 0  # not a trivially zero comparison
    if kind == "pose":  # a rigid transform: R orthonormal, last row (0, 0, 0, 1)
        R = got[0, :3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.allclose(got[0, 3], [0, 0, 0, 1])


def test_corrupted_export_is_refused(tmp_path, exported, monkeypatch):
    """A graph whose weights differ from torch's is refused: exit != 0, nothing written."""
    import effiscene.export.onnx_export as oe

    original = oe._postprocess

    def corrupt(model, meta):
        original(model, meta)
        if meta.get("effiscene.kind") == "depth":
            from onnx import numpy_helper

            for init in model.graph.initializer:
                arr = numpy_helper.to_array(init)
                if arr.dtype == np.float32 and arr.ndim >= 1:  # weights and biases 10 % too large
                    init.CopyFrom(numpy_helper.from_array((arr * 1.1).astype(arr.dtype), init.name))
        return model

    monkeypatch.setattr(oe, "_postprocess", corrupt)
    out = tmp_path / "models"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(exported[0]), "-o", str(out), "--size", "64x128"])
    assert res.exit_code != 0
    msg = res.output.strip()
    assert "depth.onnx" in msg and "disagree" in msg and "max |Δ|" in msg
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no staging folder or partial file left behind


def test_bad_inputs(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["export", "--ckpt", str(tmp_path / "nope.pt"), "-o", str(tmp_path / "m")])
    assert res.exit_code == 2 and "nope.pt" in res.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = runner.invoke(app, ["export", "--ckpt", str(bad), "-o", str(tmp_path / "m")])
    assert res.exit_code != 0 and "bad.pt" in res.output
    res = runner.invoke(app, ["export", "--ckpt", str(bad), "-o", str(tmp_path / "m"), "--size", "64by128"])
    assert res.exit_code != 0
    assert not (tmp_path / "m").exists()


def test_verify_export_reports_the_difference():
    from effiscene.errors import ModelError
    from effiscene.export.onnx_export import export_to_model
    from effiscene.export.verify import verify_export

    class Tiny(torch.nn.Module):
        def __init__(self, scale: float) -> None:
            super().__init__()
            self.lin = torch.nn.Linear(100, 1)
            self.scale = scale

        def forward(self, hist):
            return torch.sigmoid(self.scale * self.lin(hist))

    torch.manual_seed(0)
    a = Tiny(1.0)
    model = export_to_model("rfm_boundary", a, (0, 0))
    ok = verify_export("rfm_boundary", a, model.SerializeToString(), (0, 0))
    assert ok.ok and ok.max_abs < 1e-6
    b = Tiny(1.0)
    b.load_state_dict(a.state_dict())
    b.scale = 1.01  # ~1 % off: far beyond g's 1e-5 tolerance
    with pytest.raises(ModelError, match=r"max \|Δ\| = [0-9.e-]+ g \(tolerance 1e-05\)"):
        verify_export("rfm_boundary", b, model.SerializeToString(), (0, 0), name="rfm_boundary.onnx")


def test_sizes_helpers():
    from effiscene.export import metadata
    from effiscene.export.verify import verify_size_for
    from effiscene.sizes import parse_hw

    assert metadata.parse_hw is parse_hw  # one HxW parser, re-exported
    assert parse_hw("256x832") == (256, 832) and parse_hw("64X128") == (64, 128)
    with pytest.raises(ValueError, match="HxW"):
        parse_hw("256")
    res = CliRunner().invoke(app, ["export", "--ckpt", "x.ckpt", "-o", "out", "--size", "64x"])
    assert res.exit_code == 2 and "--size" in res.output
    for size, div in (((64, 128), 8), ((64, 128), 32), ((256, 832), 64), ((96, 96), 32)):
        h, w = verify_size_for(size, div)
        assert h % div == 0 and w % div == 0 and h != w
        assert h != size[0] and w != size[1]


def test_restore_identity_initializers():
    """A Conv bias read through Identity(shared initializer) becomes a plain initializer."""
    from onnx import TensorProto, helper, numpy_helper

    from effiscene.export.quantize import restore_identity_initializers

    w = numpy_helper.from_array(np.ones((2, 1, 1, 1), np.float32), "w")
    b = numpy_helper.from_array(np.zeros(2, np.float32), "b_shared")
    nodes = [
        helper.make_node("Identity", ["b_shared"], ["b1"]),
        helper.make_node("Conv", ["x", "w", "b1"], ["y"]),
    ]
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 4, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 4, 4])], [w, b],
    )
    model = helper.make_model(graph)
    assert restore_identity_initializers(model) == 1
    assert [n.op_type for n in model.graph.node] == ["Conv"]
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    assert "b1" in inits and np.array_equal(inits["b1"], np.zeros(2, np.float32))
    onnx.checker.check_model(model)


def test_int8_flow(tmp_path, exported, nets):
    """Static QDQ int8 of the flow graph: int8 convs, measured error in its metadata, any size."""
    from onnx import numpy_helper

    from effiscene.export.metadata import read_metadata
    from effiscene.export.quantize import calibration_frames, feeds_from_frames, output_error, quantize_model
    from effiscene.export.verify import make_inputs, run_onnx
    from effiscene.runtime.models import model_path

    _, out = exported
    fp32 = onnx.load(str(model_path(out, "flow")))
    frames = calibration_frames(None, EXPORT_SIZE, n=3)
    feeds = feeds_from_frames("flow", frames)
    dst = tmp_path / "flow.int8.onnx"
    meta = {p.key: p.value for p in fp32.metadata_props}
    res = quantize_model("flow", fp32, dst, feeds[:2], feeds[2:], metadata=meta)
    assert res.ok and res.path == dst and res.error <= 0.1
    q = onnx.load(str(dst))
    ops = [n.op_type for n in q.graph.node]
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    int8_weights = [t for t in q.graph.initializer if t.data_type == onnx.TensorProto.INT8]
    n_convs = sum(1 for n in fp32.graph.node if n.op_type == "Conv")
    assert len(int8_weights) >= n_convs  # every conv weight quantized (per-channel s8)
    assert any(numpy_helper.to_array(t).ndim == 4 for t in int8_weights)
    # the sampling-coordinate path (gather indices) stays float: no DequantizeLinear feeds it
    from effiscene.nn.common import quantization_exclude

    keep = set(quantization_exclude(fp32))
    assert keep and res.excluded_nodes >= len(keep)
    dq_out = {o for n in q.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    kept = [n for n in q.graph.node if n.name in keep]
    assert kept and not any(i in dq_out for n in kept for i in n.input)
    got = read_metadata(dst)
    assert got["effiscene.kind"] == "flow" and got["effiscene.int8_calib_size"] == "64x128"
    assert float(got["effiscene.int8_epe_vs_fp32"]) == pytest.approx(res.error, rel=1e-4)
    # recompute the stored error independently
    again = output_error("flow", run_onnx(dst, feeds[2]), run_onnx(model_path(out, "flow"), feeds[2]))
    assert again == pytest.approx(res.error, rel=1e-3, abs=1e-6)
    # the int8 graph keeps dynamic shapes: it runs at another size
    other = make_inputs("flow", (72, 144), seed=3)
    assert run_onnx(dst, other).shape == (1, 2, 72, 144)
    # a bar it cannot meet: nothing written
    from effiscene.export import quantize as qmod

    strict = tmp_path / "strict.int8.onnx"
    old = dict(qmod.INT8_BARS)
    try:
        qmod.INT8_BARS["flow"] = 0.0
        res2 = quantize_model("flow", fp32, strict, feeds[:2], feeds[2:], metadata=meta)
    finally:
        qmod.INT8_BARS.clear()
        qmod.INT8_BARS.update(old)
    assert not res2.ok and res2.path is None and not strict.exists()


def test_output_error_by_hand():
    from effiscene.export.quantize import output_error

    a = np.zeros((1, 2, 2, 3), np.float32)
    b = a.copy()
    b[0, 0, 0, 0], b[0, 1, 0, 0] = 3.0, 4.0  # one pixel off by a 3-4-5 vector
    assert output_error("flow", a, b) == pytest.approx(5.0 / 6.0)
    T = np.eye(4)[None]
    T2 = T.copy()
    T2[0, 0, 3] = 0.12
    assert output_error("pose", T, T2) == pytest.approx(0.01)


def test_torch_backend_matches_onnx_backend(exported):
    """The bench's torch rows run the same weights as its onnxruntime rows."""
    from effiscene.export.torch_bench import torch_backend_from_checkpoint
    from effiscene.export.verify import smooth_texture
    from effiscene.runtime.backends import OnnxBackend

    _, out = exported
    tb = torch_backend_from_checkpoint(out / "weights.pt", threads=1)
    ob = OnnxBackend.from_dir(out, threads=1, need_pose=True)
    rng = np.random.default_rng(0)
    a, b = smooth_texture(64, 96, rng), smooth_texture(64, 96, rng)
    np.testing.assert_allclose(tb.flow(a, b), ob.flow(a, b), atol=1e-3)
    np.testing.assert_allclose(tb.disparity(a, b), ob.disparity(a, b), atol=1e-3)
    np.testing.assert_allclose(tb.pose(a, b), ob.pose(a, b), atol=1e-5)
    h = rng.random(100).astype(np.float32)
    h /= h.sum()
    assert tb.boundary(h) == pytest.approx(ob.boundary(h), abs=1e-5)
    assert tb.size_divisor == ob.size_divisor and tb.has_pose
    assert tb.params["rfm_boundary"] == 3265
    assert tb.rfm_evidence == ob.rfm_evidence  # the same RfM rule in both rows (off for this checkpoint)


def _kitti_layout(root: Path, n: int, size: tuple[int, int]) -> Path:
    """A minimal KITTI-2015 layout of ``n`` textured triples (PNG, 8-bit)."""
    import cv2

    from effiscene.export.verify import smooth_texture

    rng = np.random.default_rng(1)
    for sub in ("image_2", "image_3"):
        (root / "training" / sub).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        for sub, suffix in (("image_2", "_10"), ("image_2", "_11"), ("image_3", "_10")):
            img = (smooth_texture(size[0] + 11, size[1] + 30, rng) * 255).astype(np.uint8)  # resized on read
            cv2.imwrite(str(root / "training" / sub / f"{i:06d}{suffix}.png"), img)
    return root


def test_export_int8_cli(tmp_path, exported):
    """`export --int8 --calib-data`: int8 twins with their measured error, loadable by the runtime."""
    from effiscene.export.metadata import read_metadata
    from effiscene.export.quantize import calibration_frames
    from effiscene.runtime import Pipeline

    calib = _kitti_layout(tmp_path / "calib", 3, EXPORT_SIZE)
    frames = calibration_frames(calib, EXPORT_SIZE, n=3)
    assert len(frames) == 3 and frames[0][0].shape == (64, 128, 3) and frames[0][0].dtype == np.float32
    out = tmp_path / "models"
    js = tmp_path / "e.json"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(exported[0]), "-o", str(out), "--size", "64x128",
                                   "--int8", "--calib-data", str(calib), "--calib-frames", "3", "--json", str(js)])
    assert res.exit_code == 0, res.output
    report = json.loads(js.read_text())
    for kind in ("flow", "depth", "pose"):
        q = report["int8"][kind]
        path = out / f"{kind}.int8.onnx"
        assert q["ok"] and path.is_file(), q
        meta = read_metadata(path)
        assert float(meta["effiscene.int8_epe_vs_fp32"]) == pytest.approx(q["error"], rel=1e-4)
        assert float(meta["effiscene.int8_epe_vs_fp32"]) <= q["bar"]
        assert meta["effiscene.kind"] == kind and meta["effiscene.format_version"] == "1"
    assert not (out / "rfm_boundary.int8.onnx").exists()  # 3,265 parameters: nothing to gain
    pipe = Pipeline.from_dir(out, threads=1, variant="dnn", working_size=(64, 192), int8=True)
    a, b, c = (np.ascontiguousarray(f) for f in frames[0])
    import cv2

    big = [cv2.resize(x, (192, 64)) for x in (a, b, c)]
    K = np.array([[100.0, 0, 95.0], [0, 90.0, 31.0], [0, 0, 1]])
    r = pipe(big[0], big[1], big[2], K, 0.5)
    assert r.flow.shape == (64, 192, 2) and np.isfinite(r.flow).all()
    assert r.models["flow"]["file"] == "flow.int8.onnx"
    # re-export without --int8 into the same folder: the old int8 twins are removed
    res = CliRunner().invoke(app, ["export", "--ckpt", str(exported[0]), "-o", str(out), "--size", "64x128"])
    assert res.exit_code == 0, res.output
    assert not list(out.glob("*.int8.onnx")) and (out / "flow.onnx").is_file()
    assert "removed flow.int8.onnx" in " ".join(res.output.split())


def test_calibration_frames_errors(tmp_path):
    from effiscene.errors import InputError
    from effiscene.export.quantize import calibration_frames

    with pytest.raises(InputError, match="image_2"):
        calibration_frames(tmp_path, (64, 128))
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    (tmp_path / "training" / "image_3").mkdir(parents=True)
    with pytest.raises(InputError, match="triples"):
        calibration_frames(tmp_path, (64, 128))


def test_float_inputs_for_excluded_consumers():
    """An excluded node reading a quantized tensor gets the float tensor back; dead Q/DQ go."""
    from onnx import TensorProto, helper, numpy_helper

    from effiscene.export.quantize import float_inputs_for

    def graph(with_other_consumer: bool):
        inits = [numpy_helper.from_array(np.array(0.1, np.float32), "s"),
                 numpy_helper.from_array(np.array(128, np.uint8), "z")]
        nodes = [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["xq"], name="q"),
                 helper.make_node("DequantizeLinear", ["xq", "s", "z"], ["xd"], name="dq"),
                 helper.make_node("Floor", ["xd"], ["idx"], name="floor")]
        outs = [helper.make_tensor_value_info("idx", TensorProto.FLOAT, [4])]
        if with_other_consumer:
            nodes.append(helper.make_node("Relu", ["xd"], ["r"], name="relu"))
            outs.append(helper.make_tensor_value_info("r", TensorProto.FLOAT, [4]))
        g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4])], outs, inits)
        return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])

    m = graph(True)
    assert float_inputs_for(m, {"floor"}) == 1
    by = {n.name: n for n in m.graph.node}
    assert list(by["floor"].input) == ["x"] and list(by["relu"].input) == ["xd"]  # others stay quantized
    assert {"q", "dq"} <= set(by)
    m = graph(False)
    float_inputs_for(m, {"floor"})
    assert [n.name for n in m.graph.node] == ["floor"] and len(m.graph.initializer) == 0
    onnx.checker.check_model(m)
    from effiscene.export.verify import run_onnx

    x = np.array([0.26, 1.97, -0.5, 3.04], np.float32)  # 8-bit (step 0.1) would round these
    np.testing.assert_array_equal(run_onnx(m.SerializeToString(), {"x": x}), np.floor(x))


def test_flow_iters_override_reaches_onnx_metadata_and_weights(tmp_path, exported):
    """--flow-iters exports a different RAFT iteration count, recorded in flow.onnx and weights.pt."""
    from effiscene.export.metadata import read_metadata
    from effiscene.train.checkpoint import load_nets_and_config

    out = tmp_path / "models"
    res = CliRunner().invoke(
        app, ["export", "--ckpt", str(exported[0]), "-o", str(out), "--size", "64x128", "--flow-iters", "3"]
    )
    assert res.exit_code == 0, res.output
    assert read_metadata(out / "flow.onnx")["effiscene.iters"] == "3"
    assert read_metadata(exported[1] / "flow.onnx")["effiscene.iters"] == "2"  # the checkpoint's
    back_cfg, back = load_nets_and_config(out / "weights.pt")
    assert back["flow"].iters == 3 and back_cfg.model.flow_iters == 3
    res = CliRunner().invoke(
        app, ["export", "--ckpt", str(exported[0]), "-o", str(tmp_path / "m0"), "--flow-iters", "0"]
    )
    assert res.exit_code != 0 and not (tmp_path / "m0").exists()


def test_convex_upsampling_flow_exports_with_parity(tmp_path):
    """A small-preset FlowCNN with a trained-looking convex mask head exports and matches torch at a 2nd size."""
    from effiscene.export.metadata import read_metadata
    from effiscene.runtime.backends import OnnxBackend
    from effiscene.train.checkpoint import load_nets
    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.config import default_config
    from effiscene.train.stages import build_nets

    cfg = default_config(stage=1)
    cfg.model.flow_iters = 2
    cfg.model.flow_upsample = "convex"
    cfg.model.flow_mask_dim = 32
    cfg.data.size = [64, 128]
    torch.manual_seed(3)
    nets = build_nets(cfg.model)
    with torch.no_grad():  # a mask far from the bilinear start, and a non-zero flow
        for p in nets["flow"].update.mask_head.parameters():
            p.add_(0.5 * torch.randn_like(p))
        for p in nets["flow"].update.flow_head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ckpt = save_checkpoint(tmp_path / "ckpt.pt", nets=nets, config=cfg, step=1)
    out = tmp_path / "models"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(ckpt), "-o", str(out), "--size", "64x128"])
    assert res.exit_code == 0, res.output
    assert read_metadata(out / "flow.onnx")["effiscene.upsample"] == "convex"
    back = load_nets(out / "weights.pt")["flow"]
    rng = np.random.default_rng(0)
    a, b = (rng.random((72, 104, 3), dtype=np.float32) for _ in range(2))  # neither export size
    with torch.no_grad():
        ref = back(*(torch.from_numpy(x.transpose(2, 0, 1).copy())[None] for x in (a, b)))[0].permute(1, 2, 0).numpy()
    got = OnnxBackend.from_dir(out, threads=1).flow(a, b)
    assert got.shape == (72, 104, 2) and np.abs(ref).max() > 0.05
    np.testing.assert_allclose(got, ref, atol=1e-3)


def test_fast_flow_exports_with_parity_and_int8_covering_its_refinement(tiny, tmp_path):
    """flow_kind = "fast" (issue 13): `effiscene export --int8` writes it with its metadata, the
    int8 twin quantises the refinement block too and stays close to fp32 on a smooth shift, and the
    runtime runs it at a size that is no multiple of 16 as torch does."""
    from effiscene.export.metadata import read_metadata
    from effiscene.export.torch_bench import TorchBackend
    from effiscene.export.verify import run_onnx, shift_image, smooth_texture
    from effiscene.runtime.backends import OnnxBackend
    from effiscene.train.checkpoint import load_nets

    ckpt = tiny.make_fast_checkpoint(tmp_path / "ckpt.pt", head_gain=10.0)
    out, js = tmp_path / "models", tmp_path / "export.json"
    res = CliRunner().invoke(app, ["export", "--ckpt", str(ckpt), "-o", str(out), "--size", "64x128", "--int8",
                                   "--json", str(js)])
    assert res.exit_code == 0, res.output
    meta = read_metadata(out / "flow.onnx")
    assert meta["effiscene.name"] == "FastFlowCNN (fast-small)" and meta["effiscene.iters"] == "2"
    assert meta["effiscene.size_divisor"] == "16" and meta["effiscene.upsample"] == "bilinear"
    report = json.loads(js.read_text())
    assert report["verify"]["flow"]["ok"] and report["verify"]["flow"]["size"] != [64, 128]
    q = report["int8"]["flow"]
    assert q["file"] == "flow.int8.onnx" and q["error"] <= q["bar"] and "update block fp32" not in q["strategy"]
    qm = onnx.load(str(out / "flow.int8.onnx"))
    producer = {o: n.op_type for n in qm.graph.node for o in n.output}
    refine = [n for n in qm.graph.node if n.op_type == "Conv" and "/update/" in n.name]
    assert refine and all(producer.get(n.input[0]) == "DequantizeLinear" for n in refine)  # int8 inputs
    assert all(producer.get(n.input[1]) == "DequantizeLinear" for n in refine)  # and int8 weights
    rng = np.random.default_rng(4)
    a = smooth_texture(64, 128, rng)
    b = shift_image(a, 3.0, -1.0)
    feeds = {"image1": a.transpose(2, 0, 1)[None].copy(), "image2": b.transpose(2, 0, 1)[None].copy()}
    f32, f8 = run_onnx(out / "flow.onnx", feeds), run_onnx(out / "flow.int8.onnx", feeds)
    assert np.abs(f32).max() > 0.1
    assert float(np.sqrt(((f8 - f32) ** 2).sum(axis=1)).mean()) < 0.1
    back = load_nets(out / "weights.pt")
    assert type(back["flow"]).__name__ == "FastFlowCNN" and back["flow"].iters == 2
    a2, b2 = (rng.random((72, 104, 3), dtype=np.float32) for _ in range(2))  # padded to 80x112 inside
    got = OnnxBackend.from_dir(out, threads=1).flow(a2, b2)
    ref = TorchBackend(back, threads=1).flow(a2, b2)  # the same padding, in torch
    assert got.shape == (72, 104, 2) and np.abs(ref).max() > 0.1
    np.testing.assert_allclose(got, ref, atol=1e-3)

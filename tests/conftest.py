"""Shared fixtures and helpers of the test suite.

- ``one_torch_thread``: one torch thread for a module.
- Tiny ONNX models with the runtime's tensor names and metadata, built with
  ``onnx.helper`` (no torch): ``models_dir`` (a folder of them, per session) and the
  ``tiny`` namespace (``tiny.save_tiny``, ``tiny.make_tiny_models``, ``tiny.tiny_meta``,
  ``tiny.rfm_weights``, ``tiny.FLOW_BIAS`` …) for tests that build their own.
- ``exported_models``: ``(checkpoint, models folder)`` of tiny random torch networks
  (small presets, 2 RAFT iterations, PoseNet) exported once per session at 64x128 through
  ``effiscene export`` (needs torch; skipped without it).
- ``tiny.make_fast_checkpoint(path, seed, head_gain)``: a trainer checkpoint of a random fast
  FlowCNN (flow-only, stage 1), for the export, bench and flow-network tests.
- Synthetic scenes: ``scene`` (one rendered pair with ground truth), and
  ``tiny.synth_scene`` / ``tiny.smooth_mask`` / ``tiny.write_kitti_layout``.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from effiscene.runtime.models import FORMAT_VERSION, INPUT_NAMES, MODEL_FILES, OUTPUT_NAMES


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a test module: on a shared machine it avoids OpenMP spin
    collapse (restored afterwards). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ----------------------------------------------------------------------------- tiny ONNX models and scenes

FLOW_BIAS = (1.5, -0.5)  # the tiny flow net outputs ≈ this constant flow
RFM_SEED = 3


def tiny_meta(kind: str, **extra: str) -> dict[str, str]:
    m = {
        "kind": kind,
        "format_version": FORMAT_VERSION,
        "version": "0.1.0",
        "name": f"tiny-{kind}",
        "train_size": "64x208",
        "size_divisor": {"flow": "8", "depth": "16", "pose": "8", "rfm_boundary": "1"}[kind],
        "iters": "1",
        "params": "0",
        "normalisation": "none",
        "train_data": "random",
    }
    if kind == "rfm_boundary":
        m.update(alpha="12.5", residual_q="0.95", floor_px="0.75")
    m.update(extra)
    return m


def rfm_weights() -> dict[str, np.ndarray]:
    """The boundary MLP weights of the tiny rfm_boundary model (100-32-1)."""
    r = np.random.default_rng(RFM_SEED)
    return {
        "w1": r.normal(0, 0.3, (32, 100)).astype(np.float32),
        "b1": r.normal(0, 0.1, (32,)).astype(np.float32),
        "w2": r.normal(0, 0.3, (1, 32)).astype(np.float32),
        "b2": np.array([0.2], np.float32),
    }


def build_tiny(kind: str, meta: dict[str, str] | None = None, input_names=None):
    """A tiny ONNX ModelProto of ``kind`` with the runtime's tensor names and metadata."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    ins = list(input_names or INPUT_NAMES[kind])
    (out,) = OUTPUT_NAMES[kind]
    r = np.random.default_rng(0)
    nodes, inits = [], []
    img = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, ["B", 3, "H", "W"])  # noqa: E731
    if kind in ("flow", "depth"):
        co = 2 if kind == "flow" else 1
        w = (r.normal(0, 0.004, (co, 6, 3, 3))).astype(np.float32)
        b = np.array(FLOW_BIAS if kind == "flow" else [0.5], np.float32)
        inits += [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")]
        nodes.append(helper.make_node("Concat", ins, ["x"], axis=1))
        if kind == "flow":
            nodes.append(helper.make_node("Conv", ["x", "w", "b"], [out], pads=[1, 1, 1, 1]))
        else:
            nodes.append(helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1, 1, 1]))
            inits.append(numpy_helper.from_array(np.array([2.0], np.float32), "two"))
            nodes += [helper.make_node("Softplus", ["c"], ["s"]), helper.make_node("Add", ["s", "two"], [out])]
        inputs = [img(n) for n in ins]
        outputs = [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["B", co, "H", "W"])]
    elif kind == "rfm_boundary":
        wts = rfm_weights()
        inits += [numpy_helper.from_array(v, k) for k, v in wts.items()]
        nodes += [
            helper.make_node("Gemm", [ins[0], "w1", "b1"], ["h1"], transB=1),
            helper.make_node("Relu", ["h1"], ["a1"]),
            helper.make_node("Gemm", ["a1", "w2", "b2"], ["z"], transB=1),
            helper.make_node("Sigmoid", ["z"], [out]),
        ]
        inputs = [helper.make_tensor_value_info(ins[0], TensorProto.FLOAT, ["B", 100])]
        outputs = [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["B", 1])]
    elif kind == "pose":
        # T = I + mean(image_t1 - image_t) * E_23 : a translation tz equal to the mean difference.
        E = np.zeros((1, 4, 4), np.float32)
        E[0, 2, 3] = 1.0
        inits += [
            numpy_helper.from_array(E, "E"),
            numpy_helper.from_array(np.eye(4, dtype=np.float32)[None], "I"),
            numpy_helper.from_array(np.array([-1, 1, 1], np.int64), "shape"),
        ]
        nodes += [
            helper.make_node("Sub", [ins[1], ins[0]], ["d"]),
            helper.make_node("ReduceMean", ["d"], ["m"], axes=[1, 2, 3], keepdims=1),
            helper.make_node("Reshape", ["m", "shape"], ["m3"]),
            helper.make_node("Mul", ["m3", "E"], ["mt"]),
            helper.make_node("Add", ["mt", "I"], [out]),
        ]
        inputs = [img(n) for n in ins]
        outputs = [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["B", 4, 4])]
    else:  # pragma: no cover
        raise ValueError(kind)
    graph = helper.make_graph(nodes, f"tiny_{kind}", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (meta if meta is not None else tiny_meta(kind)).items():
        p = model.metadata_props.add()
        p.key, p.value = (k if k.startswith("effiscene.") else f"effiscene.{k}"), str(v)
    onnx.checker.check_model(model)
    return model


def save_tiny(path: Path, kind: str, meta: dict[str, str] | None = None, input_names=None) -> Path:
    import onnx

    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(build_tiny(kind, meta, input_names), str(path))
    return path


def make_tiny_models(folder: Path, pose: bool = True) -> Path:
    """Write flow/depth/rfm_boundary (and pose) tiny models into ``folder``."""
    for kind in ("flow", "depth", "rfm_boundary") + (("pose",) if pose else ()):
        save_tiny(folder / MODEL_FILES[kind], kind)
    return folder


# ----------------------------------------------------------------------------- scenes


def synth_scene(index: int = 0, size=(120, 400)):
    """A rendered synthetic pair (effiscene.synth), with ground truth."""
    from effiscene.synth.render import render_pair

    return render_pair(index, 0, size=size)


def blurred_noise(shape: tuple[int, ...], sigma: float, seed: int) -> np.ndarray:
    """Unit-std white noise blurred over ``sigma`` px (each channel alike): a learned estimate's
    kind of error, smooth over a few pixels; float32 of ``shape`` ``(H, W)`` or ``(H, W, C)``."""
    n = cv2.GaussianBlur(np.random.default_rng(seed).normal(size=shape).astype(np.float32), (0, 0), sigma)
    return (n / n.std()).astype(np.float32)


def smooth_mask(p, win: int = 7) -> np.ndarray:
    """Pixels away from depth / flow discontinuities (where resampling is exact up to rounding)."""
    k = np.ones((win, win), np.uint8)
    fl = np.linalg.norm(p.flow, axis=2).astype(np.float32)
    m = (cv2.dilate(p.disp, k) - cv2.erode(p.disp, k)) < 0.5
    m &= (cv2.dilate(fl, k) - cv2.erode(fl, k)) < 1.0
    return m


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory) -> Path:
    return make_tiny_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="session")
def scene():
    return synth_scene(0)


def write_kitti_layout(root: Path, scenes) -> None:
    from effiscene.io import write_calib_cam_to_cam, write_image

    t = root / "training"
    for i, p in enumerate(scenes):
        n = f"{i:06d}"
        write_image(t / "image_2" / f"{n}_10.png", p.left_t)
        write_image(t / "image_2" / f"{n}_11.png", p.left_t1)
        write_image(t / "image_3" / f"{n}_10.png", p.right_t)
        write_image(t / "image_3" / f"{n}_11.png", p.right_t1)
        K = p.K
        P2 = np.hstack([K, np.zeros((3, 1))])
        P3 = np.hstack([K, np.array([[-K[0, 0] * p.baseline], [0], [0]])])
        write_calib_cam_to_cam(t / "calib_cam_to_cam" / f"{n}.txt", P2, P3, image_hw=p.left_t.shape[:2])


@pytest.fixture(scope="session")
def tiny():
    """The tiny-model and scene helpers above, for tests that build their own."""
    return SimpleNamespace(
        FLOW_BIAS=FLOW_BIAS, RFM_SEED=RFM_SEED, tiny_meta=tiny_meta, rfm_weights=rfm_weights,
        build_tiny=build_tiny, save_tiny=save_tiny, make_tiny_models=make_tiny_models,
        synth_scene=synth_scene, smooth_mask=smooth_mask, write_kitti_layout=write_kitti_layout,
        make_fast_checkpoint=make_fast_checkpoint,
    )


# ----------------------------------------------------------------------------- exported torch networks


def make_checkpoint(path: Path) -> Path:
    """A stage-3 −dnn checkpoint of tiny random networks, in the trainer's format."""
    import torch

    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.config import default_config
    from effiscene.train.stages import build_nets

    cfg = default_config(stage=3, pose="posenet")
    cfg.model.flow_iters = 2
    cfg.data.size = [64, 128]
    cfg.data.root = "tests-synthetic"
    torch.manual_seed(0)
    nets = build_nets(cfg.model)
    with torch.no_grad():  # non-trivial outputs: a random flow head gives ~0 px otherwise
        for p in nets["rfm"].parameters():
            p.add_(0.3 * torch.randn_like(p))
    save_checkpoint(path, nets=nets, config=cfg, step=1)
    return path


def make_fast_checkpoint(path: Path, seed: int = 0, head_gain: float = 1.0) -> Path:
    """A stage-1 checkpoint whose FlowCNN is a random fast one (small preset, 2 refinements, 64x128)
    beside a small DepthCNN. ``head_gain`` scales its refinement's flow head: 10 gives steps of a
    few pixels, as a trained net takes."""
    import torch

    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.config import default_config
    from effiscene.train.stages import build_nets

    cfg = default_config(stage=1)
    cfg.model.flow_kind, cfg.model.flow_iters = "fast", 2
    cfg.model.depth_pyramid = [8, 8, 8, 8, 8]  # a small DepthCNN: these checkpoints are about the flow net
    cfg.data.size = [64, 128]
    torch.manual_seed(seed)
    nets = build_nets(cfg.model)
    with torch.no_grad():
        nets["flow"].update.flow_head.weight.mul_(head_gain)
    return save_checkpoint(path, nets=nets, config=cfg, step=1)


@pytest.fixture(scope="session")
def exported_models(tmp_path_factory) -> tuple[Path, Path]:
    """(checkpoint, models folder) exported once per session at 64x128 by ``effiscene export``."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from typer.testing import CliRunner

    from effiscene.cli.main import app

    root = tmp_path_factory.mktemp("export-shared")
    ckpt = make_checkpoint(root / "ckpt.pt")
    out = root / "models"
    res = CliRunner().invoke(
        app, ["export", "--ckpt", str(ckpt), "-o", str(out), "--size", "64x128", "--json", str(root / "export.json")]
    )
    assert res.exit_code == 0, res.output
    return ckpt, out

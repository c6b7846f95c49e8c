"""Export the effiscene networks to ONNX (opset 17), verified against torch.

Each network is wrapped so that its ONNX graph has exactly the runtime's
tensors (``effiscene.runtime.models``):

=============  ==========================================  ===================
file           inputs                                      output
=============  ==========================================  ===================
flow.onnx      image1, image2 (B, 3, H, W) RGB [0, 1]      flow (B, 2, H, W) px
depth.onnx     left, right (B, 3, H, W) RGB [0, 1]         disp (B, 1, H, W) px
rfm_boundary   hist (B, N_BINS), sums to 1                 g (B, 1) in [0, 1]
pose.onnx      image_t, image_t1 (B, 3, H, W) RGB [0, 1]   T_t1_t (B, 4, 4)
=============  ==========================================  ===================

Batch, height and width are dynamic axes (H, W must stay multiples of the
file's ``effiscene.size_divisor``). The legacy TorchScript exporter is used
(``dynamo=False``: seconds instead of the dynamo exporter's minutes) with constant
folding. Every file is verified with onnxruntime against torch on a second
input size before it is written (``export.verify``), and written through a
temporary file renamed into place, so a refused or interrupted export leaves
no file behind.

Torch weights for the benchmark's torch-eager rows are written beside the
ONNX files as ``weights.pt`` (the checkpoint's network state dicts and
config, no optimiser), readable by
:func:`effiscene.train.checkpoint.load_nets_and_config` like any checkpoint.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from torch import nn

from effiscene.errors import InputError, ModelError
from effiscene.io import atomic_write_bytes
from effiscene.runtime.models import model_path
from effiscene.rfm.constants import ALPHA, BOUNDARY_HIDDEN, EVIDENCE_DELTA, FLOOR_PX, N_BINS, RESIDUAL_Q
from effiscene.sizes import format_hw, parse_hw

from .metadata import (
    INPUT_NAMES,
    KINDS,
    OUTPUT_NAMES,
    build_metadata,
    set_metadata,
)
from .verify import VerifyResult, make_inputs, verify_export, verify_size_for

__all__ = [
    "OPSET",
    "WEIGHTS_FILE",
    "FlowExport",
    "DepthExport",
    "BoundaryExport",
    "PoseExport",
    "wrap_network",
    "count_params",
    "size_divisor_of",
    "export_to_model",
    "save_model_atomic",
    "export_network",
    "save_weights",
    "ExportReport",
    "export_all",
    "INT8_STRATEGIES",
]

OPSET = 17
WEIGHTS_FILE = "weights.pt"
_DEFAULT_DIVISOR = {"flow": 8, "depth": 32, "rfm_boundary": 1, "pose": 32}


class FlowExport(nn.Module):
    """``(image1, image2) (B,3,H,W) -> flow (B,2,H,W)`` from a FlowCNN's ``forward``."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        out = self.net(image1, image2)
        if isinstance(out, (list, tuple)):  # a network returning every iteration
            out = out[-1]
        return out


class DepthExport(nn.Module):
    """``(left, right) (B,3,H,W) -> disp (B,1,H,W)`` (left-image disparity, px)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        out = self.net(left, right)
        if isinstance(out, dict):
            out = out.get("disp", out.get("disp_left"))
        if isinstance(out, (list, tuple)):  # (disp_left, disp_right) or scales, finest first
            out = out[0]
        return out


class BoundaryExport(nn.Module):
    """``hist (B, N_BINS) -> g (B, 1)``: the RfM boundary MLP."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        return self.net(hist)


class PoseExport(nn.Module):
    """``(image_t, image_t1) -> T_t1_t (B,4,4)`` from PoseNet + ``pose_vec_to_mat``."""

    def __init__(self, net: nn.Module, to_mat: Callable[[torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        self.net = net
        self._to_mat = to_mat

    def forward(self, image_t: torch.Tensor, image_t1: torch.Tensor) -> torch.Tensor:
        if hasattr(self.net, "forward_matrix"):  # PoseNet's own network + Rodrigues graph
            return self.net.forward_matrix(image_t, image_t1)
        out = self.net(image_t, image_t1)
        if out.dim() == 3 and out.shape[-2:] == (4, 4):
            return out
        return self._to_mat(out.reshape(out.shape[0], 6))


def _boundary_of(rfm: Any) -> Any:
    for attr in ("boundary", "boundary_net", "g", "mlp"):
        sub = getattr(rfm, attr, None)
        if sub is not None and callable(sub):
            return sub
    return rfm  # already the BoundaryNet


def wrap_network(kind: str, net: Any) -> Any:
    """The export wrapper of ``net`` for model ``kind`` (see the module table).

    ``kind="rfm_boundary"`` accepts an ``RfMLayer`` (its ``.boundary`` is used)
    or a ``BoundaryNet``. ``kind="pose"`` uses ``effiscene.nn.pose_vec_to_mat``
    when the PoseNet returns a 6-vector.
    """
    if kind == "flow":
        return FlowExport(net)
    if kind == "depth":
        return DepthExport(net)
    if kind == "rfm_boundary":
        return BoundaryExport(_boundary_of(net))
    if kind == "pose":
        to_mat = getattr(net, "pose_vec_to_mat", None)
        if to_mat is None:
            from effiscene.nn import pose_vec_to_mat as to_mat
        return PoseExport(net, to_mat)
    raise ValueError(f"unknown model kind {kind!r}; expected one of {KINDS}")


def count_params(module: Any) -> int:
    """Number of parameters of a torch module."""
    return int(sum(p.numel() for p in module.parameters()))


def size_divisor_of(kind: str, net: Any) -> int:
    """The network's declared ``size_divisor`` (default per kind: flow 8, depth 32, pose 32)."""
    return int(getattr(net, "size_divisor", None) or _DEFAULT_DIVISOR[kind])


def _dynamic_axes(kind: str, dynamic: bool) -> dict[str, dict[int, str]] | None:
    if not dynamic:
        return None
    out = OUTPUT_NAMES[kind]
    if kind == "rfm_boundary":
        return {"hist": {0: "batch"}, out: {0: "batch"}}
    axes = {0: "batch", 2: "height", 3: "width"}
    d = {n: dict(axes) for n in INPUT_NAMES[kind]}
    d[out] = {0: "batch"} if kind == "pose" else dict(axes)
    return d


def _postprocess(model: Any, meta: Mapping[str, str]) -> Any:
    """Set metadata / producer on a freshly exported ``onnx.ModelProto`` (in place)."""
    from effiscene import __version__

    set_metadata(model, meta)
    model.producer_name = "effiscene.export"
    model.producer_version = __version__
    model.doc_string = f"effiscene {meta.get('effiscene.kind', '')} model {meta.get('effiscene.name', '')}"
    return model


def export_to_model(
    kind: str,
    wrapper: Any,
    size: tuple[int, int],
    *,
    dynamic: bool = True,
    metadata: Mapping[str, str] | None = None,
) -> Any:
    """Trace ``wrapper`` at ``size`` (H, W) and return the ``onnx.ModelProto``.

    Inputs of the trace are image-like textures (``verify.make_inputs``) so
    data-dependent branches, if any, see realistic values.
    """
    import onnx

    wrapper.eval()
    feeds = make_inputs(kind, size, seed=0)
    if kind == "rfm_boundary":
        feeds = {k: v[:1] for k, v in feeds.items()}
    args = tuple(torch.from_numpy(feeds[n]) for n in INPUT_NAMES[kind])
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(
                wrapper,
                args,
                buf,
                dynamo=False,
                opset_version=OPSET,
                input_names=list(INPUT_NAMES[kind]),
                output_names=[OUTPUT_NAMES[kind]],
                dynamic_axes=_dynamic_axes(kind, dynamic),
                do_constant_folding=True,
            )
    model = onnx.load_from_string(buf.getvalue())
    _postprocess(model, metadata or {})
    onnx.checker.check_model(model)
    return model


def save_model_atomic(model: Any, path: str | PathLike[str]) -> Path:
    """Write an ``onnx.ModelProto`` to ``path`` via a temporary file + rename
    (:func:`effiscene.io.atomic_write_bytes`; the models are a few MB, far from
    protobuf's 2 GB limit)."""
    return atomic_write_bytes(path, model.SerializeToString())


def export_network(
    kind: str,
    net: Any,
    out_path: str | PathLike[str],
    *,
    size: tuple[int, int],
    verify_size: tuple[int, int] | None = None,
    metadata: Mapping[str, str] | None = None,
    dynamic: bool = True,
) -> tuple[Path, VerifyResult]:
    """Export one network, verify it on a second size, then write it.

    Args:
        kind: ``flow`` | ``depth`` | ``rfm_boundary`` | ``pose``.
        net: the torch network (wrapped here with :func:`wrap_network`).
        out_path: the ``.onnx`` file to write.
        size: (H, W) the graph is traced at (multiples of the size divisor).
        verify_size: (H, W) of the ONNX-vs-torch check; default
            :func:`export.verify.verify_size_for` (different H and W).
        metadata: ``effiscene.*`` metadata (see ``export.metadata``).

    Raises:
        ModelError: the ONNX graph disagrees with torch (nothing is written).
        ValueError: a size is not a multiple of the network's size divisor.
    """
    div = size_divisor_of(kind, net)
    vsize = verify_size or verify_size_for(size, div)
    if kind != "rfm_boundary":
        for label, hw in (("size", size), ("verify size", vsize)):
            if hw[0] % div or hw[1] % div:
                raise ValueError(f"{kind}: {label} {hw[0]}x{hw[1]} is not a multiple of {div}")
        if tuple(vsize) == tuple(size) and dynamic:
            raise ValueError(f"{kind}: verify size must differ from the export size {size}")
    wrapper = wrap_network(kind, net)
    model = export_to_model(kind, wrapper, size, dynamic=dynamic, metadata=metadata)
    result = verify_export(
        kind, wrapper, model.SerializeToString(), vsize if dynamic else size, name=Path(out_path).name
    )
    return save_model_atomic(model, out_path), result


# --------------------------------------------------------------------------- checkpoints


def save_weights(
    path_in: str | PathLike[str], path_out: str | PathLike[str], config: Mapping[str, Any] | None = None
) -> Path:
    """Copy a trainer checkpoint without optimiser, scheduler and RNG states (atomically).

    The result (``weights.pt`` beside the ONNX files) is still a valid trainer
    checkpoint, so :func:`effiscene.train.checkpoint.load_nets` and the trainer's
    ``--init`` read it; the benchmark builds its torch-eager rows from it.
    ``config`` (the exported networks' config, e.g. with ``flow_iters``
    overridden) replaces the recorded one, so the torch rows run what the ONNX runs.
    """
    from effiscene.train.checkpoint import load_checkpoint, slim_checkpoint, write_checkpoint

    slim = slim_checkpoint(load_checkpoint(path_in))
    if config:
        slim["config"] = dict(config)
    return write_checkpoint(slim, path_out)


def _lookup(cfg: Mapping[str, Any], *paths: str, default: Any = None) -> Any:
    """First value found at any dotted path of a nested config dict."""
    for p in paths:
        node: Any = cfg
        for part in p.split("."):
            if isinstance(node, Mapping) and part in node:
                node = node[part]
            else:
                node = None
                break
        if node is not None:
            return node
    return default


# --------------------------------------------------------------------------- everything


@dataclass
class ExportReport:
    """What :func:`export_all` wrote and measured (``as_dict`` for ``--json``)."""

    out_dir: Path
    size: tuple[int, int]
    files: dict[str, str] = field(default_factory=dict)
    verify: dict[str, dict[str, Any]] = field(default_factory=dict)
    params: dict[str, int] = field(default_factory=dict)
    int8: dict[str, dict[str, Any]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "size": list(self.size),
            "files": self.files,
            "params": self.params,
            "verify": self.verify,
            "int8": self.int8,
            "notes": self.notes,
        }


def _metadata_for(kind: str, net: Any, cfg: Mapping[str, Any], train_size: tuple[int, int] | None,
                  working_size: tuple[int, int] | None = None) -> dict[str, str]:
    module = _boundary_of(net) if kind == "rfm_boundary" else net
    name = type(net).__name__
    if kind == "flow":
        fkind = _lookup(cfg, "model.flow_kind", default="raft")
        name = f"{type(net).__name__} ({fkind}-{_lookup(cfg, 'model.flow_preset', default='small')})"
    elif kind == "depth":
        dkind = _lookup(cfg, "model.depth_kind", default="pwc")
        name = f"{type(net).__name__} ({dkind}-{_lookup(cfg, 'model.depth_preset', default='small')})"
    elif kind == "rfm_boundary":
        name = f"RfM boundary MLP (Linear({N_BINS},{BOUNDARY_HIDDEN})-ReLU-Linear({BOUNDARY_HIDDEN},1)-Sigmoid)"
    iters = getattr(net, "iters", None) if kind == "flow" else None
    extra: dict[str, Any] = {}
    up = getattr(getattr(net, "config", None), "upsample", None) if kind == "flow" else None
    if up is not None:  # RAFT: how its 1/8-resolution flow is brought to full size
        extra["upsample"] = str(up)
    if kind == "flow" and working_size is not None:  # where the runtime runs it unless told otherwise
        extra["working_size"] = format_hw(working_size)
    root = _lookup(cfg, "data.root", default="")
    stage = _lookup(cfg, "stage")
    train_data = f"{root or 'unknown'} ({_lookup(cfg, 'data.format', default='auto')} layout)" + (
        f", stage {stage}" if stage is not None else ""
    )
    if kind == "rfm_boundary":
        extra = {
            "alpha": float(getattr(net, "alpha", _lookup(cfg, "model.rfm_alpha", default=ALPHA))),
            "residual_q": float(getattr(net, "q", RESIDUAL_Q)),
            "floor_px": float(getattr(net, "floor_px", FLOOR_PX)),
            "evidence_tau": float(getattr(net, "evidence_tau", 0.0)),
            "evidence_delta": float(getattr(net, "evidence_delta", EVIDENCE_DELTA)),
        }
    return build_metadata(
        kind,
        name=str(name),
        params=count_params(module),
        train_size=train_size,
        size_divisor=1 if kind == "rfm_boundary" else size_divisor_of(kind, net),
        iters=iters,
        normalisation=str(
            getattr(net, "normalisation", None)
            or ("none (hist sums to 1)" if kind == "rfm_boundary" else "inside the graph; input RGB in [0, 1]")
        ),
        train_data=str(train_data),
        extra=extra,
    )


def _train_size(cfg: Mapping[str, Any]) -> tuple[int, int] | None:
    s = _lookup(cfg, "data.size")
    if isinstance(s, str):
        try:
            return parse_hw(s)
        except ValueError:
            return None
    if isinstance(s, (list, tuple)) and len(s) == 2:
        return int(s[0]), int(s[1])
    return None


def export_all(
    nets: Mapping[str, Any],
    out_dir: str | PathLike[str],
    *,
    size: tuple[int, int],
    verify_size: tuple[int, int] | None = None,
    config: Mapping[str, Any] | None = None,
    int8: bool = False,
    calib_frames: list | None = None,
    int8_size: tuple[int, int] | None = None,
    weights_from: str | PathLike[str] | None = None,
    on_step: Callable[[str], None] | None = None,
    flow_net: str | None = None,
    flow_working_size: tuple[int, int] | None = None,
    flow_only: bool = False,
) -> ExportReport:
    """Export flow, depth, rfm_boundary (and pose when present) into ``out_dir``.

    Args:
        nets: ``{"flow", "depth", "rfm"[, "pose"]}`` torch networks.
        size: (H, W) the graphs are traced at.
        verify_size: second (H, W) for the parity check (default: per network).
        config: the training config (metadata: train size, data, names).
        int8: also write static-int8 twins of flow, depth (and pose) when
            each meets its accuracy bar (``export.quantize.INT8_BARS``).
        calib_frames: ``(left_t, left_t1, right_t)`` triples at ``int8_size``
            (the first three quarters calibrate, the rest measure int8 vs fp32).
        int8_size: the size of the calibration frames (default ``size``).
        weights_from: a checkpoint to copy (slimmed) as ``weights.pt`` beside
            the models, for the benchmark's torch rows.
        on_step: called with a label before each step (progress bars).
        flow_net: export only the FlowCNN, as ``flow_NAME.onnx`` (and its int8 twin):
            another flow network for a models folder that already holds the rest
            (``--flow-net NAME`` at run time).
        flow_working_size: the flow model's declared ``working_size`` (where the
            runtime runs it by default; None: not declared, so its train size).
        flow_only: export only the FlowCNN (as ``flow.onnx``, or ``flow_NAME.onnx`` with
            ``flow_net``): a new default flow network for a folder that keeps its other
            models; no ``weights.pt`` is written (``flow_net`` implies it).

    Raises:
        ModelError: a model disagrees with torch; nothing of that model is written.
    """
    cfg = dict(config or {})
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = ExportReport(out_dir=out_dir, size=tuple(size))  # type: ignore[arg-type]
    train_size = _train_size(cfg)
    plan = [("flow", "flow"), ("depth", "depth"), ("rfm_boundary", "rfm")]
    if nets.get("pose") is not None:
        plan.append(("pose", "pose"))
    flow_only = flow_only or flow_net is not None
    if flow_only:
        plan = [("flow", "flow")]
    for kind, key in plan:
        net = nets.get(key)
        if net is None:
            raise ModelError(key, "network missing from the checkpoint")
        net.eval()
        if on_step:
            on_step(f"export {kind}")
        meta = _metadata_for(kind, net, cfg, train_size, flow_working_size)
        vsize = verify_size
        if vsize is not None and kind != "rfm_boundary":
            div = size_divisor_of(kind, net)
            if vsize[0] % div or vsize[1] % div:
                vsize = verify_size_for(size, div)
        path, res = export_network(
            kind, net, model_path(out_dir, kind, flow_net=flow_net), size=size, verify_size=vsize, metadata=meta
        )
        report.files[kind] = path.name
        report.verify[kind] = res.as_dict()
        report.params[kind] = int(meta["effiscene.params"])
    if int8:
        _export_int8(nets, report, cfg, train_size, calib_frames, int8_size or tuple(size), on_step,
                     kinds=[k for k, _ in plan], flow_net=flow_net, flow_working_size=flow_working_size)
    if weights_from is not None and not flow_only:
        save_weights(weights_from, out_dir / WEIGHTS_FILE, config=config)
        report.files["weights"] = WEIGHTS_FILE
    return report


def _not_in_update_block(node: Any) -> bool:
    return "/update/" in node.name


#: int8 recipes tried in order; the first whose error meets the bar ships.
#: Measured on RAFT-small (random weights, 256x832, 2 threads, loaded machine,
#: median of 9; fp32 470 ms): convs + elementwise 279 ms (EPE 0.022 px), convs
#: only 358 ms (0.012 px). Quantizing the all-pairs correlation MatMul itself
#: is a loss: dequantizing its (HW/64)^2 output costs more (80 ms) than the
#: int8 product saves, so MatMul is not in the lists (onnxruntime still fuses
#: it into MatMulIntegerToFloat when its inputs arrive quantized).
INT8_STRATEGIES: list[tuple[str, tuple[str, ...], Callable[[Any], bool] | None]] = [
    ("convs + elementwise", ("Conv", "Add", "Mul", "Concat", "Sigmoid", "Tanh"), None),
    ("convs only", ("Conv",), None),
    ("encoder convs only (update block fp32)", ("Conv",), _not_in_update_block),
]


def _export_int8(
    nets: Mapping[str, Any],
    report: ExportReport,
    cfg: Mapping[str, Any],
    train_size: tuple[int, int] | None,
    frames: list | None,
    size: tuple[int, int],
    on_step: Callable[[str], None] | None,
    kinds: Sequence[str] = ("flow", "depth", "pose"),
    flow_net: str | None = None,
    flow_working_size: tuple[int, int] | None = None,
) -> None:
    from .quantize import calibration_frames, feeds_from_frames, quantize_model

    if frames is None:
        frames = calibration_frames(None, size, n=8)
    if len(frames) < 2:
        raise InputError(None, f"int8 needs at least 2 calibration frames, got {len(frames)}")
    n_cal = max(1, (len(frames) * 3) // 4)
    cal, ev = frames[:n_cal], frames[n_cal:]
    kinds = [k for k in ("flow", "depth", "pose") if k in kinds and nets.get(k) is not None]
    for kind in kinds:
        if on_step:
            on_step(f"int8 {kind}")
        net = nets[kind]
        div = size_divisor_of(kind, net)
        if size[0] % div or size[1] % div:
            raise ValueError(f"{kind}: int8 size {format_hw(size)} is not a multiple of {div}")
        meta = _metadata_for(kind, net, cfg, train_size, flow_working_size)
        # Quantize the dynamic-shape graph: measured as fast as a static export
        # at 256x832 (both ~280 ms for RAFT-small int8) and it keeps working at
        # every size, so the runtime needs no special case for int8.
        graph = export_to_model(kind, wrap_network(kind, net), size, dynamic=True, metadata=meta)
        cfeeds, efeeds = feeds_from_frames(kind, cal), feeds_from_frames(kind, ev)
        attempts = INT8_STRATEGIES
        best = None
        for label, op_types, excl in attempts:
            res = quantize_model(
                kind, graph, model_path(report.out_dir, kind, int8=True, flow_net=flow_net), cfeeds, efeeds,
                op_types=op_types, exclude=excl, metadata=meta,
            )
            entry = res.as_dict() | {"strategy": label}
            if best is None or res.error < best["error"]:
                best = entry
            if res.ok:
                break
        assert best is not None
        report.int8[kind] = best
        if best["file"]:
            report.files[f"{kind}_int8"] = best["file"]
        else:
            report.notes.append(
                f"{kind}: int8 not written, error {best['error']:.4g} > bar {best['bar']:g} ({best['metric']})"
            )


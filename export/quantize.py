"""Static int8 quantization of the exported networks (onnxruntime QDQ).

Recipe: ``quantize_static`` in QDQ format, unsigned 8-bit
activations (asymmetric), signed 8-bit symmetric weights, per output channel,
MinMax calibration on a handful of real frames. ``quant_pre_process`` is
optional (off by default: no measured gain here, and it fails on dynamic
shapes); the quantizer itself handles dynamic shapes, and an int8
graph quantized from the dynamic export measured as fast as one from a
static export (RAFT-small, 256x832, 2 threads: 285 vs 281 ms median), so the
exporter ships dynamic-shape int8 models. Before quantizing,
initializers that the legacy exporter shared between several nodes through
``Identity`` (it folds identical zero biases that way) are given back to each
consumer, otherwise the quantizer leaves those convolutions in float. The
nodes that compute gather indices (sampling coordinates of the flow lookup
and of disparity warping) always stay float32: an 8-bit index is a wrong
gather (``effiscene.nn.common.quantization_exclude`` finds them), and they
read float inputs (``float_inputs_for`` undoes the quantizer's habit of
feeding every consumer of a quantized tensor its dequantized copy).

The accuracy change is measured against the fp32 graph on frames that were
not used for calibration: mean end-point error between the int8 and fp32
outputs for flow (px), mean |Δ disparity| for depth (px), mean |Δ T| entry
for pose. The result goes into the int8 model's metadata
(``effiscene.int8_epe_vs_fp32``, ``effiscene.int8_error_metric``,
``effiscene.int8_calib_size``).
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from effiscene.errors import InputError
from effiscene.sizes import format_hw

from .metadata import set_metadata
from .verify import make_inputs, run_onnx, shift_image, smooth_texture

__all__ = [
    "INT8_BARS",
    "Int8Result",
    "restore_identity_initializers",
    "float_inputs_for",
    "FeedReader",
    "calibration_frames",
    "feeds_from_frames",
    "output_error",
    "quantize_model",
    "quantize_qdq",
]

#: Largest accepted int8-vs-fp32 error per kind (metric of :func:`output_error`).
INT8_BARS: dict[str, float] = {"flow": 0.1, "depth": 0.1, "pose": 1e-3}

_METRIC = {
    "flow": "mean end-point error between int8 and fp32 flow (px)",
    "depth": "mean |int8 - fp32| disparity (px)",
    "pose": "mean |int8 - fp32| over the 3x4 entries of T_t1_t",
}


@dataclass(frozen=True)
class Int8Result:
    """Outcome of quantizing one model."""

    kind: str
    path: Path | None
    error: float
    bar: float
    metric: str
    excluded_nodes: int
    quantized_ops: tuple[str, ...]
    calib_size: tuple[int, int]
    preprocessed: bool = False

    @property
    def ok(self) -> bool:
        return bool(np.isfinite(self.error) and self.error <= self.bar)

    def as_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "file": self.path.name if self.path else None,
            "error": self.error,
            "bar": self.bar,
            "metric": self.metric,
            "ok": self.ok,
            "excluded_nodes": self.excluded_nodes,
            "quantized_ops": list(self.quantized_ops),
            "calib_size": list(self.calib_size),
            "preprocessed": self.preprocessed,
        }


def restore_identity_initializers(model: Any) -> int:
    """Replace ``Identity(initializer)`` nodes by a copy of the initializer (in place).

    The legacy exporter deduplicates equal constants (typically zero biases)
    into one initializer read through ``Identity`` nodes; onnxruntime's
    quantizer only quantizes a Conv whose weight and bias are initializers.
    Returns the number of Identity nodes removed.
    """
    import onnx

    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    graph_outputs = {o.name for o in graph.output}
    keep, removed = [], 0
    for node in graph.node:
        if (
            node.op_type == "Identity"
            and len(node.input) == 1
            and node.input[0] in inits
            and node.output[0] not in graph_outputs
        ):
            copy = onnx.TensorProto()
            copy.CopyFrom(inits[node.input[0]])
            copy.name = node.output[0]
            graph.initializer.append(copy)
            removed += 1
            continue
        keep.append(node)
    if removed:
        del graph.node[:]
        graph.node.extend(keep)
    return removed


class FeedReader:
    """``CalibrationDataReader`` over a list of feed dicts (one per frame)."""

    def __init__(self, feeds: Sequence[dict[str, np.ndarray]]) -> None:
        self._feeds = list(feeds)
        self._i = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._i >= len(self._feeds):
            return None
        self._i += 1
        return self._feeds[self._i - 1]

    def rewind(self) -> None:
        self._i = 0


def _resize(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = hw
    if img.shape[:2] == (h, w):
        return img.astype(np.float32)
    interp = cv2.INTER_AREA if img.shape[0] > h else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp).astype(np.float32)


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "not a readable image")
    return (bgr[:, :, ::-1].astype(np.float32) / 255.0).copy()


def calibration_frames(
    root: str | PathLike[str] | None, size: tuple[int, int], n: int = 8, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` frame triples ``(left_t, left_t1, right_t)``, each ``(H, W, 3)`` RGB [0, 1].

    From a KITTI-2015-layout folder (what ``effiscene synth`` writes:
    ``root/training/image_2/NNNNNN_10.png``, ``_11.png``, ``image_3/NNNNNN_10.png``),
    resized to ``size`` (H, W); ``root=None`` generates scenes with
    ``effiscene.synth`` in a temporary folder when it is available, else
    image-like textures with a small camera shift.
    """
    h, w = size
    if root is None:
        frames = _generated_frames(size, n, seed)
        if frames:
            return frames
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(n):
            base = smooth_texture(h, w, rng)
            dx, dy = rng.uniform(-6, 6), rng.uniform(-2, 2)
            out.append((base, shift_image(base, dx, dy), shift_image(base, -rng.uniform(2, 12), 0.0)))
        return out
    root = Path(root)
    base = root / "training" if (root / "training").is_dir() else root
    left_dir, right_dir = base / "image_2", base / "image_3"
    if not left_dir.is_dir() or not right_dir.is_dir():
        raise InputError(root, "no image_2/ and image_3/ folders (expected a KITTI 2015 layout)")
    names = sorted(p.name for p in left_dir.glob("*_10.png"))
    triples = []
    for name in names:
        t1 = left_dir / name.replace("_10.png", "_11.png")
        r = right_dir / name
        if t1.is_file() and r.is_file():
            triples.append((left_dir / name, t1, r))
        if len(triples) >= n:
            break
    if not triples:
        raise InputError(root, "no NNNNNN_10.png / _11.png / image_3 triples found")
    return [tuple(_resize(_read_rgb(p), (h, w)) for p in tri) for tri in triples]  # type: ignore[misc]


def _generated_frames(size: tuple[int, int], n: int, seed: int) -> list | None:
    """Scenes rendered by ``effiscene.synth`` at ``size``, or None if it is unavailable."""
    try:
        from effiscene.synth.render import render_pair
    except Exception:  # noqa: BLE001 - synth not installed / not written
        return None
    try:
        out = []
        for i in range(n):
            p = render_pair(i, seed + 1000, size=tuple(size))
            out.append((p.left_t, p.left_t1, p.right_t))
        return out
    except Exception:  # noqa: BLE001
        return None


def feeds_from_frames(
    kind: str, frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]
) -> list[dict[str, np.ndarray]]:
    """One feed dict per frame triple for the ``kind`` model (batch 1, NCHW)."""
    out = []
    for tri in frames:
        h, w = tri[0].shape[:2]
        out.append(make_inputs(kind, (h, w), frames=tri))
    return out


def output_error(kind: str, a: np.ndarray, b: np.ndarray) -> float:
    """The int8-vs-fp32 error of ``kind`` (see module docstring) between outputs."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a64.shape != b64.shape:
        raise ValueError(f"outputs differ in shape: {a64.shape} vs {b64.shape}")
    if kind == "flow":  # (B, 2, H, W)
        return float(np.sqrt(((a64 - b64) ** 2).sum(axis=1)).mean())
    if kind == "pose":  # (B, 4, 4): the 3x4 part
        return float(np.abs(a64[:, :3, :] - b64[:, :3, :]).mean())
    return float(np.abs(a64 - b64).mean())


def float_inputs_for(model: Any, keep: set[str]) -> int:
    """Give the nodes named in ``keep`` their float inputs back (in place); returns how many.

    onnxruntime's QDQ quantizer routes *every* consumer of a quantized tensor
    through its ``DequantizeLinear``, excluded nodes included, so an excluded
    node can still see 8-bit values. Here each input of a kept node that is
    ``DequantizeLinear(QuantizeLinear(x))`` is rewired to ``x``; Q/DQ nodes left
    without consumers, and their scale / zero-point initializers, are removed.
    """
    graph = model.graph
    producer = {o: n for n in graph.node for o in n.output}
    rewired = 0
    for node in graph.node:
        if node.name not in keep:
            continue
        for i, name in enumerate(node.input):
            dq = producer.get(name)
            if dq is None or dq.op_type != "DequantizeLinear":
                continue
            q = producer.get(dq.input[0])
            if q is not None and q.op_type == "QuantizeLinear":
                node.input[i] = q.input[0]
                rewired += 1
    outputs = {o.name for o in graph.output}
    while True:
        used = {i for n in graph.node for i in n.input} | outputs
        dead = [n for n in graph.node
                if n.op_type in ("QuantizeLinear", "DequantizeLinear") and not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            graph.node.remove(n)
    used = {i for n in graph.node for i in n.input}
    orphans = [t for t in graph.initializer if t.name not in used and t.name not in outputs]
    for t in orphans:  # the scales / zero points of removed pairs
        graph.initializer.remove(t)
    return rewired


def _index_path_nodes(model: Any) -> list[str]:
    """Nodes that compute gather indices (``effiscene.nn.common.quantization_exclude``)."""
    try:
        from effiscene.nn.common import quantization_exclude
    except ImportError:  # pragma: no cover - networks package without the helper
        return []
    return list(quantization_exclude(model))


def quantize_qdq(
    src: str | PathLike[str],
    dst: str | PathLike[str],
    calib_feeds: Sequence[dict[str, np.ndarray]],
    *,
    op_types: Sequence[str] = ("Conv", "Add", "Mul", "Concat", "Sigmoid", "Tanh"),
    exclude: Sequence[str] = (),
) -> None:
    """The exporter's int8 recipe, file to file: static QDQ, per-channel symmetric s8 weights,
    asymmetric u8 activations, MinMax calibration on ``calib_feeds``; ``exclude``: node names kept fp32."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(
        str(src),
        str(dst),
        FeedReader(calib_feeds),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=list(op_types),
        per_channel=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=list(exclude) or None,
        calibrate_method=CalibrationMethod.MinMax,
        extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
    )


def quantize_model(
    kind: str,
    fp32_model: Any,
    out_path: str | PathLike[str],
    calib_feeds: Sequence[dict[str, np.ndarray]],
    eval_feeds: Sequence[dict[str, np.ndarray]],
    *,
    op_types: Sequence[str] = ("Conv", "Add", "Mul", "Concat", "Sigmoid", "Tanh"),
    exclude: Callable[[Any], bool] | None = None,
    metadata: dict[str, str] | None = None,
    write_if_worse: bool = False,
    preprocess: bool = False,
) -> Int8Result:
    """Quantize a static-shape fp32 model and measure it; write it if it meets the bar.

    Args:
        kind: model kind (``flow``, ``depth``, ``pose``).
        fp32_model: ``onnx.ModelProto`` of the fp32 export (dynamic or
            static shapes), metadata included.
        out_path: where the int8 model goes (written atomically, only when
            the error is within :data:`INT8_BARS` unless ``write_if_worse``).
        calib_feeds: feeds used to calibrate activation ranges.
        eval_feeds: other feeds, on which int8 is compared with fp32.
        op_types: op types to quantize.
        exclude: predicate on an ``onnx.NodeProto``; matching nodes stay fp32.
            Whatever the predicate, the nodes computing gather indices
            (``effiscene.nn.common.quantization_exclude``) always stay fp32.
        metadata: metadata to write into the int8 file (the fp32 model's own
            metadata is kept, int8 keys are added).
        preprocess: run ``quant_pre_process`` (symbolic shape inference +
            optimisation) first; skipped silently when it fails. Off by
            default: on RAFT-small at 256x832 it gave the same int8 error
            (0.0223 px) and no speed-up (263 vs 293 ms median, noise) while
            costing seconds of symbolic shape inference.

    Returns:
        :class:`Int8Result`; ``path`` is None when nothing was written.
    """
    import onnx

    out_path = Path(out_path)
    model = onnx.ModelProto()
    model.CopyFrom(fp32_model)
    restore_identity_initializers(model)
    # Sampling coordinates (everything upstream of a gather's index input) stay
    # float32 always: an 8-bit index is a wrong gather (effiscene.nn's rule).
    excluded = _index_path_nodes(model)
    excluded += [n.name for n in model.graph.node if exclude is not None and exclude(n) and n.name not in excluded]
    feed0 = calib_feeds[0]
    calib_size = tuple(int(s) for s in next(iter(feed0.values())).shape[-2:])

    with tempfile.TemporaryDirectory(prefix="effiscene-q-") as tmp:
        src = Path(tmp) / "fp32.onnx"
        pre = Path(tmp) / "fp32.pre.onnx"
        dst = Path(tmp) / "int8.onnx"
        onnx.save(model, str(src))
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # the quantizer logs advice on the root logger
        try:
            qin, preprocessed = src, False
            if preprocess:
                try:
                    from onnxruntime.quantization.shape_inference import quant_pre_process

                    quant_pre_process(str(src), str(pre), skip_symbolic_shape=False)
                    qin, preprocessed = pre, True
                except Exception:  # noqa: BLE001 - optional; fails on dynamic shapes
                    pass
            quantize_qdq(qin, dst, calib_feeds, op_types=op_types, exclude=excluded)
        finally:
            root.setLevel(level)
        qmodel = onnx.load(str(dst))
        float_inputs_for(qmodel, set(excluded))
        qbytes = qmodel.SerializeToString()
        fbytes = model.SerializeToString()
        errs = [
            output_error(kind, run_onnx(qbytes, f), run_onnx(fbytes, f)) for f in eval_feeds
        ]
        err = float(np.mean(errs)) if errs else float("nan")
        bar = INT8_BARS.get(kind, 0.1)
        result_ok = np.isfinite(err) and err <= bar
        written: Path | None = None
        if result_ok or write_if_worse:
            meta = dict(metadata or {})
            meta.update(
                {
                    "effiscene.quantization": "static int8 QDQ, u8 activations (asymmetric), "
                    "s8 weights (symmetric, per-channel), MinMax calibration on "
                    f"{len(calib_feeds)} frames; ops {','.join(op_types)}; "
                    f"{len(excluded)} nodes kept in fp32",
                    "effiscene.int8_epe_vs_fp32": f"{err:.6g}",
                    "effiscene.int8_error_metric": _METRIC.get(kind, "mean |int8 - fp32|"),
                    "effiscene.int8_calib_size": format_hw(calib_size),
                }
            )
            set_metadata(qmodel, meta)
            from .onnx_export import save_model_atomic

            written = save_model_atomic(qmodel, out_path)
    return Int8Result(
        kind=kind,
        path=written,
        error=err,
        bar=bar,
        metric=_METRIC.get(kind, "mean |int8 - fp32|"),
        excluded_nodes=len(excluded),
        quantized_ops=tuple(op_types),
        calib_size=calib_size,  # type: ignore[arg-type]
        preprocessed=preprocessed,
    )

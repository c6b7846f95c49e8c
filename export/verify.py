"""Check an exported ONNX model against the torch module it came from.

The check runs on a *second* input size, different from the one the graph
was traced at (both multiples of the network's ``size_divisor``, H != W), so a
shape frozen by tracing shows up as an error or a mismatch instead of
shipping. Inputs are smooth random textures with a shifted second frame
(image-like, so the networks see gradients and produce non-trivial flow), or
frames given by the caller.

Tolerances (absolute, on the model's output, in its own unit):

=============  ===============  ================  ==========================
kind           max |Δ|          mean |Δ|          unit
=============  ===============  ================  ==========================
flow           1e-2             1e-3              px (both channels)
depth          1e-2             1e-3              px of disparity
rfm_boundary   1e-5             1e-6              g in [0, 1]
pose           1e-4             1e-5              T_t1_t entries (R, t in m)
=============  ===============  ================  ==========================
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from typing import Any

import numpy as np

from effiscene.errors import ModelError
from effiscene.rfm.constants import N_BINS

from .metadata import INPUT_NAMES

__all__ = [
    "Tolerance",
    "TOLERANCES",
    "VerifyResult",
    "make_inputs",
    "smooth_texture",
    "shift_image",
    "verify_size_for",
    "run_onnx",
    "run_torch",
    "verify_export",
]


@dataclass(frozen=True)
class Tolerance:
    """Largest accepted absolute difference between ONNX and torch outputs."""

    max_abs: float
    mean_abs: float
    unit: str


TOLERANCES: dict[str, Tolerance] = {
    "flow": Tolerance(1e-2, 1e-3, "px"),
    "depth": Tolerance(1e-2, 1e-3, "px"),
    "rfm_boundary": Tolerance(1e-5, 1e-6, "g"),
    "pose": Tolerance(1e-4, 1e-5, "T entries"),
}


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of one ONNX-vs-torch comparison."""

    kind: str
    size: tuple[int, int]
    max_abs: float
    mean_abs: float
    tolerance: Tolerance

    @property
    def ok(self) -> bool:
        return bool(
            np.isfinite(self.max_abs)
            and self.max_abs <= self.tolerance.max_abs
            and self.mean_abs <= self.tolerance.mean_abs
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "size": list(self.size),
            "max_abs": self.max_abs,
            "mean_abs": self.mean_abs,
            "tol_max_abs": self.tolerance.max_abs,
            "tol_mean_abs": self.tolerance.mean_abs,
            "unit": self.tolerance.unit,
            "ok": self.ok,
        }


def smooth_texture(h: int, w: int, rng: np.random.Generator, channels: int = 3) -> np.ndarray:
    """An image-like random texture ``(H, W, C)`` float32 in [0, 1].

    Sum of bilinearly-upsampled noise octaves (coarse blobs + fine detail), so
    it has gradients at every scale like a photograph, unlike white noise.
    """
    import cv2

    img = np.zeros((h, w, channels), np.float32)
    for cell, weight in ((32, 0.5), (8, 0.3), (2, 0.2)):
        gh, gw = max(2, h // cell + 2), max(2, w // cell + 2)
        noise = rng.random((gh, gw, channels), dtype=np.float32)
        up = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
        img += weight * up.reshape(h, w, channels)
    img -= img.min()
    img /= max(float(img.max()), 1e-6)
    return img.astype(np.float32)


def shift_image(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``img`` translated by ``(dx, dy)`` px (bilinear, reflected border): a second view of a texture."""
    import cv2

    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float64)
    h, w = img.shape[:2]
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _to_nchw(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None]).astype(np.float32)


def make_inputs(
    kind: str, size: tuple[int, int], seed: int = 0, frames: tuple[np.ndarray, ...] | None = None
) -> dict[str, np.ndarray]:
    """Feeds for one model, keyed by its ONNX input names.

    Image models get ``(1, 3, H, W)`` float32 RGB in [0, 1]: a texture and the
    same texture shifted by (+3, +1) px (flow, pose: frame t and t+1) or by
    (-4, 0) px (depth: left and right view). ``frames`` may give real
    ``(H, W, 3)`` images instead: ``(left_t, left_t1, right_t)``.
    rfm_boundary gets 4 soft histograms ``(4, N_BINS)`` that sum to 1.
    """
    h, w = size
    rng = np.random.default_rng(seed)
    names = INPUT_NAMES[kind]
    if kind == "rfm_boundary":
        hist = rng.random((4, N_BINS)).astype(np.float32) ** 4
        hist /= hist.sum(axis=1, keepdims=True)
        return {names[0]: hist.astype(np.float32)}
    if frames is not None:
        left_t, left_t1, right_t = frames
        for f in frames:
            if f.shape != (h, w, 3):
                raise ValueError(f"frames must be ({h}, {w}, 3), got {f.shape}")
    else:
        left_t = smooth_texture(h, w, rng)
        left_t1 = shift_image(left_t, 3.0, 1.0)
        right_t = shift_image(left_t, -4.0, 0.0)
    second = right_t if kind == "depth" else left_t1
    return {names[0]: _to_nchw(left_t), names[1]: _to_nchw(second)}


def verify_size_for(size: tuple[int, int], divisor: int) -> tuple[int, int]:
    """A second size for verification: different from ``size`` in both sides,
    multiples of ``divisor``, H != W."""
    h, w = size
    h2, w2 = h + divisor, w + 2 * divisor
    if h2 == w2:
        w2 += divisor
    return h2, w2


def run_onnx(path_or_bytes: str | PathLike[str] | bytes, feeds: dict[str, np.ndarray]) -> np.ndarray:
    """Run an ONNX model on CPU (full graph optimisation, as the runtime does)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = 2
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    src = path_or_bytes if isinstance(path_or_bytes, bytes) else str(path_or_bytes)
    sess = ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])
    return np.asarray(sess.run(None, feeds)[0])


def run_torch(module: Any, kind: str, feeds: dict[str, np.ndarray]) -> np.ndarray:
    """Run the (wrapped) torch module on the same feeds, in eval mode."""
    import torch

    module.eval()
    args = [torch.from_numpy(feeds[n]) for n in INPUT_NAMES[kind]]
    with torch.inference_mode():
        out = module(*args)
    return out.detach().cpu().numpy()


def verify_export(
    kind: str,
    module: Any,
    onnx_model: str | PathLike[str] | bytes,
    size: tuple[int, int],
    *,
    seed: int = 1,
    tolerance: Tolerance | None = None,
    frames: tuple[np.ndarray, ...] | None = None,
    raise_on_fail: bool = True,
    name: str | None = None,
) -> VerifyResult:
    """Compare ``onnx_model`` with ``module`` on inputs of ``size`` (H, W).

    ``module`` is the export wrapper (same inputs/outputs as the ONNX graph).
    Raises ``ModelError`` naming the model, the size and the measured
    difference when the outputs disagree beyond ``tolerance`` (the table in
    this module's docstring) or the ONNX graph fails to run at this size.
    """
    tol = tolerance or TOLERANCES[kind]
    label = name or kind
    feeds = make_inputs(kind, size, seed=seed, frames=frames)
    try:
        got = run_onnx(onnx_model, feeds)
    except Exception as exc:  # noqa: BLE001 - a shape frozen by tracing, typically
        raise ModelError(
            label,
            f"ONNX export fails to run at verification size {size[0]}x{size[1]} "
            f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); refusing to write it",
        ) from None
    ref = run_torch(module, kind, feeds)
    if got.shape != ref.shape:
        raise ModelError(
            label,
            f"ONNX output shape {got.shape} != torch {ref.shape} at {size[0]}x{size[1]}; "
            "refusing to write it",
        )
    diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
    if kind == "rfm_boundary":  # no image: report the (batch, bins) shape checked
        size = tuple(feeds["hist"].shape)  # type: ignore[assignment]
    result = VerifyResult(
        kind=kind,
        size=(int(size[0]), int(size[1])),
        max_abs=float(diff.max()) if diff.size else 0.0,
        mean_abs=float(diff.mean()) if diff.size else 0.0,
        tolerance=tol,
    )
    if not np.all(np.isfinite(got)):
        result = VerifyResult(kind, result.size, float("inf"), float("inf"), tol)
    if raise_on_fail and not result.ok:
        raise ModelError(
            label,
            f"ONNX and torch disagree at {size[0]}x{size[1]}: max |Δ| = {result.max_abs:.3g} "
            f"{tol.unit} (tolerance {tol.max_abs:g}), mean |Δ| = {result.mean_abs:.3g} "
            f"(tolerance {tol.mean_abs:g}); refusing to write it",
        )
    return result

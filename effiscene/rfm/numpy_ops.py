"""Rigidity-from-Motion math for the runtime (numpy, no torch).

Pipeline (DESIGN §1, §3)::

    C_F = residual_map(F^o, F^r, valid)        # (H, W) in [0, 1]
    h_F = soft_histogram(C_F, valid)           # (100,), sums to 1
    g   = BoundaryMLP(weights)(h_F)            # scalar in (0, 1)
    M_R = rigid_map(C_F, g, alpha)             # (H, W), 1 = static
    F   = fuse(M_R, F^r, F^o)                  # (H, W, 2)

Flows are ``(H, W, 2)`` (u, v) in pixels; maps ``(H, W)``. The torch twins in
:mod:`effiscene.rfm.torch_ops` compute the same numbers on ``B×C×H×W``.
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike

import numpy as np

__all__ = ["residual_map", "soft_histogram", "rigid_map", "fuse", "BoundaryMLP", "N_BINS"]

#: Number of histogram bins the paper's boundary MLP takes.
N_BINS = 100


def _check_flow(f: np.ndarray, name: str) -> np.ndarray:
    f = np.asarray(f)
    if f.ndim != 3 or f.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (H, W, 2), got {f.shape}")
    return f


def _check_valid(valid, hw, name: str = "valid") -> np.ndarray:
    if valid is None:
        return np.ones(hw, bool)
    valid = np.asarray(valid)
    if valid.shape != tuple(hw):
        raise ValueError(f"{name} must have shape {tuple(hw)} (H, W), got {valid.shape}")
    return valid.astype(bool, copy=False)


def residual_map(
    flow_o: np.ndarray,
    flow_r: np.ndarray,
    valid: np.ndarray | None = None,
    q: float = 0.99,
    floor_px: float = 1.0,
) -> np.ndarray:
    """Normalised flow residual ``C_F = clip(‖F^o − F^r‖₂ / s, 0, 1)``.

    ``s = max(quantile_q(‖F^o − F^r‖ over valid pixels), floor_px)``: a high
    percentile keeps a few huge residuals from squashing the rest; the floor
    keeps sub-pixel noise of a fully static scene from being stretched to 1.

    Args:
        flow_o: ``(H, W, 2)`` optical flow F^o (pixels).
        flow_r: ``(H, W, 2)`` rigid flow F^r (pixels).
        valid: optional ``(H, W)`` bool (e.g. rigid-flow validity); C_F = 0 elsewhere.
        q: quantile in [0, 1] used for the normaliser.
        floor_px: smallest normaliser, pixels (> 0).

    Returns:
        ``(H, W)`` float32 C_F in [0, 1].
    """
    flow_o = _check_flow(flow_o, "flow_o")
    flow_r = _check_flow(flow_r, "flow_r")
    if flow_o.shape != flow_r.shape:
        raise ValueError(f"flow_o {flow_o.shape} and flow_r {flow_r.shape} must have the same shape")
    if not 0.0 <= q <= 1.0 or floor_px <= 0:
        raise ValueError(f"need 0 <= q <= 1 and floor_px > 0, got q={q}, floor_px={floor_px}")
    valid = _check_valid(valid, flow_o.shape[:2])
    d = flow_o.astype(np.float64) - flow_r.astype(np.float64)
    r = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    valid = valid & np.isfinite(r)
    scale = float(floor_px)
    if valid.any():
        scale = max(float(np.quantile(r[valid], q)), scale)
    c = np.clip(np.where(valid, r, 0.0) / scale, 0.0, 1.0)
    return c.astype(np.float32)


def soft_histogram(C: np.ndarray, valid: np.ndarray | None = None, bins: int = N_BINS) -> np.ndarray:
    """Soft (linear-kernel) histogram of C over [0, 1], normalised to sum 1.

    Bin centres are ``c_k = k / (bins − 1)``; a value ``x`` (clipped to [0, 1])
    gives weight ``max(0, 1 − |x − c_k|·(bins − 1))`` to bin k, i.e. it is
    split linearly between its two neighbouring centres (weights sum to 1).
    With no valid pixel the histogram is all in bin 0 (as if C = 0 everywhere,
    which is what :func:`residual_map` writes at invalid pixels).

    Args:
        C: ``(H, W)`` values in [0, 1] (any shape is accepted).
        valid: optional bool mask of C's shape.
        bins: number of bins (>= 2).

    Returns:
        ``(bins,)`` float32 histogram summing to 1.
    """
    C = np.asarray(C)
    if C.ndim < 1:
        raise ValueError(f"C must be an array (H, W), got shape {C.shape}")
    bins = int(bins)
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    valid = _check_valid(valid, C.shape)
    x = C.astype(np.float64)[valid & np.isfinite(C)]
    h = np.zeros(bins, np.float64)
    if x.size == 0:
        h[0] = 1.0
        return h.astype(np.float32)
    x = np.clip(x, 0.0, 1.0) * (bins - 1)
    i0 = np.minimum(np.floor(x).astype(np.int64), bins - 2)
    frac = x - i0
    h += np.bincount(i0, weights=1.0 - frac, minlength=bins)
    h += np.bincount(i0 + 1, weights=frac, minlength=bins)
    return (h / x.size).astype(np.float32)


def rigid_map(C: np.ndarray, g, alpha: float = 20.0) -> np.ndarray:
    """Rigid map ``M_R = 1 − sigmoid(alpha·(C − g))`` (DESIGN §3); 1 = static, 0.5 at C = g.

    Args:
        C: ``(H, W)`` C_F in [0, 1].
        g: boundary, a scalar (or an array broadcastable to C).
        alpha: hardness (large → hard mask).

    Returns:
        ``(H, W)`` float32 M_R in [0, 1].
    """
    C = np.asarray(C, dtype=np.float64)
    z = float(alpha) * (C - np.asarray(g, dtype=np.float64))
    # 1 − sigmoid(z) = sigmoid(−z) = (1 − tanh(z/2)) / 2, overflow-free.
    return (0.5 * (1.0 - np.tanh(0.5 * z))).astype(np.float32)


def fuse(M_R: np.ndarray, flow_r: np.ndarray, flow_o: np.ndarray) -> np.ndarray:
    """Fused flow ``F = M_R·F^r + (1 − M_R)·F^o``.

    Args:
        M_R: ``(H, W)`` rigid map in [0, 1].
        flow_r, flow_o: ``(H, W, 2)`` rigid and optical flow.

    Returns:
        ``(H, W, 2)`` float32 fused flow.
    """
    flow_r = _check_flow(flow_r, "flow_r")
    flow_o = _check_flow(flow_o, "flow_o")
    M_R = np.asarray(M_R)
    if flow_r.shape != flow_o.shape or M_R.shape != flow_r.shape[:2]:
        raise ValueError(
            f"M_R must be (H, W) and flows (H, W, 2) of one size, got {M_R.shape}, {flow_r.shape}, {flow_o.shape}"
        )
    m = M_R.astype(np.float32)[..., None]
    return (m * flow_r.astype(np.float32) + (1.0 - m) * flow_o.astype(np.float32)).astype(np.float32)


_KEYS = {
    "w1": ("w1", "0.weight"),
    "b1": ("b1", "0.bias"),
    "w2": ("w2", "2.weight"),
    "b2": ("b2", "2.bias"),
}


class BoundaryMLP:
    """The RfM boundary ``g = sigmoid(w2·relu(w1·h + b1) + b2)`` in numpy.

    Same function as torch ``nn.Sequential(Linear(100, 32), ReLU(), Linear(32, 1),
    Sigmoid())`` (3,265 parameters), for running without torch or ONNX.

    Construct with the four arrays, ``BoundaryMLP(w1 (32, 100), b1 (32,),
    w2 (1, 32), b2 (1,))``, or with one mapping: ``BoundaryMLP(weights)`` where
    ``weights`` has keys ``w1, b1, w2, b2`` or the ``nn.Sequential`` state-dict
    names ``0.weight, 0.bias, 2.weight, 2.bias`` (optionally with a prefix such
    as ``mlp.0.weight``); torch tensors are accepted via ``np.asarray``.
    """

    def __init__(self, w1, b1=None, w2=None, b2=None) -> None:
        if isinstance(w1, Mapping):
            if b1 is not None or w2 is not None or b2 is not None:
                raise ValueError("pass either one weights mapping or the four arrays w1, b1, w2, b2")
            w1, b1, w2, b2 = (self._lookup(w1, k) for k in ("w1", "b1", "w2", "b2"))
        elif b1 is None or w2 is None or b2 is None:
            raise ValueError("BoundaryMLP needs w1, b1, w2 and b2 (or one weights mapping)")
        self.w1 = self._arr(w1)
        self.b1 = self._arr(b1)
        self.w2 = self._arr(w2)
        self.b2 = self._arr(b2)
        hid, nin = self.w1.shape if self.w1.ndim == 2 else (None, None)
        if self.w1.ndim != 2 or self.b1.shape != (hid,) or self.w2.shape != (1, hid) or self.b2.shape != (1,):
            raise ValueError(
                "BoundaryMLP weights must be w1 (H, N), b1 (H,), w2 (1, H), b2 (1,); got "
                f"w1 {self.w1.shape}, b1 {self.b1.shape}, w2 {self.w2.shape}, b2 {self.b2.shape}"
            )
        self.n_in = int(nin)

    @staticmethod
    def _arr(a) -> np.ndarray:
        if hasattr(a, "detach"):  # a torch tensor, without importing torch
            a = a.detach().cpu().numpy()
        return np.asarray(a, dtype=np.float64)

    @staticmethod
    def _lookup(weights: Mapping, key: str):
        for name in _KEYS[key]:
            if name in weights:
                return weights[name]
            hits = [k for k in weights if isinstance(k, str) and k.endswith("." + name)]
            if len(hits) == 1:
                return weights[hits[0]]
        raise ValueError(f"weights mapping has no entry for {key} (tried {_KEYS[key]}); keys: {sorted(map(str, weights))}")

    @classmethod
    def from_npz(cls, path: str | PathLike[str]) -> "BoundaryMLP":
        """Load from an ``.npz`` holding ``w1, b1, w2, b2`` (see :meth:`save_npz`)."""
        with np.load(path) as z:
            return cls({k: z[k] for k in z.files})

    def save_npz(self, path: str | PathLike[str]) -> None:
        """Write ``w1, b1, w2, b2`` to an ``.npz``."""
        np.savez(path, w1=self.w1, b1=self.b1, w2=self.w2, b2=self.b2)

    @property
    def n_params(self) -> int:
        """Number of parameters (3,265 for the paper's 100-32-1 MLP)."""
        return int(self.w1.size + self.b1.size + self.w2.size + self.b2.size)

    def __call__(self, h: np.ndarray):
        """Boundary from a histogram.

        Args:
            h: ``(N_in,)`` histogram → returns a float in (0, 1); or ``(M, N_in)``
               → returns ``(M,)`` float64.
        """
        h = np.asarray(h, dtype=np.float64)
        if h.ndim not in (1, 2) or h.shape[-1] != self.n_in:
            raise ValueError(f"h must have shape ({self.n_in},) or (M, {self.n_in}), got {h.shape}")
        a = np.maximum(h @ self.w1.T + self.b1, 0.0)
        z = a @ self.w2.T + self.b2
        g = 0.5 * (1.0 + np.tanh(0.5 * z[..., 0]))
        return float(g) if h.ndim == 1 else g

"""Rigidity-from-Motion math for the runtime (numpy, no torch).

The RfM layer of the paper (§3.2; how it is read: docs/DESIGN.md §3)::

    C_F = residual_map(F^o, F^r, valid)   # (H, W) in [0, 1): r / (r + s), s = max(quantile_q(r), floor)
    h_F = soft_histogram(C_F, valid)      # (N_BINS,), sums to 1
    g   = BoundaryMLP(weights)(h_F)       # scalar in (0, 1)
    M_R = rigid_map(C_F, g, alpha)        # (H, W), 1 = static
    F   = fuse(M_R, F^r, F^o)             # (H, W, 2)

:func:`rfm_fuse` is the whole stage as the runtime runs it, with the
motion-evidence rule (:mod:`effiscene.rfm.evidence`) and the handling of pixels
where F^r is undefined. It works on the statistics pixels alone (gathered once),
which keeps it cheap when the evidence rule leaves few of them.

Flows are ``(H, W, 2)`` (u, v) in pixels, maps ``(H, W)``; all work is float32
(the histogram sums float64). The torch twins in :mod:`effiscene.rfm.torch_ops`
have the same names and compute the same numbers on ``B×C×H×W`` tensors.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from os import PathLike
from typing import NamedTuple

import numpy as np

from .constants import ALPHA, FLOOR_PX, N_BINS, RESIDUAL_Q

__all__ = ["residual_map", "soft_histogram", "rigid_map", "fuse", "rfm_fuse", "RfmResult", "BoundaryMLP",
           "otsu_boundary", "N_BINS"]


def _flow_pair(flow_o, flow_r) -> tuple[np.ndarray, np.ndarray]:
    """Both flows as C-contiguous float32 ``(H, W, 2)`` of one shape."""
    out = []
    for f, name in ((flow_o, "flow_o"), (flow_r, "flow_r")):
        f = np.asarray(f)
        if f.ndim != 3 or f.shape[-1] != 2:
            raise ValueError(f"{name} must have shape (H, W, 2), got {f.shape}")
        out.append(np.ascontiguousarray(f, dtype=np.float32))
    if out[0].shape != out[1].shape:
        raise ValueError(f"flow_o {out[0].shape} and flow_r {out[1].shape} must have the same shape")
    return out[0], out[1]


def _mask(m, hw, name: str) -> np.ndarray | None:
    if m is None:
        return None
    m = np.asarray(m)
    if m.shape != tuple(hw):
        raise ValueError(f"{name} must have shape {tuple(hw)} (H, W), got {m.shape}")
    return m.astype(bool, copy=False)


def _check_q(q: float, floor_px: float) -> None:
    if not 0.0 <= q <= 1.0 or not floor_px > 0:
        raise ValueError(f"need 0 <= q <= 1 and floor_px > 0, got q={q}, floor_px={floor_px}")


def _complex(f: np.ndarray) -> np.ndarray:
    """``(H, W, 2)`` float32 as ``(H·W,)`` complex64 u + iv: the norm is ``abs`` and an
    ``(H, W)`` map scales both components without a length-2 broadcast."""
    return f.reshape(-1, 2).view(np.complex64)[:, 0]


def _quantile(r: np.ndarray, q: float) -> float:
    """``np.quantile(r, q)`` (method 'linear', as torch.quantile) of the 1-D float32 ``r``,
    interpolated in float64 from its two order statistics (one ``np.partition``)."""
    n = r.size
    virtual = (n - 1) * float(q)
    lo = n - 1 if virtual >= n - 1 else max(int(np.floor(virtual)), 0)
    gamma = virtual - lo if lo < n - 1 else 0.0
    p = np.partition(r, lo)
    a = float(p[lo])
    if gamma == 0.0:
        return a
    b = float(p[lo + 1 :].min())
    # numpy's _lerp: a + d·t below t = 0.5, b − d·(1 − t) from there
    return b - (b - a) * (1.0 - gamma) if gamma >= 0.5 else a + (b - a) * gamma


def _normalised(r: np.ndarray, q: float, floor_px: float) -> np.ndarray:
    """``C = r / (r + s)``, ``s = max(quantile_q(r), floor_px)``, in place in the float32
    ``r``; a non-finite residual is left out of the quantile and gets C = 0."""
    fin = np.isfinite(r)
    if not fin.all():
        r[~fin] = 0.0
        stats = r[fin]
    else:
        stats = r
    scale = max(_quantile(stats, q), float(floor_px)) if stats.size else float(floor_px)
    return np.divide(r, np.add(r, np.float32(scale)), out=r)


def _hist(c: np.ndarray, bins: int) -> np.ndarray:
    """Linear-kernel histogram of the finite 1-D ``c`` (clipped to [0, 1]), summing to 1;
    all in bin 0 when ``c`` is empty."""
    h = np.zeros(bins, np.float64)
    if c.size == 0:
        h[0] = 1.0
        return h.astype(np.float32)
    x = np.clip(c, 0.0, 1.0, out=np.empty(c.shape, np.float64))
    x *= bins - 1  # exact for float32 c
    i0 = x.astype(np.intp)  # floor, as x >= 0; x = bins − 1 lands in the last bin with frac 0
    cnt = np.bincount(i0, minlength=bins).astype(np.float64)
    frac = np.bincount(i0, weights=x, minlength=bins) - np.arange(bins) * cnt  # Σ frac per bin
    h += cnt - frac  # weight 1 − frac to bin i0 ...
    h[1:] += frac[:-1]  # ... and frac to bin i0 + 1
    return (h / c.size).astype(np.float32)


def _rigid(C: np.ndarray, g, alpha: float, out: np.ndarray | None = None) -> np.ndarray:
    """``1 / (1 + exp(alpha·(C − g)))`` = 1 − sigmoid, float32, exact limits 0 and 1."""
    z = np.subtract(C, g, out=out, dtype=np.float32)
    z *= np.float32(alpha)
    with np.errstate(over="ignore"):
        np.exp(z, out=z)
    z += 1.0
    return np.reciprocal(z, out=z)


def residual_map(flow_o, flow_r, valid=None, q: float = RESIDUAL_Q, floor_px: float = FLOOR_PX) -> np.ndarray:
    """Normalised flow residual ``C_F = r / (r + s)``, ``r = ‖F^o − F^r‖₂``, ``(H, W)`` float32.

    ``s = max(quantile_q(r over valid pixels), floor_px)``: the residual in units of
    the image's typical residual (q = 0.5: the median), saturating into [0, 1); C_F =
    0.5 where r = s. A 99th-percentile normaliser would let one fast mover push the
    slower ones below any fixed boundary; the median is robust to a few huge
    residuals, and the floor keeps the sub-pixel noise of a static scene from being
    stretched to 0.5. The quantile is exact (np.quantile's 'linear'); pixels with a
    non-finite residual count as invalid. C_F = 0 where invalid.
    """
    fo, fr = _flow_pair(flow_o, flow_r)
    _check_q(q, floor_px)
    valid = _mask(valid, fo.shape[:2], "valid")
    r = np.abs(_complex(fo) - _complex(fr))
    C = np.zeros(r.size, np.float32)
    v = slice(None) if valid is None else valid.reshape(-1)
    C[v] = _normalised(r[v], q, floor_px)
    return C.reshape(fo.shape[:2])


def soft_histogram(C, valid=None, bins: int = N_BINS) -> np.ndarray:
    """Soft (linear-kernel) histogram of C over [0, 1], ``(bins,)`` float32 summing to 1.

    Bin centres ``c_k = k / (bins − 1)``; a value x (clipped to [0, 1]) gives weight
    ``max(0, 1 − |x − c_k|·(bins − 1))`` to bin k, i.e. it is split linearly between
    its two neighbouring centres. Non-finite values count as invalid; with no valid
    value the histogram is all in bin 0 (as if C = 0, what :func:`residual_map`
    writes at invalid pixels).
    """
    C = np.asarray(C)
    bins = int(bins)
    if C.ndim < 1 or bins < 2:
        raise ValueError(f"need an array C and bins >= 2, got shape {C.shape}, bins {bins}")
    c = C.reshape(-1) if valid is None else C[_mask(valid, C.shape, "valid")]
    with np.errstate(invalid="ignore"):
        fin = np.isfinite(c)
    return _hist(c if fin.all() else c[fin], bins)


def rigid_map(C, g, alpha: float = ALPHA) -> np.ndarray:
    """Rigid map ``M_R = 1 − sigmoid(alpha·(C − g))``, float32; 1 = static, 0.5 at C = g.

    ``g`` is a scalar or an array broadcastable to C.
    """
    g = float(g) if np.ndim(g) == 0 else np.asarray(g, dtype=np.float32)
    return _rigid(np.asarray(C), g, alpha)


def fuse(M_R, flow_r, flow_o) -> np.ndarray:
    """Fused flow ``F = M_R·F^r + (1 − M_R)·F^o``, ``(H, W, 2)`` float32."""
    fo, fr = _flow_pair(flow_o, flow_r)
    m = np.asarray(M_R, dtype=np.float32)
    if m.shape != fr.shape[:2]:
        raise ValueError(f"M_R must be (H, W) = {fr.shape[:2]}, got {m.shape}")
    m = m.reshape(-1)
    out = np.empty(fr.shape, np.float32)
    np.add(_complex(fr) * m, _complex(fo) * (1.0 - m), out=_complex(out))
    return out


class RfmResult(NamedTuple):
    """What :func:`rfm_fuse` returns."""

    C: np.ndarray  #: (H, W) float32 C_F in [0, 1), 0 outside the statistics pixels
    hist: np.ndarray  #: (bins,) float32 soft histogram of C_F over the statistics pixels
    g: float  #: boundary
    M_R: np.ndarray  #: (H, W) float32 rigid map, 1 outside the statistics pixels
    fused: np.ndarray  #: (H, W, 2) float32 fused flow: F^o where F^r is undefined


def rfm_fuse(flow_o, flow_r, valid=None, boundary: Callable[[np.ndarray], float] | None = None, *,
             g: float | None = None, alpha: float = ALPHA, q: float = RESIDUAL_Q, floor_px: float = FLOOR_PX,
             bins: int = N_BINS, evidence=None) -> RfmResult:
    """The RfM + fusion stage of the runtime.

    The statistics pixels are ``valid & evidence`` (``valid``: where F^r is defined,
    None = everywhere; ``evidence``: :func:`effiscene.rfm.evidence.motion_evidence`,
    None = every pixel, the paper's layer). There::

        C = residual_map(F^o, F^r, stats, q, floor_px); hist = soft_histogram(C, stats, bins)
        g = boundary(hist)  (unless g is given);        M_R = rigid_map(C, g, alpha)
        F = F^o − M_R·(F^o − F^r)                       (= fuse(M_R, F^r, F^o) up to rounding)

    A valid pixel without evidence is static: C = 0, M_R = 1, F = F^r. Where F^r is
    undefined, C = 0, M_R = 1 (no evidence of motion) and F = F^o, whatever F^r holds.
    """
    fo, fr = _flow_pair(flow_o, flow_r)
    _check_q(q, floor_px)
    bins = int(bins)
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    if (boundary is None) == (g is None):
        raise ValueError("pass exactly one of boundary (hist -> g) and g")
    hw = fo.shape[:2]
    valid, evidence = _mask(valid, hw, "valid"), _mask(evidence, hw, "evidence")
    foc, frc = _complex(fo), _complex(fr)
    stats = valid if evidence is None else evidence if valid is None else valid & evidence
    idx = slice(None) if stats is None else np.flatnonzero(stats)  # gathered: often few
    fo_s, d = foc[idx], (frc.copy() if stats is None else frc[idx])  # d: its own buffer
    np.subtract(fo_s, d, out=d)
    C, M = np.zeros(foc.size, np.float32), np.ones(foc.size, np.float32)
    C[idx] = C_s = _normalised(np.abs(d), q, floor_px)
    hist = _hist(C_s, bins)
    g = float(boundary(hist)) if g is None else float(g)
    M[idx] = M_s = _rigid(C_s, g, alpha, out=C_s)  # C_s is stored in C
    # F^o where F^r is undefined, F^r where only the rigid flow counts (selected as int64
    # bits), and the blend at the statistics pixels
    if evidence is None:
        Fc = foc.copy()
    elif valid is None:
        Fc = frc.copy()
    else:
        Fc = np.where(valid.reshape(-1), frc.view(np.int64), foc.view(np.int64)).view(np.complex64)
    np.multiply(d, M_s, out=d)
    Fc[idx] = np.subtract(fo_s, d, out=d)
    return RfmResult(C.reshape(hw), hist, g, M.reshape(hw), Fc.view(np.float32).reshape(fo.shape))


_KEYS = {"w1": ("w1", "0.weight"), "b1": ("b1", "0.bias"), "w2": ("w2", "2.weight"), "b2": ("b2", "2.bias")}


class BoundaryMLP:
    """The RfM boundary ``g = sigmoid(w2·relu(w1·h + b1) + b2)`` in numpy.

    The function of torch's ``effiscene.nn.rfm.BoundaryNet`` (``Linear(100, 32), ReLU,
    Linear(32, 1), Sigmoid``; 3,265 parameters), for running without torch or ONNX.
    Construct with the four arrays ``BoundaryMLP(w1 (32, 100), b1 (32,), w2 (1, 32),
    b2 (1,))`` or one mapping with keys ``w1, b1, w2, b2`` or the state-dict names
    ``0.weight, 0.bias, 2.weight, 2.bias`` (optionally prefixed, e.g. ``mlp.0.weight``);
    torch tensors are accepted.
    """

    def __init__(self, w1, b1=None, w2=None, b2=None) -> None:
        if isinstance(w1, Mapping):
            if b1 is not None or w2 is not None or b2 is not None:
                raise ValueError("pass either one weights mapping or the four arrays w1, b1, w2, b2")
            w1, b1, w2, b2 = (self._lookup(w1, k) for k in ("w1", "b1", "w2", "b2"))
        elif b1 is None or w2 is None or b2 is None:
            raise ValueError("BoundaryMLP needs w1, b1, w2 and b2 (or one weights mapping)")
        self.w1, self.b1, self.w2, self.b2 = (self._arr(a) for a in (w1, b1, w2, b2))
        hid = self.w1.shape[0] if self.w1.ndim == 2 else None
        if hid is None or self.b1.shape != (hid,) or self.w2.shape != (1, hid) or self.b2.shape != (1,):
            raise ValueError(
                "BoundaryMLP weights must be w1 (H, N), b1 (H,), w2 (1, H), b2 (1,); got "
                f"w1 {self.w1.shape}, b1 {self.b1.shape}, w2 {self.w2.shape}, b2 {self.b2.shape}"
            )
        self.n_in = int(self.w1.shape[1])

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

    def __call__(self, h):
        """``(N_in,)`` histogram → float g in (0, 1); ``(M, N_in)`` → ``(M,)`` float64."""
        h = np.asarray(h, dtype=np.float64)
        if h.ndim not in (1, 2) or h.shape[-1] != self.n_in:
            raise ValueError(f"h must have shape ({self.n_in},) or (M, {self.n_in}), got {h.shape}")
        z = np.maximum(h @ self.w1.T + self.b1, 0.0) @ self.w2.T + self.b2
        g = 0.5 * (1.0 + np.tanh(0.5 * z[..., 0]))  # sigmoid without overflow
        return float(g) if h.ndim == 1 else g


def otsu_boundary(hist) -> float:
    """Boundary g in (0, 1) from a soft histogram by Otsu's criterion.

    The classical, parameter-free stand-in for the learned boundary (the OpenCV peer
    pipeline has no trained ``rfm_boundary``): the threshold between bin centres
    ``c_k = k / (bins − 1)`` that maximises the between-class variance
    ``w0·w1·(μ0 − μ1)²``. All mass in one bin gives the midpoint above that bin.
    """
    h = np.asarray(hist, dtype=np.float64)
    if h.ndim != 1 or h.shape[0] < 2:
        raise ValueError(f"hist must be (bins,) with bins >= 2, got shape {h.shape}")
    bins = h.shape[0]
    total = h.sum()
    centres = np.arange(bins, dtype=np.float64) / (bins - 1)
    if not np.isfinite(total) or total <= 0:
        return float(0.5 / (bins - 1))
    p = h / total
    w0 = np.cumsum(p)[:-1]  # class 0 = bins 0..k, threshold between k and k+1
    m0 = np.cumsum(p * centres)[:-1]
    mu_t = m0[-1] + p[-1] * centres[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu_t * w0 - m0) ** 2 / (w0 * (1.0 - w0))
    between[~np.isfinite(between)] = -1.0
    k = int(np.argmax(between))
    if between[k] <= 0:  # one populated bin: everything is one class
        k = int(np.argmax(p))
    return float(min(0.5 * (centres[k] + centres[min(k + 1, bins - 1)]), 1.0 - 1e-6))

"""Rigidity-from-Motion math for the runtime (numpy, no torch).

Pipeline (DESIGN §1, §3)::

    C_F = residual_map(F^o, F^r, valid)        # (H, W) in [0, 1): r / (r + s), s = max(median r, 0.5 px)
    h_F = soft_histogram(C_F, valid)           # (100,), sums to 1
    g   = BoundaryMLP(weights)(h_F)            # scalar in (0, 1)
    M_R = rigid_map(C_F, g, alpha)             # (H, W), 1 = static
    F   = fuse(M_R, F^r, F^o)                  # (H, W, 2)

or all of it in one call with shared scratch buffers, the way the runtime
uses it (M_R = 1 and F = F^o where ``valid`` is False)::

    C_F, h_F, g, M_R, F = rfm_fuse(F^o, F^r, valid, boundary, alpha=..., q=..., floor_px=...)

Flows are ``(H, W, 2)`` (u, v) in pixels; maps ``(H, W)``. The torch twins in
:mod:`effiscene.rfm.torch_ops` compute the same numbers on ``B×C×H×W``.

Speed (``benchmarks/bench_rfm.py``; :func:`rfm_fuse` at 256×832 on one core):
about 2.5–2.9 ms with warm caches; inside the pipeline, where FlowCNN and
DepthCNN have just evicted the flows from the caches, the ``rfm`` lap of
``effiscene bench --size 256x832`` measured 3.7 ms (4.6 ms before the blocked
passes below; 11 ms for the first version's five calls). With the evidence rule
(~4–13 % of the pixels in the statistics in the shipped pipeline) the statistics
pixels are gathered and worked alone, the rest of the image filled (M_R = 1, F = F^r
or F^o): 1.1 ms against 2.2 ms for the blocked passes below, on a pipeline's own
256×832 flows (medians of 50 runs, warm or with the caches evicted between runs
alike; the blocked passes had measured 2.9–3.2 ms as the in-pipeline lap). How: float32 work
for float32 inputs (float64 inputs are worked in float64); each (u, v) pair
viewed as one complex number, so the norm is ``abs`` and an (H, W) map scales
both components without numpy's slow length-2 broadcast loop; the exact
quantile from one ``np.partition`` (invalid pixels are set to 0, below every
valid residual, so they are the smallest ranks; ~0.2–0.4 ms for the median at
256×832; a high quantile such as 0.99 partitions only the top values, picked
by a threshold from a strided sample, with the full partition as fallback);
the histogram from two ``np.bincount`` calls (counts and Σx per bin);
elementwise work in blocks of :data:`CHUNK` pixels whose scratch stays in L2
(whole-image temporaries went out to memory and back: ~0.5–0.9 ms of the
in-pipeline time); scratch buffers reused between calls. Tried and not kept:
numexpr (its fused norm pass was slower than numpy's three, 1.1 vs 0.7 ms) and
two Python threads over halves of the image (``np.bincount`` holds the GIL;
thread hand-offs cost more than they saved on this 2-core machine).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from os import PathLike
from typing import NamedTuple

import numpy as np

__all__ = [
    "residual_map",
    "soft_histogram",
    "rigid_map",
    "fuse",
    "rfm_fuse",
    "RfmResult",
    "RfmWorkspace",
    "BoundaryMLP",
    "N_BINS",
]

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


def _valid_or_none(valid, hw) -> np.ndarray | None:
    """Like :func:`_check_valid` but ``None`` stays ``None`` (all valid, nothing to mask)."""
    return None if valid is None else _check_valid(valid, hw)


class RfmWorkspace:
    """Scratch buffers reused between calls (one set per name; resized on demand).

    Not thread-safe: use one per thread. The functions of this module take
    ``workspace=None`` to mean a per-thread default one, so callers never need
    to create one; pass your own only to control its lifetime. Returned arrays
    never alias a workspace buffer. Up to about 25 bytes per pixel of the last
    size used (the quantile's copy, soft_histogram's float64 values); :meth:`clear` frees them.
    """

    def __init__(self) -> None:
        self._bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape, dtype) -> np.ndarray:
        shape = tuple(int(s) for s in shape)
        dtype = np.dtype(dtype)
        b = self._bufs.get(name)
        if b is None or b.shape != shape or b.dtype != dtype:
            b = np.empty(shape, dtype)
            self._bufs[name] = b
        return b

    def clear(self) -> None:
        """Free the buffers."""
        self._bufs.clear()


_local = threading.local()


def _ws(workspace: RfmWorkspace | None) -> RfmWorkspace:
    if workspace is not None:
        return workspace
    ws = getattr(_local, "ws", None)
    if ws is None:
        ws = _local.ws = RfmWorkspace()
    return ws


def _work_dtype(*arrays: np.ndarray) -> np.dtype:
    """float64 when any input needs it (float64, integers), else float32."""
    return np.dtype(np.float64 if np.result_type(*arrays, np.float32) == np.float64 else np.float32)


def _order_stats(r: np.ndarray, k: int, two: bool, ws: RfmWorkspace, inplace: bool = False) -> tuple[float, float]:
    """The k-th and (if ``two``) (k+1)-th smallest of the 1-D ``r``, exactly (``r`` is not
    modified unless ``inplace``: then it may be partitioned in place, saving a copy).

    A high k (e.g. the 0.99 quantile) is found without partitioning all of ``r``: a
    threshold t below the k-th value, estimated from a strided sample, leaves
    about 1 % of the values >= t, and only those are partitioned. If the
    sample misjudged t, or k is not high (the default median), all of ``r`` is
    partitioned instead: numpy's SIMD introselect does the median of 256×832
    float32 in ~0.19 ms, faster than selecting a band around it (two
    thresholds, masks, a gather: ~0.5 ms, measured).
    """
    N = r.size
    if k + 1 >= N:
        two = False
    top = N - k  # values of rank >= k
    if N >= 65536 and top <= N // 16:
        sub = r[:: N // 8192].copy()
        ns = sub.size
        p_top = top / N
        kk = int(k / N * ns - 6.0 * np.sqrt(ns * p_top) - 8.0)  # ~6 sigma below the k-th value
        if kk > 0:
            sub.partition(kk)
            t = sub[kk]
            ge = np.greater_equal(r, t, out=ws.get("sel_mask", (N,), bool))
            n_lt = N - int(np.count_nonzero(ge))
            if n_lt <= k and N - n_lt <= N // 8:  # every value of rank >= k is >= t: exact
                cand = r[ge]
                kc = k - n_lt
                cand.partition(kc)
                return float(cand[kc]), (float(cand[kc + 1 :].min()) if two else 0.0)
    if inplace:
        part = r
    else:
        part = ws.get("part", (N,), r.dtype)
        np.copyto(part, r)
    part.partition(k)
    return float(part[k]), (float(part[k + 1 :].min()) if two else 0.0)


def _linear_quantile(r: np.ndarray, offset: int, n: int, q: float, ws: RfmWorkspace, inplace: bool = False) -> float:
    """``np.quantile(values, q)`` (method 'linear', == torch.quantile) of ``n`` values
    that are the largest ``n`` of the 1-D ``r``, the other ``offset = r.size − n`` being
    ``<=`` them (invalid pixels set to 0 below residuals >= 0)."""
    # Index and weight as numpy computes them for method 'linear' (torch: the same).
    virtual = (n - 1) * float(q)
    if virtual >= n - 1:
        lo, gamma = n - 1, 0.0
    else:
        lo = max(int(np.floor(virtual)), 0)
        gamma = virtual - lo
    two = gamma != 0.0
    k = offset + lo
    if offset > 0 and r.size >= 4096:
        # The invalid pixels are zeros, often in large blocks (no depth, no evidence), and
        # introselect degrades on those: 5.5 ms instead of 0.4 for the median of 256×832
        # with 69 % zeros in one block (measured). Select among the positive values
        # instead, exactly: ranks below the number of zeros z are 0.
        pos = r[r > 0]
        z = r.size - pos.size
        if k + (1 if two else 0) < z:
            a, b = 0.0, 0.0
        elif k < z:  # k is a zero, k + 1 the smallest positive value
            a, b = 0.0, float(pos.min())
        else:
            a, b = _order_stats(pos, k - z, two, ws, inplace=True)
    else:
        a, b = _order_stats(r, k, two, ws, inplace=inplace)
    if not two:
        return a
    diff = b - a
    # numpy's _lerp (and torch.lerp): a + d·t below t = 0.5, b − d·(1 − t) from there.
    return b - diff * (1.0 - gamma) if gamma >= 0.5 else a + diff * gamma


class _Blocks:
    """The passes :func:`residual_map` and :func:`rfm_fuse` share, in blocks of :data:`CHUNK`
    pixels (each block's scratch stays in L2; whole-image temporaries went out to memory).

    ``valid``: where the residual counts (None = everywhere); ``rigid_only``: valid pixels
    of the caller left out of the statistics (no evidence of motion), or None.
    """

    def __init__(self, flow_o, flow_r, valid, rigid_only, ws: RfmWorkspace) -> None:
        H, W = flow_o.shape[:2]
        self.N = N = H * W
        self.dt = _work_dtype(flow_o, flow_r)
        self.ct = np.complex64 if self.dt == np.float32 else np.complex128
        self.fo1, self.fr1 = flow_o.reshape(N, 2), flow_r.reshape(N, 2)
        self.v1 = None if valid is None else valid.reshape(N)
        self.ro1 = None if rigid_only is None else rigid_only.reshape(N)
        self.vm1 = self.v1 if self.ro1 is None else self.v1 | self.ro1  # where F^r is defined
        self.n_v1 = N if self.v1 is None else int(np.count_nonzero(self.v1))  # counted once
        #: few statistics pixels (the evidence rule): quantile and histogram on those only
        self.sparse = self.v1 is not None and self.n_v1 < SPARSE_HIST * N
        self.dbuf = ws.get("blk_d", (CHUNK, 2), self.dt)
        self.ws = ws
        self.masked = False

    def diff(self, a: int, b: int, masked: bool) -> np.ndarray:
        """F^o − F^r of pixels a..b as complex (u + iv); 0 where F^r is undefined if
        ``masked`` (the slow path, for a non-finite difference somewhere)."""
        d = self.dbuf[: b - a]
        np.subtract(self.fo1[a:b], self.fr1[a:b], out=d, dtype=self.dt)
        dc = d.view(self.ct)[:, 0]
        if masked and self.vm1 is not None:
            dc[~self.vm1[a:b]] = 0.0  # exactly 0 there, whatever F^r holds
        return dc

    def residual(self, r: np.ndarray, q: float, floor_px: float) -> float:
        """Fill the 1-D ``r`` (work dtype) with ‖F^o − F^r‖, 0 outside ``valid``; return the
        scale s = max(quantile_q(r over valid), floor_px). Sets :attr:`masked`.

        Fast path: the difference finite everywhere (the runtime's case), r masked after
        the norm (one real pass instead of a complex one). Otherwise the difference is
        masked first and pixels with a non-finite residual count as invalid.
        """
        N, v1 = self.N, self.v1
        # Few valid pixels (the evidence rule): their residuals are compressed out block by
        # block while the block is in cache, and the quantile selects among them in place
        # (instead of a compression of the whole masked r from memory afterwards).
        sparse = self.sparse
        rv = self.ws.get("res_valid", (N,), self.dt) if sparse else None
        nv = 0
        for a in range(0, N, CHUNK):
            b = min(a + CHUNK, N)
            rb = r[a:b]
            np.abs(self.diff(a, b, masked=False), out=rb)
            if sparse:
                vb = v1[a:b]
                m = int(np.count_nonzero(vb))
                np.compress(vb, rb, out=rv[nv : nv + m])
                nv += m
                with np.errstate(invalid="ignore"):  # inf·0 = NaN: caught by the check below
                    np.multiply(rb, vb, out=rb)
        self.masked = not bool(np.isfinite(np.add.reduce(r)))  # r >= 0: finite sum = all finite
        if not self.masked:
            if v1 is not None and not sparse:
                np.multiply(r, v1, out=r)
            n_valid = self.n_v1
            if sparse and n_valid > 0:
                scale = max(_linear_quantile(rv[:nv], 0, nv, q, self.ws, inplace=True), float(floor_px))
                return scale
        else:
            for a in range(0, N, CHUNK):
                b = min(a + CHUNK, N)
                np.abs(self.diff(a, b, masked=True), out=r[a:b])
            fin = np.isfinite(r)
            r[~fin] = 0.0
            if self.ro1 is not None:
                np.multiply(r, v1, out=r)
            n_valid = int(np.count_nonzero(fin if v1 is None else fin & v1))
        scale = float(floor_px)
        if n_valid > 0:
            # Invalid pixels hold 0 <= every valid residual: they are the N − n_valid smallest.
            scale = max(_linear_quantile(r, N - n_valid, n_valid, q, self.ws), scale)
        return scale

    def normalise(self, r: np.ndarray, C1: np.ndarray, scale: float, hist: tuple | None = None) -> bool:
        """``C1 = r / (r + s)`` (float32; 0 where invalid, 0.5 at r = s, below 1), and with
        ``hist = (cnt, fsum)`` the histogram sums of ``C·(bins − 1)``, block by block.

        Returns whether the invalid pixels were left out of ``cnt`` (then ``cnt[0]`` holds
        no count for them): where fewer than :data:`SPARSE_HIST` of the pixels are valid
        (the evidence rule leaves ~10 % in the shipped pipeline) each block's valid values
        are compressed out before the two bincounts. The sums are bit for bit the same as
        binning every pixel: the skipped values are exact zeros of bin 0, the blocks and
        the order within them are unchanged. Measured on a pipeline's own 256×832 flows
        (9 % evidence): the histogram 1.2 → 0.2 ms of a 3.3 ms call.
        """
        dt, N = self.dt, self.N
        den = self.ws.get("blk_den", (CHUNK,), dt)
        xbuf = self.ws.get("blk_x", (CHUNK,), np.float64) if hist is not None else None
        sparse = hist is not None and self.sparse
        for a in range(0, N, CHUNK):
            b = min(a + CHUNK, N)
            rb, cb = r[a:b], C1[a:b]
            dn = np.add(rb, scale, out=den[: b - a])
            if dt == np.float32:
                np.divide(rb, dn, out=cb)
            else:
                np.divide(rb, dn, out=dn)
                np.copyto(cb, dn, casting="same_kind")
            if hist is not None:
                cnt, fsum = hist
                if sparse:
                    cv = cb[self.v1[a:b]]
                    x = np.multiply(cv, cnt.size - 1, out=xbuf[: cv.size], dtype=np.float64)
                else:
                    x = xbuf[: b - a]
                    np.multiply(cb, cnt.size - 1, out=x, dtype=np.float64)
                _hist_accumulate(x, cnt, fsum, self.ws)
        return sparse


def residual_map(
    flow_o: np.ndarray,
    flow_r: np.ndarray,
    valid: np.ndarray | None = None,
    q: float = 0.5,
    floor_px: float = 0.5,
    *,
    workspace: RfmWorkspace | None = None,
) -> np.ndarray:
    """Normalised flow residual ``C_F = r / (r + s)``, ``r = ‖F^o − F^r‖₂``.

    ``s = max(quantile_q(r over valid pixels), floor_px)``: the residual in
    units of the image's typical residual (q = 0.5: the median), mapped
    saturating into [0, 1): C_F = 0.5 exactly where r = s, so a fixed boundary
    g = 0.5 means "residual above the image's median (and >= floor_px)".
    Why not ``clip(r / quantile_0.99, 0, 1)`` (the earlier reading): one fast
    mover dominates the 99th percentile and pushes slower movers below any
    fixed g (IoU with the moving-object map 0.63–0.84 at g = 0.5 on synthetic
    scenes with ground-truth flows, against 0.97–1.0 with this one). A few huge
    residuals do not move the median, and ``r / (r + s)`` saturates them
    smoothly instead of clipping (differentiable everywhere). The floor keeps
    sub-pixel noise of a fully static scene from being stretched to 0.5.
    The quantile is exact (numpy's / torch's 'linear' interpolation); pixels
    with a non-finite residual count as invalid.

    Args:
        flow_o: ``(H, W, 2)`` optical flow F^o (pixels).
        flow_r: ``(H, W, 2)`` rigid flow F^r (pixels).
        valid: optional ``(H, W)`` bool (e.g. rigid-flow validity); C_F = 0 elsewhere.
        q: quantile in [0, 1] of the valid residuals used as the scale s (0.5: median).
        floor_px: smallest scale s, pixels (> 0).
        workspace: scratch buffers (default: a per-thread one).

    Returns:
        ``(H, W)`` float32 C_F in [0, 1) (0 where invalid).
    """
    flow_o = _check_flow(flow_o, "flow_o")
    flow_r = _check_flow(flow_r, "flow_r")
    if flow_o.shape != flow_r.shape:
        raise ValueError(f"flow_o {flow_o.shape} and flow_r {flow_r.shape} must have the same shape")
    if not 0.0 <= q <= 1.0 or floor_px <= 0:
        raise ValueError(f"need 0 <= q <= 1 and floor_px > 0, got q={q}, floor_px={floor_px}")
    valid = _valid_or_none(valid, flow_o.shape[:2])
    ws = _ws(workspace)
    blk = _Blocks(flow_o, flow_r, valid, None, ws)
    out = np.empty(flow_o.shape[:2], np.float32)
    C1 = out.reshape(-1)
    r = C1 if blk.dt == np.float32 else ws.get("r", (blk.N,), blk.dt)
    blk.normalise(r, C1, blk.residual(r, q, floor_px))
    return out


#: Below this fraction of valid pixels the histogram bins only the valid ones
#: (:meth:`_Blocks.normalise`); above it the compression costs more than it saves.
SPARSE_HIST = 0.6

#: Pixels per block of the blocked passes (:func:`rfm_fuse`, the histogram): a block's
#: float64 / complex64 scratch (256 KB) stays in L2, where a whole-image temporary
#: (1.7 MB each at 256×832) goes out to memory and back.
CHUNK = 32768


def _hist_accumulate(x: np.ndarray, cnt: np.ndarray, fsum: np.ndarray, ws: RfmWorkspace) -> None:
    """Add one block's counts and Σx per bin ``floor(x)`` (``x`` float64, 1-D, >= 0) into
    ``cnt`` / ``fsum``. Every histogram of this module accumulates block by block (of
    :data:`CHUNK` values, in order), so all paths sum in the same order, bit for bit."""
    i0 = ws.get("hist_i0", (CHUNK,), np.intp)[: x.size]
    np.copyto(i0, x, casting="unsafe")  # truncation = floor, as x >= 0
    bins = cnt.size
    cnt += np.bincount(i0, minlength=bins)
    fsum += np.bincount(i0, weights=x, minlength=bins)


def _hist_finish(cnt: np.ndarray, fsum: np.ndarray, n_total: int, n_valid: int) -> np.ndarray:
    """The soft histogram from the per-bin counts and Σx over ``n_total`` values of which
    the ``n_total − n_valid`` not counted hold exactly 0."""
    bins = cnt.size
    if n_valid == 0:
        h = np.zeros(bins, np.float32)
        h[0] = 1.0
        return h
    # Bin k = i0 gets Σ(1 − frac) = cnt_k − fsum_k and bin k + 1 gets fsum_k = Σ frac, with
    # fsum_k = Σ_{i0 = k} x − k·cnt_k: one weighted bincount of x, no frac array (rounding
    # ~1e-16 of Σ x, far below float32). x = bins − 1 gives i0 = bins − 1, frac = 0: all
    # to the last bin, as the kernel says.
    fsum = fsum - np.arange(bins) * cnt
    cnt = cnt.copy()
    cnt[0] -= n_total - n_valid  # the uncounted pixels: x = 0 put exactly 1 each into bin 0
    h = cnt - fsum
    h[1:] += fsum[:-1]
    h /= n_valid
    return h.astype(np.float32)


def _hist_from_x(x: np.ndarray, n_valid: int, bins: int, ws: RfmWorkspace) -> np.ndarray:
    """Histogram from ``x = clip(C, 0, 1)·(bins − 1)`` (float64, 1-D) where the
    ``x.size − n_valid`` pixels not counted hold exactly 0."""
    cnt = np.zeros(bins, np.float64)
    fsum = np.zeros(bins, np.float64)
    if n_valid > 0:
        for a in range(0, x.size, CHUNK):
            _hist_accumulate(x[a : a + CHUNK], cnt, fsum, ws)
    return _hist_finish(cnt, fsum, x.size, n_valid)


def soft_histogram(
    C: np.ndarray,
    valid: np.ndarray | None = None,
    bins: int = N_BINS,
    *,
    workspace: RfmWorkspace | None = None,
) -> np.ndarray:
    """Soft (linear-kernel) histogram of C over [0, 1], normalised to sum 1.

    Bin centres are ``c_k = k / (bins − 1)``; a value ``x`` (clipped to [0, 1])
    gives weight ``max(0, 1 − |x − c_k|·(bins − 1))`` to bin k, i.e. it is
    split linearly between its two neighbouring centres (weights sum to 1).
    Non-finite values count as invalid. With no valid pixel the histogram is
    all in bin 0 (as if C = 0 everywhere, which is what :func:`residual_map`
    writes at invalid pixels). ``x·(bins − 1)`` and the bin sums are float64
    (the product is exact for float32 C).

    Args:
        C: ``(H, W)`` values in [0, 1] (any shape is accepted).
        valid: optional bool mask of C's shape.
        bins: number of bins (>= 2).
        workspace: scratch buffers (default: a per-thread one).

    Returns:
        ``(bins,)`` float32 histogram summing to 1.
    """
    C = np.asarray(C)
    if C.ndim < 1:
        raise ValueError(f"C must be an array (H, W), got shape {C.shape}")
    bins = int(bins)
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    valid = _valid_or_none(valid, C.shape)
    ws = _ws(workspace)
    dt = _work_dtype(C)
    x = ws.get("hist_x", (C.size,), dt)
    xs = x.reshape(C.shape)
    with np.errstate(invalid="ignore", over="ignore"):
        if valid is None:
            np.copyto(xs, C, casting="same_kind")
        else:
            np.multiply(C, valid, out=xs, dtype=dt)  # 0 where invalid (inf/NaN stay non-finite)
        total = np.add.reduce(x)  # finite => all finite (an overflow only takes the slow way)
    if np.isfinite(total):
        n_valid = C.size if valid is None else int(np.count_nonzero(valid))
    else:
        fin = np.isfinite(x)
        x[~fin] = 0.0
        n_valid = int(np.count_nonzero(fin if valid is None else fin & valid.reshape(-1)))
    np.clip(x, 0.0, 1.0, out=x)
    x64 = x if dt == np.float64 else ws.get("hist_x64", (C.size,), np.float64)
    np.multiply(x, bins - 1, out=x64, dtype=np.float64)  # exact for float32 C (24 + 7 bits)
    return _hist_from_x(x64, n_valid, bins, ws)


def _sigmoid_neg(z: np.ndarray) -> np.ndarray:
    """In place: z ← 1 / (1 + exp(z)) = 1 − sigmoid(z) (exact limits 0 and 1, no warning)."""
    with np.errstate(over="ignore"):
        np.exp(z, out=z)
    z += 1.0
    np.reciprocal(z, out=z)
    return z


def _rigid_block(cb: np.ndarray, mb: np.ndarray, g: float, alpha: float) -> np.ndarray:
    """``mb ← 1 / (1 + exp(alpha·(cb − g)))`` in place (a block of :func:`rigid_map`); returns ``mb``."""
    np.subtract(cb, g, out=mb)
    mb *= float(alpha)
    return _sigmoid_neg(mb)


def rigid_map(C: np.ndarray, g, alpha: float = 20.0) -> np.ndarray:
    """Rigid map ``M_R = 1 − sigmoid(alpha·(C − g))`` (DESIGN §3); 1 = static, 0.5 at C = g.

    Computed like torch's ``sigmoid(alpha·(g − C))``: ``1 / (1 + exp(alpha·(C − g)))``
    (float32 for float32 C; the limits 0 and 1 are exact, no overflow).

    Args:
        C: ``(H, W)`` C_F in [0, 1].
        g: boundary, a scalar (or an array broadcastable to C).
        alpha: hardness (large → hard mask).

    Returns:
        ``(H, W)`` float32 M_R in [0, 1].
    """
    C = np.asarray(C)
    dt = _work_dtype(C)
    if np.ndim(g) == 0:
        g = float(g)  # a Python float keeps float32 work float32
    else:
        g = np.asarray(g, dtype=dt)
    shape = np.broadcast_shapes(C.shape, np.shape(g))
    z = np.empty(shape, dt)
    np.subtract(C, g, out=z, dtype=dt)
    z *= float(alpha)
    _sigmoid_neg(z)
    return z if dt == np.float32 else z.astype(np.float32)


def fuse(
    M_R: np.ndarray, flow_r: np.ndarray, flow_o: np.ndarray, *, workspace: RfmWorkspace | None = None
) -> np.ndarray:
    """Fused flow ``F = M_R·F^r + (1 − M_R)·F^o``.

    Args:
        M_R: ``(H, W)`` rigid map in [0, 1].
        flow_r, flow_o: ``(H, W, 2)`` rigid and optical flow.
        workspace: scratch buffers (default: a per-thread one).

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
    ws = _ws(workspace)
    H, W = M_R.shape
    m = np.ascontiguousarray(M_R, dtype=np.float32)
    # The float32 operations of m·F^r + (1 − m)·F^o, with each (u, v) pair as one complex
    # number u + iv: (u + iv)·m = um + ivm, so the (H, W) map needs no broadcast over the
    # pairs (a stride-0 loop of length 2 is slow in numpy).
    fr = np.ascontiguousarray(flow_r, dtype=np.float32).view(np.complex64)[..., 0]
    fo = np.ascontiguousarray(flow_o, dtype=np.float32).view(np.complex64)[..., 0]
    out = np.empty((H, W, 2), np.float32)
    oc = out.view(np.complex64)[..., 0]
    np.multiply(fr, m, out=oc)
    om = np.subtract(1.0, m, out=ws.get("fuse_om", (H, W), np.float32))
    tmp = np.multiply(fo, om, out=ws.get("fuse_tmp", (H, W), np.complex64))
    np.add(oc, tmp, out=oc)
    return out


class RfmResult(NamedTuple):
    """What :func:`rfm_fuse` returns (fresh arrays, never workspace buffers)."""

    C: np.ndarray  #: (H, W) float32 C_F = r / (r + s) in [0, 1), 0 where invalid
    hist: np.ndarray  #: (bins,) float32 soft histogram of C_F over valid pixels
    g: float  #: boundary
    M_R: np.ndarray  #: (H, W) float32 rigid map, 1 where invalid
    fused: np.ndarray  #: (H, W, 2) float32 fused flow, F^o where invalid


def rfm_fuse(
    flow_o: np.ndarray,
    flow_r: np.ndarray,
    valid: np.ndarray | None = None,
    boundary: Callable[[np.ndarray], float] | None = None,
    *,
    g: float | None = None,
    alpha: float = 20.0,
    q: float = 0.5,
    floor_px: float = 0.5,
    bins: int = N_BINS,
    workspace: RfmWorkspace | None = None,
    out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    evidence: np.ndarray | None = None,
) -> RfmResult:
    """The whole RfM + fusion stage in one pass over shared scratch buffers.

    Same numbers as the runtime's sequence::

        C = residual_map(flow_o, flow_r, valid, q, floor_px)
        hist = soft_histogram(C, valid, bins)
        g = float(boundary(hist))                  # unless g is given
        M_R = rigid_map(C, g, alpha)
        fused = fuse(M_R * valid, flow_r, flow_o)  # F^o where invalid
        M_R[~valid] = 1

    ``C``, ``hist``, ``g`` and ``M_R`` bit for bit; ``fused`` is computed as
    ``F^o − M_R·(F^o − F^r)`` from the residual's difference (exactly F^o where
    invalid), which equals ``fuse``'s ``M·F^r + (1 − M)·F^o`` up to float32
    rounding (a few ulp of the flow values). Faster than the sequence: C is known
    to be finite, in [0, 1] and 0 where invalid, so the histogram skips its clip /
    mask / finiteness passes, and scratch buffers are reused. Pixels whose
    residual is not finite are left out of the quantile and get C = 0, as in
    :func:`residual_map`.

    Args:
        flow_o, flow_r: ``(H, W, 2)`` optical and rigid flow (pixels).
        valid: optional ``(H, W)`` bool (rigid-flow validity); None = all valid.
        boundary: ``hist → g`` (e.g. :class:`BoundaryMLP` or the ONNX boundary).
        g: the boundary itself, instead of ``boundary`` (then ``hist`` is still computed).
        alpha, q, floor_px, bins: as in :func:`rigid_map`, :func:`residual_map`, :func:`soft_histogram`.
        workspace: scratch buffers (default: a per-thread one).
        evidence: optional ``(H, W)`` bool: where the residual is evidence of motion
            (:func:`effiscene.rfm.evidence.motion_evidence`). A valid pixel without
            evidence is left out of the quantile and histogram (C = 0), reported static
            (M_R = 1) and fused to F^r. None = every pixel (the paper's layer).
        out: optional caller-owned ``(C, M_R, fused)`` float32 C-contiguous arrays
            ``(H, W)``, ``(H, W)``, ``(H, W, 2)`` to write into (and return) instead
            of fresh ones: saves the page faults of ~3.4 MB of new memory per call
            (~0.4 ms at 256×832 when other stages churn the heap).

    Returns:
        :class:`RfmResult` ``(C, hist, g, M_R, fused)``.
    """
    flow_o = _check_flow(flow_o, "flow_o")
    flow_r = _check_flow(flow_r, "flow_r")
    if flow_o.shape != flow_r.shape:
        raise ValueError(f"flow_o {flow_o.shape} and flow_r {flow_r.shape} must have the same shape")
    if not 0.0 <= q <= 1.0 or floor_px <= 0:
        raise ValueError(f"need 0 <= q <= 1 and floor_px > 0, got q={q}, floor_px={floor_px}")
    bins = int(bins)
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    if (boundary is None) == (g is None):
        raise ValueError("pass exactly one of boundary (hist -> g) and g")
    H, W = flow_o.shape[:2]
    valid = _valid_or_none(valid, (H, W))
    rigid_only = None  # valid pixels without evidence: M_R = 1, F = F^r
    if evidence is not None:
        evidence = _check_valid(evidence, (H, W), "evidence")
        if valid is None:
            rigid_only, valid = ~evidence, evidence
        else:
            rigid_only, valid = valid & ~evidence, valid & evidence
        if not rigid_only.any():
            rigid_only = None
    ws = _ws(workspace)
    if out is None:
        C, M, fused = np.empty((H, W), np.float32), np.empty((H, W), np.float32), np.empty((H, W, 2), np.float32)
    else:
        C, M, fused = out
        for a, shp, name in ((C, (H, W), "C"), (M, (H, W), "M_R"), (fused, (H, W, 2), "fused")):
            if not (isinstance(a, np.ndarray) and a.shape == shp and a.dtype == np.float32 and a.flags.c_contiguous):
                raise ValueError(f"out {name} must be a C-contiguous float32 array of shape {shp}")

    if rigid_only is not None and valid is not None:
        res = _rfm_fuse_scatter(flow_o, flow_r, valid, rigid_only, boundary, g, alpha, q, floor_px, bins, ws, C, M, fused)
        if res is not None:
            return res

    # Three blocked passes (_Blocks): (1) r = ‖F^o − F^r‖ (0 where invalid) and the exact
    # quantile; (2) C = r / (r + s) and its histogram; g; (3) M_R and
    # F = F^o − M·(F^o − F^r), the difference recomputed per block.
    blk = _Blocks(flow_o, flow_r, valid, rigid_only, ws)
    dt, N, v1, ro1 = blk.dt, blk.N, blk.v1, blk.ro1
    fo1, C1, M1, F1 = blk.fo1, C.reshape(N), M.reshape(N), fused.reshape(N, 2)
    vbuf = ws.get("blk_v", (CHUNK,), dt)
    r = C1 if dt == np.float32 else ws.get("r", (N,), dt)
    scale = blk.residual(r, q, floor_px)
    masked = blk.masked

    # C is finite, in [0, 1] and 0 where invalid. Like soft_histogram(C, valid), count every
    # valid pixel (one whose residual was not finite has C = 0 and counts in bin 0).
    n_hist = blk.n_v1
    cnt, fsum = np.zeros(bins, np.float64), np.zeros(bins, np.float64)
    sparse = blk.normalise(r, C1, scale, hist=(cnt, fsum) if n_hist > 0 else None)
    hist = _hist_finish(cnt, fsum, n_hist if sparse else N, n_hist)
    g = float(boundary(hist)) if g is None else float(g)

    # F = F^o − M·(F^o − F^r) with the difference 0 where invalid (so F = F^o there). Equal
    # to M·F^r + (1 − M)·F^o up to float rounding. As complex numbers (u + iv) the map
    # multiplies both components without a broadcast.
    if ro1 is not None and not masked:
        # The evidence rule, finite difference (the runtime's case): the output map
        # M = max(sigmoid, ~stats) is already 1 where only F^r counts, so it is the fusion
        # weight itself wherever F^r is defined, and 0 elsewhere (F = F^o). Two ufunc
        # passes per block fewer than the general loop below; the same numbers.
        not_v = np.logical_not(v1, out=ws.get("not_v1", (N,), bool))
        vm1 = None if bool(blk.vm1.all()) else blk.vm1
        for a in range(0, N, CHUNK):
            b = min(a + CHUNK, N)
            mb = _rigid_block(C1[a:b], M1[a:b], g, alpha)
            np.maximum(mb, not_v[a:b], out=mb)
            dc = blk.diff(a, b, False)
            np.multiply(dc, mb if vm1 is None else np.multiply(mb, vm1[a:b], out=vbuf[: b - a]), out=dc)
            np.subtract(fo1[a:b], blk.dbuf[: b - a], out=F1[a:b], dtype=dt, casting="same_kind")
        return RfmResult(C, hist, g, M, fused)
    for a in range(0, N, CHUNK):
        b = min(a + CHUNK, N)
        mb = _rigid_block(C1[a:b], M1[a:b], g, alpha)
        dc = blk.diff(a, b, masked)
        if v1 is None or (masked and ro1 is None):  # the difference is 0 where invalid
            np.multiply(dc, mb, out=dc)
        else:  # M·valid: F = F^o exactly where invalid (the difference is 0 or finite there)
            mv = np.multiply(mb, v1[a:b], out=vbuf[: b - a])
            if ro1 is not None:  # 1 where only the rigid flow counts: F = F^o − (F^o − F^r)
                np.maximum(mv, ro1[a:b], out=mv)
            np.multiply(dc, mv, out=dc)
        np.subtract(fo1[a:b], blk.dbuf[: b - a], out=F1[a:b], dtype=dt, casting="same_kind")
        if v1 is not None:
            np.maximum(mb, ~v1[a:b], out=mb)  # M where valid, exactly 1 elsewhere (M <= 1)
    return RfmResult(C, hist, g, M, fused)


#: :func:`rfm_fuse` with the evidence rule works on the statistics pixels alone (gathered,
#: then scattered back) where they are at most this share of the image; above it the
#: blocked passes over every pixel are faster.
SCATTER_MAX = 0.25


def _rfm_fuse_scatter(flow_o, flow_r, valid, rigid_only, boundary, g, alpha, q, floor_px, bins, ws, C, M, fused):
    """:func:`rfm_fuse` with the evidence rule, on the statistics pixels only; None when
    it does not apply (float64 or non-contiguous flows, too many statistics pixels, or a
    residual there that is not finite: the blocked passes handle those).

    With ~10 % of the pixels carrying evidence (the shipped pipeline) most of the image is
    either static (M_R = 1, F = F^r where F^r is defined) or outside (C = 0, M_R = 1,
    F = F^o): three fills and one masked copy there, and the residual, quantile, C,
    histogram, M_R and the blended F only at the gathered statistics pixels. ``C``,
    ``hist``, ``g`` and ``M_R`` are bit for bit those of the blocked passes (the same
    elementwise float32 operations; the histogram accumulated in the same
    :data:`CHUNK` blocks of the raster order); F is F^r exactly where only the rigid
    flow counts (the blocked passes give F^o − (F^o − F^r), a few ulp away).
    """
    if flow_o.dtype != np.float32 or flow_r.dtype != np.float32:
        return None
    if not (flow_o.flags.c_contiguous and flow_r.flags.c_contiguous):
        return None
    H, W = valid.shape
    N = H * W
    v1 = valid.reshape(N)
    idx = np.flatnonzero(v1)
    n = idx.size
    if n == 0 or n > SCATTER_MAX * N:
        return None
    foc = flow_o.reshape(N, 2).view(np.complex64)[:, 0]
    frc = flow_r.reshape(N, 2).view(np.complex64)[:, 0]
    fo_v = foc[idx]
    d = np.subtract(fo_v, frc[idx])  # complex u + iv: the same float32 subtractions
    r = np.abs(d)
    if not np.isfinite(np.add.reduce(r)):
        return None
    part = ws.get("scatter_part", (n,), np.float32)
    np.copyto(part, r)
    scale = max(_linear_quantile(part, 0, n, q, ws, inplace=True), float(floor_px))
    C_v = np.divide(r, np.add(r, scale, dtype=np.float32), dtype=np.float32)
    cnt, fsum = np.zeros(bins, np.float64), np.zeros(bins, np.float64)
    x = np.multiply(C_v, bins - 1, dtype=np.float64)
    cuts = np.searchsorted(idx, np.arange(CHUNK, N, CHUNK))  # the blocked passes' block bounds
    for a, b in zip(np.concatenate(([0], cuts)), np.concatenate((cuts, [n]))):
        if b > a:
            _hist_accumulate(x[a:b], cnt, fsum, ws)
    hist = _hist_finish(cnt, fsum, n, n)
    g = float(boundary(hist)) if g is None else float(g)
    M_v = _rigid_block(C_v, np.empty(n, np.float32), g, alpha)
    C1, M1 = C.reshape(N), M.reshape(N)
    Fc = fused.reshape(N, 2).view(np.complex64)[:, 0]
    C1.fill(0.0)
    M1.fill(1.0)
    np.copyto(Fc, foc)
    np.copyto(Fc, frc, where=rigid_only.reshape(N))
    C1[idx] = C_v
    M1[idx] = M_v
    np.multiply(d, M_v, out=d)
    Fc[idx] = np.subtract(fo_v, d, out=d)
    return RfmResult(C, hist, g, M, fused)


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


def otsu_boundary(hist: np.ndarray) -> float:
    """Boundary g from a soft histogram h_F by Otsu's criterion.

    The classical, parameter-free stand-in for the learned boundary net: the
    threshold between bin centres ``c_k = k/(bins−1)`` that maximises the
    between-class variance ``w0·w1·(μ0 − μ1)²`` of h_F. Used when no trained
    ``rfm_boundary`` model is available (the OpenCV peer pipeline) and as a
    reference in tests. A histogram with all its mass in one bin returns the
    midpoint above that bin (everything on the static side).

    Args:
        hist: ``(bins,)`` non-negative histogram (need not sum to 1).

    Returns:
        g in (0, 1).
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
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu_t * w0 - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    k = int(np.argmax(between))
    if between[k] <= 0:  # one populated bin: everything is one class
        k = int(np.argmax(p))
    return float(min(0.5 * (centres[k] + centres[min(k + 1, bins - 1)]), 1.0 - 1e-6))

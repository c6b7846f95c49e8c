"""Where the optical flow is evidence of motion (numpy + OpenCV, no torch).

The RfM layer reads motion from the residual ``‖F^o − F^r‖``. That residual
is large wherever F^o is *wrong* — occluded pixels, pixels leaving the frame,
textureless patches — and the paper's layer cannot tell that from motion: on
the synthetic tuning split (40 scenes of ``data/synth_train``) the OpenCV
pipeline called 33 % of the pixels moving where 4 % move (mean IoU 0.47).
So the residual counts only where the optical flow is itself trustworthy
and explains the pixel better than the rigid flow does::

    e_o = |Y_t(x) − Y_t+1(x + F^o(x))|      (luma Y, bilinear; x + F^o inside the image)
    e_r = the same for F^r
    evidence = inside_o  &  e_o < tau  &  (e_r > e_o + delta  or  x + F^r outside)

Elsewhere there is no evidence of motion: :func:`effiscene.rfm.rfm_fuse`
leaves those pixels out of the residual statistics (quantile, histogram),
reports them static (M_R = 1) and fuses them to F^r — the rigid explanation,
which is what the paper's uncover loss trusts on occluded pixels too.
Defaults tau = 0.03, delta = 0.01 were picked on the tuning split (OpenCV
flows: mean IoU 0.47 → 0.70, fused EPE-all 9.3 → 5.2 px; first-round
networks: 0.30 → 0.57, 13.5 → 9.6 px) and then measured on the held-aside
validation set (models/README.md). Luma instead of the mean RGB error (tau
0.05, delta 0.02 there) scored the same on that split (IoU 0.699 vs 0.689 and
0.570 vs 0.570) and is cheaper (the RGB version measured 6.5 ms at 256×832, under a
training load; the luma one 2.9 ms on a quiet machine, 1.8 ms since
:func:`motion_evidence` skips the inside masks). The
torch twin is :func:`effiscene.rfm.torch_ops.motion_evidence`.

Images are ``(H, W, 3)`` float32 RGB in [0, 1] (luma Y = 0.299 R + 0.587 G +
0.114 B, OpenCV's weights); flows ``(H, W, 2)`` pixels. Sampling is cv2.remap
(bilinear, pixel centres at integers), whose 1/32-pixel interpolation weights
differ from torch's grid_sample by far less than tau.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EVIDENCE_TAU", "EVIDENCE_DELTA", "photometric_error", "motion_evidence"]

#: Largest absolute luma difference (images in [0, 1]) at which a flow explains a pixel.
EVIDENCE_TAU = 0.03
#: How much better F^o must explain a pixel than F^r for its residual to count.
EVIDENCE_DELTA = 0.01


def _luma(img: np.ndarray, name: str) -> np.ndarray:
    import cv2

    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        return img
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{name} must be (H, W, 3) RGB or (H, W) luma, got {img.shape}")
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def photometric_error(img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(e, inside)``: ``e = |Y_t − Y_t+1(x + F)|`` ``(H, W)`` float32 (luma, bilinear,
    zero padding) and ``inside`` ``(H, W)`` bool (the target lies in ``[0, W−1] × [0, H−1]``).

    Args:
        img_t, img_t1: ``(H, W, 3)`` float32 RGB in [0, 1], or their ``(H, W)`` luma.
        flow: ``(H, W, 2)`` flow t → t+1, pixels.
    """
    import cv2

    y_t, y_t1 = _luma(img_t, "img_t"), _luma(img_t1, "img_t1")
    flow = np.asarray(flow, dtype=np.float32)
    if y_t1.shape != y_t.shape:
        raise ValueError(f"images must have one size, got {y_t.shape} and {y_t1.shape}")
    if flow.shape != y_t.shape + (2,):
        raise ValueError(f"flow must have shape {y_t.shape + (2,)} (H, W, 2), got {flow.shape}")
    H, W = y_t.shape
    gx = flow[..., 0] + np.arange(W, dtype=np.float32)[None, :]
    gy = flow[..., 1] + np.arange(H, dtype=np.float32)[:, None]
    warped = cv2.remap(y_t1, gx, gy, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cv2.absdiff(warped, y_t, dst=warped)
    inside = (gx >= 0) & (gx <= W - 1) & (gy >= 0) & (gy <= H - 1)
    return warped, inside


#: Luma written where a bilinear sample reaches outside the image: any target not fully
#: inside then has an error far above every tau (cv2.remap's weights are multiples of
#: 1/32, so the outside part weighs at least 1/32 of this), which is the ``inside`` test.
_OUTSIDE = 1.0e4

_GRIDS: dict[tuple[int, int], np.ndarray] = {}


def _grid(H: int, W: int) -> np.ndarray:
    """``(H, W, 2)`` float32 pixel coordinates (x, y), cached per size (a few sizes at most)."""
    g = _GRIDS.get((H, W))
    if g is None:
        if len(_GRIDS) > 8:
            _GRIDS.clear()
        g = np.empty((H, W, 2), np.float32)
        g[..., 0] = np.arange(W, dtype=np.float32)[None, :]
        g[..., 1] = np.arange(H, dtype=np.float32)[:, None]
        g.setflags(write=False)
        _GRIDS[(H, W)] = g
    return g


def _warp_error(y_t: np.ndarray, y_t1: np.ndarray, flow: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``|Y_t − Y_t+1(x + F)|``, and at least ~300 where x + F is not inside the image."""
    import cv2

    m = np.add(flow, grid, dtype=np.float32)  # one interleaved (x, y) map: no split planes
    e = cv2.remap(y_t1, m, None, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=_OUTSIDE)
    return cv2.absdiff(e, y_t, dst=e)


def motion_evidence(
    img_t: np.ndarray,
    img_t1: np.ndarray,
    flow_o: np.ndarray,
    flow_r: np.ndarray,
    tau: float = EVIDENCE_TAU,
    delta: float = EVIDENCE_DELTA,
) -> np.ndarray:
    """``(H, W)`` bool: pixels whose residual ‖F^o − F^r‖ is evidence of motion (module docstring).

    Computed as :func:`photometric_error` would give it, in fewer passes: the image
    outside is sampled as a luma of 1e4, so a target that is not inside has an error
    above any ``tau`` (``inside_o``) and above ``e_o + delta`` (``or x + F^r outside``),
    and the two ``inside`` masks are never built; each flow becomes one interleaved
    remap map. (cv2.remap rounds a coordinate to 1/32 px, so a target within 1/64 px
    outside the last row or column counts as inside; :func:`photometric_error`'s exact
    test says outside.) On a pipeline's own 256×832 flows (6 training scenes, shipped models
    forced to 256×832) the result differed from the exact test in 1 pixel of 1.28 M, and
    the call took 1.8 ms against 2.7–3.1 ms (medians of 35 runs each, caches evicted
    between runs, interleaved; the same 2-core machine, training paused).

    Args:
        img_t, img_t1: ``(H, W, 3)`` float32 RGB images in [0, 1] (or their luma).
        flow_o: ``(H, W, 2)`` optical flow; flow_r: ``(H, W, 2)`` rigid flow (any value
            where it is undefined: those pixels are the RfM's ``valid`` = False).
        tau: largest absolute luma error at which F^o explains a pixel (> 0).
        delta: margin by which F^o must beat F^r (>= 0).
    """
    if not tau > 0 or not delta >= 0:
        raise ValueError(f"need tau > 0 and delta >= 0, got tau={tau}, delta={delta}")
    y_t, y_t1 = _luma(img_t, "img_t"), _luma(img_t1, "img_t1")
    if y_t1.shape != y_t.shape:
        raise ValueError(f"images must have one size, got {y_t.shape} and {y_t1.shape}")
    H, W = y_t.shape
    fo = np.asarray(flow_o, dtype=np.float32)
    fr = np.asarray(flow_r, dtype=np.float32)
    for f, name in ((fo, "flow_o"), (fr, "flow_r")):
        if f.shape != (H, W, 2):
            raise ValueError(f"{name} must have shape {(H, W, 2)} (H, W, 2), got {f.shape}")
    if not np.isfinite(np.add.reduce(fo, axis=None)):
        fo = np.nan_to_num(fo, nan=-1e6, posinf=-1e6, neginf=-1e6)  # a non-finite F^o explains nothing
    if not np.isfinite(np.add.reduce(fr, axis=None)):
        fr = np.nan_to_num(fr, nan=-1e6, posinf=-1e6, neginf=-1e6)  # undefined F^r: outside
    grid = _grid(H, W)
    e_o = _warp_error(y_t, y_t1, fo, grid)
    e_r = _warp_error(y_t, y_t1, fr, grid)
    ok = e_o < tau
    e_o += delta
    return np.logical_and(ok, e_r > e_o, out=ok)

"""Sparse Lucas–Kanade refinement of a dense flow at the PnP grid.

A learned flow is smooth and right to about a pixel everywhere; PnP needs
correspondences right to a tenth of a pixel where the image has texture. On the
synthetic tuning split, PnP on the FastFlowCNN's flow is 5× less accurate than
on OpenCV's DIS flow, although its dense EPE is the lower, and with DIS's flow
in place of the network's (the network's depth kept) the pose error falls to
DIS's level: the flow's local precision is what limits the pose. So before PnP
the pipeline refines the network's flow at the pixels PnP reads, with OpenCV's
pyramidal Lucas–Kanade started from the network's flow
(``OPTFLOW_USE_INITIAL_FLOW``), and drops the points whose refinement fails or
moves them more than :data:`LK_MAX_SHIFT_PX` (there LK has locked onto another
structure, or the window straddles a motion boundary). The network's dense flow
itself is left as it is. The constants were picked on the tuning split
(figures: docs/HISTORY.md).

The stereo twin (:func:`refine_disp_lk`) tracks the left image into the right one, whose camera
may differ in gain and offset on a real rig; :func:`match_right_to_left` undoes that difference
first, fitted through the network's disparity.
"""

from __future__ import annotations

import cv2
import numpy as np

from effiscene.io.images import gray_u8

__all__ = [
    "LK_WINDOW", "LK_LEVELS", "LK_MAX_SHIFT_PX", "LK_ITERATIONS", "LK_STEREO_MAX_DY_PX", "refine_flow_lk",
    "refine_disp_lk", "PNP_REFINES", "refine_pnp_inputs", "gray_pair", "LK_STEREO_GAIN_TOL",
    "LK_STEREO_OFFSET_TOL", "match_right_to_left", "EXPOSURE_TOL", "exposure_gain",
]

#: How the PnP correspondences are taken from F^o and the depth (:func:`refine_pnp_inputs`):
#: ``"stereo"``, F^o and the disparity both refined by Lucas–Kanade at the PnP grid;
#: ``"lk"``, F^o alone; ``"none"``, both read as they are.
PNP_REFINES = ("stereo", "lk", "none")

#: LK window side (pixels at the working size), pyramid levels above the image
#: (0: the image alone), largest accepted move from the dense flow's end point (pixels),
#: and iteration cap per level.
LK_WINDOW, LK_LEVELS, LK_MAX_SHIFT_PX, LK_ITERATIONS = 9, 1, 2.0, 30

#: Stereo refinement (:func:`refine_disp_lk`): a rectified pair has no vertical disparity, and a
#: real rig's rectification error moves the rows of the whole image alike (a common offset, or
#: one growing across it when the rectification is rolled), so a track that ends farther than
#: this (pixels) from the row its neighbours share (:func:`_row_model`) has locked onto another
#: structure and is dropped.
LK_STEREO_MAX_DY_PX = 0.5
#: The share of the stereo tracks the median offset may leave off their row before the row is
#: fitted as ``a + b·x + c·y`` instead (a rolled rectification; :func:`_row_model`).
LK_ROW_FIT_DROP = 0.3

#: Two cameras of a real rig differ in gain and offset; Lucas–Kanade assumes the same brightness
#: in both, and with the right camera at 0.7× the left's gain the stereo pass took the street
#: tuning translation error from 0.32 to 14 % (models/README.md). Before the pass, the right grey
#: image's gain and offset against the left one are fitted through the disparity
#: (:func:`match_right_to_left`); when the gain is off 1 by more than this, or the offset off 0 by
#: more than the other (grey levels of 255), the right image is corrected by the fit. The
#: tolerances lie just outside the fits on rendered tuning pairs, whose cameras are matched by
#: construction (gain 0.92–1.15, offset −10.7 to 8.6: close layers fill the two views differently).
LK_STEREO_GAIN_TOL = 0.15
LK_STEREO_OFFSET_TOL = 12.0


def _track(g0: np.ndarray, g1: np.ndarray, p0: np.ndarray, p1: np.ndarray, window: int, levels: int):
    """OpenCV's pyramidal LK from ``p0`` in ``g0``, started at ``p1`` in ``g1`` (``(N, 2)`` float32):
    ``(end points (N, 2), status (N,) bool)``."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, LK_ITERATIONS, 0.01)
    p1r, status, _ = cv2.calcOpticalFlowPyrLK(
        g0, g1, p0.reshape(-1, 1, 2), p1.reshape(-1, 1, 2).copy(), winSize=(int(window), int(window)),
        maxLevel=int(levels), criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    p1r = p1r.reshape(-1, 2)
    return p1r, status.reshape(-1).astype(bool) & np.isfinite(p1r).all(axis=1)


def _grid(H: int, W: int, step: int) -> np.ndarray:
    """``(N, 2)`` float32 (x, y) of the grid ``[step//2::step, step//2::step]``, row by row."""
    o = step // 2
    ii, jj = np.mgrid[o:H:step, o:W:step]
    return np.stack([jj.ravel(), ii.ravel()], axis=1).astype(np.float32)


def _check_step(step: int) -> int:
    step = int(step)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    return step


def gray_pair(a: np.ndarray, b: np.ndarray, hw: tuple[int, int], names: tuple[str, str], like: str):
    """The uint8 grey images of two frames (:func:`effiscene.io.images.gray_u8`), each checked to
    be ``hw`` like the array named ``like``; ``ValueError`` naming the frame otherwise."""
    H, W = hw
    out = (gray_u8(a), gray_u8(b))
    for name, g in zip(names, out):
        if g.shape != (H, W):
            raise ValueError(f"{name} must be {H}x{W} (HxW) like {like}, got {g.shape[:2]}")
    return out


def _on_grid(a: np.ndarray, step: int):
    """``(copy of a, ok mask all False, the copy's grid view [step//2::step, step//2::step])``."""
    refined = a.copy()
    ok = np.zeros(a.shape[:2], dtype=bool)
    return refined, ok, refined[step // 2::step, step // 2::step]


def refine_flow_lk(
    img_t: np.ndarray,
    img_t1: np.ndarray,
    flow: np.ndarray,
    step: int,
    *,
    window: int = LK_WINDOW,
    levels: int = LK_LEVELS,
    max_shift: float = LK_MAX_SHIFT_PX,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``flow`` by Lucas–Kanade on the grid ``[step//2::step, step//2::step]``.

    Args:
        img_t, img_t1: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey frames.
        flow: ``(H, W, 2)`` flow t → t+1 in pixels, the starting point of every track.
        step: grid step (>= 1), the one :func:`effiscene.geometry.pnp.pnp_from_flow` reads.
        window, levels, max_shift: see :data:`LK_WINDOW`, :data:`LK_LEVELS`, :data:`LK_MAX_SHIFT_PX`.

    Returns:
        ``(refined, ok)``: ``refined`` is a copy of ``flow`` whose grid pixels hold the
        refined flow where the track succeeded; ``ok`` ``(H, W)`` bool is True on the grid
        pixels whose track succeeded within ``max_shift`` of the dense flow's end point and
        False everywhere else (the mask to give PnP).

    Raises:
        ValueError: shapes that do not agree, or ``step`` < 1.
    """
    flow = np.asarray(flow, dtype=np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {flow.shape}")
    H, W = flow.shape[:2]
    g0, g1 = gray_pair(img_t, img_t1, (H, W), ("img_t", "img_t1"), "flow")
    step = _check_step(step)
    o = step // 2
    refined, ok, grid = _on_grid(flow, step)  # grid: a view, written in place below
    gh, gw = grid.shape[:2]
    if gh == 0 or gw == 0:
        return refined, ok
    p0 = _grid(H, W, step)
    f0 = grid.reshape(-1, 2)
    finite = np.isfinite(f0).all(axis=1)
    p1 = p0 + np.where(finite[:, None], f0, 0.0).astype(np.float32)
    p1r, tracked = _track(g0, g1, p0, p1, window, levels)
    with np.errstate(invalid="ignore"):
        good = finite & tracked
        good &= np.linalg.norm(p1r - p1, axis=1) <= float(max_shift)
    f = f0.copy()
    f[good] = (p1r - p0)[good]
    grid[...] = f.reshape(gh, gw, 2)
    ok[o::step, o::step] = good.reshape(gh, gw)
    return refined, ok


def _row_model(p0: np.ndarray, dy: np.ndarray, good: np.ndarray, max_dy: float) -> np.ndarray:
    """The vertical offset each stereo track is expected at: a rig's rectification error.

    A rectified pair has none. A real rig's residual error shifts the rows (a common offset) or
    rolls them (an offset growing across the image). First the tracks' median offset, taken as 0
    where it is within half of ``max_dy`` (LK's own noise about the true row 0). Where that leaves
    more than :data:`LK_ROW_FIT_DROP` of the tracks off their row, ``dy ≈ a + b·x + c·y`` is fitted
    by least squares (twice, the second time on the tracks within ``2 × max_dy`` of the first fit)
    and used instead if it keeps more of them.
    """
    zero = np.zeros(dy.shape, np.float64)
    if not np.any(good):
        return zero
    med = float(np.median(dy[good]))
    model = zero if abs(med) <= 0.5 * max_dy else np.full(dy.shape, med)
    kept = int(np.count_nonzero(good & (np.abs(dy - model) <= max_dy)))
    n_good = int(np.count_nonzero(good))
    if kept >= (1.0 - LK_ROW_FIT_DROP) * n_good:
        return model
    A = np.column_stack([np.ones(dy.size), p0[:, 0], p0[:, 1]]).astype(np.float64)
    fit, use = model, good & (np.abs(dy - med) <= 2.0 * max_dy)
    for _ in range(2):
        if np.count_nonzero(use) < 8:
            return model
        coef, *_ = np.linalg.lstsq(A[use], dy[use].astype(np.float64), rcond=None)
        fit = A @ coef
        use = good & (np.abs(dy - fit) <= 2.0 * max_dy)
    return fit if np.count_nonzero(good & (np.abs(dy - fit) <= max_dy)) > kept else model


def refine_disp_lk(
    img_l: np.ndarray,
    img_r: np.ndarray,
    disp: np.ndarray,
    step: int,
    *,
    window: int = LK_WINDOW,
    levels: int = LK_LEVELS,
    max_shift: float = LK_MAX_SHIFT_PX,
    max_dy: float = LK_STEREO_MAX_DY_PX,
    only: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine a left-view disparity by Lucas–Kanade on the grid ``[step//2::step, step//2::step]``.

    The stereo twin of :func:`refine_flow_lk`: the pixel ``(x, y)`` of the left image is
    tracked into the right image from ``(x − disp, y)``. The depth of a PnP point scales its
    3-D position, so a disparity right to a pixel costs the pose's translation what a flow
    right to a pixel costs its rotation; the refinement brings the points PnP reads to LK's
    precision where the image has texture. A track is kept when it succeeds, ends within
    ``max_shift`` of its start, at a positive disparity, and within ``max_dy`` of the row the
    tracks share: their median vertical offset (a rig whose rectification is a pixel off shifts
    every track alike), taken as 0 when it is within half of ``max_dy``, or, where that drops many
    tracks, an offset fitted over them as ``a + b·x + c·y`` (a rig whose rectification is rolled;
    :func:`_row_model`).

    Args:
        img_l, img_r: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey, rectified.
        disp: ``(H, W)`` disparity of the left image in pixels (positive: the point lies at
            ``x − disp`` in the right image).
        step: grid step (>= 1), the one :func:`effiscene.geometry.pnp.pnp_from_flow` reads.
        window, levels, max_shift: as :func:`refine_flow_lk`; max_dy: see :data:`LK_STEREO_MAX_DY_PX`.
        only: optional ``(H, W)`` bool: track only the grid pixels where it is True (the
            others keep their disparity and are not ``ok``), e.g. those PnP may read anyway.

    Returns:
        ``(refined, ok)``: ``refined`` is a float32 copy of ``disp`` whose grid pixels hold the
        refined disparity where the track was kept; ``ok`` ``(H, W)`` bool is True on those
        grid pixels and False everywhere else.

    Raises:
        ValueError: shapes that do not agree, or ``step`` < 1.
    """
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disp must have shape (H, W), got {disp.shape}")
    if only is not None and np.shape(only) != disp.shape:
        raise ValueError(f"only must have shape {disp.shape} (H, W) like disp, got {np.shape(only)}")
    H, W = disp.shape
    g0, g1 = gray_pair(img_l, img_r, (H, W), ("img_l", "img_r"), "disp")
    step = _check_step(step)
    o = step // 2
    refined, ok, grid = _on_grid(disp, step)  # grid: a view, written in place below
    gh, gw = grid.shape
    if gh == 0 or gw == 0:
        return refined, ok
    d0 = grid.reshape(-1)
    sel = np.isfinite(d0)
    if only is not None:
        sel &= np.asarray(only, dtype=bool)[o::step, o::step].reshape(-1)
    idx = np.flatnonzero(sel)
    if idx.size == 0:
        return refined, ok
    p0 = _grid(H, W, step)[idx]
    p1 = p0.copy()
    p1[:, 0] -= d0[idx]
    p1r, tracked = _track(g0, g1, p0, p1, window, levels)
    d = p0[:, 0] - p1r[:, 0]
    dy = p1r[:, 1] - p0[:, 1]
    with np.errstate(invalid="ignore"):
        good = tracked & (d > 0) & (np.abs(p1r[:, 0] - p1[:, 0]) <= float(max_shift))
        good &= np.abs(dy - _row_model(p0, dy, good, float(max_dy))) <= float(max_dy)
    keep = idx[good]
    out = d0.copy()
    out[keep] = d[good]
    grid[...] = out.reshape(gh, gw)
    ok_g = np.zeros(gh * gw, dtype=bool)
    ok_g[keep] = True
    ok[o::step, o::step] = ok_g.reshape(gh, gw)
    return refined, ok


def match_right_to_left(g_l: np.ndarray, g_r: np.ndarray, disp: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The right grey image with its gain and offset against the left one undone, where they are
    off (:data:`LK_STEREO_GAIN_TOL`, :data:`LK_STEREO_OFFSET_TOL`).

    The right image is sampled at ``x − disp`` (the left pixels' matches) and fitted to the left
    one as ``right ≈ gain · left + offset`` by the means and standard deviations of the pixels
    whose match lies inside the image and whose disparity is positive.

    Args:
        g_l, g_r: ``(H, W)`` uint8 grey images of a rectified pair.
        disp: ``(H, W)`` left disparity in pixels (``<= 0`` or non-finite: unknown).

    Returns:
        ``(right image, gain, offset)``: ``g_r`` itself when the fit is within tolerance (or fewer
        than 100 pixels have a match), else ``(g_r − offset) / gain`` rounded to uint8.
    """
    H, W = g_l.shape
    d = np.asarray(disp, dtype=np.float32)
    xs = np.arange(W, dtype=np.float32)[None, :] - d
    ok = np.isfinite(d) & (d > 0) & (xs >= 0) & (xs <= W - 1)
    if np.count_nonzero(ok) < 100:
        return g_r, 1.0, 0.0
    ys = np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W))
    warped = cv2.remap(g_r.astype(np.float32), np.where(ok, xs, 0).astype(np.float32), np.ascontiguousarray(ys),
                       cv2.INTER_LINEAR)
    a, b = g_l[ok].astype(np.float64), warped[ok].astype(np.float64)
    gain = float(b.std() / max(a.std(), 1e-6))
    offset = float(b.mean() - gain * a.mean())
    if abs(gain - 1.0) <= LK_STEREO_GAIN_TOL and abs(offset) <= LK_STEREO_OFFSET_TOL or gain <= 0.0:
        return g_r, gain, offset
    out = (g_r.astype(np.float32) - np.float32(offset)) * np.float32(1.0 / gain)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8), gain, offset


#: A camera's exposure can change between two frames (auto-exposure). Every photometric stage
#: after the flow network assumes it does not: at 0.8× the exposure of frame t, F^o went 4.89 →
#: 6.38 px and the pose's translation 0.29 → 2.07 % on the street tuning scenes, 1.63 → 131 % on
#: the layered ones (models/README.md). The pipeline measures the exposure ratio through the
#: network's flow (:func:`exposure_gain`) and, when it is off 1 by more than this, divides frame
#: t+1 by it and runs the flow again. On rendered tuning pairs, whose exposure does not change,
#: the ratio lies in 0.985–1.035.
EXPOSURE_TOL = 0.04


def exposure_gain(img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray, step: int = 4) -> float:
    """The brightness of frame t+1 over frame t along ``flow``: the mean of ``img_t1`` sampled at
    ``x + flow(x)`` over the mean of ``img_t`` at ``x``, over the pixels of the ``step`` grid whose
    match lies inside the image (a ratio of means: an exposure change is a gain, and a mean,
    unlike a standard deviation, is not lowered by the bilinear sampling).

    Args:
        img_t, img_t1: ``(H, W, 3)`` or ``(H, W)`` float32 frames.
        flow: ``(H, W, 2)`` flow t → t+1 in pixels (non-finite values are read as 0).
        step: grid step of the pixels read.

    Returns:
        the ratio, or 1.0 where fewer than 100 pixels match or frame t is black there.
    """
    from .flow import remap_backward

    f = np.asarray(flow, dtype=np.float32)
    a = np.asarray(img_t, dtype=np.float32)
    b = np.asarray(img_t1, dtype=np.float32)
    if a.shape != b.shape or f.ndim != 3 or a.shape[:2] != f.shape[:2]:
        raise ValueError(f"img_t {a.shape}, img_t1 {b.shape} and flow {f.shape} must agree in (H, W)")
    if not np.isfinite(f).all():
        f = np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0)
    warped, inside = remap_backward(b, f, step=step)
    o = int(step) // 2
    mask = inside.astype(np.uint8)
    if cv2.countNonZero(mask) < 100:
        return 1.0
    num = float(np.sum(cv2.mean(warped, mask=mask)[:1 if warped.ndim == 2 else warped.shape[2]]))
    den = float(np.sum(cv2.mean(np.ascontiguousarray(a[o::step, o::step]), mask=mask)[:1 if a.ndim == 2 else a.shape[2]]))
    return num / den if den > 1e-6 else 1.0


def refine_pnp_inputs(
    refine: str,
    img_t: np.ndarray,
    img_t1: np.ndarray,
    img_r: np.ndarray | None,
    flow: np.ndarray,
    depth: np.ndarray,
    fx: float,
    baseline: float,
    step: int,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The flow, depth and mask PnP reads, refined as ``refine`` says (:data:`PNP_REFINES`);
    the one definition the runtime's pose stage and training's PnP share.

    ``"lk"`` refines the flow (:func:`refine_flow_lk`); ``"stereo"`` also the disparity
    ``fx·B / depth`` (:func:`refine_disp_lk`), on a right image whose gain and offset against
    the left one are first undone where they are off (:func:`match_right_to_left`), and the
    depth is recomputed from it on the grid (off the grid it is returned as given: PnP reads
    the grid alone). The tracks that fail are dropped from ``mask``.

    Args:
        refine: one of :data:`PNP_REFINES`.
        img_t, img_t1: the frames of the flow; img_r: the right view of ``img_t`` (``"stereo"`` only).
        flow: ``(H, W, 2)`` F^o; depth: ``(H, W)`` metres of frame t (0 where unknown).
        fx, baseline: focal length (pixels, at this size) and stereo baseline (metres).
        step: the PnP grid step; mask: ``(H, W)`` bool of the pixels PnP may read, or None.

    Returns:
        ``(flow, depth, mask)`` for :func:`effiscene.geometry.pnp.pnp_from_flow` (the inputs
        themselves where ``refine`` is ``"none"``).

    Raises:
        ValueError: an unknown ``refine``, or ``"stereo"`` without ``img_r``.
    """
    if refine not in PNP_REFINES:
        raise ValueError(f"pnp refine must be one of {PNP_REFINES}, got {refine!r}")
    if refine == "none":
        return flow, depth, mask
    if refine == "stereo" and img_r is None:
        raise ValueError("pnp refine 'stereo' needs the right view img_r")
    g_t = gray_u8(img_t)  # once for both refinements
    flow, tracked = refine_flow_lk(g_t, img_t1, flow, step)
    mask = tracked if mask is None else mask & tracked
    if refine == "stereo":
        from .camera import disp_to_depth

        depth = np.asarray(depth, dtype=np.float32)
        g = np.s_[step // 2::step, step // 2::step]
        with np.errstate(divide="ignore", invalid="ignore"):
            dense = np.where(depth > 0, np.float32(float(fx) * float(baseline)) / depth, np.float32(0))
        g_r, _, _ = match_right_to_left(g_t, gray_u8(img_r), dense)
        disp = np.zeros(depth.shape, np.float32)
        disp[g] = dense[g]
        # only the points PnP may still read are tracked: the others are dropped anyway
        disp, matched = refine_disp_lk(g_t, g_r, disp, step, only=mask)
        depth = depth.copy()
        depth[g] = disp_to_depth(disp[g], float(fx), float(baseline))
        mask &= matched
    return flow, depth, mask

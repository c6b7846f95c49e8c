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
"""

from __future__ import annotations

import cv2
import numpy as np

from effiscene.io.images import gray_u8

__all__ = ["LK_WINDOW", "LK_LEVELS", "LK_MAX_SHIFT_PX", "LK_ITERATIONS", "refine_flow_lk"]

#: LK window side (pixels at the working size), pyramid levels above the image
#: (0: the image alone), largest accepted move from the dense flow's end point (pixels),
#: and iteration cap per level.
LK_WINDOW, LK_LEVELS, LK_MAX_SHIFT_PX, LK_ITERATIONS = 9, 1, 2.0, 30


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
    g0, g1 = gray_u8(img_t), gray_u8(img_t1)
    for name, g in (("img_t", g0), ("img_t1", g1)):
        if g.shape != (H, W):
            raise ValueError(f"{name} must be {H}x{W} (HxW) like flow, got {g.shape[:2]}")
    step = int(step)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    o = step // 2
    refined = flow.copy()
    ok = np.zeros((H, W), dtype=bool)
    grid = refined[o::step, o::step]  # a view: written in place below
    gh, gw = grid.shape[:2]
    if gh == 0 or gw == 0:
        return refined, ok
    ii, jj = np.mgrid[o:H:step, o:W:step]
    p0 = np.stack([jj.ravel(), ii.ravel()], axis=1).astype(np.float32)
    f0 = grid.reshape(-1, 2)
    finite = np.isfinite(f0).all(axis=1)
    p1 = p0 + np.where(finite[:, None], f0, 0.0).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, LK_ITERATIONS, 0.01)
    p1r, status, _ = cv2.calcOpticalFlowPyrLK(
        g0, g1, p0.reshape(-1, 1, 2), p1.reshape(-1, 1, 2).copy(), winSize=(int(window), int(window)),
        maxLevel=int(levels), criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    p1r = p1r.reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        good = finite & status.reshape(-1).astype(bool) & np.isfinite(p1r).all(axis=1)
        good &= np.linalg.norm(p1r - p1, axis=1) <= float(max_shift)
    f = f0.copy()
    f[good] = (p1r - p0)[good]
    grid[...] = f.reshape(gh, gw, 2)
    ok[o::step, o::step] = good.reshape(gh, gw)
    return refined, ok

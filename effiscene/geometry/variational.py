"""Dense variational refinement of an optical flow (OpenCV's ``VariationalRefinement``).

The FlowCNN predicts at 1/8 of the working size and upsamples; its flow is right to about
a pixel and smooth, and where nothing can be matched it can still carry a learned prior
(the textureless pairs' corners, models/README.md). A few iterations of the variational
energy that DIS runs as its own last step (a brightness- and gradient-constancy data term
plus a smoothness term, minimised by fixed-point iterations with successive
over-relaxation, started from the given flow) sharpen it where the frames have texture and,
where they have none, leave only the smoothness term, which flattens the flow towards its
surroundings. ``Pipeline(flow_refine="variational")`` (``--flow-refine variational``)
applies it to F^o at the working size, coarse to fine at 1/4 and 1/2 of it (:data:`VR_LEVELS`).
The energy's weights are OpenCV's DIS defaults; the levels and iterations were picked on the
tuning split (models/README.md).
"""

from __future__ import annotations

import numpy as np

from .cv_cache import cached
from .lk import gray_pair

__all__ = [
    "VR_LEVELS", "VR_DISP_LEVELS", "VR_FIXED_POINT", "VR_SOR", "VR_ALPHA", "VR_DELTA", "VR_GAMMA",
    "refine_flow_variational", "refine_disp_variational",
]

#: The pyramid: the refinement runs at 1/4 and then at 1/2 of the flow's size, coarse to fine,
#: each time on the correction only (the flow is brought down, refined, and what the
#: refinement changed is brought back up and added), never at the full size: at a coarser
#: level an error of a pixel or two is a fraction of a pixel, within the linearised data
#: term's reach, and a level costs a quarter of the next. Picked on the tuning split against
#: the full size alone (models/README.md).
VR_LEVELS = (4, 2)
#: The disparity's pyramid (:func:`refine_disp_variational`): 1/2, then the full size of
#: DepthCNN's working size, which is already small (128×416); picked on the tuning split.
VR_DISP_LEVELS = (2, 1)
#: Fixed-point iterations (outer) and SOR iterations (inner) per level, and the weights of the
#: energy: smoothness α, colour constancy δ, gradient constancy γ (OpenCV's defaults).
VR_FIXED_POINT, VR_SOR = 5, 5
VR_ALPHA, VR_DELTA, VR_GAMMA = 20.0, 5.0, 10.0


def _refine_once(g0: np.ndarray, g1: np.ndarray, flow: np.ndarray, fixed_point: int, sor: int) -> np.ndarray:
    import cv2

    def make():
        vr = cv2.VariationalRefinement_create()
        vr.setFixedPointIterations(int(fixed_point))
        vr.setSorIterations(int(sor))
        vr.setAlpha(VR_ALPHA)
        vr.setDelta(VR_DELTA)
        vr.setGamma(VR_GAMMA)
        return vr

    # this thread's refinement for the iteration counts and size, its buffers kept (cv_cache)
    vr = cached(("variational", int(fixed_point), int(sor), g0.shape), make)
    # calc writes into the flow it is given: a copy, so the caller's start is kept
    return vr.calc(g0, g1, np.array(flow, dtype=np.float32, order="C", copy=True))


def refine_flow_variational(
    img_t: np.ndarray,
    img_t1: np.ndarray,
    flow: np.ndarray,
    *,
    levels: tuple[int, ...] = VR_LEVELS,
    fixed_point: int = VR_FIXED_POINT,
    sor: int = VR_SOR,
) -> np.ndarray:
    """Refine ``flow`` (t → t+1) by the variational energy on the two frames, coarse to fine.

    Args:
        img_t, img_t1: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey frames.
        flow: ``(H, W, 2)`` flow in pixels, the starting point (non-finite values start at 0).
        levels: the pyramid's downscale factors, coarse to fine (1 = the full size); see
            :data:`VR_LEVELS`.
        fixed_point, sor: iteration counts per level (see :data:`VR_FIXED_POINT`, :data:`VR_SOR`).

    Returns:
        the refined ``(H, W, 2)`` float32 flow (a new array).

    Raises:
        ValueError: shapes that do not agree, a level below 1, or an iteration count below 1.
    """
    from effiscene.runtime.backends import resize_flow, resize_image

    f = np.array(flow, dtype=np.float32, copy=True)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {f.shape}")
    H, W = f.shape[:2]
    g0, g1 = gray_pair(img_t, img_t1, (H, W), ("img_t", "img_t1"), "flow")
    if int(fixed_point) < 1 or int(sor) < 1:
        raise ValueError(f"fixed_point and sor must be >= 1, got {fixed_point} and {sor}")
    if not levels or any(int(k) < 1 for k in levels):
        raise ValueError(f"levels must be factors >= 1, got {levels!r}")
    f[~np.isfinite(f)] = 0.0
    for k in levels:
        hw = (max(1, H // int(k)), max(1, W // int(k)))
        if hw == (H, W):
            f = _refine_once(g0, g1, f, fixed_point, sor)
            continue
        # grey images of the level from the grey frames: the refinement reads grey only
        a = np.rint(resize_image(g0, hw)).astype(np.uint8)
        b = np.rint(resize_image(g1, hw)).astype(np.uint8)
        small = resize_flow(f, hw)
        f = f + resize_flow(_refine_once(a, b, small, fixed_point, sor) - small, (H, W))
    return f.astype(np.float32, copy=False)


def refine_disp_variational(
    img_l: np.ndarray, img_r: np.ndarray, disp: np.ndarray, *, levels: tuple[int, ...] = VR_DISP_LEVELS
) -> np.ndarray:
    """Refine a left-view disparity by the same energy, as the flow ``(−disp, 0)`` from the left
    image to the right one of a rectified pair; the disparity is minus its horizontal component
    (its vertical one is dropped). Pixels without a disparity (``<= 0`` or non-finite) stay 0,
    and a refined disparity below 0 becomes 0 (no depth).

    Args:
        img_l, img_r: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey, rectified.
        disp: ``(H, W)`` disparity of the left image in pixels.
        levels: as :func:`refine_flow_variational` (default :data:`VR_DISP_LEVELS`).

    Returns:
        the refined ``(H, W)`` float32 disparity (a new array).

    Raises:
        ValueError: shapes that do not agree.
    """
    d = np.asarray(disp, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disp must have shape (H, W), got {d.shape}")
    known = np.isfinite(d) & (d > 0)
    start = np.stack([-np.where(known, d, 0.0), np.zeros_like(d)], axis=-1).astype(np.float32)
    out = -refine_flow_variational(img_l, img_r, start, levels=levels)[..., 0]
    return np.where(known & (out > 0), out, 0.0).astype(np.float32)

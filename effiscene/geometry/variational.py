"""Dense variational refinement of an optical flow (OpenCV's ``VariationalRefinement``).

The FlowCNN predicts at 1/8 of the working size and upsamples; its flow is right to about
a pixel and smooth, and where nothing can be matched it can still carry a learned prior
(the textureless pairs' corners, models/README.md). A few iterations of the variational
energy that DIS runs as its own last step (a brightness- and gradient-constancy data term
plus a smoothness term, minimised by fixed-point iterations with successive
over-relaxation, started from the given flow) sharpen it where the frames have texture and,
where they have none, leave only the smoothness term, which flattens the flow towards its
surroundings. ``Pipeline(flow_refine="variational")`` (``--flow-refine variational``)
applies it to F^o at the working size; it is opt-in because it costs 10-20 ms a frame at
192×624 on 2 cores (docs/HISTORY.md). The settings are OpenCV's DIS defaults except the
fixed-point iterations, picked on the tuning split (models/README.md).
"""

from __future__ import annotations

import numpy as np

from effiscene.io.images import gray_u8

__all__ = ["VR_FIXED_POINT", "VR_SOR", "VR_ALPHA", "VR_DELTA", "VR_GAMMA", "refine_flow_variational"]

#: Fixed-point iterations (outer), SOR iterations (inner), and the weights of the energy:
#: smoothness α, colour constancy δ, gradient constancy γ (OpenCV's defaults).
VR_FIXED_POINT, VR_SOR = 5, 5
VR_ALPHA, VR_DELTA, VR_GAMMA = 20.0, 5.0, 10.0


def refine_flow_variational(
    img_t: np.ndarray,
    img_t1: np.ndarray,
    flow: np.ndarray,
    *,
    fixed_point: int = VR_FIXED_POINT,
    sor: int = VR_SOR,
) -> np.ndarray:
    """Refine ``flow`` (t → t+1) by the variational energy on the two frames.

    Args:
        img_t, img_t1: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey frames.
        flow: ``(H, W, 2)`` flow in pixels, the starting point (non-finite values start at 0).
        fixed_point, sor: iteration counts (see :data:`VR_FIXED_POINT`, :data:`VR_SOR`).

    Returns:
        the refined ``(H, W, 2)`` float32 flow (a new array).

    Raises:
        ValueError: shapes that do not agree, or an iteration count below 1.
    """
    import cv2

    f = np.array(flow, dtype=np.float32, copy=True)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {f.shape}")
    H, W = f.shape[:2]
    g0, g1 = gray_u8(img_t), gray_u8(img_t1)
    for name, g in (("img_t", g0), ("img_t1", g1)):
        if g.shape != (H, W):
            raise ValueError(f"{name} must be {H}x{W} (HxW) like flow, got {g.shape[:2]}")
    if int(fixed_point) < 1 or int(sor) < 1:
        raise ValueError(f"fixed_point and sor must be >= 1, got {fixed_point} and {sor}")
    f[~np.isfinite(f)] = 0.0
    vr = cv2.VariationalRefinement_create()
    vr.setFixedPointIterations(int(fixed_point))
    vr.setSorIterations(int(sor))
    vr.setAlpha(VR_ALPHA)
    vr.setDelta(VR_DELTA)
    vr.setGamma(VR_GAMMA)
    out = vr.calc(g0, g1, f)
    return np.ascontiguousarray(out, dtype=np.float32)

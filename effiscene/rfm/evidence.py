"""Where the optical flow is evidence of motion (numpy + OpenCV, no torch).

The RfM layer reads motion from the residual ``‖F^o − F^r‖``. That residual is
large wherever F^o is *wrong* — occluded pixels, pixels leaving the frame,
textureless patches — and the paper's layer cannot tell that from motion (on
synthetic scenes the OpenCV pipeline called about a third of the pixels moving
where a few per cent move). So the residual counts only where the optical flow
is itself trustworthy and explains the pixel better than the rigid flow does::

    e_o = |Y_t(x) − Y_t+1(x + F^o(x))|      (luma Y, bilinear; x + F^o inside the image)
    e_r = the same for F^r
    evidence = inside_o  &  e_o < tau  &  (e_r > e_o + delta  or  x + F^r outside)

Elsewhere there is no evidence of motion: :func:`effiscene.rfm.rfm_fuse` leaves
those pixels out of the residual statistics (quantile, histogram), reports them
static (M_R = 1) and fuses them to F^r — the rigid explanation, which is what
the paper's uncover loss trusts on occluded pixels too. tau and delta
(:mod:`effiscene.rfm.constants`) were picked on a synthetic tuning split and
checked on held-aside validation data (models/README.md); luma scores as well as
the mean RGB error there and is cheaper. A non-finite flow explains nothing: its
pixels have no target (outside). The torch twins are
:func:`effiscene.rfm.torch_ops.luma_warp_error` and
:func:`effiscene.rfm.torch_ops.motion_evidence`.

Images are ``(H, W, 3)`` float32 RGB in [0, 1] (luma Y = 0.299 R + 0.587 G +
0.114 B, OpenCV's weights); flows ``(H, W, 2)`` pixels. Sampling is
:func:`effiscene.geometry.flow.remap_backward` (cv2.remap, bilinear, pixel centres
at integers), whose 1/32-pixel interpolation weights differ from torch's
grid_sample by far less than tau.
"""

from __future__ import annotations

import numpy as np

from effiscene.geometry.flow import remap_backward

from .constants import EVIDENCE_DELTA, EVIDENCE_TAU, NOWHERE_PX

__all__ = ["EVIDENCE_TAU", "EVIDENCE_DELTA", "luma_warp_error", "motion_evidence"]


def _luma(img: np.ndarray, name: str) -> np.ndarray:
    import cv2

    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        return img
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{name} must be (H, W, 3) RGB or (H, W) luma, got {img.shape}")
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def _lumas(img_t, img_t1) -> tuple[np.ndarray, np.ndarray]:
    y_t, y_t1 = _luma(img_t, "img_t"), _luma(img_t1, "img_t1")
    if y_t1.shape != y_t.shape:
        raise ValueError(f"images must have one size, got {y_t.shape} and {y_t1.shape}")
    return y_t, y_t1


def _finite_flow(flow, hw: tuple[int, int], name: str) -> np.ndarray:
    """``flow`` as float32 ``(H, W, 2)``, a non-finite vector replaced by one far outside."""
    f = np.asarray(flow, dtype=np.float32)
    if f.shape != tuple(hw) + (2,):
        raise ValueError(f"{name} must have shape {tuple(hw) + (2,)} (H, W, 2), got {f.shape}")
    with np.errstate(invalid="ignore"):  # inf − inf: not finite, as wanted
        finite = np.isfinite(np.add.reduce(f, axis=None))
    if not finite:
        f = np.nan_to_num(f, nan=NOWHERE_PX, posinf=NOWHERE_PX, neginf=NOWHERE_PX)
    return f


def luma_warp_error(img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(e, inside)``: ``e = |Y_t − Y_t+1(x + F)|`` ``(H, W)`` float32 (luma, bilinear,
    zero padding) and ``inside`` ``(H, W)`` bool (the target lies in ``[0, W−1] × [0, H−1]``;
    False where F is not finite, and e = Y_t there).

    Args:
        img_t, img_t1: ``(H, W, 3)`` float32 RGB in [0, 1], or their ``(H, W)`` luma.
        flow: ``(H, W, 2)`` flow t → t+1, pixels.
    """
    import cv2

    y_t, y_t1 = _lumas(img_t, img_t1)
    warped, inside = remap_backward(y_t1, _finite_flow(flow, y_t.shape, "flow"))
    return cv2.absdiff(warped, y_t, dst=warped), inside


#: Luma sampled outside the image by :func:`motion_evidence`: any target not fully inside
#: then has an error far above every tau (cv2.remap's weights are multiples of 1/32, so
#: the outside part weighs at least 1/32 of this), which is the ``inside`` test.
_OUTSIDE = 1.0e4


def motion_evidence(
    img_t: np.ndarray,
    img_t1: np.ndarray,
    flow_o: np.ndarray,
    flow_r: np.ndarray,
    tau: float = EVIDENCE_TAU,
    delta: float = EVIDENCE_DELTA,
) -> np.ndarray:
    """``(H, W)`` bool: pixels whose residual ‖F^o − F^r‖ is evidence of motion (module docstring).

    :func:`luma_warp_error` of both flows in fewer passes: the image outside is sampled
    as a luma of 1e4, so a target that is not inside has an error above any ``tau``
    (``inside_o``) and above ``e_o + delta`` (``or x + F^r outside``), and no inside
    mask is built. (cv2.remap rounds a coordinate to 1/32 px, so a target within
    1/64 px outside the last row or column counts as inside here.)

    Args:
        img_t, img_t1: ``(H, W, 3)`` float32 RGB images in [0, 1] (or their luma).
        flow_o: ``(H, W, 2)`` optical flow; flow_r: ``(H, W, 2)`` rigid flow (any value
            where it is undefined: those pixels are the RfM's ``valid`` = False).
        tau: largest absolute luma error at which F^o explains a pixel (> 0).
        delta: margin by which F^o must beat F^r (>= 0).
    """
    import cv2

    if not tau > 0 or not delta >= 0:
        raise ValueError(f"need tau > 0 and delta >= 0, got tau={tau}, delta={delta}")
    y_t, y_t1 = _lumas(img_t, img_t1)
    e = []
    for f, name in ((flow_o, "flow_o"), (flow_r, "flow_r")):
        warped, _ = remap_backward(y_t1, _finite_flow(f, y_t.shape, name), border=_OUTSIDE, with_inside=False)
        e.append(cv2.absdiff(warped, y_t, dst=warped))
    e_o, e_r = e
    ok = e_o < tau
    e_o += delta
    return np.logical_and(ok, e_r > e_o, out=ok)

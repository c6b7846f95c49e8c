"""Where the optical flow is evidence of motion (numpy + OpenCV, no torch).

The RfM layer reads motion from the residual ``‖F^o − F^r‖``. That residual
is large wherever F^o is *wrong* — occluded pixels, pixels leaving the frame,
textureless patches — and the paper's layer cannot tell that from motion: on
the synthetic tuning split (40 scenes of ``data/synth_train``) the OpenCV
pipeline called 33 % of the pixels moving where 4 % move (mean IoU 0.47).
So the residual counts only where the optical flow is itself trustworthy
and explains the pixel better than the rigid flow does::

    e_o = mean_RGB |I_t(x) − I_t+1(x + F^o(x))|      (bilinear, x + F^o inside the image)
    e_r = the same for F^r
    evidence = inside_o  &  e_o < tau  &  (e_r > e_o + delta  or  x + F^r outside)

Elsewhere there is no evidence of motion: :func:`effiscene.rfm.rfm_fuse`
leaves those pixels out of the residual statistics (quantile, histogram),
reports them static (M_R = 1) and fuses them to F^r — the rigid explanation,
which is what the paper's uncover loss trusts on occluded pixels too.
Defaults tau = 0.05, delta = 0.02 were picked on the tuning split (OpenCV
flows: mean IoU 0.47 → 0.69, fused EPE-all 9.3 → 5.4 px; shipped networks:
0.30 → 0.57, 13.5 → 10.0 px) and then measured on the held-aside validation
set (models/README.md). The torch twin is
:func:`effiscene.rfm.torch_ops.motion_evidence`.

Images are ``(H, W, 3)`` float32 RGB in [0, 1]; flows ``(H, W, 2)`` pixels.
Sampling is cv2.remap (bilinear, pixel centres at integers), whose 1/32-pixel
interpolation weights differ from torch's grid_sample by far less than tau.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EVIDENCE_TAU", "EVIDENCE_DELTA", "photometric_error", "motion_evidence"]

#: Largest mean absolute RGB difference at which a flow explains a pixel.
EVIDENCE_TAU = 0.05
#: How much better F^o must explain a pixel than F^r for its residual to count.
EVIDENCE_DELTA = 0.02


def _check(img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray, name: str) -> None:
    if img_t.ndim != 3 or img_t.shape[2] != 3 or img_t1.shape != img_t.shape:
        raise ValueError(f"images must be (H, W, 3) alike, got {img_t.shape} and {img_t1.shape}")
    if flow.shape != img_t.shape[:2] + (2,):
        raise ValueError(f"{name} must have shape {img_t.shape[:2] + (2,)} (H, W, 2), got {flow.shape}")


def photometric_error(img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(e, inside)``: ``e = mean_RGB |I_t − I_t+1(x + F)|`` ``(H, W)`` float32 and
    ``inside`` ``(H, W)`` bool (the target lies in ``[0, W−1] × [0, H−1]``).

    Args:
        img_t, img_t1: ``(H, W, 3)`` float32 images in [0, 1].
        flow: ``(H, W, 2)`` flow t → t+1, pixels.
    """
    import cv2

    img_t = np.asarray(img_t, dtype=np.float32)
    img_t1 = np.asarray(img_t1, dtype=np.float32)
    flow = np.asarray(flow, dtype=np.float32)
    _check(img_t, img_t1, flow, "flow")
    H, W = flow.shape[:2]
    gx = flow[..., 0] + np.arange(W, dtype=np.float32)[None, :]
    gy = flow[..., 1] + np.arange(H, dtype=np.float32)[:, None]
    warped = cv2.remap(img_t1, gx, gy, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cv2.absdiff(warped, img_t, dst=warped)
    e = cv2.transform(warped, np.full((1, 3), 1.0 / 3.0, np.float32))  # per-pixel mean over RGB
    inside = (gx >= 0) & (gx <= W - 1) & (gy >= 0) & (gy <= H - 1)
    return e.reshape(H, W), inside


def motion_evidence(
    img_t: np.ndarray,
    img_t1: np.ndarray,
    flow_o: np.ndarray,
    flow_r: np.ndarray,
    tau: float = EVIDENCE_TAU,
    delta: float = EVIDENCE_DELTA,
) -> np.ndarray:
    """``(H, W)`` bool: pixels whose residual ‖F^o − F^r‖ is evidence of motion (module docstring).

    Args:
        img_t, img_t1: ``(H, W, 3)`` float32 images in [0, 1].
        flow_o: ``(H, W, 2)`` optical flow; flow_r: ``(H, W, 2)`` rigid flow (any finite
            value where it is undefined: those pixels are the RfM's ``valid`` = False).
        tau: largest mean absolute RGB error at which F^o explains a pixel (> 0).
        delta: margin by which F^o must beat F^r (>= 0).
    """
    if not tau > 0 or not delta >= 0:
        raise ValueError(f"need tau > 0 and delta >= 0, got tau={tau}, delta={delta}")
    img_t = np.asarray(img_t, dtype=np.float32)
    img_t1 = np.asarray(img_t1, dtype=np.float32)
    _check(img_t, img_t1, np.asarray(flow_r), "flow_r")
    e_o, in_o = photometric_error(img_t, img_t1, flow_o)
    fr = np.nan_to_num(np.asarray(flow_r, dtype=np.float32), nan=-1e6, posinf=-1e6, neginf=-1e6)
    e_r, in_r = photometric_error(img_t, img_t1, fr)
    ok = in_o & (e_o < tau)
    e_o += delta
    return ok & ((e_r > e_o) | ~in_r)

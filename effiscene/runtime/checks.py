"""Checks of the inputs a command is given, before they are trusted (no torch).

The pipeline itself only refuses what it cannot compute with (K not 3×3,
fx ≤ 0, …). These checks refuse what it *could* compute with but would give
nonsense for, with one line naming the file:

- :func:`check_image_size`: an image under :data:`MIN_SIDE` px a side. The
  networks downsample by 32 (DepthCNN's pyramid, FlowCNN's coarsest level), and
  the working size is chosen to keep the aspect ratio near the models' training
  size, so a 20 px wide image would be upscaled twentyfold: refused instead.
- :func:`check_calibration`: a calibration that cannot belong to the images:

  * a NaN / inf anywhere in K or the baseline;
  * a principal point outside the image, ``cx ∉ [−0.5, W − 0.5]`` or
    ``cy ∉ [−0.5, H − 0.5]`` (pixel centres at 0 … W−1). This is what the
    calibration of another resolution looks like: KITTI's cx ≈ 610 on a
    416 px wide image;
  * a focal length outside ``[FX_MIN · W, FX_MAX · W]`` (fx and fy, both
    against the width). ``fx = W / (2·tan(HFOV/2))``: ``0.1·W`` is a horizontal
    field of view of 157°, beyond what a rectified pinhole stereo pair can
    have; ``20·W`` is 2.9°, a telescope. KITTI's colour cameras are 0.58·W;
    phones, dash-cams and machine-vision lenses lie within 0.3–5·W. A
    calibration in the wrong unit (mm, metres) or of another camera usually
    lands far outside;
  * a pixel aspect ``fy / fx`` outside ``[0.5, 2]`` (square pixels are 1);
  * a baseline that is not a positive, finite number of metres.

Calibration scaled for another resolution by a factor within the focal range
and with the principal point still inside (e.g. a half-resolution calib on
full-resolution images) cannot be told from a real camera by these rules.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from effiscene.errors import InputError

__all__ = ["MIN_SIDE", "FX_MIN", "FX_MAX", "check_image_size", "check_calibration", "check_finite_flags"]

#: Smallest image side accepted (px).
MIN_SIDE = 32
#: Focal lengths accepted, as multiples of the image width.
FX_MIN, FX_MAX = 0.1, 20.0
#: Pixel aspect ratios ``fy / fx`` accepted.
ASPECT_MIN, ASPECT_MAX = 0.5, 2.0


def check_image_size(hw: tuple[int, int], where: Any = None) -> None:
    """Refuse an image with a side under :data:`MIN_SIDE` px.

    Raises:
        InputError: naming ``where`` (the image file) and its size.
    """
    h, w = int(hw[0]), int(hw[1])
    if min(h, w) < MIN_SIDE:
        raise InputError(
            where, f"is {w}x{h} (WxH): images under {MIN_SIDE} px a side are refused (the networks "
            f"need at least {MIN_SIDE} px; upscaling would invent the detail they match)")


def check_calibration(K: Any, baseline: float, hw: tuple[int, int], where: Any = None) -> None:
    """Refuse a calibration that cannot belong to ``H × W`` images (module docstring).

    Args:
        K: ``(3, 3)`` intrinsics at the images' resolution.
        baseline: stereo baseline, metres.
        hw: ``(H, W)`` of the images.
        where: the calibration file (or flags) named in the error.

    Raises:
        InputError: one line naming ``where`` and the problem.
    """
    H, W = int(hw[0]), int(hw[1])
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(where, f"K must be 3x3, got shape {K.shape}")
    try:
        b = float(baseline)
    except (TypeError, ValueError):
        raise InputError(where, f"baseline must be a number of metres, got {baseline!r}") from None
    if not np.all(np.isfinite(K)) or not math.isfinite(b):
        raise InputError(where, "calibration holds NaN or inf")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not b > 0:
        raise InputError(where, f"baseline is {b:.6g} m, expected a positive number of metres")
    if not (-0.5 <= cx <= W - 0.5 and -0.5 <= cy <= H - 0.5):
        raise InputError(
            where, f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {W}x{H} (WxH) image: "
            "calibration of another camera or resolution?")
    for name, f in (("fx", fx), ("fy", fy)):
        if not FX_MIN * W <= f <= FX_MAX * W:
            raise InputError(
                where, f"{name} = {f:.1f} px cannot belong to a {W} px wide image (accepted: {FX_MIN:g}·W to "
                f"{FX_MAX:g}·W = {FX_MIN * W:.0f} to {FX_MAX * W:.0f} px): calibration of another camera or "
                "resolution?")
    if not ASPECT_MIN <= fy / fx <= ASPECT_MAX:
        raise InputError(where, f"fy / fx = {fy / fx:.3f}, expected a pixel aspect within "
                         f"[{ASPECT_MIN:g}, {ASPECT_MAX:g}]")


def check_finite_flags(**values: float | None) -> None:
    """Refuse a NaN / inf in calibration flags (``--fx nan``); ``None`` values are skipped.

    Raises:
        InputError: naming the flag.
    """
    for k, v in values.items():
        if v is not None and not math.isfinite(float(v)):
            raise InputError(None, f"--{k} must be a finite number, got {v}")


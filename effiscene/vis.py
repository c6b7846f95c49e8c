"""Pictures of the outputs: flow colour wheel, depth/disparity colour map, mask overlay (no torch).

All functions take channels-last numpy arrays and return ``(H, W, 3)`` uint8
**RGB** images (convert to BGR only when writing with OpenCV).

Flow colour wheel
-----------------
The Middlebury / Baker et al. (2011) wheel: hue encodes the direction, the
saturation the magnitude. The wheel has 55 hues (red→yellow 15, yellow→green
6, green→cyan 4, cyan→blue 11, blue→magenta 13, magenta→red 6). Hue angle is
``atan2(-v, -u) / π`` as in the reference code: motion to the right is red,
down is orange-yellow, left is cyan, up is blue-violet. Normalisation:
the radius ``‖(u, v)‖`` is divided by ``max_flow`` (default: the largest
radius among valid, finite pixels; 1 if that is 0), so the fastest pixel is
fully saturated; pixels beyond ``max_flow`` (when it is given) are dimmed to
75 %. Invalid pixels are black.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "make_colorwheel",
    "flow_to_color",
    "scalar_to_color",
    "depth_to_color",
    "disp_to_color",
    "mask_overlay",
]


def make_colorwheel() -> np.ndarray:
    """The Middlebury colour wheel: ``(55, 3)`` float64 RGB in [0, 255]."""
    RY, YG, GC, CB, BM, MR = 15, 6, 4, 11, 13, 6
    wheel = np.zeros((RY + YG + GC + CB + BM + MR, 3))
    col = 0
    wheel[col : col + RY, 0] = 255
    wheel[col : col + RY, 1] = np.floor(255 * np.arange(RY) / RY)
    col += RY
    wheel[col : col + YG, 0] = 255 - np.floor(255 * np.arange(YG) / YG)
    wheel[col : col + YG, 1] = 255
    col += YG
    wheel[col : col + GC, 1] = 255
    wheel[col : col + GC, 2] = np.floor(255 * np.arange(GC) / GC)
    col += GC
    wheel[col : col + CB, 1] = 255 - np.floor(255 * np.arange(CB) / CB)
    wheel[col : col + CB, 2] = 255
    col += CB
    wheel[col : col + BM, 2] = 255
    wheel[col : col + BM, 0] = np.floor(255 * np.arange(BM) / BM)
    col += BM
    wheel[col : col + MR, 2] = 255 - np.floor(255 * np.arange(MR) / MR)
    wheel[col : col + MR, 0] = 255
    return wheel


_WHEEL = make_colorwheel()


def flow_to_color(
    flow: np.ndarray, valid: np.ndarray | None = None, max_flow: float | None = None
) -> np.ndarray:
    """Colour-wheel picture of a flow field.

    Args:
        flow: ``(H, W, 2)`` flow (u, v) in pixels.
        valid: optional ``(H, W)`` bool; invalid pixels are drawn black.
        max_flow: radius drawn fully saturated; default the largest valid radius.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {flow.shape}")
    H, W = flow.shape[:2]
    ok = np.all(np.isfinite(flow), axis=2)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (H, W):
            raise ValueError(f"valid must have shape {(H, W)}, got {valid.shape}")
        ok &= valid
    u = np.where(ok, flow[..., 0], 0.0)
    v = np.where(ok, flow[..., 1], 0.0)
    rad = np.sqrt(u * u + v * v)
    if max_flow is None:
        max_flow = float(rad[ok].max()) if ok.any() else 0.0
    max_flow = float(max_flow) if max_flow and max_flow > 0 else 1.0
    u, v, rad = u / max_flow, v / max_flow, rad / max_flow
    n = _WHEEL.shape[0]
    a = np.arctan2(-v, -u) / np.pi  # in [-1, 1]
    fk = (a + 1.0) / 2.0 * (n - 1)
    k0 = np.floor(fk).astype(np.int64)
    k1 = (k0 + 1) % n
    f = (fk - k0)[..., None]
    col = ((1 - f) * _WHEEL[k0] + f * _WHEEL[k1]) / 255.0
    r = rad[..., None]
    inside = r <= 1
    col = np.where(inside, 1 - r * (1 - col), col * 0.75)
    out = np.floor(255.0 * np.clip(col, 0, 1)).astype(np.uint8)
    out[~ok] = 0
    return out


def scalar_to_color(
    x: np.ndarray,
    valid: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    percentiles: tuple[float, float] = (2.0, 98.0),
    colormap: int | None = None,
) -> np.ndarray:
    """Colour-map a scalar image with a robust range.

    The range is ``[vmin, vmax]``, by default the ``percentiles`` of the valid,
    finite values (robust to a few outliers); values are clipped into it and
    mapped with ``cv2.applyColorMap`` (default ``COLORMAP_MAGMA``: low = dark).

    Args:
        x: ``(H, W)`` values.
        valid: optional ``(H, W)`` bool; invalid pixels are black.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    import cv2

    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"expected an (H, W) image, got {x.shape}")
    ok = np.isfinite(x)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != x.shape:
            raise ValueError(f"valid must have shape {x.shape}, got {valid.shape}")
        ok &= valid
    vals = x[ok]
    lo = vmin if vmin is not None else (float(np.percentile(vals, percentiles[0])) if vals.size else 0.0)
    hi = vmax if vmax is not None else (float(np.percentile(vals, percentiles[1])) if vals.size else 1.0)
    if not hi > lo:
        hi = lo + 1.0
    t = np.clip((np.where(ok, x, lo) - lo) / (hi - lo), 0.0, 1.0)
    u8 = np.round(t * 255).astype(np.uint8)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA if colormap is None else colormap)
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    rgb[~ok] = 0
    return rgb


def depth_to_color(depth: np.ndarray, max_depth: float = 80.0) -> np.ndarray:
    """Depth picture: inverse depth colour-mapped, near = bright, far = dark.

    Args:
        depth: ``(H, W)`` metres; ``<= 0`` or non-finite is invalid (black).
        max_depth: depths are clamped to this (KITTI's 80 m) before inversion.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    ok = np.isfinite(depth) & (depth > 0)
    inv = np.where(ok, 1.0 / np.clip(depth, 1e-3, max_depth), 0.0)
    return scalar_to_color(inv, valid=ok)


def disp_to_color(disp: np.ndarray) -> np.ndarray:
    """Disparity picture (``(H, W)`` pixels, ``<= 0`` invalid): large disparity = bright."""
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim != 2:
        raise ValueError(f"disp must have shape (H, W), got {disp.shape}")
    return scalar_to_color(disp, valid=np.isfinite(disp) & (disp > 0))


def mask_overlay(
    image: np.ndarray | None,
    mask: np.ndarray,
    color: tuple[int, int, int] = (255, 0, 64),
    alpha: float = 0.55,
) -> np.ndarray:
    """Blend ``color`` into ``image`` where ``mask`` is set (soft masks blend proportionally).

    Args:
        image: ``(H, W, 3)`` RGB, float in [0, 1] or uint8; ``None`` gives a grey canvas.
        mask: ``(H, W)`` bool, or float in [0, 1] (e.g. the motion map S).
        color: RGB of the mask.
        alpha: opacity where the mask is 1.

    Returns:
        ``(H, W, 3)`` uint8 RGB.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {mask.shape}")
    if image is None:
        base = np.full(mask.shape + (3,), 0.5)
    else:
        img = np.asarray(image)
        if img.shape != mask.shape + (3,):
            raise ValueError(f"image must have shape {mask.shape + (3,)}, got {img.shape}")
        base = img.astype(np.float64) / 255.0 if img.dtype == np.uint8 else img.astype(np.float64)
    m = np.clip(np.nan_to_num(mask.astype(np.float64)), 0.0, 1.0)[..., None] * float(alpha)
    c = np.asarray(color, dtype=np.float64) / 255.0
    out = (1.0 - m) * base + m * c
    return np.round(np.clip(out, 0.0, 1.0) * 255).astype(np.uint8)

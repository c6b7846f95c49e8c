"""Pinhole camera helpers (numpy, no torch).

Convention
----------
- Camera frame: x right, y down, z forward; depth is z-depth (not ray length),
  in metres.
- Pixel centres are at integer coordinates: pixel ``(row i, column j)`` has
  coordinates ``(x, y) = (j, i)``.
- ``K`` is the 3x3 intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` at
  the resolution of the image it is used with.
- Arrays are channels-last single images: depth ``(H, W)``, points ``(H, W, 3)``,
  pixel coordinates ``(..., 2)`` as ``(x, y)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "check_K",
    "scale_intrinsics",
    "resize_intrinsics",
    "pixel_grid",
    "backproject",
    "project",
    "disp_to_depth",
    "depth_to_disp",
]

#: Smallest z (metres) treated as in front of the camera by :func:`project`.
Z_EPS = 1e-6


def check_K(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return ``K`` as a float64 ``(3, 3)`` array; ``ValueError`` naming the shape otherwise."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {K.shape}")
    return K


def _check_hw(hw, name: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (H, W), got {hw!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"{name} must be positive (H, W), got {hw!r}")
    return h, w


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Scale intrinsics linearly: ``fx, cx`` by ``sx`` and ``fy, cy`` by ``sy``.

    This is ``diag(sx, sy, 1) @ K``: the exact transform when pixel coordinates
    themselves are multiplied by ``(sx, sy)`` (e.g. flow or keypoints scaled).
    For images resized with ``cv2.resize`` use :func:`resize_intrinsics`, which
    adds cv2's half-pixel offset.

    Args:
        K: ``(3, 3)`` intrinsics.
        sx, sy: scale factors along x (width) and y (height).

    Returns:
        ``(3, 3)`` float64 intrinsics.
    """
    K = check_K(K)
    S = np.diag([float(sx), float(sy), 1.0])
    return S @ K


def resize_intrinsics(K: np.ndarray, src_hw, dst_hw) -> np.ndarray:
    """Intrinsics of an image resized with ``cv2.resize`` from ``src_hw`` to ``dst_hw``.

    cv2.resize aligns pixel *areas* (half-pixel rule): source coordinate
    ``x = (x' + 0.5) / sx - 0.5``. Hence with ``sx = W'/W``, ``sy = H'/H``::

        fx' = sx * fx,  cx' = sx * (cx + 0.5) - 0.5
        fy' = sy * fy,  cy' = sy * (cy + 0.5) - 0.5

    Skew (``K[0, 1]``) is scaled by ``sx``.

    Args:
        K: ``(3, 3)`` intrinsics at ``src_hw``.
        src_hw: ``(H, W)`` of the original image.
        dst_hw: ``(H', W')`` of the resized image.

    Returns:
        ``(3, 3)`` float64 intrinsics at ``dst_hw``.
    """
    K = check_K(K)
    h, w = _check_hw(src_hw, "src_hw")
    h2, w2 = _check_hw(dst_hw, "dst_hw")
    sx, sy = w2 / w, h2 / h
    out = K.copy()
    out[0, 0] = sx * K[0, 0]
    out[0, 1] = sx * K[0, 1]
    out[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    out[1, 1] = sy * K[1, 1]
    out[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return out


def pixel_grid(H: int, W: int, dtype=np.float64) -> np.ndarray:
    """Pixel-centre coordinates ``(H, W, 2)``: ``grid[i, j] = (x=j, y=i)``."""
    H, W = int(H), int(W)
    if H <= 0 or W <= 0:
        raise ValueError(f"pixel_grid needs positive H, W, got ({H}, {W})")
    ys, xs = np.meshgrid(np.arange(H, dtype=dtype), np.arange(W, dtype=dtype), indexing="ij")
    return np.stack([xs, ys], axis=-1)


def _check_depth(depth: np.ndarray, name: str = "depth") -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"{name} must have shape (H, W), got {depth.shape}")
    return depth


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift every pixel to a 3-D point in the camera frame: ``P = d(p) · K⁻¹ · (x, y, 1)``.

    Args:
        depth: ``(H, W)`` z-depth in metres (any value; 0 gives the origin).
        K: ``(3, 3)`` intrinsics at the depth map's resolution.

    Returns:
        ``(H, W, 3)`` float64 points ``(X, Y, Z)`` with ``Z = depth``.
    """
    depth = _check_depth(depth).astype(np.float64, copy=False)
    K = check_K(K)
    H, W = depth.shape
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    ys, xs = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    # Inverse of an upper-triangular K written out (exact, handles skew s).
    yn = (ys - cy) / fy
    xn = (xs - cx - s * yn) / fx
    return np.stack([xn * depth, yn * depth, depth], axis=-1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels: ``p = (K·P)[:2] / Z``.

    Args:
        points: ``(..., 3)`` points ``(X, Y, Z)`` in the camera frame (metres).
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(pixels (..., 2) float64 as (x, y), z (...) float64)``. Where
        ``z <= Z_EPS`` the division uses ``Z_EPS`` instead, so the pixels are
        finite but meaningless: check ``z > Z_EPS`` before using them.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    K = check_K(K)
    q = points @ K.T
    z = points[..., 2]
    zs = np.where(z > Z_EPS, q[..., 2], Z_EPS)
    pix = q[..., :2] / zs[..., None]
    return pix, z


def disp_to_depth(disp: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """Stereo disparity (pixels) to depth (metres): ``depth = fx·B / disp``, 0 where ``disp <= 0``.

    Args:
        disp: ``(H, W)`` (or any shape) disparity in pixels of the image it belongs to.
        fx: focal length in pixels at the same resolution.
        baseline: stereo baseline in metres.

    Returns:
        depth, same shape, float32 (float64 if ``disp`` is float64).
    """
    disp = np.asarray(disp)
    # float32 disparities (the runtime's full-resolution maps) are divided in float32,
    # anything else in float64
    work = np.float32 if disp.dtype == np.float32 else np.float64
    d = disp.astype(work, copy=False)
    pos = d > 0
    out = np.zeros(d.shape, dtype=work)
    np.divide(work(float(fx) * float(baseline)), d, out=out, where=pos)
    return out.astype(np.float64 if disp.dtype == np.float64 else np.float32, copy=False)


def depth_to_disp(depth: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """Depth (metres) to disparity (pixels): ``disp = fx·B / depth``, 0 where ``depth <= 0``.

    Same shapes and dtype rule as :func:`disp_to_depth` (the formula is its own inverse).
    """
    return disp_to_depth(depth, fx, baseline)

"""Rigid flow, backward warping and the forward-backward check (numpy + OpenCV, no torch).

Convention
----------
Flow ``(H, W, 2)`` float32, channel 0 = u (x, right), channel 1 = v (y, down),
in pixels; pixel ``(i, j)`` at ``(x, y) = (j, i)`` moves to ``(j + u, i + v)``.
Pixel centres at integer coordinates. Bilinear sampling uses zero padding with
exactly the weights of ``torch.nn.functional.grid_sample(..., mode="bilinear",
padding_mode="zeros", align_corners=True)``, so the numpy and torch versions
agree to rounding. :func:`remap_backward` is the runtime's fast warp (cv2.remap,
whose bilinear weights are rounded to 1/32 px); every photometric check of the
runtime samples through it.
"""

from __future__ import annotations

import numpy as np

from .camera import Z_EPS, check_K
from .pose import check_T

__all__ = ["rigid_flow", "warp_backward", "remap_backward", "fb_consistency", "inside_image", "bilinear_sample"]


def _check_flow(flow: np.ndarray, name: str = "flow") -> np.ndarray:
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (H, W, 2), got {flow.shape}")
    return flow


def rigid_flow(
    depth: np.ndarray, T_t1_t: np.ndarray, K: np.ndarray, eps: float = Z_EPS
) -> tuple[np.ndarray, np.ndarray]:
    """Flow a static scene induces under camera motion (paper eq. 2).

    ``p' = K · (R · D(p) · K⁻¹ · p + t)``, ``flow = p'_{xy} / z' − p``.

    Args:
        depth: ``(H, W)`` z-depth of frame t in metres (``<= 0`` = unknown).
        T_t1_t: ``(4, 4)`` pose mapping camera-t points into camera t+1.
        K: ``(3, 3)`` intrinsics at the depth map's resolution (last row ``(0, 0, 1)``).
        eps: smallest target z (metres) accepted as in front of camera t+1.

    Returns:
        ``(flow (H, W, 2) float32, valid (H, W) bool)``; ``valid`` = depth > 0,
        finite, and target ``z' > eps``. Flow is 0 where not valid. ``valid``
        does not require the target to be inside the image (see
        :func:`inside_image`).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    T = check_T(T_t1_t, "T_t1_t")
    K = check_K(K)
    # float32 throughout, like every runtime array: a flow's rounding at x = 1242 is about 1e-4 px,
    # and it is twice as fast as float64 at the working size (4.6 against 8.8 ms at 192×624)
    f32 = np.float32
    d = depth.astype(f32, copy=False)
    finite = np.isfinite(d)
    if not finite.all():
        d = np.where(finite, d, f32(0))
    H, W = d.shape
    # K·(R·d·K⁻¹·p + t) = d·(K R K⁻¹)·p + K t: one 3x3 product, then broadcasts
    # of a row vector x (1, W) and a column vector y (H, 1); no (H, W, 3) arrays.
    M = (K @ T[:3, :3] @ np.linalg.inv(K)).astype(f32)
    k = (K @ T[:3, 3]).astype(f32)
    xs = np.arange(W, dtype=f32)[None, :]
    ys = np.arange(H, dtype=f32)[:, None]
    qz = d * (M[2, 0] * xs + (M[2, 1] * ys + M[2, 2])) + k[2]
    valid = finite & (d > 0) & (qz > eps)
    inv_z = np.divide(f32(1), qz, out=np.zeros_like(qz), where=valid)
    flow = np.empty((H, W, 2), dtype=f32)
    for c, (base, row) in enumerate(((xs, 0), (ys, 1))):
        q = d * (M[row, 0] * xs + (M[row, 1] * ys + M[row, 2])) + k[row]
        np.multiply(q, inv_z, out=flow[..., c])
        flow[..., c] -= base
        flow[..., c][~valid] = 0.0
    return flow, valid


def bilinear_sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample ``img`` at float pixel coordinates, bilinear, zero padding.

    Args:
        img: ``(H, W)`` or ``(H, W, C)``.
        x, y: coordinate arrays of one common shape ``S`` (pixel centres at
            integers). Non-finite coordinates sample 0.

    Returns:
        ``S`` (or ``S + (C,)``) array, float32 for float32/integer images,
        float64 for float64 images. Each of the four neighbours contributes
        only when it lies inside the image (like grid_sample's "zeros").
    """
    img = np.asarray(img)
    if img.ndim not in (2, 3):
        raise ValueError(f"img must have shape (H, W) or (H, W, C), got {img.shape}")
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same shape, got {x.shape} and {y.shape}")
    H, W = img.shape[:2]
    dtype = np.float64 if img.dtype == np.float64 else np.float32
    fin = np.isfinite(x) & np.isfinite(y)
    # Beyond [-1, W] every neighbour is padding (below), so clipping there is exact.
    x = np.where(fin, np.clip(x, -1.0, float(W)), -1.0)
    y = np.where(fin, np.clip(y, -1.0, float(H)), -1.0)
    x0 = np.clip(np.floor(x), -1, W - 1)
    y0 = np.clip(np.floor(y), -1, H - 1)
    wx = (x - x0).astype(dtype).reshape(-1)
    wy = (y - y0).astype(dtype).reshape(-1)
    one = dtype(1)
    w00 = (one - wx) * (one - wy)
    w01 = wx * (one - wy)
    w10 = (one - wx) * wy
    w11 = wx * wy
    Wp = W + 2
    b00 = ((y0 + 1).astype(np.int64) * Wp + (x0 + 1).astype(np.int64)).reshape(-1)
    b01, b10, b11 = b00 + 1, b00 + Wp, b00 + Wp + 1
    planes = img[..., None] if img.ndim == 2 else img
    C = planes.shape[2]
    out = np.empty((C, b00.size), dtype=dtype)
    plane = np.zeros((H + 2, Wp), dtype=dtype)
    for c in range(C):
        # Zero-pad by one pixel: a neighbour outside the image reads 0, which is
        # grid_sample's padding_mode="zeros" without per-corner masks. Planar
        # 1-D gathers are several times faster than gathering (N, C) rows.
        plane[1:-1, 1:-1] = planes[..., c]
        p = plane.reshape(-1)
        out[c] = w00 * p[b00] + w01 * p[b01] + w10 * p[b10] + w11 * p[b11]
    shape = x.shape
    if img.ndim == 2:
        return out[0].reshape(shape)
    return np.ascontiguousarray(out.T).reshape(shape + (C,))


def inside_image(flow: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: the flow target ``x + flow`` lies in ``[0, W−1] × [0, H−1]`` (and is finite)."""
    flow = _check_flow(flow)
    H, W = flow.shape[:2]
    tx = np.arange(W, dtype=np.float64)[None, :] + flow[..., 0]
    ty = np.arange(H, dtype=np.float64)[:, None] + flow[..., 1]
    with np.errstate(invalid="ignore"):
        return (tx >= 0) & (tx <= W - 1) & (ty >= 0) & (ty <= H - 1)


def warp_backward(img: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Backward warp: ``warped(x) = img(x + flow(x))``, bilinear, zero padding.

    Typical use: ``warp_backward(I_t1, F_fw)`` reconstructs ``I_t``.

    Args:
        img: ``(H, W)`` or ``(H, W, C)`` image sampled (frame t+1 for a forward flow).
        flow: ``(H, W, 2)`` flow defined on the output grid (frame t).

    Returns:
        ``(warped, inside)``: ``warped`` has ``img``'s shape (float32, or
        float64 for a float64 image); ``inside (H, W)`` bool from
        :func:`inside_image`.
    """
    flow = _check_flow(flow)
    img = np.asarray(img)
    if img.ndim not in (2, 3) or img.shape[:2] != flow.shape[:2]:
        raise ValueError(
            f"img must have shape (H, W) or (H, W, C) matching flow {flow.shape[:2]}, got {img.shape}"
        )
    H, W = flow.shape[:2]
    tx = np.arange(W, dtype=np.float64)[None, :] + flow[..., 0]
    ty = np.arange(H, dtype=np.float64)[:, None] + flow[..., 1]
    warped = bilinear_sample(img, tx, ty)
    return warped, inside_image(flow)


_GRIDS: dict[tuple[int, int, int], np.ndarray] = {}


def _pixel_grid(H: int, W: int, step: int) -> np.ndarray:
    """``(h, w, 2)`` float32 (x, y) of the pixels ``[o::step, o::step]`` (o = step // 2) of
    an ``H × W`` image, cached per size (read-only)."""
    g = _GRIDS.get((H, W, step))
    if g is None:
        if len(_GRIDS) > 8:
            _GRIDS.clear()
        o = step // 2
        xs, ys = np.arange(o, W, step, dtype=np.float32), np.arange(o, H, step, dtype=np.float32)
        g = np.empty((ys.size, xs.size, 2), np.float32)
        g[..., 0], g[..., 1] = xs[None, :], ys[:, None]
        g.setflags(write=False)
        _GRIDS[(H, W, step)] = g
    return g


def remap_backward(
    img: np.ndarray, flow: np.ndarray, step: int = 1, border: float = 0.0, with_inside: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Backward warp by ``cv2.remap``: ``warped(x) = img(x + flow(x))``, bilinear, constant border.

    The runtime's warp (OpenCV is several times faster than :func:`warp_backward`; its
    bilinear weights are multiples of 1/32, far below any photometric threshold).

    Args:
        img: ``(H, W)`` or ``(H, W, C)`` float32 image sampled (frame t+1 for a forward flow).
        flow: ``(H, W, 2)`` flow on frame t's grid, pixels (finite: clean it first).
        step: warp only the pixels ``x = [o::step, o::step]`` (o = step // 2) of the grid.
        border: value sampled outside the image.
        with_inside: also return the inside test (else None).

    Returns:
        ``(warped, inside)`` on the ``[o::step, o::step]`` grid: ``warped`` float32 with
        ``img``'s channels; ``inside`` bool, ``x + flow`` (float32) in ``[0, W−1] × [0, H−1]``.
    """
    import cv2

    flow = _check_flow(flow)
    H, W = flow.shape[:2]
    if np.shape(img)[:2] != (H, W):
        raise ValueError(f"img must be (H, W) or (H, W, C) of flow's {(H, W)}, got {np.shape(img)}")
    o = step // 2
    f = flow if step == 1 else flow[o::step, o::step]
    m = np.add(f, _pixel_grid(H, W, step), dtype=np.float32)  # one interleaved (x, y) map
    warped = cv2.remap(img, m, None, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=border)
    if not with_inside:
        return warped, None
    mx, my = m[..., 0], m[..., 1]
    return warped, (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)


def fb_consistency(
    flow_fw: np.ndarray, flow_bw: np.ndarray, alpha1: float = 0.01, alpha2: float = 0.5
) -> np.ndarray:
    """Forward-backward occlusion check (docs/DESIGN.md §3): the non-occluded mask of frame t.

    With ``F̂_b = F_b(x + F_f)`` (backward flow sampled bilinearly at the
    forward target)::

        noc = |F_f + F̂_b|² < alpha1 · (|F_f|² + |F̂_b|²) + alpha2   and   x + F_f inside the image

    Args:
        flow_fw: ``(H, W, 2)`` flow t → t+1, on frame t's grid.
        flow_bw: ``(H, W, 2)`` flow t+1 → t, on frame t+1's grid.

    Returns:
        ``(H, W)`` bool, True = consistent (non-occluded) pixel of frame t.
    """
    flow_fw = _check_flow(flow_fw, "flow_fw")
    flow_bw = _check_flow(flow_bw, "flow_bw")
    if flow_fw.shape != flow_bw.shape:
        raise ValueError(f"flow_fw {flow_fw.shape} and flow_bw {flow_bw.shape} must have the same shape")
    bw_w, inside = warp_backward(flow_bw, flow_fw)
    f = flow_fw.astype(bw_w.dtype, copy=False)
    fu, fv, bu, bv = f[..., 0], f[..., 1], bw_w[..., 0], bw_w[..., 1]
    su, sv = fu + bu, fv + bv
    lhs = su * su + sv * sv
    rhs = alpha1 * (fu * fu + fv * fv + bu * bu + bv * bv) + alpha2
    with np.errstate(invalid="ignore"):
        return (lhs < rhs) & inside

"""Torch twins of the numpy geometry (training only; imports torch).

Same formulas as :mod:`effiscene.geometry.camera` / :mod:`.flow`, batched and
differentiable. Tests check both implementations agree on the same inputs.

Convention
----------
``B×C×H×W`` tensors: flow ``(B, 2, H, W)`` (channel 0 = u right, 1 = v down,
pixels), depth ``(B, 1, H, W)`` z-depth in metres, ``K (B, 3, 3)``, poses
``T (B, 4, 4)`` with ``T_t1_t`` mapping camera-t points into camera t+1.
Pixel centres at integer coordinates. Masks are returned as float tensors of
the input dtype holding 0/1 (no gradient), ready to multiply losses with; use
``mask > 0.5`` for a bool.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "pixel_grid",
    "backproject",
    "project",
    "rigid_flow",
    "warp",
    "inside_image",
    "fb_consistency",
    "disp_to_depth",
    "depth_to_disp",
]

#: Smallest z (metres) treated as in front of the camera (same as camera.Z_EPS).
Z_EPS = 1e-6


def _check(t: torch.Tensor, name: str, channels: int | None) -> None:
    if not isinstance(t, torch.Tensor) or t.dim() != 4 or (channels is not None and t.shape[1] != channels):
        shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        c = "C" if channels is None else str(channels)
        raise ValueError(f"{name} must have shape (B, {c}, H, W), got {shape}")


def _check_mat(m: torch.Tensor, name: str, n: int, B: int) -> None:
    if not isinstance(m, torch.Tensor) or m.dim() != 3 or tuple(m.shape[1:]) != (n, n) or m.shape[0] != B:
        shape = tuple(m.shape) if isinstance(m, torch.Tensor) else type(m).__name__
        raise ValueError(f"{name} must have shape ({B}, {n}, {n}), got {shape}")


def pixel_grid(B: int, H: int, W: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates ``(B, 2, H, W)``: channel 0 = x = column, 1 = y = row."""
    if B <= 0 or H <= 0 or W <= 0:
        raise ValueError(f"pixel_grid needs positive B, H, W, got ({B}, {H}, {W})")
    ys = torch.arange(H, dtype=dtype, device=device).view(1, H, 1).expand(1, H, W)
    xs = torch.arange(W, dtype=dtype, device=device).view(1, 1, W).expand(1, H, W)
    return torch.cat([xs, ys], 0).unsqueeze(0).expand(B, 2, H, W)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift pixels to camera-frame points: ``P = d(p) · K⁻¹ · (x, y, 1)``.

    Args:
        depth: ``(B, 1, H, W)`` z-depth in metres.
        K: ``(B, 3, 3)`` intrinsics at the depth map's resolution.

    Returns:
        ``(B, 3, H, W)`` points ``(X, Y, Z)`` with ``Z = depth``.
    """
    _check(depth, "depth", 1)
    B, _, H, W = depth.shape
    _check_mat(K, "K", 3, B)
    K = K.to(depth.dtype)
    grid = pixel_grid(B, H, W, depth.dtype, depth.device)
    ones = torch.ones_like(grid[:, :1])
    hom = torch.cat([grid, ones], 1).reshape(B, 3, H * W)
    rays = torch.linalg.solve_triangular(K, hom, upper=True)  # K⁻¹ · (x, y, 1)
    return rays.reshape(B, 3, H, W) * depth


def project(points: torch.Tensor, K: torch.Tensor, eps: float = Z_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points ``(B, 3, H, W)`` with ``K (B, 3, 3)``.

    Returns:
        ``(pixels (B, 2, H, W), z (B, 1, H, W))``; where ``z <= eps`` the
        division uses ``eps`` (pixels finite but meaningless; check ``z``).
    """
    _check(points, "points", 3)
    B, _, H, W = points.shape
    _check_mat(K, "K", 3, B)
    q = torch.bmm(K.to(points.dtype), points.reshape(B, 3, H * W)).reshape(B, 3, H, W)
    z = points[:, 2:3]
    zs = torch.where(z > eps, q[:, 2:3], torch.full_like(z, eps))
    return q[:, :2] / zs, z


def rigid_flow(
    depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor, eps: float = Z_EPS
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid flow of paper eq. 2: ``p' = K·(R·D(p)·K⁻¹·p + t)``, ``flow = p'/z' − p``.

    Args:
        depth: ``(B, 1, H, W)`` z-depth of frame t in metres.
        T: ``(B, 4, 4)`` ``T_t1_t`` (camera t → camera t+1).
        K: ``(B, 3, 3)`` intrinsics.
        eps: smallest accepted target z.

    Returns:
        ``(flow (B, 2, H, W), valid (B, 1, H, W))``; ``valid`` (0/1 float) =
        depth > 0 and target z' > eps; flow is 0 where not valid.
        Differentiable w.r.t. depth, T and K.
    """
    _check(depth, "depth", 1)
    B, _, H, W = depth.shape
    _check_mat(T, "T", 4, B)
    _check_mat(K, "K", 3, B)
    T = T.to(depth.dtype)
    pts = backproject(depth, K)
    pts1 = torch.bmm(T[:, :3, :3], pts.reshape(B, 3, H * W)) + T[:, :3, 3:4]
    pix, z = project(pts1.reshape(B, 3, H, W), K, eps)
    valid = (depth > 0) & (z > eps)
    flow = pix - pixel_grid(B, H, W, depth.dtype, depth.device)
    flow = torch.where(valid, flow, torch.zeros_like(flow))
    return flow, valid.to(depth.dtype)


def inside_image(flow: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` 0/1 float: the target ``x + flow`` lies in ``[0, W−1] × [0, H−1]``."""
    _check(flow, "flow", 2)
    B, _, H, W = flow.shape
    tgt = pixel_grid(B, H, W, flow.dtype, flow.device) + flow.detach()
    tx, ty = tgt[:, 0:1], tgt[:, 1:2]
    ok = (tx >= 0) & (tx <= W - 1) & (ty >= 0) & (ty <= H - 1)
    return ok.to(flow.dtype)


def warp(img: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Backward warp ``warped(x) = img(x + flow(x))``, bilinear, zero padding.

    Args:
        img: ``(B, C, H, W)`` image to sample (frame t+1 for a forward flow).
        flow: ``(B, 2, H, W)`` flow on the output grid.

    Returns:
        ``(warped (B, C, H, W), inside (B, 1, H, W) 0/1 float)``; differentiable
        w.r.t. img and flow.
    """
    _check(img, "img", None)
    _check(flow, "flow", 2)
    B, _, H, W = flow.shape
    if img.shape[0] != B or tuple(img.shape[2:]) != (H, W):
        raise ValueError(f"img {tuple(img.shape)} must match flow {tuple(flow.shape)} in B, H, W")
    tgt = pixel_grid(B, H, W, flow.dtype, flow.device) + flow
    # Pixel centres at integers: align_corners=True maps -1/+1 to the centres
    # of the first/last pixel, so x ↦ 2·x/(W−1) − 1 (docs/DESIGN.md §2). Scale with a
    # (1, 1, 1, 2) tensor, never on a last-dim-1 tensor (slow in onnxruntime).
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], dtype=flow.dtype, device=flow.device)
    grid = tgt.permute(0, 2, 3, 1) * scale.view(1, 1, 1, 2) - 1.0
    warped = F.grid_sample(img.to(flow.dtype), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped, inside_image(flow)


def fb_consistency(
    fw: torch.Tensor, bw: torch.Tensor, alpha1: float = 0.01, alpha2: float = 0.5
) -> torch.Tensor:
    """Forward-backward check (docs/DESIGN.md §3), non-occluded mask of frame t.

    ``|F_f + F̂_b|² < alpha1·(|F_f|² + |F̂_b|²) + alpha2`` and target inside,
    with ``F̂_b = warp(F_b, F_f)``.

    Args:
        fw: ``(B, 2, H, W)`` flow t → t+1; bw: ``(B, 2, H, W)`` flow t+1 → t.

    Returns:
        ``(B, 1, H, W)`` 0/1 float mask, no gradient.
    """
    _check(fw, "fw", 2)
    _check(bw, "bw", 2)
    if fw.shape != bw.shape:
        raise ValueError(f"fw {tuple(fw.shape)} and bw {tuple(bw.shape)} must have the same shape")
    with torch.no_grad():
        bw_w, inside = warp(bw, fw)
        lhs = ((fw + bw_w) ** 2).sum(1, keepdim=True)
        rhs = alpha1 * ((fw**2).sum(1, keepdim=True) + (bw_w**2).sum(1, keepdim=True)) + alpha2
        return ((lhs < rhs).to(fw.dtype)) * inside


def _per_batch(v, B: int, like: torch.Tensor, name: str) -> torch.Tensor:
    v = torch.as_tensor(v, dtype=like.dtype, device=like.device)
    if v.dim() == 0:
        v = v.expand(B)
    if v.dim() != 1 or v.shape[0] != B:
        raise ValueError(f"{name} must be a scalar or have shape ({B},), got {tuple(v.shape)}")
    return v.view(B, 1, 1, 1)


def disp_to_depth(disp: torch.Tensor, fx, baseline) -> torch.Tensor:
    """Disparity ``(B, 1, H, W)`` pixels → depth metres ``fx·B/disp``, 0 where ``disp <= 0``.

    ``fx`` and ``baseline`` are ``(B,)`` tensors (or scalars). Differentiable where disp > 0.
    """
    _check(disp, "disp", 1)
    B = disp.shape[0]
    fb = _per_batch(fx, B, disp, "fx") * _per_batch(baseline, B, disp, "baseline")
    pos = disp > 0
    safe = torch.where(pos, disp, torch.ones_like(disp))
    return torch.where(pos, fb / safe, torch.zeros_like(disp))


def depth_to_disp(depth: torch.Tensor, fx, baseline) -> torch.Tensor:
    """Depth ``(B, 1, H, W)`` metres → disparity pixels ``fx·B/depth``, 0 where ``depth <= 0``."""
    return disp_to_depth(depth, fx, baseline)

"""Edge-aware smoothness of a flow or disparity field.

``L_s = mean_pixels Σ_c Σ_{d∈{x,y}} |∂ᵏ_d F_c| · exp(−β·mean_rgb |∂_d I|)``

with k = 2 (second order, the paper's flow smoothness: piecewise *affine*
flow costs nothing, as the flow of a rigid plane is close to affine) or
k = 1 (first order, used for disparity). Derivatives are forward
differences along x (columns, last axis) and y (rows); the image gradient of
the weight is taken at the same place as the field's (for the second
difference, the smaller weight of the two steps it spans). The x and y terms are averaged separately over their
own valid extents, then summed.

Convention: field ``(B, C, H, W)`` (flow C = 2, disparity C = 1) on the
grid of ``image (B, 3, H, W)`` in [0, 1].
"""

from __future__ import annotations

import torch

__all__ = ["edge_aware_smoothness", "image_gradient_weights"]


def _dx(t: torch.Tensor) -> torch.Tensor:
    return t[..., :, 1:] - t[..., :, :-1]


def _dy(t: torch.Tensor) -> torch.Tensor:
    return t[..., 1:, :] - t[..., :-1, :]


def image_gradient_weights(image: torch.Tensor, beta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Edge weights ``exp(−β·mean_c |∂I|)`` along x ``(B,1,H,W−1)`` and y ``(B,1,H−1,W)``."""
    wx = torch.exp(-beta * _dx(image).abs().mean(1, keepdim=True))
    wy = torch.exp(-beta * _dy(image).abs().mean(1, keepdim=True))
    return wx, wy


def edge_aware_smoothness(
    field: torch.Tensor, image: torch.Tensor, order: int = 2, beta: float = 10.0
) -> torch.Tensor:
    """Edge-aware smoothness loss (scalar).

    Args:
        field: ``(B, C, H, W)`` flow (pixels) or disparity.
        image: ``(B, 3, H, W)`` guiding image in [0, 1], same ``B, H, W``.
        order: 1 (first differences) or 2 (second differences).
        beta: edge sensitivity β of ``exp(−β·|∇I|)``.

    Returns:
        Scalar loss ≥ 0; 0 for a constant field (order 1) or any field that is
        affine along x and y (order 2).
    """
    if field.dim() != 4 or image.dim() != 4:
        raise ValueError(f"field and image must be (B, C, H, W), got {tuple(field.shape)} and {tuple(image.shape)}")
    if field.shape[0] != image.shape[0] or field.shape[2:] != image.shape[2:]:
        raise ValueError(f"field {tuple(field.shape)} and image {tuple(image.shape)} differ in B, H, W")
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    H, W = field.shape[2:]
    if H <= order or W <= order:
        raise ValueError(f"field of shape {tuple(field.shape)} is too small for order {order}")
    wx, wy = image_gradient_weights(image, beta)
    if order == 1:
        gx, gy = _dx(field).abs(), _dy(field).abs()
    else:
        gx = _dx(_dx(field)).abs()
        gy = _dy(_dy(field)).abs()
        # The 3-tap difference at i spans pixels i..i+2: an edge on either side
        # of the centre breaks it, so take the smaller of the two weights.
        wx = torch.minimum(wx[..., :, :-1], wx[..., :, 1:])
        wy = torch.minimum(wy[..., :-1, :], wy[..., 1:, :])
    lx = (gx * wx).sum(1).mean()
    ly = (gy * wy).sum(1).mean()
    return lx + ly

"""Photometric distance ρ: L1 + SSIM (paper §3.3, docs/DESIGN.md §3), and census.

``ρ(a, b) = λρ·|a − b|₁ + (1 − λρ)·(1 − SSIM(a, b))/2``, averaged over the
colour channels, per pixel. The paper's default is λρ = 0.003 (almost pure
SSIM); peers (Monodepth2, UnFlow-style) use λρ = 0.15 — both are a config
value (``loss.lambda_rho``).

SSIM uses 3×3 windows computed with ``avg_pool2d`` on reflection-padded
images (Monodepth2's formulation), so the map has the input's ``H×W``.

Convention: images are ``(B, C, H, W)`` float RGB in [0, 1]; every per-pixel
map returned here is ``(B, 1, H, W)``; masks are ``(B, 1, H, W)`` 0/1 floats
and the reduction is the mean over valid pixels (:func:`masked_mean`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "LAMBDA_RHO_PAPER",
    "LAMBDA_RHO_PEERS",
    "ssim",
    "photometric_distance",
    "census_error",
    "masked_mean",
    "fill_outside",
]

#: The paper's weight of the L1 part of ρ.
LAMBDA_RHO_PAPER = 0.003
#: The weight most peers use (0.15 L1 + 0.85 SSIM).
LAMBDA_RHO_PEERS = 0.15

_C1 = 0.01**2
_C2 = 0.03**2


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    if not isinstance(a, torch.Tensor) or a.dim() != 4:
        raise ValueError(f"images must have shape (B, C, H, W), got {tuple(getattr(a, 'shape', ()))}")
    if a.shape != b.shape:
        raise ValueError(f"images must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.shape[2] < 2 or a.shape[3] < 2:
        raise ValueError(f"images need H, W >= 2 for 3x3 SSIM, got {tuple(a.shape)}")


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel SSIM with 3×3 windows.

    Args:
        a, b: ``(B, C, H, W)`` images in [0, 1].

    Returns:
        ``(B, C, H, W)`` SSIM in [−1, 1] (1 where the windows are equal).
    """
    _check_pair(a, b)
    a = F.pad(a, (1, 1, 1, 1), mode="reflect")
    b = F.pad(b, (1, 1, 1, 1), mode="reflect")
    mu_a = F.avg_pool2d(a, 3, 1)
    mu_b = F.avg_pool2d(b, 3, 1)
    s_a = F.avg_pool2d(a * a, 3, 1) - mu_a**2
    s_b = F.avg_pool2d(b * b, 3, 1) - mu_b**2
    s_ab = F.avg_pool2d(a * b, 3, 1) - mu_a * mu_b
    num = (2 * mu_a * mu_b + _C1) * (2 * s_ab + _C2)
    den = (mu_a**2 + mu_b**2 + _C1) * (s_a + s_b + _C2)
    return num / den


def photometric_distance(a: torch.Tensor, b: torch.Tensor, lambda_rho: float = LAMBDA_RHO_PAPER) -> torch.Tensor:
    """ρ(a, b) = λρ·L1 + (1 − λρ)·(1 − SSIM)/2, mean over channels: the loss term of
    the paper (not the luma check of :mod:`effiscene.rfm.evidence`).

    Args:
        a, b: ``(B, C, H, W)`` images in [0, 1] (target and warped source).
        lambda_rho: weight of the L1 part in [0, 1] (paper 0.003, peers 0.15).

    Returns:
        ``(B, 1, H, W)`` non-negative error; exactly 0 where ``a == b`` on the
        pixel's 3×3 window.
    """
    _check_pair(a, b)
    if not 0.0 <= lambda_rho <= 1.0:
        raise ValueError(f"lambda_rho must lie in [0, 1], got {lambda_rho}")
    l1 = (a - b).abs().mean(1, keepdim=True)
    dssim = ((1.0 - ssim(a, b)) * 0.5).clamp(0.0, 1.0).mean(1, keepdim=True)
    return lambda_rho * l1 + (1.0 - lambda_rho) * dssim


def _census_transform(img: torch.Tensor, radius: int) -> torch.Tensor:
    gray = img.mean(1, keepdim=True) if img.shape[1] > 1 else img
    k = 2 * radius + 1
    patches = F.unfold(F.pad(gray, (radius,) * 4, mode="reflect"), k)  # (B, k², H·W)
    B, _, H, W = gray.shape
    patches = patches.view(B, k * k, H, W)
    diff = patches - gray
    return diff / torch.sqrt(0.81 + diff**2)  # soft sign (UnFlow / ARFlow)


def census_error(a: torch.Tensor, b: torch.Tensor, radius: int = 3) -> torch.Tensor:
    """Soft ternary census distance (UnFlow), a robust alternative to ρ.

    Args:
        a, b: ``(B, C, H, W)`` images in [0, 1]; radius: window half size.

    Returns:
        ``(B, 1, H, W)`` mean soft Hamming distance over the ``(2r+1)²`` window,
        in [0, 1); 0 where the windows' census codes are equal.
    """
    _check_pair(a, b)
    ta, tb = _census_transform(a, radius), _census_transform(b, radius)
    d = (ta - tb) ** 2
    return (d / (0.1 + d)).mean(1, keepdim=True)


def fill_outside(warped: torch.Tensor, target: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """Replace warped pixels whose source lies outside the image by the target's own.

    Those pixels are masked out of every loss anyway; filling them with the
    target (instead of the zeros of ``grid_sample``'s padding) keeps them
    from polluting the 3×3 SSIM windows of their valid neighbours, so a
    perfectly consistent pair has exactly zero error up to the border.

    Args:
        warped, target: ``(B, C, H, W)``; inside: ``(B, 1, H, W)`` 0/1.
    """
    return torch.where(inside > 0.5, warped, target.detach())


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None = None, eps: float = 1e-6) -> torch.Tensor:
    """Mean of ``x`` over the pixels where ``mask`` is set (weights allowed).

    Args:
        x: ``(B, C, H, W)`` per-pixel values.
        mask: ``(B, 1, H, W)`` or ``(B, C, H, W)`` weights (0/1 or soft); None = all.

    Returns:
        Scalar ``Σ x·m / (C·Σ m + eps)`` — the mean over valid pixels (0 when
        no pixel is valid, never NaN).
    """
    if x.dim() != 4:
        raise ValueError(f"x must have shape (B, C, H, W), got {tuple(x.shape)}")
    if mask is None:
        return x.mean()
    if mask.dim() != 4 or mask.shape[0] != x.shape[0] or mask.shape[2:] != x.shape[2:] or mask.shape[1] not in (1, x.shape[1]):
        raise ValueError(f"mask {tuple(mask.shape)} does not match x {tuple(x.shape)}")
    m = mask.expand_as(x)
    return (x * m).sum() / (m.sum() + eps)

"""Rigidity losses: L_r (rigid photometric), L_bnd (boundary), L_unc (uncover).

- ``L_r = Σ_x v(x)·M_R(x)·ρ(I_t, warp(I_t+1, F^r))(x) / Σ_x v(x)`` with v the
  valid rigid pixels (depth valid, target z > 0, target inside the image).
  Normalised by the number of valid pixels, *not* by Σ M_R: L_r alone is
  therefore lowered by M_R → 0 everywhere — the collapse L_bnd prevents.
  In stage 3 the same function is applied to the fused flow F with weight 1
  (see :mod:`effiscene.train.stages`).
- ``L_bnd = ‖(1 − M_R)·v‖₁ / (‖M_R·v‖₁ + ε)`` per image, averaged over the
  batch (ε = 1 pixel keeps it finite at M_R ≡ 0); 0 for M_R ≡ 1, and it grows
  without bound as M_R → 0.
- ``L_unc``: on the uncover region Ω_unc — pixels whose optical correspondence
  is invalid (occluded by the forward-backward check, or leaving the frame)
  but whose rigid flow is valid (depth valid, rigid target inside) — the
  photometric error is meaningless (the pixel is not visible in I_t+1), so
  the rigid flow supervises the optical flow there:
  ``L_unc = Σ_{Ω_unc} M_R·‖F^o − F^r‖₁ / |Ω_unc|``. M_R and F^r are
  detached by default (the rigid flow is the teacher; M_R says how much to
  trust it), so L_unc trains the flow net only.

Convention: images ``(B, 3, H, W)`` in [0, 1]; flows ``(B, 2, H, W)``
pixels; ``M_R`` and masks ``(B, 1, H, W)`` (M_R in [0, 1], 1 = static).
"""

from __future__ import annotations

import torch

from effiscene.geometry.torch_ops import inside_image, warp
from effiscene.losses.photometric import LAMBDA_RHO_PAPER, fill_outside, photometric_distance

__all__ = ["rigid_photometric_loss", "boundary_loss", "uncover_region", "uncover_loss"]


def _check_map(t: torch.Tensor, name: str, B: int, H: int, W: int) -> None:
    if t.dim() != 4 or tuple(t.shape) != (B, 1, H, W):
        raise ValueError(f"{name} must have shape {(B, 1, H, W)}, got {tuple(t.shape)}")


def rigid_photometric_loss(
    img1: torch.Tensor,
    img2: torch.Tensor,
    flow: torch.Tensor,
    weight: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
    *,
    lambda_rho: float = LAMBDA_RHO_PAPER,
    eps: float = 1e-6,
) -> torch.Tensor:
    """L_r: ``Σ v·w·ρ(I_t, warp(I_t+1, flow)) / Σ v``.

    Args:
        img1, img2: ``(B, 3, H, W)`` frames t and t+1.
        flow: ``(B, 2, H, W)`` rigid flow F^r (stage 2) or fused F (stage 3).
        weight: ``(B, 1, H, W)`` per-pixel weight, M_R (None = 1).
        valid: ``(B, 1, H, W)`` 0/1 valid pixels (rigid_flow's ``valid``); the
            warp's inside mask is applied on top.

    Returns:
        Scalar; 0 when ``warp(I_t+1, flow) == I_t`` on the valid pixels.
    """
    if img1.dim() != 4 or img2.shape != img1.shape:
        raise ValueError(f"img1, img2 must be (B, C, H, W) of the same shape, got {tuple(img1.shape)}, {tuple(img2.shape)}")
    B, _, H, W = img1.shape
    if tuple(flow.shape) != (B, 2, H, W):
        raise ValueError(f"flow must have shape {(B, 2, H, W)}, got {tuple(flow.shape)}")
    warped, inside = warp(img2, flow)
    warped = fill_outside(warped, img1, inside)
    v = inside
    if valid is not None:
        _check_map(valid, "valid", B, H, W)
        v = v * valid
    err = photometric_distance(img1, warped, lambda_rho)
    if weight is not None:
        _check_map(weight, "weight", B, H, W)
        err = err * weight
    return (err * v).sum() / (v.sum() + eps)


def boundary_loss(m_r: torch.Tensor, valid: torch.Tensor | None = None, eps: float = 1.0) -> torch.Tensor:
    """L_bnd = ‖1 − M_R‖₁ / ‖M_R‖₁ over valid pixels, per image, batch mean.

    Args:
        m_r: ``(B, 1, H, W)`` rigid map in [0, 1].
        valid: ``(B, 1, H, W)`` 0/1 pixels to count (None = all).
        eps: added to the denominator (in pixels).

    Returns:
        Scalar ≥ 0: 0 for M_R ≡ 1, H·W/ε for M_R ≡ 0.
    """
    if m_r.dim() != 4 or m_r.shape[1] != 1:
        raise ValueError(f"m_r must have shape (B, 1, H, W), got {tuple(m_r.shape)}")
    v = torch.ones_like(m_r) if valid is None else valid
    _check_map(v, "valid", *m_r.shape[:1], *m_r.shape[2:])
    num = ((1.0 - m_r) * v).sum((1, 2, 3))
    den = (m_r * v).sum((1, 2, 3)) + eps
    return (num / den).mean()


def uncover_region(
    noc: torch.Tensor, flow_o: torch.Tensor, valid_r: torch.Tensor, flow_r: torch.Tensor
) -> torch.Tensor:
    """Ω_unc ``(B, 1, H, W)`` 0/1: optical correspondence invalid, rigid valid.

    Args:
        noc: ``(B, 1, H, W)`` non-occluded mask of F^o (fb_consistency; it
            already excludes targets outside the image).
        flow_o: ``(B, 2, H, W)`` optical flow (its inside mask is re-applied).
        valid_r: ``(B, 1, H, W)`` rigid_flow's valid mask.
        flow_r: ``(B, 2, H, W)`` rigid flow (its target must be inside).
    """
    optical_ok = noc * inside_image(flow_o)
    rigid_ok = valid_r * inside_image(flow_r)
    return ((1.0 - optical_ok) * rigid_ok).detach()


def uncover_loss(
    flow_o: torch.Tensor,
    flow_r: torch.Tensor,
    m_r: torch.Tensor,
    region: torch.Tensor,
    *,
    detach_teacher: bool = True,
    eps: float = 1e-6,
) -> torch.Tensor:
    """L_unc = ``Σ_{Ω_unc} M_R·‖F^o − F^r‖₁ / |Ω_unc|`` (0 when Ω_unc is empty).

    Args:
        flow_o, flow_r: ``(B, 2, H, W)`` optical and rigid flow.
        m_r: ``(B, 1, H, W)`` rigid map.
        region: ``(B, 1, H, W)`` Ω_unc from :func:`uncover_region`.
        detach_teacher: stop gradients into F^r and M_R (default).
    """
    B, _, H, W = flow_o.shape
    if flow_o.dim() != 4 or flow_o.shape[1] != 2 or flow_r.shape != flow_o.shape:
        raise ValueError(f"flow_o, flow_r must be (B, 2, H, W) of the same shape, got {tuple(flow_o.shape)}, {tuple(flow_r.shape)}")
    _check_map(m_r, "m_r", B, H, W)
    _check_map(region, "region", B, H, W)
    if detach_teacher:
        flow_r, m_r = flow_r.detach(), m_r.detach()
    err = (flow_o - flow_r).abs().sum(1, keepdim=True) * m_r
    return (err * region).sum() / (region.sum() + eps)

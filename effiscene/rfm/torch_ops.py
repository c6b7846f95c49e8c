"""Rigidity-from-Motion math in torch (training; differentiable twins of numpy_ops).

Shapes: flows ``(B, 2, H, W)``, maps ``(B, 1, H, W)``, histograms ``(B, bins)``,
boundary ``g`` a float, a 0-d tensor, ``(B,)`` or ``(B, 1)``. Same formulas as
:mod:`effiscene.rfm.numpy_ops` (tests check they agree).
"""

from __future__ import annotations

import torch

__all__ = ["residual_map", "soft_histogram", "rigid_map", "fuse", "photometric_error", "motion_evidence", "N_BINS"]

N_BINS = 100


def _check(t, name: str, channels: int) -> None:
    if not isinstance(t, torch.Tensor) or t.dim() != 4 or t.shape[1] != channels:
        shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"{name} must have shape (B, {channels}, H, W), got {shape}")


def _valid(valid, like: torch.Tensor) -> torch.Tensor:
    """Valid mask as a 0/1 (or soft) float tensor ``(B, 1, H, W)`` of ``like``'s dtype."""
    B, _, H, W = like.shape
    if valid is None:
        return torch.ones(B, 1, H, W, dtype=like.dtype, device=like.device)
    if not isinstance(valid, torch.Tensor) or tuple(valid.shape) != (B, 1, H, W):
        shape = tuple(valid.shape) if isinstance(valid, torch.Tensor) else type(valid).__name__
        raise ValueError(f"valid must have shape {(B, 1, H, W)}, got {shape}")
    return valid.to(like.dtype)


def residual_map(
    flow_o: torch.Tensor,
    flow_r: torch.Tensor,
    valid: torch.Tensor | None = None,
    q: float = 0.5,
    floor_px: float = 0.5,
) -> torch.Tensor:
    """``C_F = r / (r + s)``, ``r = ‖F^o − F^r‖₂``, ``s = max(quantile_q(r over valid), floor_px)``; 0 where invalid.

    The residual in units of the image's typical residual (q = 0.5: the
    median), saturating into [0, 1) and differentiable everywhere; C_F = 0.5
    where r = s. See :func:`effiscene.rfm.numpy_ops.residual_map` for why
    (a 99th-percentile normaliser lets one fast mover push the slower ones
    below a fixed boundary).

    Args:
        flow_o, flow_r: ``(B, 2, H, W)`` optical and rigid flow.
        valid: optional ``(B, 1, H, W)`` mask (bool or 0/1 float; > 0.5 counts
            as valid for the quantile).
        q, floor_px: scale quantile and floor (pixels), as in numpy.

    Returns:
        ``(B, 1, H, W)`` C_F in [0, 1); differentiable w.r.t. both flows, also
        through the per-image quantile s (``torch.quantile`` passes gradients to
        the one or two order statistics it interpolates; where the floor is
        active s is a constant).
    """
    _check(flow_o, "flow_o", 2)
    _check(flow_r, "flow_r", 2)
    if flow_o.shape != flow_r.shape:
        raise ValueError(f"flow_o {tuple(flow_o.shape)} and flow_r {tuple(flow_r.shape)} must have the same shape")
    if not 0.0 <= q <= 1.0 or floor_px <= 0:
        raise ValueError(f"need 0 <= q <= 1 and floor_px > 0, got q={q}, floor_px={floor_px}")
    # vector_norm's backward is 0 (not NaN) where the residual is exactly 0.
    r = torch.linalg.vector_norm(flow_o - flow_r, dim=1, keepdim=True)
    v = _valid(valid, r)
    vb = v > 0.5
    B = r.shape[0]
    scales = []
    for b in range(B):  # per-image quantile over a varying number of valid pixels
        rb = r[b][vb[b]]
        s = torch.quantile(rb, q) if rb.numel() > 0 else r.new_tensor(0.0)
        scales.append(torch.clamp(s, min=floor_px))
    scale = torch.stack(scales).view(B, 1, 1, 1)
    return r / (r + scale) * vb.to(r.dtype)


def soft_histogram(C: torch.Tensor, valid: torch.Tensor | None = None, bins: int = N_BINS) -> torch.Tensor:
    """Differentiable linear-kernel histogram of C over [0, 1], each row summing to 1.

    Bin centres ``k / (bins − 1)``; each value (clipped to [0, 1]) splits its
    weight linearly between its two neighbouring centres (scatter-add, so
    memory is O(B·H·W), not O(B·H·W·bins)). A soft ``valid`` weights pixels.
    Rows with no valid pixel put all mass in bin 0.

    Args:
        C: ``(B, 1, H, W)``.
        valid: optional ``(B, 1, H, W)`` mask / weights.
        bins: number of bins (>= 2).

    Returns:
        ``(B, bins)`` histogram, differentiable w.r.t. C.
    """
    _check(C, "C", 1)
    bins = int(bins)
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    B = C.shape[0]
    w = _valid(valid, C).flatten(1)
    x = torch.clamp(C.flatten(1), 0.0, 1.0) * (bins - 1)
    i0 = torch.clamp(torch.floor(x.detach()), max=bins - 2).long()
    frac = x - i0.to(x.dtype)
    h = torch.zeros(B, bins, dtype=C.dtype, device=C.device)
    h = h.scatter_add(1, i0, (1.0 - frac) * w).scatter_add(1, i0 + 1, frac * w)
    n = w.sum(1, keepdim=True)
    empty = n <= 0
    h = h / torch.where(empty, torch.ones_like(n), n)
    first = torch.zeros_like(h)
    first[:, 0] = 1.0
    return torch.where(empty, first, h)


def _g_b(g, C: torch.Tensor) -> torch.Tensor:
    g = torch.as_tensor(g, dtype=C.dtype, device=C.device)
    B = C.shape[0]
    if g.dim() == 0:
        return g
    if g.numel() == B and g.dim() <= 2 and (g.dim() == 1 or g.shape[1] == 1):
        return g.reshape(B, 1, 1, 1)
    raise ValueError(f"g must be a scalar, ({B},) or ({B}, 1), got {tuple(g.shape)}")


def rigid_map(C: torch.Tensor, g, alpha: float = 20.0) -> torch.Tensor:
    """``M_R = 1 − sigmoid(alpha·(C − g))``; C ``(B, 1, H, W)``, g scalar / ``(B,)`` / ``(B, 1)``.

    Returns ``(B, 1, H, W)`` in [0, 1], differentiable w.r.t. C and g.
    """
    _check(C, "C", 1)
    # 1 − sigmoid(z) == sigmoid(−z), without cancellation.
    return torch.sigmoid(alpha * (_g_b(g, C) - C))


def fuse(M_R: torch.Tensor, flow_r: torch.Tensor, flow_o: torch.Tensor) -> torch.Tensor:
    """Fused flow ``M_R·F^r + (1 − M_R)·F^o``: M_R ``(B, 1, H, W)``, flows ``(B, 2, H, W)``."""
    _check(M_R, "M_R", 1)
    _check(flow_r, "flow_r", 2)
    _check(flow_o, "flow_o", 2)
    if flow_r.shape != flow_o.shape or M_R.shape[0] != flow_r.shape[0] or M_R.shape[2:] != flow_r.shape[2:]:
        raise ValueError(
            f"M_R {tuple(M_R.shape)}, flow_r {tuple(flow_r.shape)}, flow_o {tuple(flow_o.shape)} must agree in B, H, W"
        )
    return M_R * flow_r + (1.0 - M_R) * flow_o


def _luma(img: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` luma 0.299 R + 0.587 G + 0.114 B of ``(B, 3, H, W)`` RGB (OpenCV's weights)."""
    if img.dim() != 4 or img.shape[1] not in (1, 3):
        raise ValueError(f"image must be (B, 3, H, W) RGB or (B, 1, H, W) luma, got {tuple(img.shape)}")
    if img.shape[1] == 1:
        return img
    w = torch.tensor([0.299, 0.587, 0.114], dtype=img.dtype, device=img.device).view(1, 3, 1, 1)
    return (img * w).sum(1, keepdim=True)


def photometric_error(img1: torch.Tensor, img2: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(e, inside)`` ``(B, 1, H, W)``: ``e = |Y_t − Y_t+1(x + F)|`` (luma, bilinear, zero
    padding) and the 0/1 inside-the-image mask of the target; the twin of
    :func:`effiscene.rfm.evidence.photometric_error`. No gradient.

    Args:
        img1, img2: ``(B, 3, H, W)`` images in [0, 1] (t, t+1), or their luma;
        flow: ``(B, 2, H, W)`` t → t+1.
    """
    from effiscene.geometry.torch_ops import warp

    _check(flow, "flow", 2)
    with torch.no_grad():
        y1 = _luma(img1.detach().to(flow.dtype))
        warped, inside = warp(_luma(img2.detach().to(flow.dtype)), flow.detach())
        e = (warped - y1).abs()
    return e, inside


def motion_evidence(
    img1: torch.Tensor,
    img2: torch.Tensor,
    flow_o: torch.Tensor,
    flow_r: torch.Tensor,
    tau: float = 0.03,
    delta: float = 0.01,
) -> torch.Tensor:
    """``(B, 1, H, W)`` 0/1 float, no gradient: where ‖F^o − F^r‖ is evidence of motion.

    ``inside_o & e_o < tau & (e_r > e_o + delta or x + F^r outside)``; the twin of
    :func:`effiscene.rfm.evidence.motion_evidence` (see its module for why).
    """
    if not tau > 0 or not delta >= 0:
        raise ValueError(f"need tau > 0 and delta >= 0, got tau={tau}, delta={delta}")
    fr = torch.nan_to_num(flow_r.detach(), nan=-1e6, posinf=-1e6, neginf=-1e6)
    y1, y2 = _luma(img1.detach().to(flow_o.dtype)), _luma(img2.detach().to(flow_o.dtype))
    e_o, in_o = photometric_error(y1, y2, flow_o)
    e_r, in_r = photometric_error(y1, y2, fr)
    ok = (in_o > 0.5) & (e_o < tau) & ((e_r > e_o + delta) | (in_r < 0.5))
    return ok.to(flow_o.dtype)

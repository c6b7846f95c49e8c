"""Rigidity-from-Motion math in torch: the differentiable twins of :mod:`effiscene.rfm.numpy_ops`
and :mod:`effiscene.rfm.evidence`, for training.

Same names, formulas and defaults (:mod:`effiscene.rfm.constants`) as the numpy
functions, on tensors: flows ``(B, 2, H, W)``, maps ``(B, 1, H, W)``, histograms
``(B, bins)``, boundary ``g`` a float, a 0-d tensor, ``(B,)`` or ``(B, 1)``.
tests/test_rfm.py checks that each pair agrees.
"""

from __future__ import annotations

import torch

from .constants import ALPHA, EVIDENCE_DELTA, EVIDENCE_TAU, FLOOR_PX, N_BINS, NOWHERE_PX, RESIDUAL_Q
from .numpy_ops import RfmResult

__all__ = ["residual_map", "soft_histogram", "rigid_map", "fuse", "rfm_fuse", "statistics_masks",
           "luma_warp_error", "motion_evidence", "N_BINS"]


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


def residual_map(flow_o, flow_r, valid=None, q: float = RESIDUAL_Q, floor_px: float = FLOOR_PX) -> torch.Tensor:
    """``C_F = r / (r + s)``, ``r = ‖F^o − F^r‖₂``, ``s = max(quantile_q(r over valid), floor_px)``,
    ``(B, 1, H, W)``; 0 where invalid (``valid`` > 0.5 counts) or the residual is not finite.

    Why this normaliser: :func:`effiscene.rfm.numpy_ops.residual_map`. Differentiable
    w.r.t. both flows, also through the per-image quantile s (``torch.quantile`` passes
    gradients to the order statistics it interpolates; where the floor is active s is
    a constant).
    """
    _check(flow_o, "flow_o", 2)
    _check(flow_r, "flow_r", 2)
    if flow_o.shape != flow_r.shape:
        raise ValueError(f"flow_o {tuple(flow_o.shape)} and flow_r {tuple(flow_r.shape)} must have the same shape")
    if not 0.0 <= q <= 1.0 or not floor_px > 0:
        raise ValueError(f"need 0 <= q <= 1 and floor_px > 0, got q={q}, floor_px={floor_px}")
    # vector_norm's backward is 0 (not NaN) where the residual is exactly 0.
    r = torch.linalg.vector_norm(flow_o - flow_r, dim=1, keepdim=True)
    fin = torch.isfinite(r)
    r = torch.where(fin, r, torch.zeros_like(r))
    vb = (_valid(valid, r) > 0.5) & fin
    scales = []
    for b in range(r.shape[0]):  # per-image quantile over a varying number of valid pixels
        rb = r[b][vb[b]]
        s = torch.quantile(rb, q) if rb.numel() > 0 else r.new_tensor(0.0)
        scales.append(torch.clamp(s, min=floor_px))
    scale = torch.stack(scales).view(-1, 1, 1, 1)
    return r / (r + scale) * vb.to(r.dtype)


def soft_histogram(C: torch.Tensor, valid=None, bins: int = N_BINS) -> torch.Tensor:
    """Linear-kernel histogram of C over [0, 1], ``(B, bins)``, each row summing to 1.

    As :func:`effiscene.rfm.numpy_ops.soft_histogram` (a soft ``valid`` weights pixels;
    non-finite values count as invalid; a row without valid pixels is all in bin 0),
    by scatter-add: memory O(B·H·W), differentiable w.r.t. C.
    """
    _check(C, "C", 1)
    bins = int(bins)
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    fin = torch.isfinite(C).flatten(1)
    w = _valid(valid, C).flatten(1) * fin.to(C.dtype)
    x = torch.where(fin, torch.clamp(C.flatten(1), 0.0, 1.0), torch.zeros_like(w)) * (bins - 1)
    i0 = torch.clamp(torch.floor(x.detach()), max=bins - 2).long()
    frac = x - i0.to(x.dtype)
    h = torch.zeros(C.shape[0], bins, dtype=C.dtype, device=C.device)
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


def rigid_map(C: torch.Tensor, g, alpha: float = ALPHA) -> torch.Tensor:
    """``M_R = 1 − sigmoid(alpha·(C − g))``, ``(B, 1, H, W)`` in [0, 1], differentiable w.r.t. C and g."""
    _check(C, "C", 1)
    return torch.sigmoid(alpha * (_g_b(g, C) - C))  # = 1 − sigmoid(z), without cancellation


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


def statistics_masks(valid, evidence, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(stats, rigid_only)`` bool ``(B, 1, H, W)``: the pixels whose residual counts
    (``valid & evidence``) and the valid ones left static for want of evidence (None
    without ``evidence``), as in :func:`effiscene.rfm.numpy_ops.rfm_fuse`."""
    v = _valid(valid, like) > 0.5
    if evidence is None:
        return v, None
    ev = _valid(evidence, like) > 0.5
    return v & ev, v & ~ev


def rfm_fuse(
    flow_o: torch.Tensor,
    flow_r: torch.Tensor,
    valid: torch.Tensor | None = None,
    boundary=None,
    *,
    g=None,
    alpha: float = ALPHA,
    q: float = RESIDUAL_Q,
    floor_px: float = FLOOR_PX,
    bins: int = N_BINS,
    evidence: torch.Tensor | None = None,
) -> RfmResult:
    """The twin of :func:`effiscene.rfm.numpy_ops.rfm_fuse` (the runtime's RfM + fusion):
    ``RfmResult(C, hist (B, bins), g, M_R, fused)``; M_R = 1 outside the statistics
    pixels, F = F^r where only the rigid flow counts and F^o where F^r is undefined.
    ``boundary``: ``hist → g`` (e.g. ``effiscene.nn.rfm.BoundaryNet``), or pass ``g``."""
    if (boundary is None) == (g is None):
        raise ValueError("pass exactly one of boundary (hist -> g) and g")
    _check(flow_r, "flow_r", 2)
    stats, rigid_only = statistics_masks(valid, evidence, flow_r[:, :1])
    s = stats.to(flow_o.dtype)
    C = residual_map(flow_o, flow_r, s, q=q, floor_px=floor_px)
    hist = soft_histogram(C, s, bins=bins)
    g = boundary(hist) if g is None else g
    M = torch.where(stats, rigid_map(C, g, alpha), torch.ones_like(C))
    defined = _valid(valid, C) > 0.5
    w = torch.where(stats, M, defined.to(C.dtype))
    fused = fuse(w, torch.where(defined, flow_r, flow_o), flow_o)
    return RfmResult(C, hist, g, M, fused)


def _luma(img: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` luma 0.299 R + 0.587 G + 0.114 B of ``(B, 3, H, W)`` RGB (OpenCV's weights)."""
    if img.dim() != 4 or img.shape[1] not in (1, 3):
        raise ValueError(f"image must be (B, 3, H, W) RGB or (B, 1, H, W) luma, got {tuple(img.shape)}")
    if img.shape[1] == 1:
        return img
    w = torch.tensor([0.299, 0.587, 0.114], dtype=img.dtype, device=img.device).view(1, 3, 1, 1)
    return (img * w).sum(1, keepdim=True)


def luma_warp_error(img1: torch.Tensor, img2: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(e, inside)`` ``(B, 1, H, W)``, no gradient: ``e = |Y_t − Y_t+1(x + F)|`` (luma,
    bilinear, zero padding) and the 0/1 inside-the-image mask of the target; a
    non-finite F has no target (inside 0, e = Y_t). The twin of
    :func:`effiscene.rfm.evidence.luma_warp_error`.

    Args:
        img1, img2: ``(B, 3, H, W)`` images in [0, 1] (t, t+1), or their luma;
        flow: ``(B, 2, H, W)`` t → t+1.
    """
    from effiscene.geometry.torch_ops import warp

    _check(flow, "flow", 2)
    with torch.no_grad():
        f = torch.nan_to_num(flow.detach(), nan=NOWHERE_PX, posinf=NOWHERE_PX, neginf=NOWHERE_PX)
        y1 = _luma(img1.detach().to(f.dtype))
        warped, inside = warp(_luma(img2.detach().to(f.dtype)), f)
        return (warped - y1).abs(), inside


def motion_evidence(
    img1, img2, flow_o, flow_r, tau: float = EVIDENCE_TAU, delta: float = EVIDENCE_DELTA
) -> torch.Tensor:
    """``(B, 1, H, W)`` 0/1 float, no gradient: where ‖F^o − F^r‖ is evidence of motion,
    ``inside_o & e_o < tau & (e_r > e_o + delta or x + F^r outside)``; the twin of
    :func:`effiscene.rfm.evidence.motion_evidence` (see its module for why)."""
    if not tau > 0 or not delta >= 0:
        raise ValueError(f"need tau > 0 and delta >= 0, got tau={tau}, delta={delta}")
    y1, y2 = _luma(img1.detach().to(flow_o.dtype)), _luma(img2.detach().to(flow_o.dtype))
    e_o, in_o = luma_warp_error(y1, y2, flow_o)
    e_r, in_r = luma_warp_error(y1, y2, flow_r)
    ok = (in_o > 0.5) & (e_o < tau) & ((e_r > e_o + delta) | (in_r < 0.5))
    return ok.to(flow_o.dtype)

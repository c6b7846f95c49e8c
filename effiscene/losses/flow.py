"""Optical-flow losses: L_f (photometric on non-occluded pixels) and L_s.

``L_f = mean_{x ∈ M_noc} ρ(I_t(x), I_t+1(x + F^o(x)))`` where ``M_noc`` is
the forward-backward check of docs/DESIGN.md §3 (which also drops targets outside
the image). The trainer runs the flow net both ways (t→t+1 and t+1→t), so
the loss is evaluated symmetrically: the mean of the forward term (target
I_t, mask from (F_fw, F_bw)) and the backward term (target I_t+1, mask from
(F_bw, F_fw)).

RAFT-style nets return one flow per refinement iteration; the sequence loss
weights iteration i of n by ``γ^(n−1−i)`` normalised to sum 1 (so the value
is comparable with a single-flow loss). The occlusion mask comes from the
last (best) estimate and is used for every iteration, as in SMURF.

``L_s`` is the second-order edge-aware smoothness of
:mod:`effiscene.losses.smoothness` on the forward flow.

Convention: images ``(B, 3, H, W)`` in [0, 1]; flows ``(B, 2, H, W)`` in
pixels (u right, v down); masks ``(B, 1, H, W)`` 0/1 float.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from effiscene.geometry.torch_ops import fb_consistency, inside_image, warp
from effiscene.losses.photometric import LAMBDA_RHO_PAPER, census_error, fill_outside, masked_mean, photometric_distance
from effiscene.losses.smoothness import edge_aware_smoothness

__all__ = ["flow_photometric_loss", "sequence_weights", "flow_losses", "occlusion_masks", "noc_mask"]


def _check_flow(flow: torch.Tensor, img: torch.Tensor, name: str) -> None:
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"{name} must have shape (B, 2, H, W), got {tuple(flow.shape)}")
    if flow.shape[0] != img.shape[0] or flow.shape[2:] != img.shape[2:]:
        raise ValueError(f"{name} {tuple(flow.shape)} does not match image {tuple(img.shape)} in B, H, W")


def noc_mask(flow_fw: torch.Tensor, flow_bw: torch.Tensor, *, occlusion: bool = True, min_fraction: float = 0.05) -> torch.Tensor:
    """Non-occluded mask of frame t ``(B, 1, H, W)`` 0/1, no gradient.

    The forward-backward check of ``flow_fw`` against ``flow_bw`` (which also
    drops targets outside the image). Images where fewer than
    ``min_fraction`` of the pixels pass — typically an untrained network,
    whose flows are not yet consistent — fall back to the inside-the-image
    mask, so training never starts without a signal. ``occlusion=False``
    (the warm-up before ``loss.occ_after`` steps) always uses that fallback.
    """
    fw = flow_fw.detach()
    inside = inside_image(fw)
    if not occlusion:
        return inside
    noc = fb_consistency(fw, flow_bw.detach())
    ok = (noc.mean((1, 2, 3), keepdim=True) >= min_fraction).to(noc.dtype)
    return ok * noc + (1.0 - ok) * inside


def occlusion_masks(
    flow_fw: torch.Tensor, flow_bw: torch.Tensor, *, occlusion: bool = True, min_fraction: float = 0.05
) -> tuple[torch.Tensor, torch.Tensor]:
    """Non-occluded masks ``(noc_t, noc_t1)``, each ``(B, 1, H, W)`` 0/1, no gradient.

    ``noc_t`` marks pixels of frame t whose forward flow passes the
    forward-backward check (and lands inside frame t+1); ``noc_t1`` the same
    for frame t+1 and the backward flow; see :func:`noc_mask` for the fallback.
    """
    kw = {"occlusion": occlusion, "min_fraction": min_fraction}
    return noc_mask(flow_fw, flow_bw, **kw), noc_mask(flow_bw, flow_fw, **kw)


def flow_photometric_loss(
    target: torch.Tensor,
    source: torch.Tensor,
    flow: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    lambda_rho: float = LAMBDA_RHO_PAPER,
    census: bool = False,
) -> torch.Tensor:
    """Photometric loss of one flow: ``mean_mask ρ(target, warp(source, flow))``.

    Args:
        target: ``(B, 3, H, W)`` frame the flow is defined on (I_t for F_fw).
        source: ``(B, 3, H, W)`` frame it points into (I_t+1), sampled at x + flow.
        flow: ``(B, 2, H, W)`` flow target → source, pixels.
        mask: ``(B, 1, H, W)`` pixels to use (e.g. ``M_noc``); the warp's
            inside-the-image mask is always applied on top. None = inside only.
        lambda_rho: L1 weight of ρ; census: use the census distance instead of ρ.

    Returns:
        Scalar mean error over the used pixels (0 for a perfectly consistent pair).
    """
    _check_flow(flow, target, "flow")
    if source.shape != target.shape:
        raise ValueError(f"source {tuple(source.shape)} and target {tuple(target.shape)} differ")
    warped, inside = warp(source, flow)
    warped = fill_outside(warped, target, inside)
    err = census_error(target, warped) if census else photometric_distance(target, warped, lambda_rho)
    m = inside if mask is None else inside * mask
    return masked_mean(err, m)


def _pool_pair(img1, img2, m1, m2, k: int):
    """Frames and masks of one pyramid level (factor ``k``; identity for 1)."""
    if k == 1:
        return img1, img2, m1, m2
    pool = lambda x: F.avg_pool2d(x, k)  # noqa: E731
    return pool(img1), pool(img2), (pool(m1) > 0.5).to(m1.dtype), (pool(m2) > 0.5).to(m2.dtype)


def sequence_weights(n: int, gamma: float = 0.8) -> list[float]:
    """Weights ``γ^(n−1−i)`` of iterations i = 0..n−1, normalised to sum 1."""
    if n <= 0:
        raise ValueError(f"need at least one flow estimate, got {n}")
    w = [gamma ** (n - 1 - i) for i in range(n)]
    s = sum(w)
    return [x / s for x in w]


def flow_losses(
    img1: torch.Tensor,
    img2: torch.Tensor,
    flows_fw: Sequence[torch.Tensor],
    flows_bw: Sequence[torch.Tensor],
    *,
    lambda_rho: float = LAMBDA_RHO_PAPER,
    gamma: float = 0.8,
    smooth_beta: float = 10.0,
    smooth_order: int = 2,
    census: bool = False,
    occlusion: bool = True,
    min_noc: float = 0.05,
    scales: Sequence[int] = (1,),
) -> dict[str, torch.Tensor]:
    """L_f and L_s of stage 1 for a (sequence of) forward and backward flows.

    Args:
        img1, img2: ``(B, 3, H, W)`` frames t and t+1 in [0, 1].
        flows_fw: one or more ``(B, 2, H, W)`` flows t→t+1 (RAFT iterations,
            last = final estimate).
        flows_bw: the same number of flows t+1→t.
        lambda_rho: ρ's L1 weight; gamma: sequence decay; smooth_beta,
            smooth_order: smoothness edge sensitivity and order.
        census: use the census distance for L_f.
        occlusion, min_noc: occlusion masking on/off and the fallback
            fraction (:func:`noc_mask`).
        scales: image-pyramid factors at which L_f is evaluated and averaged
            (``(1,)`` = full resolution only, the paper's loss). At factor k the
            frames and the flow are average-pooled by k (flow values / k) and
            the mask keeps pixels more than half non-occluded. Coarse scales
            widen the loss's basin on finely textured images: on the synthetic
            scenes at 128×416, half the true flow lowers the full-resolution
            SSIM loss by only 11 % of the way to its minimum, the ×4 loss by 47 %.

    Returns:
        ``{"L_f", "L_s", "noc"}``: two scalars and the ``(B, 1, H, W)``
        non-occluded mask of frame t used for L_f.
    """
    if len(flows_fw) != len(flows_bw) or not flows_fw:
        raise ValueError(f"need equally many forward and backward flows, got {len(flows_fw)} and {len(flows_bw)}")
    if img1.dim() != 4 or img1.shape[1] != 3 or img2.shape != img1.shape:
        raise ValueError(f"img1, img2 must be (B, 3, H, W) of the same shape, got {tuple(img1.shape)}, {tuple(img2.shape)}")
    noc_t, noc_t1 = occlusion_masks(flows_fw[-1], flows_bw[-1], occlusion=occlusion, min_fraction=min_noc)
    weights = sequence_weights(len(flows_fw), gamma)
    l_f = img1.new_zeros(())
    l_s = img1.new_zeros(())
    scales = tuple(int(k) for k in scales)
    if not scales or min(scales) < 1:
        raise ValueError(f"scales must be positive integers, got {scales}")
    pyr = {k: _pool_pair(img1, img2, noc_t, noc_t1, k) for k in scales}
    for w, fw, bw in zip(weights, flows_fw, flows_bw):
        _check_flow(fw, img1, "flow_fw")
        _check_flow(bw, img1, "flow_bw")
        for k, (a, b, ma, mb) in pyr.items():
            fk, bk = (fw, bw) if k == 1 else (F.avg_pool2d(fw, k) / k, F.avg_pool2d(bw, k) / k)
            fwd = flow_photometric_loss(a, b, fk, ma, lambda_rho=lambda_rho, census=census)
            bwd = flow_photometric_loss(b, a, bk, mb, lambda_rho=lambda_rho, census=census)
            l_f = l_f + (w / len(scales)) * 0.5 * (fwd + bwd)
        l_s = l_s + w * edge_aware_smoothness(fw, img1, order=smooth_order, beta=smooth_beta)
    return {"L_f": l_f, "L_s": l_s, "noc": noc_t}

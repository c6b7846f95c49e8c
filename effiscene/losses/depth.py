"""Stereo depth loss L_d: photometric + edge-aware smoothness + left-right consistency.

For rectified stereo a left pixel x at disparity d (pixels, ≥ 0) sees the
point that the right camera images at x − d, so the left image is rebuilt
from the right one by a backward warp with the flow ``(−d_l, 0)``; the right
image from the left one with ``(+d_r, 0)``.

``L_d = ½(ρ_l + ρ_r) + w_s·½(S(d_l/‾d_l, I_l) + S(d_r/‾d_r, I_r)) + w_lr·LR``

- ``ρ_l = mean_inside ρ(I_l, warp(I_r, (−d_l, 0)))`` (and symmetric ρ_r),
- S = first-order edge-aware smoothness on the mean-normalised disparity
  (Monodepth2; scale-free, so it cannot be lowered by shrinking disparity),
- ``LR = ½ mean |d_l − warp(d_r, (−d_l, 0))| + ½ mean |d_r − warp(d_l, (d_r, 0))|``
  over inside pixels, on disparities divided by the image width (Monodepth's
  units, so ``w_lr`` does not depend on the resolution).

With ``occlusion`` (config ``loss.depth_occlusion``, off by default) each view's photometric
term also leaves out the pixels the other view does not see, by the other view's disparity
(:func:`visibility`: every pixel of that view splatted onto the one it sees): the band left of a
nearer surface, hidden from the right camera, has no right pixel to match, and without the mask
the loss asks it to match one anyway.

Convention: images ``(B, 3, H, W)`` in [0, 1], disparities ``(B, 1, H, W)``
in pixels of those images.
"""

from __future__ import annotations

import torch

from effiscene.geometry.torch_ops import warp
from effiscene.losses.photometric import LAMBDA_RHO_PAPER, fill_outside, masked_mean, photometric_distance
from effiscene.losses.smoothness import edge_aware_smoothness

__all__ = ["disp_flow", "stereo_warp", "visibility", "depth_losses"]


def disp_flow(disp: torch.Tensor, sign: float) -> torch.Tensor:
    """``(B, 1, H, W)`` disparity → ``(B, 2, H, W)`` horizontal flow ``(sign·d, 0)``."""
    if disp.dim() != 4 or disp.shape[1] != 1:
        raise ValueError(f"disp must have shape (B, 1, H, W), got {tuple(disp.shape)}")
    return torch.cat([sign * disp, torch.zeros_like(disp)], 1)


def stereo_warp(src: torch.Tensor, disp: torch.Tensor, sign: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``src`` at ``x + sign·disp``: returns ``(warped, inside (B, 1, H, W))``.

    ``sign = −1`` rebuilds the left view from the right with the left disparity,
    ``sign = +1`` the right view from the left with the right disparity.
    """
    return warp(src, disp_flow(disp, sign))


def visibility(disp: torch.Tensor, sign: float) -> torch.Tensor:
    """``(B, 1, H, W)`` in [0, 1]: how much of each pixel of one view the other view sees.

    Every pixel ``x`` of the other view, whose disparity is ``disp``, sees the pixel
    ``x + sign·disp`` of this one (``sign = +1``: ``disp`` is the right view's and the result is
    the left view's visibility; ``−1`` the reverse); its weight 1 is splatted there linearly
    onto the two nearest pixels, and the sum is clipped at 1. A pixel that no other-view pixel
    lands on scores 0: occluded. No gradient flows through it.
    """
    if disp.dim() != 4 or disp.shape[1] != 1:
        raise ValueError(f"disp must have shape (B, 1, H, W), got {tuple(disp.shape)}")
    B, _, H, W = disp.shape
    with torch.no_grad():
        x = torch.arange(W, device=disp.device, dtype=disp.dtype).view(1, 1, 1, W) + sign * disp
        x0 = torch.floor(x)
        w1 = (x - x0).reshape(B * H, W)
        # columns shifted by one, with a bin on either side for what lands outside the image
        i0 = (x0.clamp(-1, W) + 1).long().reshape(B * H, W)
        i1 = (i0 + 1).clamp(max=W + 1)
        acc = disp.new_zeros(B * H, W + 2)
        acc.scatter_add_(1, i0, 1.0 - w1)
        acc.scatter_add_(1, i1, w1)
        return acc[:, 1:W + 1].clamp(max=1.0).reshape(B, 1, H, W)


def depth_losses(
    left: torch.Tensor,
    right: torch.Tensor,
    disp_l: torch.Tensor,
    disp_r: torch.Tensor | None = None,
    *,
    lambda_rho: float = LAMBDA_RHO_PAPER,
    smooth_weight: float = 0.1,
    lr_weight: float = 1.0,
    smooth_beta: float = 10.0,
    occlusion: bool = False,
) -> dict[str, torch.Tensor]:
    """Stereo loss L_d and its parts.

    Args:
        left, right: ``(B, 3, H, W)`` rectified stereo pair at time t, [0, 1].
        disp_l: ``(B, 1, H, W)`` left disparity (pixels, ≥ 0).
        disp_r: ``(B, 1, H, W)`` right disparity, or None (then the right
            photometric and the left-right terms are skipped).
        lambda_rho: ρ's L1 weight; smooth_weight, lr_weight: w_s, w_lr;
        smooth_beta: edge sensitivity of the smoothness.
        occlusion: leave out of each photometric term the pixels the other view does not see
            (:func:`visibility`; without ``disp_r`` there is nothing to tell them by, and it is
            ignored).

    Returns:
        ``{"L_d", "L_d_photo", "L_d_smooth", "L_d_lr"}`` scalars; all 0 for a
        pair rendered from a constant disparity and evaluated with it.
    """
    if left.dim() != 4 or left.shape[1] != 3 or right.shape != left.shape:
        raise ValueError(f"left, right must be (B, 3, H, W) of the same shape, got {tuple(left.shape)}, {tuple(right.shape)}")
    B, _, H, W = left.shape
    for name, d in (("disp_l", disp_l), ("disp_r", disp_r)):
        if d is not None and tuple(d.shape) != (B, 1, H, W):
            raise ValueError(f"{name} must have shape {(B, 1, H, W)}, got {tuple(d.shape)}")

    rec_l, in_l = stereo_warp(right, disp_l, -1.0)
    rec_l = fill_outside(rec_l, left, in_l)
    seen_l = in_l * (visibility(disp_r, 1.0) > 0.5) if occlusion and disp_r is not None else in_l
    photo = masked_mean(photometric_distance(left, rec_l, lambda_rho), seen_l)
    smooth = edge_aware_smoothness(disp_l / (disp_l.mean((2, 3), keepdim=True) + 1e-6), left, order=1, beta=smooth_beta)
    lr = left.new_zeros(())
    if disp_r is not None:
        rec_r, in_r = stereo_warp(left, disp_r, 1.0)
        rec_r = fill_outside(rec_r, right, in_r)
        seen_r = in_r * (visibility(disp_l, -1.0) > 0.5) if occlusion else in_r
        photo = 0.5 * (photo + masked_mean(photometric_distance(right, rec_r, lambda_rho), seen_r))
        smooth_r = edge_aware_smoothness(disp_r / (disp_r.mean((2, 3), keepdim=True) + 1e-6), right, order=1, beta=smooth_beta)
        smooth = 0.5 * (smooth + smooth_r)
        r_in_l, _ = stereo_warp(disp_r, disp_l, -1.0)  # right disparity seen from the left view
        l_in_r, _ = stereo_warp(disp_l, disp_r, 1.0)
        lr = 0.5 * (masked_mean((disp_l - r_in_l).abs() / W, in_l) + masked_mean((disp_r - l_in_r).abs() / W, in_r))
    total = photo + smooth_weight * smooth + lr_weight * lr
    return {"L_d": total, "L_d_photo": photo, "L_d_smooth": smooth, "L_d_lr": lr}

"""Unsupervised losses of EffiScene (torch): ρ, L_f, L_s, L_d, L_r, L_bnd, L_unc, L_t, E.

See each module for the formulas; all take ``B×C×H×W`` tensors, reduce by
the mean over valid pixels and return scalars (plus masks where useful).
"""

from effiscene.losses.depth import depth_losses, disp_flow, stereo_warp
from effiscene.losses.distill import distillation_loss, pose_distillation_loss, still_loss, teacher_masks
from effiscene.losses.energy import STAGE_WEIGHTS, TERMS, Energy, LossWeights
from effiscene.losses.flow import flow_losses, flow_photometric_loss, noc_mask, occlusion_masks, sequence_weights
from effiscene.losses.photometric import (
    LAMBDA_RHO_PAPER,
    LAMBDA_RHO_PEERS,
    census_error,
    fill_outside,
    masked_mean,
    photometric_distance,
    ssim,
)
from effiscene.losses.rigid import boundary_loss, rigid_photometric_loss, uncover_loss, uncover_region
from effiscene.losses.smoothness import edge_aware_smoothness

__all__ = [
    "distillation_loss",
    "pose_distillation_loss",
    "still_loss",
    "teacher_masks",
    "LAMBDA_RHO_PAPER",
    "LAMBDA_RHO_PEERS",
    "ssim",
    "photometric_distance",
    "census_error",
    "masked_mean",
    "fill_outside",
    "edge_aware_smoothness",
    "flow_photometric_loss",
    "flow_losses",
    "occlusion_masks",
    "noc_mask",
    "sequence_weights",
    "depth_losses",
    "disp_flow",
    "stereo_warp",
    "rigid_photometric_loss",
    "boundary_loss",
    "uncover_region",
    "uncover_loss",
    "TERMS",
    "LossWeights",
    "STAGE_WEIGHTS",
    "Energy",
]

"""Geometry core (numpy, torch-free): cameras, poses, rigid flow, warping, PnP.

The torch twins live in :mod:`effiscene.geometry.torch_ops` and must be
imported explicitly (this package never imports torch).
"""

from .camera import (
    backproject,
    depth_to_disp,
    disp_to_depth,
    pixel_grid,
    project,
    resize_intrinsics,
    scale_intrinsics,
)
from .flow import bilinear_sample, fb_consistency, inside_image, remap_backward, rigid_flow, warp_backward
from .pose import (
    compose,
    exp_so3,
    from_rt,
    invert,
    log_so3,
    pose_error,
    rotation_angle_deg,
    transform_points,
)

__all__ = [
    "remap_backward",
    "scale_intrinsics",
    "resize_intrinsics",
    "pixel_grid",
    "backproject",
    "project",
    "disp_to_depth",
    "depth_to_disp",
    "compose",
    "invert",
    "transform_points",
    "rotation_angle_deg",
    "pose_error",
    "exp_so3",
    "log_so3",
    "from_rt",
    "rigid_flow",
    "warp_backward",
    "bilinear_sample",
    "fb_consistency",
    "inside_image",
]

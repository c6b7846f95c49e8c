"""Evaluation metrics (numpy only): flow, depth, segmentation, pose, odometry.

Each accumulator has ``.add(...)`` per image and ``.result() -> dict`` with
exactly the keys of docs/DESIGN.md §6; see each module for its protocol.
``effiscene.metrics.scoring`` scores a prediction folder against a dataset.
"""

from effiscene.metrics.depth import DepthAccumulator, depth_errors
from effiscene.metrics.flow import FlowAccumulator, flow_epe, flow_outliers, interpolate_background
from effiscene.metrics.odometry import ate_5frame, snippet_ate
from effiscene.metrics.pose import PoseAccumulator, relative_pose_error, rotation_angle_deg
from effiscene.metrics.seg import SegAccumulator, seg_scores

__all__ = [
    "FlowAccumulator",
    "DepthAccumulator",
    "SegAccumulator",
    "PoseAccumulator",
    "ate_5frame",
    "snippet_ate",
    "flow_epe",
    "flow_outliers",
    "interpolate_background",
    "depth_errors",
    "seg_scores",
    "relative_pose_error",
    "rotation_angle_deg",
]

"""effiscene.nn — the torch networks.

- :class:`FlowCNN` (RAFT-style, :mod:`.flow_raft`, :class:`RAFTConfig` presets
  ``small`` / ``full``), :class:`PWCFlowCNN` (:mod:`.flow_pwc`) and
  :class:`FastFlowCNN` (CPU-shaped, :mod:`.flow_fast`), all with
  ``size_divisor``, ``forward(image1, image2) -> (B, 2, H, W)`` and
  ``forward_train(image1, image2, iters=None) -> list[Tensor]``;
- :class:`DepthCNN` (:mod:`.depth_pwc`) and :class:`VolumeDepthCNN`
  (:mod:`.depth_volume`): ``forward(left, right) -> (B, 1, H, W)``,
  ``forward_both(left, right) -> (disp_left, disp_right)``;
- :class:`RfMLayer` / :class:`BoundaryNet` (:mod:`.rfm`);
- :class:`PoseNet` and :func:`pose_vec_to_mat` (:mod:`.posenet`);
- constructors by name in :mod:`.factory`; padding helpers ``pad_to`` /
  ``unpad`` in :mod:`.common`.

Inputs are RGB float32 in [0, 1], ``(B, 3, H, W)``; every network normalises
inside (so normalisation is inside the ONNX graph).
"""

from .common import count_parameters, pad_to, unpad
from .depth_pwc import DepthCNN, DepthConfig
from .depth_volume import VolumeDepthCNN, VolumeDepthConfig
from .factory import build_depth_net, build_flow_net, build_pose_net, build_rfm, flow_config
from .flow_fast import FastFlowCNN, FastFlowConfig
from .flow_pwc import PWCConfig, PWCFlowCNN
from .flow_raft import FlowCNN, RAFTConfig
from .posenet import PoseNet, pose_vec_to_mat
from .rfm import BoundaryNet, RfMLayer

__all__ = [
    "FlowCNN",
    "RAFTConfig",
    "PWCFlowCNN",
    "PWCConfig",
    "FastFlowCNN",
    "FastFlowConfig",
    "DepthCNN",
    "DepthConfig",
    "VolumeDepthCNN",
    "VolumeDepthConfig",
    "RfMLayer",
    "BoundaryNet",
    "PoseNet",
    "pose_vec_to_mat",
    "build_flow_net",
    "build_depth_net",
    "build_pose_net",
    "build_rfm",
    "flow_config",
    "pad_to",
    "unpad",
    "count_parameters",
]

"""Constructors by name, used by the trainer, the exporter and the benchmarks.

- ``build_flow_net(kind="raft"|"pwc"|"fast", preset="small"|"full", **kw) -> FlowNetBase``
  (``kw`` overrides fields of :class:`~effiscene.nn.flow_raft.RAFTConfig` /
  :class:`~effiscene.nn.flow_pwc.PWCConfig` /
  :class:`~effiscene.nn.flow_fast.FastFlowConfig`, e.g. ``iters=6``).
- ``build_depth_net(preset="small"|"full", kind="pwc"|"volume", **kw)`` → :class:`DepthCNN`
  (PWC-style, the first two rounds') or :class:`VolumeDepthCNN` (cost volume + soft-argmin)
- ``build_pose_net(**kw) -> PoseNet``
- ``build_rfm(alpha=ALPHA, **kw) -> RfMLayer`` (α from :mod:`effiscene.rfm.constants`)
- ``flow_config(kind, preset, **kw)`` returns the config dataclass alone.
"""

from __future__ import annotations

from torch import nn

from effiscene.rfm.constants import ALPHA

__all__ = ["build_flow_net", "build_depth_net", "build_pose_net", "build_rfm", "flow_config"]


def flow_config(kind: str = "raft", preset: str = "small", **kw):
    """The config dataclass of a FlowCNN ``kind`` at ``preset``, with ``kw`` overrides."""
    if kind == "raft":
        from .flow_raft import PRESETS
    elif kind == "pwc":
        from .flow_pwc import PRESETS
    elif kind == "fast":
        from .flow_fast import PRESETS
    else:
        raise ValueError(f"unknown flow network kind {kind!r}; expected 'raft', 'pwc' or 'fast'")
    if preset not in PRESETS:
        raise ValueError(f"unknown {kind} preset {preset!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[preset](**kw)


def build_flow_net(kind: str = "raft", preset: str = "small", **kw) -> nn.Module:
    """A FlowCNN: ``kind="raft"`` → :class:`FlowCNN`, ``"pwc"`` → :class:`PWCFlowCNN`,
    ``"fast"`` → :class:`~effiscene.nn.flow_fast.FastFlowCNN`."""
    cfg = flow_config(kind, preset, **kw)
    if kind == "raft":
        from .flow_raft import FlowCNN

        return FlowCNN(cfg)
    if kind == "fast":
        from .flow_fast import FastFlowCNN

        return FastFlowCNN(cfg)
    from .flow_pwc import PWCFlowCNN

    return PWCFlowCNN(cfg)


def build_depth_net(preset: str = "small", kind: str = "pwc", **kw) -> nn.Module:
    """A depth network of ``kind`` at ``preset`` with config overrides ``kw``.

    ``"pwc"``: :class:`~effiscene.nn.depth_pwc.DepthCNN`; ``"volume"``:
    :class:`~effiscene.nn.depth_volume.VolumeDepthCNN`.
    """
    if kind == "pwc":
        from .depth_pwc import PRESETS, DepthCNN as cls
    elif kind == "volume":
        from .depth_volume import VOLUME_PRESETS as PRESETS, VolumeDepthCNN as cls
    else:
        raise ValueError(f"unknown depth network kind {kind!r}; expected 'pwc' or 'volume'")
    if preset not in PRESETS:
        raise ValueError(f"unknown depth preset {preset!r}; expected one of {sorted(PRESETS)}")
    return cls(PRESETS[preset](**kw))


def build_pose_net(**kw) -> nn.Module:
    """A :class:`~effiscene.nn.posenet.PoseNet` (the −dnn variant)."""
    from .posenet import PoseNet

    return PoseNet(**kw)


def build_rfm(alpha: float = ALPHA, **kw) -> nn.Module:
    """An :class:`~effiscene.nn.rfm.RfMLayer`."""
    from .rfm import RfMLayer

    return RfMLayer(alpha=alpha, **kw)

"""Training checkpoints: networks, optimiser, scheduler, step, config, RNG states.

A checkpoint is one ``torch.save`` dict (written atomically: temp + rename)::

    {"format": "effiscene-train", "version": 1,
     "stage": 1, "step": 1234, "elapsed_s": 56.7,
     "config": TrainConfig.to_dict(),            # the whole run config
     "nets": {"flow":  {"kind": "raft", "preset": "small", "config": {...}, "state_dict": {...}},
              "depth": {"preset": "small", "config": {...}, "state_dict": {...}},
              "rfm":   {"alpha": α, "state_dict": {...}},
              "pose":  {"state_dict": {...}}},    # only in the −dnn variant
     "optimizer": ..., "scheduler": ...,
     "rng": {"torch", "cuda", "numpy", "python"}}

``nets[name]["state_dict"]`` loads into the network built from the same
``config["model"]`` (:func:`effiscene.train.stages.build_nets`).
:func:`load_nets_and_config` does both: it is the one way to build networks from a
checkpoint (validation, export, the benchmarks, the checkpoint tools of
:mod:`effiscene.train.ckpt_tools`). An exported ``weights.pt`` is such a
checkpoint without optimiser, scheduler and RNG states (:func:`slim_checkpoint`).
"""

from __future__ import annotations

import dataclasses
import io
import random
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from effiscene.errors import ModelError
from effiscene.io.atomic import atomic_write_bytes, check_file

__all__ = [
    "CKPT_FORMAT",
    "CKPT_VERSION",
    "capture_rng",
    "restore_rng",
    "net_record",
    "save_checkpoint",
    "write_checkpoint",
    "slim_checkpoint",
    "load_checkpoint",
    "load_nets",
    "load_nets_and_config",
    "init_from_checkpoint",
]

CKPT_FORMAT = "effiscene-train"
CKPT_VERSION = 1


def capture_rng() -> dict[str, Any]:
    """States of torch (CPU and CUDA), numpy's global and Python's ``random``."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng` (missing parts are skipped)."""
    if state.get("torch") is not None:
        torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if state.get("numpy") is not None:
        np.random.set_state(state["numpy"])
    if state.get("python") is not None:
        random.setstate(state["python"])


def _cfg_dict(net: nn.Module) -> dict | None:
    cfg = getattr(net, "config", None)
    if cfg is None:
        return None
    if hasattr(cfg, "to_dict"):
        return cfg.to_dict()
    try:
        import dataclasses

        return dataclasses.asdict(cfg)
    except TypeError:
        return None


def net_record(name: str, net: nn.Module, model_cfg: Any) -> dict[str, Any]:
    """The ``nets[name]`` entry: construction info + CPU ``state_dict``."""
    rec: dict[str, Any] = {"state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()}, "config": _cfg_dict(net)}
    if name == "flow":
        rec.update(kind=model_cfg.flow_kind, preset=model_cfg.flow_preset, iters=model_cfg.flow_iters)
    elif name == "depth":
        rec.update(kind=getattr(model_cfg, "depth_kind", "pwc"), preset=model_cfg.depth_preset)
    elif name == "rfm":
        rec.update(alpha=float(model_cfg.rfm_alpha))
    return rec


def save_checkpoint(
    path: str | PathLike[str],
    *,
    nets: dict[str, nn.Module],
    config: Any,
    step: int,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    elapsed_s: float = 0.0,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint (format in the module docstring) atomically; returns the path."""
    obj = {
        "format": CKPT_FORMAT,
        "version": CKPT_VERSION,
        "stage": int(config.stage),
        "step": int(step),
        "elapsed_s": float(elapsed_s),
        "config": config.to_dict(),
        "nets": {name: net_record(name, net, config.model) for name, net in nets.items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "rng": capture_rng(),
    }
    if extra:
        obj.update(extra)
    return write_checkpoint(obj, path)


def write_checkpoint(obj: dict[str, Any], path: str | PathLike[str]) -> Path:
    """``torch.save`` a checkpoint dict to ``path`` atomically (temp + rename); returns the path."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(Path(path), buf.getvalue())


def slim_checkpoint(ckpt: dict[str, Any]) -> dict[str, Any]:
    """A shallow copy of ``ckpt`` without optimiser, scheduler and RNG states (for ``--init`` and export)."""
    slim = {k: v for k, v in ckpt.items() if k not in ("optimizer", "scheduler", "rng")}
    slim["nets"] = dict(ckpt.get("nets") or {})
    slim["config"] = dict(ckpt.get("config") or {})
    return slim


def load_checkpoint(path: str | PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint; ``ModelError`` when it is not an effiscene training checkpoint."""
    p = check_file(path)
    try:
        obj = torch.load(p, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ModelError(p, f"not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict) or obj.get("format") != CKPT_FORMAT:
        raise ModelError(p, f"not an effiscene training checkpoint (expected format {CKPT_FORMAT!r})")
    if int(obj.get("version", 0)) > CKPT_VERSION:
        raise ModelError(p, f"checkpoint version {obj.get('version')} is newer than this effiscene ({CKPT_VERSION})")
    return obj


def load_nets_and_config(
    ckpt: dict[str, Any] | str | PathLike[str],
    *,
    flow_iters: int | None = None,
    require: tuple[str, ...] = ("flow", "depth", "rfm"),
) -> tuple[Any, dict[str, nn.Module]]:
    """The run config and the networks a checkpoint records, weights loaded (eval mode).

    The networks are built from the saved ``config["model"]`` (flat keys, older
    checkpoints lacking newer keys get their defaults). ``flow_iters`` overrides
    the RAFT or fast FlowCNN's refinement count (the weights are shared by all
    iterations; the returned config records it). PoseNet weights in the
    checkpoint build the −dnn variant's network (the config keeps its recorded
    ``model.pose``). Only the networks the checkpoint holds
    are returned; ``ModelError`` names the file when one of ``require`` is
    missing or the weights do not fit the configured networks.
    """
    from effiscene.train.config import config_from_dict
    from effiscene.train.stages import build_nets

    source = "checkpoint" if isinstance(ckpt, dict) else str(ckpt)
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    recorded = dict(ckpt.get("nets") or {})
    missing = [n for n in require if n not in recorded]
    if missing:
        raise ModelError(source, f"checkpoint holds no weights for {', '.join(missing)} (has {sorted(recorded)})")
    cfg = config_from_dict(dict(ckpt.get("config") or {}))
    if flow_iters is not None:
        if int(flow_iters) < 1:
            raise ValueError(f"flow_iters must be >= 1, got {flow_iters}")
        if cfg.model.flow_kind not in ("raft", "fast"):
            raise ModelError(
                source, f"--flow-iters applies to the RAFT and fast FlowCNNs, this one is {cfg.model.flow_kind!r}"
            )
        cfg.model.flow_iters = int(flow_iters)
    # PoseNet weights present: build the network that takes them; the returned config keeps
    # the recorded model.pose (a PnP pipeline may carry a PoseNet for its -dnn variant)
    build = dataclasses.replace(cfg.model, pose="posenet") if "pose" in recorded else cfg.model
    nets = {k: v for k, v in build_nets(build).items() if k in recorded}
    init_from_checkpoint(nets, ckpt, source=source)
    return cfg, {k: v.eval() for k, v in nets.items()}


def load_nets(ckpt: dict[str, Any] | str | PathLike[str], **kw: Any) -> dict[str, nn.Module]:
    """The networks of :func:`load_nets_and_config` alone."""
    return load_nets_and_config(ckpt, **kw)[1]


def init_from_checkpoint(
    nets: dict[str, nn.Module], ckpt: dict[str, Any], source: str = "checkpoint", partial: bool = False
) -> list[str]:
    """Load the weights of every network present in ``ckpt`` into ``nets`` (``--init``).

    Networks the checkpoint lacks keep their fresh weights (e.g. RfM when
    starting stage 2 from a stage-1 run that did not save it). A shape or
    key mismatch (another kind or preset) raises ``ModelError`` naming it,
    unless ``partial`` (config ``init_partial``, for a grown architecture such
    as DepthCNN with one more output level): then every tensor whose name and
    shape match is loaded, the rest keep their fresh weights, and at least
    half of each network's tensors must match. Returns the names loaded.
    """
    loaded = []
    for name, net in nets.items():
        rec = ckpt.get("nets", {}).get(name)
        if rec is None:
            continue
        if partial:
            own = net.state_dict()
            take = {k: v for k, v in rec["state_dict"].items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
            if len(take) < len(own) / 2:
                raise ModelError(source, f"the {name} network shares only {len(take)} of {len(own)} tensors with this config")
            own.update(take)
            net.load_state_dict(own)
            loaded.append(name)
            continue
        try:
            net.load_state_dict(rec["state_dict"])
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0]
            raise ModelError(source, f"the {name} network does not match this config ({first})") from None
        loaded.append(name)
    return loaded

"""Training checkpoints: networks, optimiser, scheduler, step, config, RNG states.

A checkpoint is one ``torch.save`` dict (written atomically: temp + rename)::

    {"format": "effiscene-train", "version": 1,
     "stage": 1, "step": 1234, "elapsed_s": 56.7,
     "config": TrainConfig.to_dict(),            # the whole run config
     "nets": {"flow":  {"kind": "raft", "preset": "small", "config": {...}, "state_dict": {...}},
              "depth": {"preset": "small", "config": {...}, "state_dict": {...}},
              "rfm":   {"alpha": 20.0, "state_dict": {...}},
              "pose":  {"state_dict": {...}}},    # only in the −dnn variant
     "optimizer": ..., "scheduler": ...,
     "rng": {"torch", "cuda", "numpy", "python"}}

``nets[name]["state_dict"]`` loads into the network built from the same
``config["model"]`` (:func:`effiscene.train.stages.build_nets`);
:func:`load_nets` does both, for the exporter and for ``--init``.
"""

from __future__ import annotations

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
    "load_checkpoint",
    "load_nets",
    "init_from_checkpoint",
    "average_state_dicts",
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
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(Path(path), buf.getvalue())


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


def load_nets(ckpt: dict[str, Any] | str | PathLike[str]) -> dict[str, nn.Module]:
    """Build the networks recorded in a checkpoint and load their weights (eval mode)."""
    from effiscene.train.config import config_from_dict
    from effiscene.train.stages import build_nets

    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt)
    cfg = config_from_dict(ckpt["config"])
    nets = build_nets(cfg.model)
    for name, net in nets.items():
        rec = ckpt["nets"].get(name)
        if rec is not None:
            net.load_state_dict(rec["state_dict"])
        net.eval()
    return nets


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


#: Model-config keys that belong to each network (copied with it by :func:`merge_checkpoints`).
NET_CONFIG_KEYS = {
    "flow": ("flow_kind", "flow_preset", "flow_iters", "flow_upsample", "flow_mask_dim"),
    "depth": ("depth_kind", "depth_preset", "depth_max_disp", "depth_out_level", "depth_pyramid", "depth_coarse_disp", "depth_update", "depth_corr"),
    "rfm": ("rfm_alpha", "rfm_evidence_tau", "rfm_evidence_delta"),
    "pose": ("pose",),
}


def average_state_dicts(sds: list[dict[str, torch.Tensor]], *, name: str = "network") -> dict[str, torch.Tensor]:
    """Mean of one network's state dicts (weight averaging over checkpoints).

    Floating-point tensors (weights, biases, BatchNorm running statistics) are
    averaged in float64 and cast back; integer tensors (BatchNorm's batch counter)
    keep the last dict's value. Raises :class:`ModelError` if the dicts hold
    different architectures (keys or shapes).
    """
    if not sds:
        raise ModelError(None, f"{name}: no state dicts to average")
    last = sds[-1]
    if any(sd.keys() != last.keys() or any(sd[k].shape != last[k].shape for k in sd) for sd in sds):
        raise ModelError(None, f"{name}: the checkpoints hold different architectures")
    return {
        k: (sum(sd[k].double() for sd in sds) / len(sds)).to(v.dtype) if v.is_floating_point() else v
        for k, v in last.items()
    }


def merge_checkpoints(
    base: str | PathLike[str], take: dict[str, str | PathLike[str]], out: str | PathLike[str]
) -> Path:
    """Write ``out``: checkpoint ``base`` with some networks taken from others (atomically).

    ``take`` maps a network name (``"flow"``, ``"depth"``, ``"rfm"``, ``"pose"``) to the
    checkpoint it comes from; its weights and its model-config keys
    (:data:`NET_CONFIG_KEYS`) replace the base's. Optimiser, scheduler and RNG states
    are dropped (the result is meant for ``--init``). E.g. the second round's flow from
    one run and its DepthCNN from a depth-only run. The result loads with
    :func:`load_nets` (checked before writing).
    """
    ckpt = load_checkpoint(base)
    merged = {k: v for k, v in ckpt.items() if k not in ("optimizer", "scheduler", "rng")}
    merged["nets"] = dict(ckpt["nets"])
    merged["config"] = dict(ckpt["config"])
    merged["config"]["model"] = dict(ckpt["config"].get("model", {}))
    merged["merged_from"] = {"base": str(base), **{k: str(v) for k, v in take.items()}}
    for name, src in take.items():
        if name not in NET_CONFIG_KEYS:
            raise ValueError(f"unknown network {name!r}; expected one of {sorted(NET_CONFIG_KEYS)}")
        other = load_checkpoint(src)
        rec = other.get("nets", {}).get(name)
        if rec is None:
            raise ModelError(src, f"holds no {name} network")
        merged["nets"][name] = rec
        om = other.get("config", {}).get("model", {})
        for key in NET_CONFIG_KEYS[name]:
            if key in om:
                merged["config"]["model"][key] = om[key]
    load_nets(merged)  # refuse a merge whose networks do not fit the merged config
    buf = io.BytesIO()
    torch.save(merged, buf)
    return atomic_write_bytes(Path(out), buf.getvalue())

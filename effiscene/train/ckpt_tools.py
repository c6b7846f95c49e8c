"""Checkpoint tools: average one network over checkpoints, merge networks, fork a run, widen a FlowCNN.

The recipe of the shipped weights (``configs/ship/train.sh``) needs three
operations the trainer does not do, run as ``effiscene ckpt average|merge|fork``:

- :func:`average_checkpoints`: one network's weights averaged over several
  checkpoints of a run (Polyak / SWA-style: the shipped FlowCNN is the mean of
  six; models/README.md gives why);
- :func:`merge_checkpoints`: one checkpoint with some networks (and their
  model-config keys that shape them, :data:`~effiscene.train.config.NET_BUILDER_KEYS`) taken
  from others, e.g. a FlowCNN from one run and a DepthCNN from a depth-only run;
- :func:`fork_run`: a copy of a run folder with some saved config keys changed,
  to ``--resume`` it with its optimiser state (``--resume`` refuses a changed
  config, ``--init`` starts a fresh optimiser state);
- :func:`widen_checkpoint`: a checkpoint whose fast FlowCNN is a wider preset
  initialised to compute exactly what the trained narrower one computes
  (:func:`effiscene.nn.flow_fast.widen_state_dict`), to go on training with ``--init``.

Averages, merges and widenings drop optimiser, scheduler and RNG states (they are meant
for ``--init``) and are checked to load (:func:`~effiscene.train.checkpoint.load_nets`)
before anything is written; every file is written atomically.
"""

from __future__ import annotations

import shutil
import tomllib
from os import PathLike
from pathlib import Path
from typing import Any

import torch

from effiscene.errors import InputError, ModelError
from effiscene.io.atomic import atomic_write_text
from effiscene.train.checkpoint import load_checkpoint, load_nets, slim_checkpoint, write_checkpoint
from effiscene.train.config import NET_BUILDER_KEYS, NET_CONFIG_KEYS, config_from_dict, config_to_toml

__all__ = ["average_state_dicts", "average_checkpoints", "merge_checkpoints", "fork_run", "widen_checkpoint",
           "parse_assignment"]

PathArg = str | PathLike[str]


def average_state_dicts(sds: list[dict[str, torch.Tensor]], *, name: str = "network") -> dict[str, torch.Tensor]:
    """Mean of one network's state dicts.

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


def _check_net(name: str) -> None:
    if name not in NET_CONFIG_KEYS:
        raise InputError(name, f"unknown network; expected one of {', '.join(NET_CONFIG_KEYS)}")


def average_checkpoints(out: PathArg, net: str, paths: list[PathArg]) -> Path:
    """Write ``out``: the last of ``paths`` with network ``net`` averaged over all of them.

    The other networks are the last checkpoint's; ``averaged_from`` records the
    sources and their steps.
    """
    _check_net(net)
    if len(paths) < 2:
        raise InputError(None, f"averaging needs at least 2 checkpoints, got {len(paths)}")
    cks = [load_checkpoint(p) for p in paths]
    for p, c in zip(paths, cks):
        if net not in (c.get("nets") or {}):
            raise ModelError(p, f"holds no {net} network")
    avg = average_state_dicts([c["nets"][net]["state_dict"] for c in cks], name=net)
    res = slim_checkpoint(cks[-1])
    res["nets"][net] = dict(cks[-1]["nets"][net], state_dict=avg)
    res["averaged_from"] = {"net": net, "checkpoints": [str(p) for p in paths], "steps": [int(c["step"]) for c in cks]}
    load_nets(res)  # refuse a result that does not load
    return write_checkpoint(res, out)


def merge_checkpoints(base: PathArg, take: dict[str, PathArg], out: PathArg) -> Path:
    """Write ``out``: checkpoint ``base`` with some networks taken from others.

    ``take`` maps a network name (``"flow"``, ``"depth"``, ``"rfm"``, ``"pose"``) to
    the checkpoint it comes from; its weights and the model-config keys that shape it
    (:data:`NET_BUILDER_KEYS`) replace the base's. How the pipeline uses it stays the
    base's: a PoseNet merged into a PnP checkpoint rides along for the −dnn variant while
    ``model.pose`` stays ``"pnp"``.
    """
    for name in take:
        _check_net(name)
    merged = slim_checkpoint(load_checkpoint(base))
    merged["config"]["model"] = dict(merged["config"].get("model", {}))
    merged["merged_from"] = {"base": str(base), **{k: str(v) for k, v in take.items()}}
    for name, src in take.items():
        other = load_checkpoint(src)
        rec = (other.get("nets") or {}).get(name)
        if rec is None:
            raise ModelError(src, f"holds no {name} network")
        merged["nets"][name] = rec
        om = other.get("config", {}).get("model", {})
        for key in NET_BUILDER_KEYS[name]:
            if key in om:
                merged["config"]["model"][key] = om[key]
    load_nets(merged)  # refuse a merge whose networks do not fit the merged config
    return write_checkpoint(merged, out)


def parse_assignment(text: str) -> tuple[list[str], Any]:
    """``"loss.lambda_d=0"`` → ``(["loss", "lambda_d"], 0)``; the value is read as a TOML value."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise InputError(text, "expected KEY=VALUE, e.g. loss.lambda_d=0")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        raise InputError(text, f"{value!r} is not a TOML value (strings need quotes: \"text\")") from None
    return key.strip().split("."), parsed


def fork_run(src: PathArg, dst: PathArg, changes: list[str]) -> Path:
    """Copy run folder ``src`` to ``dst`` with the saved config keys ``changes`` set.

    ``changes`` are ``KEY=VALUE`` texts (dotted keys of the saved config, TOML
    values; keys the code gained after the run began are accepted at their defaults).
    The copy keeps the networks, optimiser and scheduler states, the step and the logs (``log.jsonl``, ``val.jsonl``); its ``config.toml`` and
    ``last.ckpt`` carry the new config (validated), and ``forked_from`` records
    the source. An existing ``dst`` is refused; nothing is left behind on error.
    Returns ``dst / "last.ckpt"``.
    """
    src, dst = Path(src), Path(dst)
    if dst.exists():
        raise InputError(dst, "exists; refusing to overwrite a run")
    if not changes:
        raise InputError(None, "no KEY=VALUE to change")
    ckpt = load_checkpoint(src / "last.ckpt")
    # the saved config with today's defaults filled in: keys added since the run began can be set
    cfg_dict = config_from_dict(dict(ckpt["config"])).to_dict()
    for text in changes:
        path, value = parse_assignment(text)
        node = cfg_dict
        for part in path[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
            if not isinstance(node, dict):
                raise InputError(text, "not a key of the saved config")
        if path[-1] not in node:
            raise InputError(text, "not a key of the saved config")
        node[path[-1]] = value
    cfg = config_from_dict(cfg_dict)  # the edited config must still be valid
    ckpt["config"] = cfg.to_dict()
    ckpt["forked_from"] = {"run": str(src), "step": int(ckpt["step"]), "changed": list(changes)}
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for name in ("log.jsonl", "val.jsonl"):
            if (src / name).is_file():
                shutil.copy2(src / name, tmp / name)
        atomic_write_text(tmp / "config.toml", config_to_toml(cfg))
        write_checkpoint(ckpt, tmp / "last.ckpt")
        tmp.rename(dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dst / "last.ckpt"


def widen_checkpoint(src: PathArg, out: PathArg, preset: str) -> Path:
    """Write ``out``: checkpoint ``src`` with its fast FlowCNN grown to ``preset`` (``model.flow_preset``).

    The wider network starts from the narrower one's function (the new channels
    are not read yet; :func:`~effiscene.nn.flow_fast.widen_state_dict`); the other
    networks are ``src``'s. ``widened_from`` records the source and its step.
    Refused (``InputError``) for another FlowCNN kind, a preset the config
    does not allow, or one that does not widen ``src``'s network.
    """
    from dataclasses import replace

    from effiscene.nn.flow_fast import widen_state_dict
    from effiscene.train.stages import build_nets

    ckpt = slim_checkpoint(load_checkpoint(src))
    cfg = config_from_dict(dict(ckpt["config"]))
    if cfg.model.flow_kind != "fast":
        raise InputError(src, f"widening is for the fast FlowCNN, this one is {cfg.model.flow_kind!r}")
    if "flow" not in (ckpt.get("nets") or {}):
        raise ModelError(src, "holds no flow network")
    if preset == cfg.model.flow_preset:
        raise InputError(preset, f"is already {src}'s FlowCNN preset")
    cfg.model = replace(cfg.model, flow_preset=preset)
    cfg = config_from_dict(cfg.to_dict())  # validated: the preset must exist for this kind
    net = build_nets(cfg.model)["flow"]
    try:
        sd = widen_state_dict(ckpt["nets"]["flow"]["state_dict"], net)
    except ValueError as exc:
        raise InputError(preset, f"does not widen {src}'s FlowCNN: {exc}") from None
    ckpt["config"] = cfg.to_dict()
    ckpt["nets"]["flow"] = dict(ckpt["nets"]["flow"], state_dict=sd)
    ckpt["widened_from"] = {"checkpoint": str(src), "step": int(ckpt["step"]), "preset": preset}
    load_nets(ckpt)  # refuse a result that does not load
    return write_checkpoint(ckpt, out)

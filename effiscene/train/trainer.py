"""The training loop: data, optimiser, logging, validation, checkpoints, resume, DDP.

:func:`train` runs one stage (see :mod:`effiscene.train.stages`) for
``config.steps`` optimiser steps in total and writes into ``out_dir``:

- ``config.toml`` — the complete configuration of the run;
- ``log.jsonl`` — one JSON object per logged step: ``step`` (steps done),
  ``loss``, every loss term (``L_f``, ``L_s``, ``L_d``, …, and parts such as
  ``L_d_photo``), ``lr``, ``seconds`` (training time so far, resumes
  included) and ``steps_per_s`` (since the previous log line); values are
  averaged over the DDP ranks;
- ``val.jsonl`` — one object per validation (``step`` + :func:`validate`'s dict);
- ``last.ckpt`` (every ``ckpt_every`` steps and at the end) and
  ``step_NNNNNNN.ckpt`` (every ``ckpt_every``);
- ``summary.json`` — final step, loss, world size, per-rank checksums of the
  parameters (``param_checksums``) and of the whole state after rank 0's
  buffers are broadcast (``state_checksums``), whether they agree
  (``in_sync``), per-rank first batch indices.

Determinism and resume: the networks are initialised from ``config.seed``;
the data order is a ``DistributedSampler`` shuffle seeded by
``seed + epoch``; augmentation is drawn from ``(seed, epoch, index)``; PnP is
seeded. A resumed run (``resume=True``) reloads ``last.ckpt`` (networks,
optimiser, scheduler, step, RNG states, elapsed time), drops log lines past
that step and continues the same data order from the same position, so the
loss curve continues as if uninterrupted.

DDP: launched by torchrun the same function trains on every rank
(:mod:`effiscene.train.distributed`); only rank 0 writes files and calls the
callbacks.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from effiscene.errors import InputError, ModelError
from effiscene.io.atomic import atomic_write_text
from effiscene.train.checkpoint import init_from_checkpoint, load_checkpoint, restore_rng, save_checkpoint
from effiscene.train.config import TrainConfig, config_from_dict, dump_config
from effiscene.train.dataset import EpochSampler, PairDataset, open_dataset, split_indices
from effiscene.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    broadcast_buffers,
    cleanup,
    gather_objects,
    init_distributed,
    param_checksum,
    wrap_ddp,
)
from effiscene.train.stages import StageModel, build_nets
from effiscene.train.validate import validate

__all__ = ["TrainResult", "train", "check_train_size", "make_optimizer", "make_scheduler", "read_log"]

StepCallback = Callable[[int, int, "dict[str, float] | None"], None]


@dataclass
class TrainResult:
    """What :func:`train` returns (on every rank; files only on rank 0)."""

    out_dir: Path
    step: int
    last: dict[str, float] = field(default_factory=dict)
    val: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: Path | None = None
    world_size: int = 1
    rank: int = 0
    seconds: float = 0.0


def make_optimizer(model: StageModel, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable networks (one parameter group per network)."""
    groups = []
    for name, net in model.nets().items():
        params = [p for p in net.parameters() if p.requires_grad]
        if params:
            groups.append({"params": params, "name": name})
    if not groups:
        raise ModelError(None, f"stage {cfg.stage} has no trainable parameters")
    o = cfg.optim
    return torch.optim.AdamW(groups, lr=o.lr, betas=(o.beta1, o.beta2), weight_decay=o.weight_decay)


def make_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LRScheduler:
    """lr × ``lr_decay`` every ``lr_step`` batches (paper: halved every 50 k).

    With ``optim.warmup`` = N > 0 the factor is also × (s + 1) / N for the
    first N batches s (a :class:`~torch.optim.lr_scheduler.LambdaLR`; without
    it the plain ``StepLR`` that older checkpoints saved).
    """
    o = cfg.optim
    if o.warmup <= 0:
        return torch.optim.lr_scheduler.StepLR(opt, step_size=o.lr_step, gamma=o.lr_decay)
    n, step, decay = o.warmup, o.lr_step, o.lr_decay
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / n) * decay ** (s // step))


def read_log(path: str | PathLike[str]) -> list[dict[str, Any]]:
    """The objects of a ``log.jsonl`` (or ``val.jsonl``)."""
    p = Path(path)
    if not p.is_file():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def _truncate_log(path: Path, step: int) -> None:
    """Drop lines past ``step`` (left by a run interrupted after its last checkpoint)."""
    if not path.is_file():
        return
    rows = read_log(path)
    keep = [r for r in rows if int(r.get("step", 0)) <= step]
    if len(keep) != len(rows):
        atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in keep))


def _append(path: Path, obj: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(obj) + "\n")


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    random.seed(seed)


def _scalars(out: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.dim() == 0}


def train(
    config: TrainConfig,
    out_dir: str | PathLike[str],
    *,
    resume: bool = False,
    on_step: StepCallback | None = None,
    on_val: Callable[[dict[str, Any]], None] | None = None,
    dist_info: DistInfo | None = None,
    progress: Any = None,
) -> TrainResult:
    """Train ``config.stage`` into ``out_dir`` (module docstring); returns a :class:`TrainResult`.

    Args:
        config: the run's configuration (``data.root`` must be set).
        out_dir: output folder (created).
        resume: continue from ``out_dir/last.ckpt`` up to ``config.steps``.
        on_step: rank-0 callback ``(step, total, logged values or None)`` after every step.
        on_val: rank-0 callback with each validation result.
        dist_info: an already initialised :class:`DistInfo` (default: from the environment).
        progress: where building a teacher cache (``data.teacher_cache``) reports
            (:mod:`effiscene.progress`).
    """
    config.validate()
    if not config.data.root:
        raise InputError("--data", "no dataset folder given")
    out = Path(out_dir)
    info = dist_info or init_distributed(config.device)
    try:
        return _train(config, out, resume, on_step, on_val, info, progress)
    finally:
        if dist_info is None:
            cleanup(info)


def check_train_size(config: TrainConfig) -> None:
    """Refuse a ``data.size`` the configured networks cannot take, before anything is prepared.

    Every network's ``size_divisor`` must divide both sides (the trainer feeds the
    networks crops of exactly this size, unpadded); the error names the multiple and
    the nearest larger size that works.
    """
    from math import lcm

    nets = build_nets(config.model)
    divisors = {name: int(getattr(net, "size_divisor", 1)) for name, net in nets.items()}
    div = lcm(*divisors.values())
    H, W = (int(v) for v in config.data.size)
    if H % div or W % div:
        up = lambda v: -(-v // div) * div  # noqa: E731
        parts = ", ".join(f"{k} {v}" for k, v in divisors.items() if v > 1)
        raise InputError(
            "--size", f"{H}x{W}: both sides must be multiples of {div} ({parts}); try {up(H)}x{up(W)}"
        )


def _train(config, out: Path, resume: bool, on_step, on_val, info: DistInfo, teacher_progress: Any = None) -> TrainResult:
    check_train_size(config)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    device = info.device
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
    log_path, val_path, last_path = out / "log.jsonl", out / "val.jsonl", out / "last.ckpt"

    ckpt = None
    if resume:
        if not last_path.is_file():
            raise InputError(last_path, "no checkpoint to resume from")
        ckpt = load_checkpoint(last_path)
        saved = ckpt["config"]
        # through the config class, so model keys added since the checkpoint was written
        # compare at their defaults (a round-2 checkpoint has no model.depth_kind)
        saved_model = config_from_dict(saved).to_dict()["model"]
        if int(saved["stage"]) != config.stage or saved_model != config.to_dict()["model"]:
            raise ModelError(last_path, "was written by a run with another stage or model config; resume with the same config")

    _seed_all(config.seed)
    nets = build_nets(config.model)
    if config.init and ckpt is None:
        init_from_checkpoint(nets, load_checkpoint(config.init), source=config.init, partial=bool(config.init_partial))
    model = StageModel(config, nets).to(device)
    opt = make_optimizer(model, config)
    sched = make_scheduler(opt, config)
    start_step, elapsed0 = 0, 0.0
    if ckpt is not None:
        init_from_checkpoint(model.nets(), ckpt, source=str(last_path))
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        start_step, elapsed0 = int(ckpt["step"]), float(ckpt.get("elapsed_s", 0.0))
        restore_rng(ckpt["rng"])
    ddp = wrap_ddp(model, info)

    base = open_dataset(config.data.root, config.data.format, load_gt=False)
    train_idx, val_idx = split_indices(len(base), config.data.val_count)
    teacher = None
    if config.loss.lambda_t > 0 and config.data.teacher_cache:
        from effiscene.train.teacher import crop_canvas, ensure_teacher_cache

        canvas = crop_canvas(config.data.teacher_size or config.data.size, config.data.crop_scale)
        args = (config.data.teacher_cache, config.loss.teacher, base, train_idx, canvas, config.data.root)
        if info.is_main:  # built once, by the main process; the others open it after the barrier
            teacher = ensure_teacher_cache(*args, progress=teacher_progress)
        barrier(info)
        teacher = teacher or ensure_teacher_cache(*args)
    poses = None
    if config.loss.lambda_p > 0:
        from effiscene.train.teacher import ensure_pose_targets

        args = (config.data.pose_targets, config.loss.pose_teacher, base, train_idx, config.data.root)
        if info.is_main:
            poses = ensure_pose_targets(*args, threads=config.threads or None, progress=teacher_progress)
        barrier(info)
        poses = poses or ensure_pose_targets(*args)
        pose_net = model.nets()["pose"]
        if ckpt is None and not pose_net.has_prior():  # a fresh PoseNet starts at the targets' median
            pose_net.set_output_prior(*poses.prior(train_idx))
    ds = PairDataset(base, train_idx, config.data, train=True, seed=config.seed, teacher=teacher, poses=poses)
    sampler = EpochSampler(ds, num_replicas=info.world_size, rank=info.rank, seed=config.seed)
    batch = config.data.batch
    per_epoch = sampler.num_samples // batch
    if per_epoch == 0:
        raise InputError(
            config.data.root,
            f"{len(train_idx)} training pairs are fewer than batch {batch} × {info.world_size} process(es)",
        )
    loader = DataLoader(
        ds, batch_size=batch, sampler=sampler, num_workers=config.data.workers, drop_last=True,
        pin_memory=device.type == "cuda", persistent_workers=False,
    )
    val_base = None
    if val_idx and info.is_main:
        val_base = open_dataset(config.data.root, config.data.format, load_gt=True)

    if info.is_main:
        dump_config(config, out / "config.toml")
        if resume:
            _truncate_log(log_path, start_step)
            _truncate_log(val_path, start_step)
    barrier(info)

    clip = config.optim.grad_clip
    groups = [(g["name"], g["params"]) for g in opt.param_groups]
    step = start_step
    t0 = time.perf_counter()
    t_last, step_last = t0, step
    last: dict[str, float] = {}
    vals: list[dict[str, Any]] = []
    first_indices: list[int] | None = None
    skipped = 0
    ddp.train()
    while step < config.steps:
        epoch, within = divmod(step, per_epoch)
        sampler.set_position(epoch, within * batch)
        for b in loader:
            if first_indices is None:
                first_indices = [int(i) for i in b["index"]]
            b = {k: v.to(device, non_blocking=True) for k, v in b.items() if k != "index"}
            model.step = step
            terms = ddp(b)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            finite = True
            for _name, params in groups:
                if clip > 0:
                    norm = torch.nn.utils.clip_grad_norm_(params, clip)
                else:
                    norm = torch.stack([p.grad.norm() for p in params if p.grad is not None]).norm() if any(p.grad is not None for p in params) else torch.zeros(())
                finite = finite and bool(torch.isfinite(norm))
            if finite:  # grads are all-reduced, so every rank takes the same branch
                opt.step()
            else:
                skipped += 1
            sched.step()
            step += 1
            logged = None
            if config.log_every > 0 and (step % config.log_every == 0 or step == config.steps):
                vals_now = all_reduce_mean(_scalars(terms), info)
                now = time.perf_counter()
                logged = {"step": step, "loss": vals_now.pop("loss")}
                logged.update(vals_now)
                logged["lr"] = float(opt.param_groups[0]["lr"])
                logged["seconds"] = round(elapsed0 + now - t0, 4)
                logged["steps_per_s"] = round((step - step_last) / max(now - t_last, 1e-9), 4)
                if skipped:
                    logged["skipped_steps"] = skipped
                t_last, step_last = now, step
                last = logged
                if info.is_main:
                    _append(log_path, logged)
            if config.ckpt_every > 0 and step % config.ckpt_every == 0 and step < config.steps:
                if info.is_main:
                    kw = dict(nets=model.nets(), config=config, step=step, optimizer=opt, scheduler=sched,
                              elapsed_s=elapsed0 + time.perf_counter() - t0)
                    save_checkpoint(out / f"step_{step:07d}.ckpt", **kw)
                    save_checkpoint(last_path, **kw)
                barrier(info)
            if val_base is not None and config.val_every > 0 and step % config.val_every == 0:
                res = {"step": step, **validate(model, val_base, val_idx, config.data.size, device)}
                vals.append(res)
                _append(val_path, res)
                if on_val is not None:
                    on_val(res)
            if info.distributed and config.val_every > 0 and step % config.val_every == 0 and val_idx:
                barrier(info)
            if on_step is not None and info.is_main:
                on_step(step, config.steps, logged)
            if step >= config.steps:
                break

    seconds = elapsed0 + time.perf_counter() - t0
    ckpt_path = None
    if info.is_main:
        ckpt_path = save_checkpoint(
            last_path, nets=model.nets(), config=config, step=step, optimizer=opt, scheduler=sched, elapsed_s=seconds
        )
    params_sum = param_checksum(model)  # parameters: kept identical by DDP's gradient all-reduce
    broadcast_buffers(model, info)  # BatchNorm statistics: rank 0's everywhere, as checkpointed
    sums = gather_objects(
        {"rank": info.rank, "checksum": params_sum, "state": param_checksum(model, buffers=True), "first_batch": first_indices},
        info,
    )
    if info.is_main:
        summary = {
            "stage": config.stage,
            "step": step,
            "steps": config.steps,
            "seconds": round(seconds, 3),
            "world_size": info.world_size,
            "device": str(device),
            "last": last,
            "param_checksums": [s["checksum"] for s in sums],
            "state_checksums": [s["state"] for s in sums],
            "in_sync": len({s["checksum"] for s in sums}) == 1 and len({s["state"] for s in sums}) == 1,
            "first_batch_indices": [s["first_batch"] for s in sums],
            "skipped_steps": skipped,
        }
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    barrier(info)
    return TrainResult(out, step, last, vals, ckpt_path, info.world_size, info.rank, seconds)

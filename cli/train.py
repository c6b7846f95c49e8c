"""``effiscene train``: the three-stage unsupervised trainer (single process or torchrun DDP)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from effiscene.cli._common import JsonOpt, console, err_console, guarded, make_progress, parse_size_option, write_json

__all__ = ["register", "train_command", "build_config"]

HELP = """Train EffiScene without ground truth (paper §4.1), one stage per run.

Stage 1 trains FlowCNN (L_f + 0.5 L_s) and DepthCNN (L_d) in the same run with disjoint loss terms; stage 2 trains the RfM layer only (L_r + 0.023 L_bnd) from a stage-1 checkpoint (--init); stage 3 fine-tunes all networks on the fused flow (L_r + L_d + 0.023 L_bnd + L_unc). --data is a KITTI 2015 / synthetic layout (ROOT/training/image_2) or KITTI raw (ROOT/YYYY_MM_DD/..._sync), auto-detected.

Writes OUT/config.toml, OUT/log.jsonl (one line per logged step: step, loss, each term, lr, seconds), OUT/val.jsonl, OUT/last.ckpt (+ step_N.ckpt) and OUT/summary.json. --steps is the total: --resume continues up to it. Settings: stage defaults < --config FILE < options.

Example: effiscene train --stage 1 --data data/synth --out runs/s1 --steps 100000

Example: effiscene train --stage 2 --data data/synth --init runs/s1/last.ckpt --out runs/s2

Example: effiscene train --out runs/s1 --resume --steps 150000

Example (2 processes, DDP): torchrun --nproc_per_node 2 -m effiscene.cli.main train --stage 1 --data data/synth --out runs/ddp
"""

# run-control options that may change when a run is resumed
_RUN_KEYS = ("steps", "log_every", "val_every", "ckpt_every", "device", "threads", "data.workers", "data.root")


def build_config(
    *,
    stage: int | None,
    config_file: Path | None,
    resume_ckpt: dict[str, Any] | None,
    options: dict[str, Any],
    init_ckpt: dict[str, Any] | None = None,
):
    """The run's TrainConfig: stage defaults < config file (or checkpoint) < options.

    ``options`` maps dotted config keys (``"data.batch"``) to values; None = not given.
    With ``resume_ckpt`` only run-control keys may differ from the saved config.
    Without a config file, an ``init_ckpt`` (``--init``) supplies the ``[model]``
    section (kind, presets, iterations, pose source), so the networks match the
    previous stage's; explicit options still win.
    """
    from effiscene.errors import InputError
    from effiscene.train.config import config_from_dict, default_config, load_config

    if resume_ckpt is not None:
        cfg = config_from_dict(resume_ckpt["config"])
        if stage is not None and stage != cfg.stage:
            raise InputError("--stage", f"the run being resumed is stage {cfg.stage}, not {stage}")
        for key, value in options.items():
            if value is None:
                continue
            if key not in _RUN_KEYS:
                current = _get(cfg, key)
                if current != value:
                    flag = "--" + key.split(".")[-1].replace("_", "-")
                    raise InputError(flag, f"cannot change {key} of a resumed run ({current!r} → {value!r})")
            _set(cfg, key, value)
        return cfg.validate()
    if config_file is not None:
        cfg = load_config(config_file, stage)
    else:
        cfg = default_config(stage or 1, pose=options.get("model.pose") or "pnp")
        if init_ckpt is not None:  # networks as the previous stage built them
            saved = dict(init_ckpt.get("config", {}).get("model", {}))
            for key, value in saved.items():
                if hasattr(cfg.model, key):
                    setattr(cfg.model, key, value)
    for key, value in options.items():
        if value is not None:
            _set(cfg, key, value)
    return cfg.validate()


def _get(cfg, key: str):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _set(cfg, key: str, value) -> None:
    *path, last = key.split(".")
    obj = cfg
    for part in path:
        obj = getattr(obj, part)
    setattr(obj, last, value)


def train_command(
    stage: Annotated[Optional[int], typer.Option("--stage", min=1, max=3, help="Training stage: 1, 2 or 3.")] = None,
    data: Annotated[Optional[Path], typer.Option("--data", help="Dataset root (KITTI 2015 / synthetic layout, or KITTI raw).")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", min=0, help="Total optimiser steps (default: config, 100000).")] = None,
    size: Annotated[Optional[str], typer.Option("--size", help="Working size HxW, e.g. 256x832.")] = None,
    batch: Annotated[Optional[int], typer.Option("--batch", min=1, help="Batch size per process.")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Output folder (default: runs/stageN).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from OUT/last.ckpt.")] = False,
    config: Annotated[Optional[Path], typer.Option("--config", help="TOML config (see configs/stage1.toml).")] = None,
    init: Annotated[Optional[Path], typer.Option("--init", help="Start the networks from this checkpoint (previous stage).")] = None,
    flow_kind: Annotated[Optional[str], typer.Option("--flow-kind", help="FlowCNN kind: raft, pwc or fast (CPU-shaped).")] = None,
    preset: Annotated[Optional[str], typer.Option("--preset", help="Network size: small or full sets FlowCNN and DepthCNN; wide (the fast FlowCNN only) sets FlowCNN alone.")] = None,
    flow_iters: Annotated[Optional[int], typer.Option("--flow-iters", min=1, help="Refinement iterations (raft, fast).")] = None,
    pose: Annotated[Optional[str], typer.Option("--pose", help="Pose source: pnp (paper) or posenet (-dnn variant).")] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", min=0, help="DataLoader worker processes.")] = None,
    val_every: Annotated[Optional[int], typer.Option("--val-every", min=0, help="Validate every N steps (0 = never).")] = None,
    val_count: Annotated[Optional[int], typer.Option("--val-count", min=0, help="Pairs held aside for validation.")] = None,
    log_every: Annotated[Optional[int], typer.Option("--log-every", min=1, help="Write log.jsonl every N steps.")] = None,
    ckpt_every: Annotated[Optional[int], typer.Option("--ckpt-every", min=0, help="Checkpoint every N steps.")] = None,
    lr: Annotated[Optional[float], typer.Option("--lr", min=0.0, help="Learning rate (default: 1e-4, 1.25e-5 in stage 3).")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", min=0, help="Seed of initialisation, data order, augmentation.")] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="auto (cuda if available), cpu or cuda.")] = None,
    threads: Annotated[Optional[int], typer.Option("--threads", min=0, help="torch CPU threads (0 = torch default).")] = None,
    json_out: JsonOpt = None,
) -> None:
    """Train one stage (see the command help for the full description)."""
    from effiscene.errors import InputError
    from effiscene.train.checkpoint import load_checkpoint
    from effiscene.train.config import model_choices
    from effiscene.train.trainer import train

    for name, value, allowed in (
        ("--flow-kind", flow_kind, model_choices("flow_kind")),
        ("--preset", preset, model_choices("flow_preset")),
        ("--pose", pose, model_choices("pose")),
        ("--device", device, ("auto", "cpu", "cuda")),
    ):
        if value is not None and value not in allowed:
            raise typer.BadParameter(f"{value!r} is not one of {', '.join(allowed)}", param_hint=name)
    if resume and out is None:
        raise InputError("--resume", "needs --out, the folder of the run to continue")
    if resume and (init is not None or config is not None):
        raise InputError("--resume", "continues a run with its saved config; drop --init / --config")
    rank = int(os.environ.get("RANK", "0"))
    ckpt = load_checkpoint(out / "last.ckpt") if resume else None
    options: dict[str, Any] = {
        "data.root": None if data is None else str(data),
        "steps": steps,
        "data.size": None if size is None else list(parse_size_option(size)),
        "data.batch": batch,
        "init": None if init is None else str(init),
        "model.flow_kind": flow_kind,
        "model.flow_preset": preset,
        # "wide" exists for the fast FlowCNN only: the DepthCNN keeps its config's preset
        "model.depth_preset": preset if preset in model_choices("depth_preset") else None,
        "model.flow_iters": flow_iters,
        "model.pose": pose,
        "data.workers": workers,
        "val_every": val_every,
        "data.val_count": val_count,
        "log_every": log_every,
        "ckpt_every": ckpt_every,
        "optim.lr": lr,
        "seed": seed,
        "device": device,
        "threads": threads,
    }
    init_ckpt = load_checkpoint(init) if init is not None and not resume else None
    cfg = build_config(stage=stage, config_file=config, resume_ckpt=ckpt, options=options, init_ckpt=init_ckpt)
    if not cfg.data.root:
        raise InputError("--data", "no dataset folder given (use --data ROOT or data.root in --config)")
    from effiscene.train.trainer import check_train_size

    check_train_size(cfg)  # a --size the networks cannot take fails here, before the data is read
    if cfg.init and not Path(cfg.init).is_file():
        raise InputError(cfg.init, "no such file")
    if cfg.stage > 1 and not cfg.init and not resume:
        err_console.print(f"[yellow]warning:[/] stage {cfg.stage} without --init starts from untrained networks")
    out = out or Path(f"runs/stage{cfg.stage}")
    from effiscene.train.dataset import open_dataset

    open_dataset(cfg.data.root, cfg.data.format)  # a bad --data fails here, before any output

    main = rank == 0
    progress = make_progress() if main else None
    task = None

    def on_step(step: int, total: int, logged: dict | None) -> None:
        if progress is None:
            return
        if logged is not None:
            terms = " ".join(f"{k[2:]}={v:.3g}" for k, v in logged.items() if k.startswith("L_") and "_" not in k[2:])
            progress.update(task, completed=step, status=f"loss {logged['loss']:.4g} ({terms}) {logged['steps_per_s']:.2f} it/s")
        else:
            progress.update(task, completed=step)

    def on_val(res: dict) -> None:
        if progress is not None:
            f = res.get("flow", {}) or {}
            progress.console.print(f"val @ {res['step']}: n={res['n']} flow epe_all={f.get('epe_all')} fl_all={f.get('fl_all')}")

    if progress is not None:
        with progress:
            task = progress.add_task(f"stage {cfg.stage}", total=cfg.steps, completed=0 if ckpt is None else int(ckpt["step"]), status="")
            result = train(cfg, out, resume=resume, on_step=on_step, on_val=on_val, progress=progress)
    else:
        result = train(cfg, out, resume=resume)
    if main:
        summary = {
            "stage": cfg.stage,
            "out": str(out),
            "step": result.step,
            "seconds": round(result.seconds, 3),
            "world_size": result.world_size,
            "last": result.last,
            "checkpoint": None if result.checkpoint is None else str(result.checkpoint),
            "val": result.val[-1] if result.val else None,
        }
        if json_out is not None:
            write_json(json_out, summary)
        loss = result.last.get("loss")
        console.print(
            f"stage {cfg.stage}: {result.step} steps in {result.seconds:.1f} s"
            + (f", loss {loss:.4g}" if loss is not None else "")
            + f" → {out}",
            highlight=False,
        )


def register(app: typer.Typer) -> None:
    """Add ``train`` to the ``effiscene`` app."""
    app.command("train", help=HELP, no_args_is_help=False)(guarded(train_command))

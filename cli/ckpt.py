"""``effiscene ckpt average|merge|fork|widen``: the checkpoint tools of :mod:`effiscene.train.ckpt_tools`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from effiscene.cli._common import console, guarded

__all__ = ["register", "average_command", "merge_command", "fork_command", "widen_command"]

HELP = """Checkpoint tools for the training recipe (configs/ship/train.sh).

average: one network's weights averaged over checkpoints of a run. merge: a checkpoint with some networks taken from others. fork: a copy of a run folder with saved config keys changed, to --resume with its optimizer state. widen: the fast FlowCNN grown to a wider preset that computes what the trained one computes. Averages, merges and widenings drop optimizer state (they are for --init) and are checked to load before they are written.
"""


def average_command(
    out: Annotated[Path, typer.Argument(help="Checkpoint to write.")],
    net: Annotated[str, typer.Argument(help="Network to average: flow, depth, rfm or pose.")],
    ckpts: Annotated[list[Path], typer.Argument(help="Two or more checkpoints of one run; the last gives the rest.")],
) -> None:
    """Average NET over CKPTS; the other networks come from the last one.

    Example: effiscene ckpt average runs/avg.ckpt flow runs/s1/step_0002500.ckpt runs/s1/last.ckpt
    """
    from effiscene.train.ckpt_tools import average_checkpoints

    console.print(str(average_checkpoints(out, net, list(ckpts))), highlight=False)


def merge_command(
    out: Annotated[Path, typer.Argument(help="Checkpoint to write.")],
    base: Annotated[Path, typer.Argument(help="Checkpoint that gives every network not taken.")],
    take: Annotated[list[str], typer.Argument(help="NET=CKPT: take network NET (and its model keys) from CKPT.")],
) -> None:
    """Merge networks of several checkpoints into one --init checkpoint.

    Example: effiscene ckpt merge runs/merged.ckpt runs/s2/last.ckpt depth=runs/depth/last.ckpt
    """
    from effiscene.errors import InputError
    from effiscene.train.ckpt_tools import merge_checkpoints

    pairs = {}
    for text in take:
        name, sep, path = text.partition("=")
        if not sep or not name or not path:
            raise InputError(text, "expected NET=CKPT, e.g. flow=runs/s1/last.ckpt")
        pairs[name] = Path(path)
    console.print(str(merge_checkpoints(base, pairs, out)), highlight=False)


def fork_command(
    src: Annotated[Path, typer.Argument(help="Run folder to copy (with last.ckpt).")],
    dst: Annotated[Path, typer.Argument(help="New run folder (must not exist).")],
    changes: Annotated[list[str], typer.Argument(help="KEY=VALUE: saved config keys to change (TOML values).")],
) -> None:
    """Copy a run with some saved config keys changed; resume the copy with --resume.

    Example: effiscene ckpt fork runs/s1 runs/s1_flow loss.lambda_d=0 val_every=0
    """
    from effiscene.train.ckpt_tools import fork_run

    console.print(str(fork_run(src, dst, list(changes))), highlight=False)


def widen_command(
    src: Annotated[Path, typer.Argument(help="Checkpoint with a trained fast FlowCNN.")],
    out: Annotated[Path, typer.Argument(help="Checkpoint to write.")],
    preset: Annotated[str, typer.Option("--preset", help="The wider fast FlowCNN preset.")] = "wide",
) -> None:
    """Grow the fast FlowCNN of SRC to a wider preset, starting from what it computes; train OUT with --init.

    Example: effiscene ckpt widen runs/fast_d4/last.ckpt runs/fast_wide_init.ckpt --preset wide
    """
    from effiscene.train.ckpt_tools import widen_checkpoint

    console.print(str(widen_checkpoint(src, out, preset)), highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``ckpt average|merge|fork|widen`` to the ``effiscene`` app."""
    sub = typer.Typer(help=HELP, no_args_is_help=True)
    sub.command("average", no_args_is_help=True)(guarded(average_command))
    sub.command("merge", no_args_is_help=True)(guarded(merge_command))
    sub.command("fork", no_args_is_help=True)(guarded(fork_command))
    sub.command("widen", no_args_is_help=True)(guarded(widen_command))
    app.add_typer(sub, name="ckpt")

"""Pieces shared by every command: option aliases, error mapping, staged output.

Errors: ``guarded`` turns any exception into one line on stderr and a
non-zero exit (2 for bad input, 1 for anything else). Set
``EFFISCENE_TRACEBACK=1`` to see the full traceback instead.

Output folders are written through ``staged_output``: files go to a hidden
sibling folder, which replaces/merges into the target only when the command
succeeds, so a failed run leaves nothing half-written behind.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Optional, TypeVar

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from effiscene.errors import InputError

__all__ = [
    "console",
    "err_console",
    "guarded",
    "staged_output",
    "make_progress",
    "write_json",
    "default_models_dir",
    "JsonOpt",
    "ModelsOpt",
    "ThreadsOpt",
]

console = Console()
err_console = Console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])

JsonOpt = Annotated[
    Optional[Path], typer.Option("--json", help="Also write the results as JSON to this file.")
]
ModelsOpt = Annotated[
    Optional[Path],
    typer.Option(
        "--models",
        help="Folder with the ONNX models (default: $EFFISCENE_MODELS or the bundled models/).",
    ),
]
ThreadsOpt = Annotated[int, typer.Option("--threads", min=1, help="CPU threads for inference.")]


def default_models_dir() -> Path:
    """The models folder used when ``--models`` is not given."""
    env = os.environ.get("EFFISCENE_MODELS")
    if env:
        return Path(env)
    import effiscene

    return Path(effiscene.__file__).resolve().parent.parent / "models"


def guarded(fn: F) -> F:
    """Decorate a command so that errors become one line and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.BadParameter, KeyboardInterrupt):
            raise
        except Exception as exc:  # noqa: BLE001 - the CLI boundary
            if os.environ.get("EFFISCENE_TRACEBACK"):
                raise
            code = 2 if isinstance(exc, (InputError, FileNotFoundError)) else 1
            if isinstance(exc, FileNotFoundError) and exc.filename:
                msg = f"{exc.filename}: no such file or directory"
            else:
                msg = str(exc) or type(exc).__name__
            err_console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
            raise typer.Exit(code) from None

    return wrapper  # type: ignore[return-value]


@contextmanager
def staged_output(out: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success its files land in ``out``.

    On any exception the temporary folder is removed and ``out`` is left as it
    was (not created if it did not exist).
    """
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    # mkdtemp makes a 0700 folder; give it the permissions a plain mkdir would.
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not out.exists():
        tmp.rename(out)
        return
    if not out.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(out, "exists and is not a directory")
    for entry in sorted(tmp.rglob("*")):
        rel = entry.relative_to(tmp)
        dest = out / rel
        if entry.is_dir():
            dest.mkdir(parents=True, exist_ok=True)
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(entry, dest)
    shutil.rmtree(tmp, ignore_errors=True)


def make_progress(transient: bool = False) -> Progress:
    """The progress bar every long command uses (stderr, so --json stays clean)."""
    return Progress(
        SpinnerColumn(),
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=err_console,
        transient=transient,
    )


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)

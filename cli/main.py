"""Entry point of the ``effiscene`` command.

Each command group lives in its own module of this package and exposes
``register(app)``. Heavy imports (torch, onnxruntime) happen inside the
commands, so ``effiscene --help`` is instant and the runtime commands never
import torch.
"""

from __future__ import annotations

import importlib

import typer

from effiscene import __version__

app = typer.Typer(
    name="effiscene",
    help="EffiScene: optical flow, stereo depth, camera pose and motion segmentation "
    "from a stereo frame pair.\n\nExample: effiscene infer left_t.png left_t1.png right_t.png "
    "--calib calib.txt -o out/",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

COMMAND_MODULES = ("synth", "eval", "infer", "odometry", "export", "bench", "train", "ckpt", "photos")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"effiscene {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """EffiScene command line."""


for _name in COMMAND_MODULES:  # a module that fails to import is an error, never a missing command
    importlib.import_module(f"effiscene.cli.{_name}").register(app)


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    main()

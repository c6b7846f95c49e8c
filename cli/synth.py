"""``effiscene synth``: synthetic KITTI-layout scenes with exact ground truth.

Writes ``ROOT/training/`` in the KITTI 2015 layout (images, flow_occ/noc,
disp_occ_0/noc_0, obj_map, calib_cam_to_cam, pose) of one scene family
(``--family``: the streets, layers of photographs on planes, boxes and
curved sheets, or still stereo pairs of photographs on slanted planes and thin
bars) and, with ``--odometry``, also an odometry sequence (always a street) ``ROOT/sequences/SS/`` + ``ROOT/poses/SS.txt``.
Everything goes through a staging folder: a failed or interrupted run leaves
ROOT as it was.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from effiscene.cli._common import JsonOpt, console, guarded, make_progress, staged_output, write_json
from effiscene.errors import InputError

__all__ = ["register", "synth"]


def _size(text: str) -> tuple[int, int]:
    from effiscene.synth.writer import parse_size

    try:
        return parse_size(text)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


def _family(text: str) -> str:
    from effiscene.synth.writer import FAMILIES

    if text not in FAMILIES:
        raise typer.BadParameter(f"must be one of {', '.join(FAMILIES)}, got {text!r}")
    return text


@guarded
def synth(
    root: Annotated[Path, typer.Argument(help="Output root; scenes go to ROOT/training/.")],
    n: Annotated[int, typer.Option("-n", "--n", min=1, help="Number of frame pairs (scenes).")] = 200,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Data-set seed; same seed, same bytes.")] = 0,
    size: Annotated[str, typer.Option("--size", help="Image size HxW (K is KITTI's, scaled).")] = "375x1242",
    odometry: Annotated[
        bool, typer.Option("--odometry", help="Also write an odometry sequence (a street: sequences/SS, poses/SS.txt).")
    ] = False,
    frames: Annotated[int, typer.Option("--frames", min=2, help="Frames of the odometry sequence.")] = 100,
    seq: Annotated[int, typer.Option("--seq", min=0, max=99, help="Odometry sequence number.")] = 0,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Rendering processes.")] = 1,
    family: Annotated[
        str, typer.Option("--family", help="Scene family: streets, layers (photographs on "
                          "planes, boxes and curved sheets, 6-DoF rig, moving layers), or slanted (still "
                          "stereo pairs of the training photographs on slanted planes and thin bars, "
                          "unequal cameras; needs `effiscene photos fetch`).")
    ] = "streets",
    json_path: JsonOpt = None,
) -> None:
    """Render N synthetic scenes with exact flow, disparity, motion masks and poses.

    Example: effiscene synth data/synth -n 200 --size 256x832 --workers 2 --odometry --frames 50

    Example: effiscene synth data/layers -n 200 --size 256x832 --family layers
    """
    hw = _size(size)
    family = _family(family)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise InputError(root, "exists and is not a directory")
    from effiscene.synth.odometry import write_odometry
    from effiscene.synth.writer import write_kitti2015

    t0 = time.perf_counter()
    with make_progress() as progress, staged_output(root) as tmp:
        summary = write_kitti2015(tmp, n, seed=seed, size=hw, workers=workers, progress=progress,
                                  family=family)
        summary["root"] = str(root)
        if odometry:
            odo = write_odometry(tmp, frames, seed=seed, size=hw, seq=seq, workers=workers,
                                 progress=progress)
            odo["root"] = str(root)
            summary["odometry"] = odo
    seconds = time.perf_counter() - t0
    summary["seconds"] = round(seconds, 3)
    summary["seconds_per_pair"] = round(seconds / n, 4) if not odometry else None
    msg = f"wrote {n} scene(s) to {root / 'training'}"
    if odometry:
        msg += f" and sequence {summary['odometry']['seq']} ({frames} frames)"
    console.print(f"{msg} in {seconds:.1f} s", highlight=False)
    if json_path is not None:
        write_json(json_path, summary)


def register(app: typer.Typer) -> None:
    """Add the ``synth`` command to the main application."""
    app.command("synth", help=synth.__doc__)(synth)

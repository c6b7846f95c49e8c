"""``effiscene export``: write the trained networks as verified ONNX models."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import JsonOpt, console, err_console, guarded, hw_param, make_progress, staged_output, write_json

__all__ = ["register", "export_cmd"]


@guarded
def export_cmd(
    ckpt: Annotated[Path, typer.Option("--ckpt", help="Trainer checkpoint (or an exported weights.pt).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Models folder to write.")],
    size: Annotated[
        str, typer.Option("--size", help="HxW the graphs are traced at (and int8 calibration frames resized to).")
    ] = "256x832",
    verify_size: Annotated[
        Optional[str],
        typer.Option("--verify-size", help="Second HxW for the ONNX-vs-torch check (default: per network)."),
    ] = None,
    int8: Annotated[bool, typer.Option("--int8", help="Also write static-int8 twins (*.int8.onnx).")] = False,
    calib_data: Annotated[
        Optional[Path],
        typer.Option("--calib-data", help="KITTI-layout folder (e.g. from `effiscene synth`) for int8 calibration."),
    ] = None,
    calib_frames: Annotated[int, typer.Option("--calib-frames", min=2, help="Frames for int8 calibration + check.")] = 8,
    flow_iters: Annotated[
        Optional[int],
        typer.Option("--flow-iters", min=1, help="Refinement iterations to export, raft or fast FlowCNN (default: the checkpoint's)."),
    ] = None,
    flow_net: Annotated[
        Optional[str],
        typer.Option("--flow-net", help="Write only the FlowCNN, as OUT/flow_NAME.onnx (and its int8 twin): "
                     "another flow network beside a models folder's own, run with `--flow-net NAME`."),
    ] = None,
    flow_only: Annotated[
        bool,
        typer.Option("--flow-only", help="Write only the FlowCNN (OUT/flow.onnx, or flow_NAME.onnx with --flow-net) "
                     "and its int8 twin, into a folder that keeps its other models (no weights.pt)."),
    ] = False,
    working_size: Annotated[
        Optional[str],
        typer.Option("--working-size", help="HxW the runtime runs the FlowCNN at unless told otherwise "
                     "(metadata; default: its training size)."),
    ] = None,
    json_out: JsonOpt = None,
) -> None:
    """Export FlowCNN, DepthCNN, the RfM boundary MLP (and PoseNet) to ONNX, verified.

    Each model is checked with onnxruntime against torch on a second input
    size (flow and disparity: max |Δ| ≤ 1e-2 px, mean ≤ 1e-3 px; g ≤ 1e-5;
    pose ≤ 1e-4); a model that disagrees is refused and nothing is written.

    Example: effiscene export --ckpt runs/stage3/last.pt -o models/ --int8 --calib-data data/synth

    Another flow network for the same folder (run with `effiscene infer --flow-net raft`):
    effiscene export --ckpt models/weights.pt -o models/ --flow-net raft --int8 --size 128x416

    A new default flow network, the folder's other models kept:
    effiscene export --ckpt models/fast_flow.pt -o models/ --flow-only --flow-iters 6 --working-size 192x624
    """
    from effiscene.errors import InputError
    from effiscene.runtime.models import FLOW_NET_RE

    hw = hw_param(size, "--size")
    vhw = None if verify_size is None else hw_param(verify_size, "--verify-size")
    whw = None if working_size is None else hw_param(working_size, "--working-size")
    if flow_net is not None and not FLOW_NET_RE.fullmatch(flow_net):
        raise InputError(None, f"--flow-net takes a name of lower-case letters, digits and '-', got {flow_net!r}")
    from effiscene.export.onnx_export import export_all
    from effiscene.train.checkpoint import load_nets_and_config

    train_cfg, nets = load_nets_and_config(ckpt, flow_iters=flow_iters)
    cfg = train_cfg.to_dict()
    frames = None
    if int8 and calib_data is not None:
        from effiscene.export.quantize import calibration_frames

        frames = calibration_frames(calib_data, hw, n=calib_frames)
    steps = 3 + (1 if nets.get("pose") is not None else 0)
    if int8:
        steps += 2 + (1 if nets.get("pose") is not None else 0)
    flow_only = flow_only or flow_net is not None
    if flow_only:
        steps = 1 + int(int8)
    with staged_output(out) as tmp, make_progress(transient=True) as progress:
        task = progress.add_task("export", total=steps, status="")

        done = {"n": 0}

        def step(label: str) -> None:
            if done["n"]:
                progress.advance(task)
            done["n"] += 1
            progress.update(task, description=label)

        if int8 and frames is None:
            from effiscene.export.quantize import calibration_frames

            frames = calibration_frames(None, hw, n=calib_frames)
        report = export_all(
            nets,
            tmp,
            size=hw,
            verify_size=vhw,
            config=cfg,
            int8=int8,
            calib_frames=frames,
            weights_from=ckpt,
            on_step=step,
            flow_net=flow_net,
            flow_working_size=whw,
            flow_only=flow_only,
        )
        progress.advance(task)
    report.out_dir = Path(out)
    report.notes.extend(_remove_stale(Path(out), set(report.files.values()), flow_net, flow_only))
    info = report.as_dict()
    _print_report(info)
    if json_out is not None:
        write_json(json_out, info)


def _remove_stale(out: Path, written: set[str], flow_net: str | None = None, flow_only: bool = False) -> list[str]:
    """Delete model files of an earlier export that this one did not rewrite.

    A folder must never mix generations: e.g. an old ``flow.int8.onnx`` beside a
    new ``flow.onnx`` would be picked up by ``--int8`` runs with other weights.
    With ``flow_only`` (which a ``flow_net`` export always is) only that network's files are this
    export's own (an old ``flow_NAME.int8.onnx`` or ``flow.int8.onnx`` goes; the folder's other models stay).
    """
    from effiscene.export.metadata import INT8_FILES, MODEL_FILES
    from effiscene.export.onnx_export import WEIGHTS_FILE
    from effiscene.runtime.models import model_path

    if flow_only:
        own = {model_path(out, "flow", int8=i, flow_net=flow_net).name for i in (False, True)}
    else:
        own = {*MODEL_FILES.values(), *INT8_FILES.values(), WEIGHTS_FILE}
    notes = []
    for name in sorted(own - written):
        path = out / name
        if path.is_file():
            path.unlink()
            notes.append(f"removed {name}: left from an earlier export, not rewritten by this one")
    return notes


def _print_report(info: dict) -> None:
    from rich.table import Table

    table = Table(title=f"exported to {info['out_dir']} (traced at {info['size'][0]}x{info['size'][1]})")
    for col in ("model", "file", "params", "verified at", "max |Δ|", "mean |Δ|", "int8 error"):
        table.add_column(col)
    for kind, v in info["verify"].items():
        q = info["int8"].get(kind)
        qtxt = "-" if q is None else f"{q['error']:.4g}" + ("" if q["file"] else " (not written)")
        table.add_row(
            kind,
            info["files"][kind],
            f"{info['params'][kind]:,}",
            "x".join(str(s) for s in v["size"]),
            f"{v['max_abs']:.2g} {v['unit']}",
            f"{v['mean_abs']:.2g}",
            qtxt,
        )
    console.print(table)
    for note in info["notes"]:
        err_console.print(f"[yellow]note:[/] {note}")


def register(app: typer.Typer) -> None:
    """Add the ``export`` command to the ``effiscene`` app."""
    app.command("export", help=export_cmd.__doc__, no_args_is_help=True)(export_cmd)

"""``effiscene infer``: flow, depth, pose and motion of one stereo frame pair, or of a whole KITTI layout.

One pair::

    effiscene infer LEFT_T LEFT_T1 RIGHT_T -o OUT [--calib FILE | --fx --fy --cx --cy --baseline]

writes the files of docs/DESIGN.md §6 into OUT (``effiscene.runtime.writer``). A dataset::

    effiscene infer --kitti ROOT -o OUT

writes the KITTI submission layout frame by frame, resumably
(``effiscene.runtime.runner``; ``--workers N`` processes, ``--overwrite``).
The pipeline options (``--models``, ``--variant``, ``--classical``, ``--size``,
...) are the ones every pipeline command shares (``effiscene.cli._common``);
``--classical`` runs the OpenCV DIS + SGBM peer, which needs no models. One
pair's output goes through ``staged_output``: a failed run leaves no OUT
behind. Inputs are checked before they are trusted
(``effiscene.runtime.checks``: images under 32 px a side, a calibration that
cannot belong to the images, NaN / inf flags).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from effiscene.cli._common import (
    CalibrationOptions,
    JsonOpt,
    OverwriteOpt,
    PipelineOptions,
    WorkersOpt,
    calibration_options,
    console,
    finish_run,
    guarded,
    pipeline_options,
    read_frames,
    run_line,
    run_resumable,
    staged_output,
    write_json,
)
from effiscene.errors import InputError

__all__ = ["register", "infer"]


def _summary(report: dict[str, Any]) -> None:
    from rich.table import Table

    t = Table(title="effiscene infer", show_header=True)
    t.add_column("stage")
    t.add_column("ms", justify="right")
    for k, v in report["timings_ms"].items():
        t.add_row(k, f"{v:.1f}")
    console.print(t)
    tr = report["pose"]["T_t1_t"]
    console.print(
        f"pose valid: {report['pose_valid']}  PnP inliers: {report['pnp_inliers']}  "
        f"t = ({tr[0][3]:.3f}, {tr[1][3]:.3f}, {tr[2][3]:.3f}) m  "
        f"moving: {100 * report['moving_fraction']:.1f} %  working size: "
        f"{report['working_size'][0]}x{report['working_size'][1]}  providers: {', '.join(report['providers']) or '-'}",
        highlight=False,
    )
    gain = float(report.get("exposure_gain", 1.0))
    if gain != 1.0:
        console.print(f"frame t+1 was {gain:.3f}× as bright as frame t: brought back before the flow ran again",
                      highlight=False)


@guarded
@pipeline_options
@calibration_options
def infer(
    left_t: Annotated[Optional[Path], typer.Argument(help="Left image at time t.", show_default=False)] = None,
    left_t1: Annotated[Optional[Path], typer.Argument(help="Left image at time t+1.", show_default=False)] = None,
    right_t: Annotated[Optional[Path], typer.Argument(help="Right image at time t.", show_default=False)] = None,
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder.")] = ...,  # type: ignore[assignment]
    kitti: Annotated[
        Optional[Path], typer.Option("--kitti", help="Run over a whole KITTI 2015/2012 (or synth) layout instead.")
    ] = None,
    cal: CalibrationOptions = CalibrationOptions(),
    pipe: PipelineOptions = PipelineOptions(),
    workers: WorkersOpt = 1,
    overwrite: OverwriteOpt = False,
    json_path: JsonOpt = None,
) -> None:
    """Flow, depth, camera pose and motion segmentation of a stereo frame pair.

    Writes flow.png, flow_optical.png, flow_rigid.png (KITTI flow PNGs), disp.png,
    depth.npy, pose.txt, motion.png, rigidity.png, *_vis.png pictures and
    report.json into OUT. With --kitti, writes the KITTI submission layout
    (flow/, disp_0/, flow_optical/, flow_rigid/, motion/, pose/) frame by frame:
    a rerun on the same OUT resumes (frames whose outputs are complete and valid
    are skipped; OUT/run.json records the models and options, and another set is
    refused), --overwrite starts afresh, Ctrl-C stops after the current frame
    (exit 130), and a frame that fails is reported and skipped (exit 1).

    Example: effiscene infer examples/left_t.png examples/left_t1.png examples/right_t.png --calib examples/calib.txt -o out/

    Example: effiscene infer --kitti data/kitti2015 -o submission/ --threads 2 --workers 2
    """
    if kitti is not None:
        if any(p is not None for p in (left_t, left_t1, right_t)):
            raise InputError(None, "give either LEFT_T LEFT_T1 RIGHT_T or --kitti ROOT, not both")
        if cal.given():
            raise InputError(None, "--kitti reads each frame's own calibration: drop --calib / --fx ...")
        kitti = Path(kitti)
        if not kitti.is_dir():
            raise InputError(kitti, "no such dataset folder")
        from effiscene.runtime.runner import KittiTask

        task = KittiTask(kitti, out)
        task.names()  # a bad layout fails here, before the models load
        pipeline = pipe.build()
        summary, state = run_resumable(task, pipe, pipeline, workers=workers, overwrite=overwrite)
        rep = summary.as_dict()
        rep.update(out=str(out), state=state, providers=pipeline.providers,
                   pose_valid=int(sum(bool(r.get("pose_valid")) for r in rep["frames"])))
        console.print(run_line(summary, out), highlight=False)
        if json_path is not None:
            write_json(json_path, rep)
        finish_run(summary)
        return

    names = {"LEFT_T": left_t, "LEFT_T1": left_t1, "RIGHT_T": right_t}
    missing = [k for k, v in names.items() if v is None]
    if missing:
        raise InputError(None, f"missing {' '.join(missing)}: give LEFT_T LEFT_T1 RIGHT_T, or --kitti ROOT")
    if workers != 1 or overwrite:
        raise InputError(None, "--workers and --overwrite are for --kitti (one pair always replaces OUT)")
    K, B = cal.resolve()
    imgs = read_frames(left_t, left_t1, right_t)  # type: ignore[arg-type]
    cal.check(K, B, imgs[0].shape[:2])
    pipeline = pipe.build()
    result = pipeline(imgs[0], imgs[1], imgs[2], K, B)
    from effiscene.runtime.writer import build_report, write_result

    inputs = {"left_t": left_t, "left_t1": left_t1, "right_t": right_t, "left_t_image": imgs[0]}
    with staged_output(out) as tmp:
        write_result(tmp, result, inputs=inputs)
    report = build_report(result, inputs)
    _summary(report)
    console.print(f"wrote {out}", highlight=False)
    if json_path is not None:
        write_json(json_path, report)


def register(app: typer.Typer) -> None:
    """Add ``infer`` to the effiscene app."""
    app.command("infer", no_args_is_help=True)(infer)

"""``effiscene eval``: score predictions (or the runtime itself) on KITTI data.

Two commands, registered as the ``eval`` group:

- ``eval kitti2015 ROOT [--pred DIR]``: flow (F^o, F^r, fused F side by
  side), depth, motion segmentation and pose, from a folder in the KITTI
  submission layout; without ``--pred`` the runtime predicts into a
  temporary folder first, or, with ``--out DIR``, into DIR, resumably (what
  ``infer --kitti -o DIR`` writes; a rerun skips the frames already there).
- ``eval odometry ROOT --seq SS [--pred FILE]``: ATE on 5-frame snippets
  (``--out DIR``: predict resumably into DIR, as ``effiscene odometry -o DIR``).

Without ``--pred`` the pipeline is built from the same options, by the same
builder, as ``effiscene infer`` (``--models``, ``--variant``, ``--int8``,
``--classical``, ``--size``, ... of ``effiscene.cli._common``), so a score is
the score of what ``infer`` with those options writes.

The scoring itself is ``effiscene.metrics.scoring``; this module only parses,
prints and writes JSON.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.table import Table

from effiscene.cli._common import (
    JsonOpt,
    OverwriteOpt,
    PipelineOptions,
    WorkersOpt,
    console,
    finish_run,
    guarded,
    make_progress,
    pipeline_options,
    run_line,
    run_resumable,
    write_json,
)
from effiscene.errors import InputError

__all__ = ["eval_app", "register", "flow_table", "depth_table", "seg_table", "pose_table"]

eval_app = typer.Typer(
    help="Score predictions against KITTI ground truth (flow, depth, segmentation, pose, odometry).\n\n"
    "Example: effiscene eval kitti2015 data/kitti2015 --pred out/ --json scores.json",
    no_args_is_help=True,
)

_FLOW_LABELS = {"flow_optical": "F^o", "flow_rigid": "F^r", "flow": "F"}


def _fmt(v: Any, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def flow_table(result: dict[str, Any]) -> Table | None:
    """Rows F^o, F^r, F (those present); columns EPE all/noc/occ/move/static, Fl-all."""
    kinds = [k for k in ("flow_optical", "flow_rigid", "flow") if k in result]
    if not kinds:
        return None
    t = Table(
        title=f"Optical flow, {result['n']} frames (EPE px; Fl %, pooled and per-image mean)",
        caption="F^o optical, F^r rigid, F fused",
    )
    t.add_column("flow")
    for col in ("EPE-all", "EPE-noc", "EPE-occ", "EPE-move", "EPE-static", "Fl-all", "Fl/img"):
        t.add_column(col, justify="right")
    for k in kinds:
        r = result[k]
        t.add_row(
            _FLOW_LABELS[k],
            *(_fmt(r[key], 3) for key in ("epe_all", "epe_noc", "epe_occ", "epe_move", "epe_static")),
            _fmt(r["fl_all"], 2),
            _fmt(r["fl_all_per_image"], 2),
        )
    return t


def depth_table(result: dict[str, Any]) -> Table | None:
    """The Eigen columns plus D1-all (metric depth, no median scaling)."""
    r = result.get("depth")
    if r is None:
        return None
    t = Table(title="Depth (metric, no median scaling; RMSE in m, D1-all in %)")
    cols = [("Abs Rel", "abs_rel", 4), ("Sq Rel", "sq_rel", 4), ("RMSE", "rmse", 3),
            ("RMSE log", "rmse_log", 4), ("δ<1.25", "a1", 4), ("δ<1.25²", "a2", 4),
            ("δ<1.25³", "a3", 4), ("D1-all", "d1_all", 2)]
    for name, _, _ in cols:
        t.add_column(name, justify="right")
    t.add_row(*(_fmt(r[k], d) for _, k, d in cols))
    return t


def seg_table(result: dict[str, Any]) -> Table | None:
    """Pixel acc., mean acc., mean IoU, f.w. IoU of the moving/static masks."""
    r = result.get("seg")
    if r is None:
        return None
    t = Table(title="Motion segmentation")
    cols = [("Pixel Acc.", "pixel_acc"), ("Mean Acc.", "mean_acc"), ("Mean IoU", "mean_iou"), ("f.w. IoU", "fw_iou")]
    for name, _ in cols:
        t.add_column(name, justify="right")
    t.add_row(*(_fmt(r[k], 4) for _, k in cols))
    return t


def pose_table(result: dict[str, Any]) -> Table | None:
    """Mean relative-pose errors of the per-pair ``T_t1_t``."""
    r = result.get("pose")
    if r is None:
        return None
    t = Table(title="Pose T_(t+1←t)")
    for name in ("rot err (°)", "trans err (m)", "trans err (rel.)"):
        t.add_column(name, justify="right")
    t.add_row(_fmt(r["rot_err_deg"], 4), _fmt(r["trans_err_m"], 4), _fmt(r["trans_err_rel"], 4))
    return t


#: Added to the missing-models error: eval can also score existing predictions.
_NO_MODELS_HINT = ", or score existing predictions with --pred"

OutOpt = Annotated[
    Optional[Path],
    typer.Option("-o", "--out", help="Without --pred: keep the predictions in this folder, resumably (a rerun "
                 "skips the frames already done; the same layout as `effiscene infer --kitti` / `effiscene "
                 "odometry` write). Default: a temporary folder."),
]

KittiPredOpt = Annotated[
    Optional[Path],
    typer.Option("--pred", help="Predictions in KITTI submission layout (flow/, disp_0/, motion/, ...). "
                 "Without it the runtime predicts first."),
]
PosesPredOpt = Annotated[
    Optional[Path],
    typer.Option("--pred", help="Predicted camera-to-world poses, KITTI format (what `effiscene odometry` "
                 "writes). Without it the runtime predicts first."),
]


@eval_app.command("kitti2015")
@guarded
@pipeline_options
def kitti2015(
    root: Annotated[Path, typer.Argument(help="KITTI 2015 (or 2012 / synthetic) root holding training/.")],
    pred: KittiPredOpt = None,
    json_path: JsonOpt = None,
    out: OutOpt = None,
    pipe: PipelineOptions = PipelineOptions(),
    workers: WorkersOpt = 1,
    overwrite: OverwriteOpt = False,
) -> None:
    """Score flow (F^o, F^r, F), depth, motion segmentation and pose on KITTI 2015.

    Every kind whose folder exists in --pred is scored; a missing or malformed
    prediction file is an error naming it.

    Example: effiscene eval kitti2015 data/kitti2015 --pred out/ --json scores.json

    Example: effiscene eval kitti2015 data/kitti2015 --classical --size 256x832

    Example: effiscene eval kitti2015 data/kitti2015 -o pred/ --workers 2   (resumable predictions)
    """
    from effiscene.metrics.scoring import score_kitti2015

    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "no such dataset folder")
    if pred is not None and out is not None:
        raise InputError(None, "give either --pred (score existing predictions) or --out (predict into it), not both")
    if pred is not None:
        with make_progress(transient=True) as progress:
            result = score_kitti2015(root, pred, progress=progress)
    else:  # predict with the dataset runner (the code of `infer --kitti`), into --out or a temporary folder
        from effiscene.runtime.runner import KittiTask

        task = KittiTask(root, out if out is not None else Path(tempfile.mkdtemp(prefix="effiscene-eval-")))
        try:
            task.names()
            pipeline = pipe.build(hint=_NO_MODELS_HINT)
            summary, _ = run_resumable(task, pipe, pipeline, workers=workers, overwrite=overwrite)
            console.print(run_line(summary, task.out), highlight=False)
            finish_run(summary)  # scores need every frame
            with make_progress(transient=True) as progress:
                result = score_kitti2015(root, task.out, progress=progress)
        finally:
            if out is None:
                import shutil

                shutil.rmtree(task.out, ignore_errors=True)
    for table in (flow_table(result), depth_table(result), seg_table(result), pose_table(result)):
        if table is not None:
            console.print(table)
    if json_path is not None:
        write_json(json_path, result)


@eval_app.command("odometry")
@guarded
@pipeline_options
def odometry(
    root: Annotated[Path, typer.Argument(help="KITTI odometry root (sequences/SS/, poses/SS.txt).")],
    seq: Annotated[str, typer.Option("--seq", help="Sequence, e.g. 09.")] = "09",
    pred: PosesPredOpt = None,
    json_path: JsonOpt = None,
    out: OutOpt = None,
    pipe: PipelineOptions = PipelineOptions(),
    workers: WorkersOpt = 1,
    overwrite: OverwriteOpt = False,
) -> None:
    """ATE on 5-frame snippets (SfMLearner protocol, least-squares scale), mean ± std.

    Example: effiscene eval odometry data/odometry --seq 09 --pred out/poses.txt --json ate.json
    """
    from effiscene.metrics.scoring import normalise_seq, score_odometry

    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "no such dataset folder")
    seq = normalise_seq(seq)
    if pred is not None and out is not None:
        raise InputError(None, "give either --pred (score existing poses) or --out (predict into it), not both")
    if pred is not None:
        result = score_odometry(root, seq, pred)
    elif out is not None:
        from effiscene.runtime.runner import OdometryTask

        seq_dir = root / "sequences" / seq
        if not seq_dir.is_dir():
            raise InputError(seq_dir, "no such sequence folder")
        from effiscene.cli.odometry import run_sequence

        task = OdometryTask(seq_dir, out)
        task.check()
        pipeline = pipe.build(hint=_NO_MODELS_HINT)
        summary, _, poses = run_sequence(task, pipe, pipeline, workers, overwrite)
        if poses is None:
            finish_run(summary, "pairs")
        result = score_odometry(root, seq, pred_poses=poses)
    else:
        seq_dir = root / "sequences" / seq
        if not seq_dir.is_dir():
            raise InputError(seq_dir, "no such sequence folder")
        pipeline = pipe.build(hint=_NO_MODELS_HINT)
        from effiscene.runtime import predict_odometry

        with make_progress(transient=True) as progress:
            poses = predict_odometry(seq_dir, pipeline, progress=progress)
        result = score_odometry(root, seq, pred_poses=poses)
    t = Table(title=f"Odometry, sequence {seq} ({result['frames']} frames, 5-frame snippets)")
    t.add_column("ATE mean (m)", justify="right")
    t.add_column("ATE std (m)", justify="right")
    t.add_row(_fmt(result["ate_mean"], 4), _fmt(result["ate_std"], 4))
    console.print(t)
    if json_path is not None:
        write_json(json_path, result)


def register(app: typer.Typer) -> None:
    """Add the ``eval`` group to the main application."""
    app.add_typer(eval_app, name="eval")

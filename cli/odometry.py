"""``effiscene odometry SEQ_DIR -o OUT``: visual odometry over a KITTI odometry sequence.

Runs the pipeline pair by pair, resumably (``effiscene.runtime.runner``):
each pair's ``T_t1_t`` lands in ``OUT/pairs/NNNNNN.txt`` as soon as it is
done; a rerun skips the pairs already there, ``--overwrite`` starts afresh,
Ctrl-C stops after the current pair (exit 130). When every pair is done the
poses are chained from those files into camera-to-world poses of the left
camera (first pose = identity) and written as ``OUT/poses.txt`` (KITTI
format, 12 numbers a line) and ``OUT/trajectory.png`` (top-down x–z plot; the ground truth
``SEQ_DIR/../../poses/SS.txt`` is drawn too when it exists, and its 5-frame
ATE is printed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from effiscene.cli._common import JsonOpt, OverwriteOpt, PipelineOptions, WorkersOpt, console, finish_run, guarded
from effiscene.cli._common import pipeline_options, run_line, run_resumable, write_json
from effiscene.errors import InputError

__all__ = ["register", "odometry", "run_sequence", "draw_trajectory", "gt_poses_path"]


def run_sequence(task: Any, pipe: PipelineOptions, pipeline: Any, workers: int, overwrite: bool,
                 gt: np.ndarray | None = None) -> tuple[Any, str, np.ndarray | None]:
    """Run an odometry sequence resumably into ``task.out`` (``OUT/pairs/``), then, once every
    pair is done, write ``poses.txt`` and ``trajectory.png`` (``gt`` drawn beside it) and return
    ``(summary, state, poses)``; with pairs missing, remove those two files (a trajectory older
    than the pairs would mislead) and return ``poses = None``. Used by ``odometry`` and
    ``eval odometry --out``."""
    from effiscene.io import write_image, write_poses

    out = Path(task.out)
    summary, state = run_resumable(task, pipe, pipeline, workers=workers, overwrite=overwrite,
                                   description="odometry")
    console.print(run_line(summary, out, "pairs"), highlight=False)
    if not summary.complete:
        for name in ("poses.txt", "trajectory.png"):
            (out / name).unlink(missing_ok=True)
        return summary, state, None
    poses = task.chain()
    write_poses(out / "poses.txt", poses)
    title = f"sequence {task.seq_dir.resolve().name}: {len(poses)} frames"
    write_image(out / "trajectory.png", draw_trajectory(poses, None if gt is None else gt[: len(poses)], title=title))
    return summary, state, poses


def gt_poses_path(seq_dir: Path) -> Path:
    """Where KITTI keeps the ground truth of ``ROOT/sequences/SS``: ``ROOT/poses/SS.txt``."""
    seq_dir = Path(seq_dir).resolve()
    return seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"


def draw_trajectory(
    poses: np.ndarray, gt: np.ndarray | None = None, size: int = 720, title: str = ""
) -> np.ndarray:
    """Top-down plot (x right, z up the picture) of camera positions.

    Args:
        poses: ``(N, 4, 4)`` camera-to-world poses (prediction, drawn red).
        gt: optional ``(M, 4, 4)`` ground truth (drawn black).
        size: picture side in pixels.
        title: text drawn at the top-left.

    Returns:
        ``(size, size, 3)`` uint8 RGB picture.
    """
    import cv2

    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {poses.shape}")
    tracks = [("prediction", poses[:, [0, 2], 3], (0, 0, 220))]  # BGR while drawing
    if gt is not None:
        gt = np.asarray(gt, dtype=np.float64)
        if gt.ndim != 3 or gt.shape[1:] != (4, 4):
            raise ValueError(f"gt must have shape (M, 4, 4), got {gt.shape}")
        tracks.insert(0, ("ground truth", gt[:, [0, 2], 3], (0, 0, 0)))
    pts = np.concatenate([t[1] for t in tracks])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-6))
    margin = 50
    scale = (size - 2 * margin) / span
    centre = (lo + hi) / 2.0

    def to_px(xz: np.ndarray) -> np.ndarray:
        u = size / 2.0 + (xz[:, 0] - centre[0]) * scale
        v = size / 2.0 - (xz[:, 1] - centre[1]) * scale
        return np.round(np.stack([u, v], axis=1)).astype(np.int32)

    img = np.full((size, size, 3), 255, np.uint8)
    for k, (name, xz, colour) in enumerate(tracks):
        px = to_px(xz)
        cv2.polylines(img, [px.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), 5, colour, -1, cv2.LINE_AA)
        cv2.putText(img, name, (12, size - 16 - 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 1, cv2.LINE_AA)
    # scale bar: a round length about a fifth of the span
    bar = 10 ** np.floor(np.log10(span / 5.0)) if span > 0 else 1.0
    bx = int(round(bar * scale))
    cv2.line(img, (size - margin - bx, size - 20), (size - margin, size - 20), (80, 80, 80), 2)
    cv2.putText(img, f"{bar:g} m", (size - margin - bx, size - 28), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (80, 80, 80), 1)
    cv2.putText(img, title or "top view (x right, z up)", (12, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (40, 40, 40), 1)
    return np.ascontiguousarray(img[..., ::-1])


@guarded
@pipeline_options
def odometry(
    seq_dir: Annotated[Path, typer.Argument(help="KITTI odometry sequence folder (image_2/, image_3/, calib.txt).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder (poses.txt, trajectory.png).")],
    pipe: PipelineOptions = PipelineOptions(),
    workers: WorkersOpt = 1,
    overwrite: OverwriteOpt = False,
    json_path: JsonOpt = None,
) -> None:
    """Chain pairwise poses over a KITTI odometry sequence into OUT/poses.txt and draw OUT/trajectory.png.

    Each pair's pose is written to OUT/pairs/ as soon as it is done: a rerun on
    the same OUT resumes (OUT/run.json records the models and options; another
    set is refused), --overwrite starts afresh, Ctrl-C stops after the current
    pair (exit 130), a pair that fails is reported and skipped (exit 1, no
    poses.txt). The ground truth ROOT/poses/SS.txt, when it exists, is drawn
    beside the prediction and scored (5-frame ATE).

    Example: effiscene odometry data/odometry/sequences/09 -o out/09 --threads 2
    """
    from effiscene.io import read_poses
    from effiscene.runtime.runner import OdometryTask

    seq_dir = Path(seq_dir)
    out = Path(out)
    task = OdometryTask(seq_dir, out)  # fail early, before loading models
    task.check()  # one calibration for the whole sequence: checked against the images once
    lefts = task.lefts
    gt_path = gt_poses_path(seq_dir)
    gt = read_poses(gt_path) if gt_path.is_file() else None
    if gt is not None and len(gt) < len(lefts):
        raise InputError(gt_path, f"has {len(gt)} poses but the sequence has {len(lefts)} frames")
    pipeline = pipe.build()
    summary, state, poses = run_sequence(task, pipe, pipeline, workers, overwrite, gt)
    result: dict[str, Any] = {"frames": len(lefts), "run": {**summary.as_dict(), "state": state}}
    if poses is None:
        if json_path is not None:
            write_json(json_path, result)
        finish_run(summary, "pairs")
    result.update(frames=int(len(poses)), poses=str(out / "poses.txt"))
    if gt is not None and len(poses) >= 5:
        from effiscene.metrics import ate_5frame

        mean, std = ate_5frame(poses, gt[: len(poses)])
        result.update({"ate_mean": mean, "ate_std": std})
    msg = f"{len(poses)} poses → {out / 'poses.txt'}"
    if "ate_mean" in result:
        msg += f"  (5-frame ATE {result['ate_mean']:.4f} ± {result['ate_std']:.4f} m)"
    console.print(msg, highlight=False)
    if json_path is not None:
        write_json(json_path, result)


def register(app: typer.Typer) -> None:
    """Add ``odometry`` to the effiscene app."""
    app.command("odometry", no_args_is_help=True)(odometry)

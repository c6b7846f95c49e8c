"""``effiscene odometry SEQ_DIR -o OUT``: visual odometry over a KITTI odometry sequence.

Chains the pipeline's pairwise ``T_t1_t`` into camera-to-world poses of the
left camera (``effiscene.runtime.batch.predict_odometry``; first pose = identity)
and writes ``OUT/poses.txt`` (KITTI format, 12 numbers a line) and
``OUT/trajectory.png`` (top-down x–z plot; the ground truth
``SEQ_DIR/../../poses/SS.txt`` is drawn too when it exists, and its 5-frame
ATE is printed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from effiscene.cli._common import (
    JsonOpt,
    ModelsOpt,
    ThreadsOpt,
    console,
    guarded,
    make_progress,
    staged_output,
    write_json,
)
from effiscene.errors import InputError

__all__ = ["register", "odometry", "draw_trajectory", "gt_poses_path"]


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
def odometry(
    seq_dir: Annotated[Path, typer.Argument(help="KITTI odometry sequence folder (image_2/, image_3/, calib.txt).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder (poses.txt, trajectory.png).")],
    models: ModelsOpt = None,
    threads: ThreadsOpt = None,  # type: ignore[assignment]  # None: $EFFISCENE_THREADS or 2
    variant: Annotated[str, typer.Option("--variant", help="Pose by 'pnp' or 'dnn' (PoseNet).")] = "pnp",
    classical: Annotated[
        bool, typer.Option("--classical", help="OpenCV DIS flow + SGBM stereo instead of the networks (no models).")
    ] = False,
    int8: Annotated[bool, typer.Option("--int8", help="Use the *.int8.onnx models where they exist.")] = False,
    size: Annotated[Optional[str], typer.Option("--size", help="Working size to aim at, HxW.")] = None,
    json_path: JsonOpt = None,
) -> None:
    """Chain pairwise poses over a KITTI odometry sequence into OUT/poses.txt and draw OUT/trajectory.png.

    The ground truth ROOT/poses/SS.txt, when it exists, is drawn beside the
    prediction and scored (5-frame ATE).

    Example: effiscene odometry data/odometry/sequences/09 -o out/09 --threads 2
    """
    from effiscene.cli.infer import build_pipeline, parse_size
    from effiscene.io import read_poses, write_image, write_poses
    from effiscene.runtime.batch import odometry_frames, predict_odometry

    seq_dir = Path(seq_dir)
    lefts, _, _ = odometry_frames(seq_dir)  # fail early, before loading models
    gt_path = gt_poses_path(seq_dir)
    gt = read_poses(gt_path) if gt_path.is_file() else None
    if gt is not None and len(gt) < len(lefts):
        raise InputError(gt_path, f"has {len(gt)} poses but the sequence has {len(lefts)} frames")
    pipeline = build_pipeline(models, threads, variant, classical, int8, parse_size(size))
    with staged_output(out) as tmp:
        with make_progress() as progress:
            poses = predict_odometry(seq_dir, pipeline, progress=progress)
        write_poses(tmp / "poses.txt", poses)
        title = f"sequence {seq_dir.resolve().name}: {len(poses)} frames"
        write_image(tmp / "trajectory.png", draw_trajectory(poses, None if gt is None else gt[: len(poses)], title=title))
    summary: dict[str, Any] = {"frames": int(len(poses)), "poses": str(Path(out) / "poses.txt")}
    if gt is not None and len(poses) >= 5:
        from effiscene.metrics import ate_5frame

        mean, std = ate_5frame(poses, gt[: len(poses)])
        summary.update({"ate_mean": mean, "ate_std": std})
    msg = f"{len(poses)} poses → {Path(out) / 'poses.txt'}"
    if "ate_mean" in summary:
        msg += f"  (5-frame ATE {summary['ate_mean']:.4f} ± {summary['ate_std']:.4f} m)"
    console.print(msg, highlight=False)
    if json_path is not None:
        write_json(json_path, summary)


def register(app: typer.Typer) -> None:
    """Add ``odometry`` to the effiscene app."""
    app.command("odometry", no_args_is_help=True)(odometry)

"""Running the pipeline over a dataset (no torch).

- :func:`predict_kitti`: a KITTI 2015 / 2012 (or ``effiscene synth``) layout →
  the submission layout (docs/DESIGN.md §6)::

      OUT/flow/NNNNNN_10.png          fused flow, KITTI flow PNG
      OUT/disp_0/NNNNNN_10.png        disparity of left t, KITTI disparity PNG
      OUT/flow_optical/NNNNNN_10.png  F^o
      OUT/flow_rigid/NNNNNN_10.png    F^r
      OUT/motion/NNNNNN_10.png        uint8, 255 = moving
      OUT/pose/NNNNNN.txt             3×4 T_t1_t

- :func:`predict_odometry`: a KITTI odometry sequence folder
  (``SEQ_DIR/image_2``, ``image_3``, ``calib.txt``) → ``(N, 4, 4)`` camera-to-world
  poses of the left camera, chained from the pairwise ``T_t1_t``:
  ``T_w_t1 = T_w_t @ inv(T_t1_t)``, the first pose the identity.

``progress`` is optional: a ``rich.progress.Progress`` (a task is added to it
and advanced per item) or a callable ``progress(done, total, name)`` called
once before the first item (``done = 0``) and after each item.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from effiscene.errors import InputError
from effiscene.progress import reporter as _reporter

__all__ = ["SUBMISSION_DIRS", "kitti_frame_paths", "write_kitti_frame", "predict_kitti", "predict_odometry", "chain_poses", "odometry_frames"]

#: Folders of the submission layout.
SUBMISSION_DIRS = ("flow", "disp_0", "flow_optical", "flow_rigid", "motion", "pose")

Progress = Optional[Any]


def _stem(name: str) -> str:
    """``"000007"`` or ``"000007_10"`` → ``"000007"``."""
    name = Path(str(name)).stem
    return name[:-3] if name.endswith("_10") else name


def kitti_frame_paths(out_dir: str | os.PathLike[str], stem: str) -> dict[str, Path]:
    """The submission-layout files of frame ``stem``, by folder (``"pose"`` is ``pose/STEM.txt``)."""
    out = Path(out_dir)
    p = {d: out / d / f"{stem}_10.png" for d in SUBMISSION_DIRS if d != "pose"}
    p["pose"] = out / "pose" / f"{stem}.txt"
    return p


def write_kitti_frame(out_dir: str | os.PathLike[str], stem: str, r) -> dict[str, Path]:
    """Write one :class:`~effiscene.runtime.result.SceneResult` into the submission layout
    (each file atomically; folders created). Returns :func:`kitti_frame_paths`."""
    from effiscene.io import write_disp_png, write_flow_png, write_image, write_pose_3x4

    p = kitti_frame_paths(out_dir, stem)
    write_flow_png(p["flow"], r.flow)
    write_disp_png(p["disp_0"], r.disp)
    write_flow_png(p["flow_optical"], r.flow_optical)
    write_flow_png(p["flow_rigid"], r.flow_rigid, valid=r.rigid_valid)
    write_image(p["motion"], r.moving.astype(np.uint8) * 255)
    write_pose_3x4(p["pose"], r.T_t1_t)
    return p


def predict_kitti(
    root: str | os.PathLike[str], out_dir: str | os.PathLike[str], pipeline, progress: Progress = None
) -> list[str]:
    """Run ``pipeline`` over every pair of ``effiscene.data.Kitti2015(root)`` and write the submission layout.

    Args:
        root: dataset root (with ``training/``).
        out_dir: destination folder (created; existing files are overwritten).
        pipeline: a :class:`~effiscene.runtime.pipeline.Pipeline` (or anything with the same call).
        progress: optional rich Progress or ``progress(done, total, name)``.

    Returns:
        One record per frame, in dataset order: ``{"name": "NNNNNN", "pose_valid",
        "pnp_inliers", "timings_ms"}``.
    """
    from effiscene.data import Kitti2015
    from effiscene.runtime.checks import check_calibration, check_image_size

    ds = Kitti2015(root, load_gt=False)
    n = len(ds)
    if n == 0:
        raise InputError(root, "no frame pairs found (expected training/image_2/NNNNNN_10.png …)")
    out = Path(out_dir)
    for d in SUBMISSION_DIRS:
        (out / d).mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    report = _reporter(progress, "infer", n)
    report(0, n, "")
    for i in range(n):
        s = ds[i]
        stem = _stem(s.name)
        hw = s.left_t.shape[:2]
        check_image_size(hw, ds.left_dir / f"{stem}_10.png")
        check_calibration(s.K, s.baseline, hw, ds.calib_path(stem))
        r = pipeline(s.left_t, s.left_t1, s.right_t, s.K, s.baseline)
        write_kitti_frame(out, stem, r)
        records.append(
            {"name": stem, "pose_valid": bool(r.pose_valid), "pnp_inliers": int(r.pnp_inliers),
             "timings_ms": dict(r.timings_ms)}
        )
        report(i + 1, n, stem)
    return records


def chain_poses(rel: np.ndarray | list[np.ndarray]) -> np.ndarray:
    """Camera-to-world poses from pairwise ``T_t1_t``: ``(N−1, 4, 4)`` → ``(N, 4, 4)``.

    ``T_w_0 = I`` and ``T_w_{t+1} = T_w_t @ inv(T_{t+1←t})``.
    """
    from effiscene.geometry.pose import invert

    rel = np.asarray(rel, dtype=np.float64).reshape(-1, 4, 4)
    out = np.empty((len(rel) + 1, 4, 4))
    out[0] = np.eye(4)
    for i, T in enumerate(rel):
        out[i + 1] = out[i] @ invert(T)
    return out


def odometry_frames(seq_dir: str | os.PathLike[str]) -> tuple[list[Path], list[Path], Path]:
    """The left and right frame files and the ``calib.txt`` of a KITTI odometry sequence folder.

    Raises:
        InputError: the folder, ``image_2``, ``image_3`` or ``calib.txt`` is missing, fewer
            than 2 frames, or a left frame has no right twin.
    """
    seq = Path(seq_dir)
    if not seq.is_dir():
        raise InputError(seq, "no such sequence folder")
    left_dir, right_dir, calib = seq / "image_2", seq / "image_3", seq / "calib.txt"
    for p in (left_dir, right_dir):
        if not p.is_dir():
            raise InputError(p, "no such folder (a KITTI odometry sequence has image_2/ and image_3/)")
    if not calib.is_file():
        raise InputError(calib, "no such file (a KITTI odometry sequence has calib.txt)")
    lefts = sorted(p for p in left_dir.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if len(lefts) < 2:
        raise InputError(left_dir, f"needs at least 2 frames, found {len(lefts)}")
    rights = [right_dir / p.name for p in lefts]
    for r in rights:
        if not r.is_file():
            raise InputError(r, "no such file (every left frame needs its right twin)")
    return lefts, rights, calib


def predict_odometry(seq_dir: str | os.PathLike[str], pipeline, progress: Progress = None) -> np.ndarray:
    """Chain the pipeline's pairwise poses over a KITTI odometry sequence.

    Args:
        seq_dir: ``ROOT/sequences/SS`` with ``image_2/``, ``image_3/`` and ``calib.txt``.
        pipeline: a :class:`~effiscene.runtime.pipeline.Pipeline`.
        progress: optional rich Progress or ``progress(done, total, name)`` over the N−1 pairs.

    Returns:
        ``(N, 4, 4)`` float64 camera-to-world poses of the left camera (first = identity).
    """
    from effiscene.io import read_calib, read_image

    from effiscene.runtime.checks import check_calibration, check_image_size

    lefts, rights, calib_path = odometry_frames(seq_dir)
    calib = read_calib(calib_path)
    n = len(lefts) - 1
    rel = []
    prev = read_image(lefts[0])
    shape = prev.shape
    check_image_size(shape[:2], lefts[0])
    check_calibration(calib.K, calib.baseline, shape[:2], calib_path)
    report = _reporter(progress, "odometry", n)
    report(0, n, "")
    for i in range(n):
        cur = read_image(lefts[i + 1])
        right = read_image(rights[i])
        for p, a in ((lefts[i + 1], cur), (rights[i], right)):
            if a.shape != shape:
                raise InputError(p, f"size {a.shape[1]}x{a.shape[0]} differs from {lefts[0].name} ({shape[1]}x{shape[0]})")
        r = pipeline(prev, cur, right, calib.K, calib.baseline)
        rel.append(r.T_t1_t)
        prev = cur
        report(i + 1, n, lefts[i + 1].stem)
    return chain_poses(rel)

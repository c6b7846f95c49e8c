"""Score a prediction folder (KITTI submission layout) against a dataset.

``score_kitti2015`` reads the ground truth through ``effiscene.data.Kitti2015``
(KITTI 2015 / 2012 or the synthetic layout) and the predictions from

```
PRED/flow/NNNNNN_10.png          fused flow F         (KITTI flow PNG)
PRED/flow_optical/NNNNNN_10.png  optical flow F^o
PRED/flow_rigid/NNNNNN_10.png    rigid flow F^r
PRED/disp_0/NNNNNN_10.png        disparity of left t  (KITTI disparity PNG)
PRED/motion/NNNNNN_10.png        uint8, > 127 = moving
PRED/pose/NNNNNN.txt             3×4 T_t1_t, metres
```

Every kind whose folder exists is scored (a folder that exists must hold a
file for every frame: a missing or malformed one raises ``InputError`` /
``FormatError`` naming it). Pixels a prediction marks invalid (flow PNG
valid bit 0, disparity 0) are filled as the KITTI devkit does
(``interpolate_background``: row-wise minimum of the neighbours, border
extrapolation) before scoring, so sparse methods are scored densely, as on
the KITTI server. Predicted depth is ``fx·B / disp`` of that dense disparity
with the frame's own calibration;
GT depth is ``fx·B / disp_occ_0`` on its valid pixels. Segmentation is
scored on every pixel (``obj_map`` is dense: 0 = static). Pose is scored
when the dataset carries ``pose/`` (synthetic scenes) and the prediction
does. The protocols are in the ``effiscene.metrics`` modules.

The result has exactly docs/DESIGN.md §6's keys: ``n`` and the sections
``flow``, ``flow_optical``, ``flow_rigid``, ``depth``, ``seg``, ``pose``
(absent when not computed).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from effiscene.errors import FormatError, InputError
from effiscene.metrics.depth import DepthAccumulator
from effiscene.metrics.flow import FlowAccumulator, interpolate_background
from effiscene.metrics.odometry import ate_5frame
from effiscene.metrics.pose import PoseAccumulator
from effiscene.metrics.seg import SegAccumulator

__all__ = [
    "FLOW_KINDS",
    "score_kitti2015",
    "score_odometry",
    "read_motion_png",
    "frame_id",
    "normalise_seq",
]

#: result section → prediction sub-folder, in the order the tables show them.
FLOW_KINDS = {"flow_optical": "flow_optical", "flow_rigid": "flow_rigid", "flow": "flow"}
_SECTION_ORDER = ("flow", "flow_optical", "flow_rigid", "depth", "seg", "pose")


def frame_id(name: str) -> str:
    """``"000012"`` from a sample name such as ``"000012"`` or ``"000012_10"``."""
    m = re.fullmatch(r"(.+?)(?:_1[01])?(?:\.png)?", str(name))
    return m.group(1) if m else str(name)


def normalise_seq(seq: str | int) -> str:
    """KITTI odometry sequence name with two digits: ``9`` / ``"9"`` → ``"09"``."""
    s = str(seq).strip()
    return f"{int(s):02d}" if s.isdigit() else s


def read_motion_png(path: Path) -> np.ndarray:
    """Read a predicted motion mask: ``(H, W)`` bool, True where the uint8 value > 127.

    A single-channel 8-bit PNG is expected (3 equal channels are accepted);
    anything else raises ``FormatError`` naming the file and what it holds.
    """
    from effiscene.io.images import decode_unchanged, describe_array

    img = decode_unchanged(path)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))):
        raise FormatError(path, f"not an 8-bit motion mask PNG (got {describe_array(img)})")
    if img.ndim == 3:
        img = img[..., 0]
    return img > 127


def _require(path: Path) -> Path:
    if not path.is_file():
        raise InputError(path, "no such file (prediction missing for this frame)")
    return path


def _check_hw(path: Path, arr: np.ndarray, hw: tuple[int, int]) -> None:
    if arr.shape[:2] != hw:
        raise FormatError(
            path, f"is {arr.shape[0]}×{arr.shape[1]} (H×W), the ground truth is {hw[0]}×{hw[1]}"
        )


def _advance(progress: Any, task: Any, i: int, n: int, name: str) -> None:
    if progress is None:
        return
    if task is not None:
        progress.update(task, advance=1, status=name)
    elif callable(progress):
        progress(i + 1, n, name)


def score_kitti2015(
    root: str | Path,
    pred_dir: str | Path,
    progress: Any = None,
    *,
    split: str = "training",
) -> dict[str, Any]:
    """Score the predictions in ``pred_dir`` against the dataset at ``root``.

    Args:
        root: KITTI 2015 / 2012 / synthetic layout root (``root/training/…``).
        pred_dir: folder in the KITTI submission layout (module docstring).
        progress: optional ``rich.progress.Progress`` (a task over the frames
            is added to it) or a callable ``progress(done, total, name)``.
        split: dataset split folder, ``"training"`` by default.

    Returns:
        ``{"n": N, "flow": {...}, "flow_optical": {...}, "flow_rigid": {...},
        "depth": {...}, "seg": {...}, "pose": {...}}`` with the sections whose
        predictions exist (docs/DESIGN.md §6 keys; ``None`` for an empty pixel set).

    Raises:
        InputError: no prediction folder, a missing prediction file or no
            ground truth for a scored kind. FormatError: a malformed file.
    """
    from effiscene.data import Kitti2015
    from effiscene.geometry.camera import disp_to_depth
    from effiscene.io import read_disp_png, read_flow_png, read_pose_3x4

    root = Path(root)
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise InputError(pred_dir, "no such prediction folder")
    flow_kinds = {k: pred_dir / sub for k, sub in FLOW_KINDS.items() if (pred_dir / sub).is_dir()}
    disp_dir = pred_dir / "disp_0"
    motion_dir = pred_dir / "motion"
    pose_dir = pred_dir / "pose"
    do_depth, do_seg, do_pose = disp_dir.is_dir(), motion_dir.is_dir(), pose_dir.is_dir()
    if not (flow_kinds or do_depth or do_seg or do_pose):
        raise InputError(
            pred_dir,
            "holds no predictions (expected flow/, flow_optical/, flow_rigid/, disp_0/, motion/ or pose/)",
        )

    ds = Kitti2015(root, split=split)
    n = len(ds)
    if n == 0:
        raise InputError(root, f"no frames found in the {split} split")

    flow_acc = {k: FlowAccumulator() for k in flow_kinds}
    depth_acc = DepthAccumulator()
    seg_acc = SegAccumulator()
    pose_acc = PoseAccumulator()
    pose_seen = False

    task = None
    if progress is not None and hasattr(progress, "add_task"):
        task = progress.add_task("scoring", total=n, status="")

    for i in range(n):
        s = ds[i]
        fid = frame_id(s.name)
        png = f"{fid}_10.png"
        if flow_kinds:
            if s.flow_occ is None or s.valid_occ is None:
                raise InputError(root, f"frame {fid} has no flow ground truth (flow_occ)")
            hw = s.valid_occ.shape
            gt_noc = s.flow_noc if s.flow_noc is not None else s.flow_occ
            valid_noc = s.valid_noc if s.valid_noc is not None else s.valid_occ
            for kind, folder in flow_kinds.items():
                path = _require(folder / png)
                pred, pvalid = read_flow_png(path)
                _check_hw(path, pred, hw)
                pred = interpolate_background(pred, pvalid)
                flow_acc[kind].add(pred, s.flow_occ, s.valid_occ, gt_noc, valid_noc, s.obj_map)
        if do_depth:
            if s.disp is None or s.valid_disp is None:
                raise InputError(root, f"frame {fid} has no disparity ground truth (disp_occ_0)")
            path = _require(disp_dir / png)
            pred_disp, pvalid = read_disp_png(path)
            _check_hw(path, pred_disp, s.disp.shape)
            pred_disp = interpolate_background(pred_disp, pvalid)
            fx = float(s.K[0, 0])
            gt_depth = disp_to_depth(s.disp.astype(np.float64), fx, s.baseline)
            pred_depth = disp_to_depth(pred_disp.astype(np.float64), fx, s.baseline)
            depth_acc.add(pred_depth, gt_depth, s.valid_disp, pred_disp, s.disp)
        if do_seg:
            if s.obj_map is None:
                raise InputError(root, f"frame {fid} has no motion ground truth (obj_map)")
            path = _require(motion_dir / png)
            pred_mov = read_motion_png(path)
            _check_hw(path, pred_mov, s.obj_map.shape)
            seg_acc.add(pred_mov, np.asarray(s.obj_map) > 0)
        if do_pose and s.T_t1_t is not None:
            path = _require(pose_dir / f"{fid}.txt")
            pose_acc.add(read_pose_3x4(path), s.T_t1_t)
            pose_seen = True
        _advance(progress, task, i, n, fid)

    result: dict[str, Any] = {"n": n}
    sections: dict[str, dict[str, Any]] = {k: a.result() for k, a in flow_acc.items()}
    if do_depth:
        sections["depth"] = depth_acc.result()
    if do_seg:
        sections["seg"] = seg_acc.result()
    if pose_seen:
        sections["pose"] = pose_acc.result()
    for key in _SECTION_ORDER:
        if key in sections:
            result[key] = sections[key]
    return result


def score_odometry(
    root: str | Path,
    seq: str | int,
    pred_poses_path: str | Path | None = None,
    *,
    pred_poses: np.ndarray | None = None,
) -> dict[str, Any]:
    """ATE on 5-frame snippets of a KITTI odometry sequence.

    Args:
        root: odometry root holding ``poses/SS.txt`` (camera-to-world of the
            left camera, KITTI format).
        seq: sequence, e.g. ``"09"`` (``9`` is accepted).
        pred_poses_path: predicted camera-to-world poses in KITTI format, one
            per frame (what ``effiscene odometry`` writes as ``poses.txt``).
        pred_poses: or the ``(N, 4, 4)`` array itself (e.g. from the runtime).

    Returns:
        ``{"frames": N, "ate_mean": m, "ate_std": s}`` in metres.

    Raises:
        InputError: missing GT or prediction file; FormatError: malformed
            file or a pose count that differs from the ground truth.
    """
    from effiscene.io import read_poses

    seq = normalise_seq(seq)
    gt_path = Path(root) / "poses" / f"{seq}.txt"
    if not gt_path.is_file():
        raise InputError(gt_path, "no such file (ground-truth poses of the sequence)")
    gt = read_poses(gt_path)
    where: Any
    if pred_poses is None:
        if pred_poses_path is None:
            raise ValueError("give pred_poses_path or pred_poses")
        where = Path(pred_poses_path)
        if not where.is_file():
            raise InputError(where, "no such file (predicted poses)")
        pred = read_poses(where)
    else:
        where = "predicted trajectory"
        pred = np.asarray(pred_poses, dtype=np.float64)
        if pred.ndim != 3 or pred.shape[1:] not in ((4, 4), (3, 4)):
            raise ValueError(f"pred_poses must be (N, 4, 4), got shape {pred.shape}")
    if pred.shape[0] != gt.shape[0]:
        raise FormatError(where, f"has {pred.shape[0]} poses, the ground truth {gt_path} has {gt.shape[0]}")
    if gt.shape[0] < 5:
        raise InputError(gt_path, f"has {gt.shape[0]} poses, at least 5 are needed for 5-frame snippets")
    mean, std = ate_5frame(pred, gt)
    return {"frames": int(gt.shape[0]), "ate_mean": mean, "ate_std": std}


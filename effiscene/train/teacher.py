"""Targets computed once per training pair: the teacher's flows of L_t and PoseNet's poses of L_p.

**Teacher flows.**
Running the teacher FlowCNN (RAFT-small, 12 iterations) on every batch cost more than
the rest of a FastFlowCNN training step (0.33 instead of 0.75 steps/s at 128×416,
batch 4, 2 threads). Its flows do not depend on the photometric augmentation, and the
geometric one is a crop of a fixed canvas: every training sample is resized to
``crop_canvas(size, crop_scale)`` and cropped at a random offset
(:func:`effiscene.train.dataset.augment_params`). So the teacher runs once per pair on
the clean frames resized to that canvas, and a sample's teacher flows are the same
crop of the canvas flows (a crop does not change flow values).

Cache layout (a folder): ``flows.npy`` ``(N, 4, Hc, Wc)`` float16 — forward (t → t+1)
and backward flow of each training pair, in canvas pixels — and ``meta.json``: the
format, the teacher file, the sha256 of its FlowCNN (weights and construction, not
the file: a checkpoint that gains another network, as ``models/weights.pt`` gained
PoseNet, keeps its cache), the data root, the canvas and the dataset indices of the N
rows. A cache whose meta does not match the run is refused
(delete it to rebuild). :func:`ensure_teacher_cache` builds it atomically (a
temporary folder renamed at the end).

**Pose targets** (:func:`ensure_pose_targets`): the runtime's PnP pose of each training
pair with the shipped networks, what PoseNet learns to regress (L_p,
:func:`effiscene.losses.distill.pose_distillation_loss`).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from effiscene.errors import InputError
from effiscene.io.atomic import file_sha256
from effiscene.progress import reporter

__all__ = [
    "CACHE_FORMAT", "crop_canvas", "TeacherCache", "ensure_teacher_cache",
    "POSE_FORMAT", "pose6_from_matrix", "PoseTargets", "ensure_pose_targets",
]

CACHE_FORMAT = 1


def crop_canvas(size: Sequence[int], crop_scale: float) -> tuple[int, int]:
    """``(Hc, Wc)`` every training sample of ``size = (H, W)`` is resized to before its random crop."""
    H, W = int(size[0]), int(size[1])
    s = float(crop_scale)
    return max(H, int(round(H * s))), max(W, int(round(W * s)))


def _open_matching(path: Path, want: dict[str, Any], opener: Callable[[Path], Any], what: str) -> Any:
    """``opener(path)`` when the folder exists and its meta.json agrees with ``want``, None when it
    does not exist; another run's folder is refused (InputError naming the keys that differ)."""
    if not path.exists():
        return None
    opened = opener(path)
    diff = [k for k in want if opened.meta.get(k) != want[k]]
    if diff:
        raise InputError(path, f"{what} made for another {', '.join(diff)}; delete the folder to rebuild")
    return opened


def _partial_folder(path: Path) -> Path:
    """A fresh ``PATH.partial`` folder to build into (an earlier interrupted build is discarded)."""
    tmp = path.with_name(path.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def _publish(tmp: Path, path: Path, meta: dict[str, Any]) -> None:
    """Write ``meta.json`` last and rename the finished folder into place (atomic)."""
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    os.replace(tmp, path)


class TeacherCache:
    """A built cache (see the module docstring); ``crop(index, oy, ox, H, W) -> (fw, bw)``, each ``(2, H, W)`` float32."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self.meta = json.loads((self.path / "meta.json").read_text())
            self.flows = np.load(self.path / "flows.npy", mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise InputError(self.path, f"not a teacher cache ({exc})") from None
        self.canvas = tuple(int(v) for v in self.meta["canvas"])
        self.row = {int(i): r for r, i in enumerate(self.meta["indices"])}
        if self.flows.shape != (len(self.row), 4, *self.canvas):
            raise InputError(self.path, f"flows.npy has shape {self.flows.shape}, meta.json says "
                             f"{(len(self.row), 4, *self.canvas)}")

    def crop(self, index: int, oy: int, ox: int, H: int, W: int,
             canvas: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Forward and backward flow ``(2, H, W)`` of pair ``index`` under the crop at ``(oy, ox)``.

        ``canvas``: the run's canvas when it is not the cache's (``data.teacher_size``): the
        pair's canvas flows are first resized to it, their values scaled by the same factors
        (:func:`effiscene.runtime.backends.resize_flow`), then cropped.
        """
        if int(index) not in self.row:
            raise InputError(self.path, f"has no teacher flows for pair {index}")
        row = self.row[int(index)]
        if canvas is None or tuple(int(v) for v in canvas) == self.canvas:
            f = np.asarray(self.flows[row, :, oy : oy + H, ox : ox + W], dtype=np.float32)
            return f[:2], f[2:]
        from effiscene.runtime.backends import resize_flow

        hw = (int(canvas[0]), int(canvas[1]))
        full = np.asarray(self.flows[row], dtype=np.float32)
        fw, bw = (resize_flow(full[k : k + 2].transpose(1, 2, 0), hw)[oy : oy + H, ox : ox + W] for k in (0, 2))
        return (np.ascontiguousarray(fw.transpose(2, 0, 1)), np.ascontiguousarray(bw.transpose(2, 0, 1)))


def flow_net_sha256(checkpoint: str | os.PathLike[str]) -> str:
    """sha256 of a checkpoint's FlowCNN: its construction record and every tensor, by name."""
    import hashlib

    from effiscene.train.checkpoint import load_checkpoint

    rec = (load_checkpoint(checkpoint).get("nets") or {}).get("flow")
    if rec is None:
        raise InputError(checkpoint, "holds no flow network to be a teacher")
    h = hashlib.sha256()
    h.update(json.dumps({k: v for k, v in rec.items() if k != "state_dict"}, sort_keys=True, default=str).encode())
    for name in sorted(rec["state_dict"]):
        t = rec["state_dict"][name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _expected_meta(teacher: Path, root: str, canvas: tuple[int, int], indices: Sequence[int]) -> dict[str, Any]:
    return {"format": CACHE_FORMAT, "teacher": str(teacher), "teacher_flow_sha256": flow_net_sha256(teacher),
            "data_root": str(Path(root).resolve()), "canvas": list(canvas), "indices": [int(i) for i in indices]}


def ensure_teacher_cache(
    path: str | os.PathLike[str],
    teacher: str | os.PathLike[str],
    base: Any,
    indices: Sequence[int],
    canvas: tuple[int, int],
    data_root: str,
    *,
    batch: int = 4,
    progress: Any = None,
) -> TeacherCache:
    """Open the cache at ``path``, building it first when it does not exist.

    Args:
        path: the cache folder.
        teacher: checkpoint (or ``weights.pt``) whose FlowCNN is the teacher.
        base: the dataset reader; indices: its pairs to cache (the training split).
        canvas: :func:`crop_canvas` of the run; data_root: the dataset folder (recorded).
        batch: pairs per teacher call; progress: see :mod:`effiscene.progress`.

    Raises:
        InputError: an existing cache was made for another teacher, data, canvas or split.
    """
    from effiscene.data.transforms import resize_image
    from effiscene.nn.common import pad_to, unpad
    from effiscene.train.checkpoint import load_nets

    path, teacher = Path(path), Path(teacher)
    want = _expected_meta(teacher, data_root, canvas, indices)
    cache = _open_matching(path, want, TeacherCache, "teacher cache")
    if cache is not None:
        return cache
    net = load_nets(teacher, require=("flow",))["flow"].eval()
    div = int(getattr(net, "size_divisor", 8))
    tmp = _partial_folder(path)
    flows = np.lib.format.open_memmap(tmp / "flows.npy", mode="w+", dtype=np.float16, shape=(len(indices), 4, *canvas))
    report = reporter(progress, "teacher flows", len(indices))
    t = lambda im: torch.from_numpy(np.ascontiguousarray(resize_image(im, canvas).transpose(2, 0, 1), dtype=np.float32))
    with torch.inference_mode():
        for start in range(0, len(indices), batch):
            chunk = [base[int(i)] for i in indices[start : start + batch]]
            a = torch.stack([t(s.left_t) for s in chunk])
            b = torch.stack([t(s.left_t1) for s in chunk])
            x1, pad = pad_to(torch.cat([a, b]), div)
            x2, _ = pad_to(torch.cat([b, a]), div)
            f = unpad(net(x1, x2), pad).numpy()
            n = len(chunk)
            flows[start : start + n, :2] = f[:n]
            flows[start : start + n, 2:] = f[n:]
            report(start + n, len(indices), chunk[-1].name)
    flows.flush()
    del flows
    _publish(tmp, path, want)
    return TeacherCache(path)


# ----------------------------------------------------------------------------- pose targets

POSE_FORMAT = 1


def pose6_from_matrix(T: np.ndarray) -> np.ndarray:
    """``(4, 4)`` ``T_t1_t`` → ``(6,)`` float32 ``(rx, ry, rz, tx, ty, tz)`` (axis-angle, metres): PoseNet's output form."""
    import cv2

    rvec, _ = cv2.Rodrigues(np.asarray(T, dtype=np.float64)[:3, :3])
    return np.concatenate([rvec.reshape(3), np.asarray(T, dtype=np.float64)[:3, 3]]).astype(np.float32)


class PoseTargets:
    """Built pose targets: ``get(index) -> (pose6 (6,) float32, valid bool)``; see :func:`ensure_pose_targets`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self.meta = json.loads((self.path / "meta.json").read_text())
            data = np.load(self.path / "poses.npz")
            self.pose6, self.valid = data["pose6"], data["valid"]
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(self.path, f"not a pose-target folder ({exc})") from None
        self.row = {int(i): r for r, i in enumerate(self.meta["indices"])}
        if self.pose6.shape != (len(self.row), 6) or self.valid.shape != (len(self.row),):
            raise InputError(self.path, f"poses.npz holds {self.pose6.shape} / {self.valid.shape}, meta.json {len(self.row)} pairs")

    def get(self, index: int) -> tuple[np.ndarray, bool]:
        if int(index) not in self.row:
            raise InputError(self.path, f"has no pose target for pair {index}")
        r = self.row[int(index)]
        return self.pose6[r].astype(np.float32), bool(self.valid[r])

    def prior(self, indices: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """``(median (6,), std (6,))`` of the valid targets of ``indices``: PoseNet's output prior.

        A component whose std is zero (or with fewer than two valid targets) gets 1e-3,
        so that the network can still move it.
        """
        rows = [self.row[int(i)] for i in indices if int(i) in self.row]
        p = self.pose6[rows][self.valid[rows]].astype(np.float64)
        if len(p) < 2:
            raise InputError(self.path, f"only {len(p)} valid pose target(s) among {len(indices)} training pairs")
        return np.median(p, axis=0).astype(np.float32), np.maximum(p.std(axis=0), 1e-3).astype(np.float32)


def ensure_pose_targets(
    path: str | os.PathLike[str],
    models_dir: str | os.PathLike[str],
    base: Any,
    indices: Sequence[int],
    data_root: str,
    *,
    threads: int | None = None,
    progress: Any = None,
) -> PoseTargets:
    """Open the pose targets at ``path``, computing them first when the folder does not exist.

    The targets of PoseNet's L_p: the runtime pipeline of ``models_dir`` (its networks
    at their default working size, PnP-RANSAC + LM on F^o and the depth; no ground
    truth) run on every training pair's clean frames; ``valid`` is the pipeline's
    ``pose_valid``. A crop or resize does not change the camera motion, so every
    augmented sample of a pair shares its target. ``meta.json`` records the models'
    sha256, the data root and the indices; a folder made for others is refused.
    """
    from effiscene.runtime.pipeline import Pipeline

    path, models_dir = Path(path), Path(models_dir)
    files = sorted(p for p in models_dir.glob("*.onnx") if ".int8." not in p.name and p.stem != "pose")
    want = {"format": POSE_FORMAT, "models": {p.name: file_sha256(p) for p in files},
            "data_root": str(Path(data_root).resolve()), "indices": [int(i) for i in indices]}
    targets = _open_matching(path, want, PoseTargets, "pose targets")
    if targets is not None:
        return targets
    pipe = Pipeline.from_dir(models_dir, threads=threads)
    pose6 = np.zeros((len(indices), 6), np.float32)
    valid = np.zeros(len(indices), bool)
    report = reporter(progress, "pose targets", len(indices))
    for r, i in enumerate(indices):
        s = base[int(i)]
        res = pipe(s.left_t, s.left_t1, s.right_t, s.K, s.baseline)
        pose6[r], valid[r] = pose6_from_matrix(res.T_t1_t), bool(res.pose_valid) and np.all(np.isfinite(res.T_t1_t))
        report(r + 1, len(indices), s.name)
    tmp = _partial_folder(path)
    np.savez(tmp / "poses.npz", pose6=pose6, valid=valid)
    _publish(tmp, path, want)
    return PoseTargets(path)

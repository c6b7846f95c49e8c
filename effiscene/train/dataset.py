"""Training data: a torch Dataset over the effiscene.data readers, with augmentation.

- :func:`open_dataset` auto-detects the layout: the KITTI 2015 / 2012 /
  synthetic scene-flow layout (``ROOT/training/image_2/NNNNNN_10.png``,
  what ``effiscene synth`` writes) or KITTI raw
  (``ROOT/YYYY_MM_DD/..._sync/image_02/data``).
- :func:`split_indices` holds the last ``val_count`` pairs aside for validation.
- :class:`PairDataset` yields dicts of tensors at the working size
  ``(H, W)``: ``img1`` (left t), ``img2`` (left t+1), ``right`` (right t),
  each ``(3, H, W)`` float32 RGB in [0, 1]; ``K`` ``(3, 3)`` float32 at
  ``(H, W)``; ``baseline`` float32 scalar (metres); ``index`` int64; ``still``
  float32 scalar, 1 for a still pair (``data.still_pairs``, :func:`make_still`), else 0.
- Augmentation (training only), drawn from a generator seeded by
  ``(seed, epoch, index)`` — the same pair in the same epoch is augmented the
  same way whatever the worker, rank or resume point:

  * random crop: the frames are resized to ``crop_scale × (H, W)``
    (``cv2.resize``, K by :func:`~effiscene.geometry.camera.resize_intrinsics`)
    and cropped to ``(H, W)`` at a random offset (ox, oy), the same for the
    three images; the principal point moves to ``(cx − ox, cy − oy)``;
  * photometric: brightness ×b, contrast about the mean ×c, gamma ``I^γ``,
    the same for the three images (so the photometric losses stay exact);
  * no flips: a horizontal flip swaps the stereo roles and a vertical flip
    breaks the rectified-stereo / ground-plane geometry.
- :class:`EpochSampler` is a ``DistributedSampler`` that yields
  ``(index, epoch)`` keys and can start in the middle of an epoch (exact
  resume).
"""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from effiscene.data import FrameSample, Kitti2015, KittiRaw
from effiscene.data.transforms import resize_image
from effiscene.errors import InputError
from effiscene.geometry.camera import resize_intrinsics

__all__ = [
    "open_dataset",
    "split_indices",
    "augment_params",
    "prepare_sample",
    "sample_tensors",
    "PairDataset",
    "EpochSampler",
]


def open_dataset(root: str | PathLike[str], format: str = "auto", load_gt: bool = False):
    """A reader of ``root``: ``Kitti2015`` (2015/2012/synthetic) or ``KittiRaw``.

    ``format="auto"`` tries the scene-flow layout first, then KITTI raw;
    raises ``InputError`` naming both expected layouts when neither fits.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "no such folder")
    if format == "kitti2015":
        return Kitti2015(root, load_gt=load_gt)
    if format == "raw":
        return KittiRaw(root)
    if format != "auto":
        raise InputError(f"format {format!r}", "expected auto, kitti2015 or raw")
    try:
        return Kitti2015(root, load_gt=load_gt)
    except InputError as first:
        try:
            return KittiRaw(root)
        except InputError:
            raise InputError(
                root,
                "neither a KITTI 2015/synthetic layout (training/image_2/NNNNNN_10.png) "
                f"nor KITTI raw (YYYY_MM_DD/*_sync/image_02/data/*.png): {first.problem}",
            ) from None


def split_indices(n: int, val_count: int) -> tuple[list[int], list[int]]:
    """``(train, val)`` indices: the last ``val_count`` of ``range(n)`` are held aside."""
    if val_count < 0 or val_count >= n:
        if val_count == 0:
            return list(range(n)), []
        raise InputError(f"val_count {val_count}", f"must be below the number of pairs ({n})")
    return list(range(n - val_count)), list(range(n - val_count, n))


def augment_params(rng: np.random.Generator, cfg_data: Any, src_hw: tuple[int, int], size: tuple[int, int]) -> dict:
    """Draw one sample's augmentation: crop offset and photometric factors."""
    from effiscene.train.teacher import crop_canvas

    H, W = size
    big = crop_canvas(size, cfg_data.crop_scale)
    oy = int(rng.integers(0, big[0] - H + 1))
    ox = int(rng.integers(0, big[1] - W + 1))
    out = {"resize": big, "crop": (oy, ox), "brightness": 1.0, "contrast": 1.0, "gamma": 1.0}
    if cfg_data.photometric:
        out["brightness"] = float(rng.uniform(1 - cfg_data.brightness, 1 + cfg_data.brightness))
        out["contrast"] = float(rng.uniform(1 - cfg_data.contrast, 1 + cfg_data.contrast))
        out["gamma"] = float(np.exp(rng.uniform(-cfg_data.gamma, cfg_data.gamma)))
    return out


def _photometric(imgs: list[np.ndarray], b: float, c: float, g: float) -> list[np.ndarray]:
    if b == 1.0 and c == 1.0 and g == 1.0:
        return imgs
    mean = float(np.mean(imgs[0]))
    out = []
    for im in imgs:
        x = np.clip((im * b - mean * b) * c + mean * b, 0.0, 1.0)
        out.append(np.power(x, g, dtype=np.float32).astype(np.float32))
    return out


def prepare_sample(sample: FrameSample, size: Sequence[int], aug: dict | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Resize (+ crop + photometric when ``aug``) one sample's images to ``size``.

    Returns:
        ``([left_t, left_t1, right_t] each (H, W, 3) float32, K (3, 3) float64)``
        with K at the output grid (principal point shifted by the crop).
    """
    H, W = int(size[0]), int(size[1])
    src = sample.hw
    target = (H, W) if aug is None else tuple(aug["resize"])
    imgs = [sample.left_t, sample.left_t1, sample.right_t]
    imgs = [im if src == target else resize_image(im, target) for im in imgs]
    K = resize_intrinsics(sample.K, src, target) if src != target else sample.K.copy()
    if aug is not None:
        oy, ox = aug["crop"]
        imgs = [np.ascontiguousarray(im[oy : oy + H, ox : ox + W]) for im in imgs]
        K = K.copy()
        K[0, 2] -= ox
        K[1, 2] -= oy
        imgs = _photometric(imgs, aug["brightness"], aug["contrast"], aug["gamma"])
    return imgs, K


#: Textureless still pairs: flat colour in [0.05, 0.95] per channel, a linear ramp of at
#: most this amplitude across the frame, and per-frame Gaussian noise up to this sigma.
STILL_RAMP, STILL_NOISE = 0.05, 0.01


def make_still(imgs: list[np.ndarray], rng: np.random.Generator, textureless: float) -> list[np.ndarray]:
    """A pair in which nothing moves, from one prepared sample ``[left_t, left_t1, right_t]``.

    With probability ``1 - textureless`` (one draw of ``rng``) frame t1 becomes frame t:
    real texture, zero motion, the stereo pair untouched. Otherwise all three frames become
    one textureless field (a flat colour with a faint linear ramp, :data:`STILL_RAMP`):
    nothing to match, zero flow and zero disparity are the small answers. ``textureless``
    is ``data.still_textureless``. Every frame gets its own Gaussian noise
    (sigma drawn up to :data:`STILL_NOISE`), so that noise alone is never read as motion.
    """
    h, w = imgs[0].shape[:2]
    sigma = float(rng.uniform(0.0, STILL_NOISE))
    if rng.uniform() < 1.0 - textureless:
        base = [imgs[0], imgs[0], imgs[2]]
    else:
        colour = rng.uniform(0.05, 0.95, size=3).astype(np.float32)
        gy, gx = rng.uniform(-STILL_RAMP, STILL_RAMP, size=2)
        ramp = gy * np.linspace(-0.5, 0.5, h, dtype=np.float32)[:, None] + gx * np.linspace(-0.5, 0.5, w, dtype=np.float32)[None, :]
        field = np.clip(colour + ramp[:, :, None], 0.0, 1.0)
        base = [field, field, field]
    return [np.clip(im + rng.normal(0.0, sigma, im.shape).astype(np.float32), 0.0, 1.0) for im in base]


def sample_tensors(imgs: list[np.ndarray], K: np.ndarray, baseline: float, index: int,
                   still: bool = False) -> dict[str, torch.Tensor]:
    """Batch-less tensors of one prepared sample (see the module docstring for keys).

    ``still``: the sample is a still pair (:func:`make_still`); every batch carries the
    flag, so that L_z finds it in validation as in training.
    """
    t = [torch.from_numpy(np.ascontiguousarray(im.transpose(2, 0, 1), dtype=np.float32)) for im in imgs]
    return {
        "img1": t[0],
        "img2": t[1],
        "right": t[2],
        "K": torch.from_numpy(K.astype(np.float32)),
        "baseline": torch.tensor(float(baseline), dtype=torch.float32),
        "index": torch.tensor(int(index), dtype=torch.int64),
        "still": torch.tensor(float(still)),
    }


class PairDataset(Dataset):
    """Frame pairs of a reader at the working size, augmented when ``train``.

    Args:
        base: a reader (``Kitti2015`` / ``KittiRaw`` / any sequence of FrameSample).
        indices: which of ``base``'s pairs this dataset covers.
        cfg_data: a :class:`~effiscene.train.config.DataConfig` (size, augmentation).
        train: augment (True) or only resize (False).
        seed: base seed of the augmentation.
        teacher: a :class:`~effiscene.train.teacher.TeacherCache`: training samples then also
            hold ``teacher_fw`` / ``teacher_bw`` ``(2, H, W)``, its flows under the same crop.
        poses: :class:`~effiscene.train.teacher.PoseTargets`: samples then also hold
            ``teacher_pose`` ``(6,)`` and ``teacher_pose_valid`` (bool).

    ``ds[key]`` with ``key`` an int ``i`` or ``(i, epoch)``; the augmentation
    of position ``i`` in ``epoch`` is drawn from ``default_rng([seed, epoch, i])``.
    """

    def __init__(self, base: Any, indices: Sequence[int], cfg_data: Any, train: bool = True, seed: int = 0,
                 teacher: Any = None, poses: Any = None) -> None:
        self.base = base
        self.indices = list(indices)
        self.cfg = cfg_data
        self.size = (int(cfg_data.size[0]), int(cfg_data.size[1]))
        self.train = train
        self.seed = int(seed)
        self.teacher = teacher
        self.poses = poses

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        i, epoch = (key, 0) if isinstance(key, (int, np.integer)) else (int(key[0]), int(key[1]))
        sample = self.base[self.indices[i]]
        aug = None
        if self.train:
            rng = np.random.default_rng([self.seed, epoch, i])
            aug = augment_params(rng, self.cfg, sample.hw, self.size)
        imgs, K = prepare_sample(sample, self.size, aug)
        still = aug is not None and self.cfg.still_pairs > 0 and rng.uniform() < self.cfg.still_pairs
        if still:
            imgs = make_still(imgs, rng, self.cfg.still_textureless)
        out = sample_tensors(imgs, K, sample.baseline, self.indices[i], still=still)
        if self.teacher is not None and aug is not None:
            other = tuple(aug["resize"]) != self.teacher.canvas
            if other and getattr(self.cfg, "teacher_size", None) is None:
                raise InputError(self.teacher.path, f"canvas {self.teacher.canvas} is not this run's {tuple(aug['resize'])}")
            extra = {"canvas": tuple(aug["resize"])} if other else {}  # data.teacher_size: resized
            fw, bw = self.teacher.crop(self.indices[i], *aug["crop"], *self.size, **extra)
            if still:
                fw, bw = np.zeros_like(fw), np.zeros_like(bw)
            out["teacher_fw"], out["teacher_bw"] = torch.from_numpy(fw), torch.from_numpy(bw)
        if self.poses is not None:
            p6, ok = self.poses.get(self.indices[i])
            if still:
                p6, ok = np.zeros_like(p6), True
            out["teacher_pose"], out["teacher_pose_valid"] = torch.from_numpy(p6), torch.tensor(ok)
        return out


class EpochSampler(DistributedSampler):
    """``DistributedSampler`` (shuffled with ``seed + epoch``, drop_last) yielding ``(index, epoch)``.

    ``set_position(epoch, start)`` makes the next iteration begin at this
    rank's ``start``-th sample of ``epoch`` — how a resumed run picks up the
    exact data order it left.
    """

    def __init__(self, dataset: Dataset, num_replicas: int = 1, rank: int = 0, seed: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=True)
        self.start = 0

    def set_position(self, epoch: int, start: int = 0) -> None:
        self.set_epoch(epoch)
        self.start = int(start)

    def __iter__(self) -> Iterator[tuple[int, int]]:  # type: ignore[override]
        idx = list(super().__iter__())
        for i in idx[self.start :]:
            yield (int(i), int(self.epoch))

    def __len__(self) -> int:
        return max(0, self.num_samples - self.start)

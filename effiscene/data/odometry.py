"""KITTI odometry sequences: ``ROOT/sequences/SS/{image_2,image_3}/NNNNNN.png``.

``ROOT/sequences/SS/calib.txt`` (P0..P3, Tr) gives K and the baseline of the
colour pair (cameras 2 and 3); ``ROOT/poses/SS.txt`` (optional, sequences
00–10) holds one camera-to-world pose ``T_w_t`` per frame. KITTI's poses are
those of the left *grayscale* camera 0; camera 2 is rectified to the same
orientation and sits ~6 cm beside it, so its relative pose differs only by
``(I − R)·d`` (≈ 1 mm at 1°/frame) and the poses are used as they are.
"""

from __future__ import annotations

from collections.abc import Iterator
from os import PathLike
from pathlib import Path

import numpy as np

from effiscene.data._load import read_triplet
from effiscene.data.sample import FrameSample
from effiscene.errors import FormatError, InputError
from effiscene.io.calib import StereoCalib, read_calib
from effiscene.io.images import read_image
from effiscene.io.poses import read_poses

__all__ = ["KittiOdometry", "relative_pose"]


def relative_pose(T_w_t: np.ndarray, T_w_t1: np.ndarray) -> np.ndarray:
    """``T_t1_t = inv(T_w_t1) @ T_w_t`` from two ``(4, 4)`` camera-to-world poses."""
    a = np.asarray(T_w_t, dtype=np.float64)
    b = np.asarray(T_w_t1, dtype=np.float64)
    if a.shape != (4, 4) or b.shape != (4, 4):
        raise ValueError(f"poses must have shape (4, 4), got {a.shape} and {b.shape}")
    R, t = b[:3, :3], b[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv @ a


class KittiOdometry:
    """One KITTI odometry sequence.

    Args:
        root: the odometry root (holding ``sequences/``), or — with
            ``seq=None`` — the sequence folder itself (``…/sequences/09``;
            poses are then looked up in ``…/poses/09.txt``).
        seq: sequence id, ``9`` or ``"09"``.

    ``len(ds)`` is the number of frames; ``ds.pair(i)`` the ``FrameSample``
    of frames ``i, i+1`` (``0 <= i < len(ds) - 1``) with ``T_t1_t`` from the
    ground truth when present. ``ds.gt_poses`` is ``(N, 4, 4)`` ``T_w_t`` or
    None; ``ds.calib`` the ``StereoCalib``.
    """

    def __init__(self, root: str | PathLike[str], seq: int | str | None = None) -> None:
        root = Path(root)
        if seq is None:
            seq_dir = root
            self.seq = root.name
            poses_file = root.parent.parent / "poses" / f"{root.name}.txt"
        else:
            s = str(seq)
            self.seq = f"{int(s):02d}" if s.isdigit() and not (root / "sequences" / s).is_dir() else s
            seq_dir = root / "sequences" / self.seq
            poses_file = root / "poses" / f"{self.seq}.txt"
        self.seq_dir = seq_dir
        left, right = seq_dir / "image_2", seq_dir / "image_3"
        if not left.is_dir():
            want = f"{seq_dir}/image_2/NNNNNN.png" if seq is None else f"sequences/{self.seq}/image_2/NNNNNN.png"
            raise InputError(root, f"not a KITTI odometry layout: expected {want}")
        if not right.is_dir():
            raise InputError(seq_dir, "no image_3/ folder (right colour camera)")
        self.left_dir, self.right_dir = left, right
        self.names: list[str] = sorted(p.stem for p in left.glob("*.png"))
        if not self.names:
            raise InputError(left, "no frames: expected NNNNNN.png files")
        calib_file = seq_dir / "calib.txt"
        if not calib_file.is_file():
            raise InputError(calib_file, "no such file (sequence calibration with P2/P3)")
        self.calib: StereoCalib = read_calib(calib_file)
        self.poses_file = poses_file if poses_file.is_file() else None
        self.gt_poses: np.ndarray | None = None
        if self.poses_file is not None:
            poses = read_poses(self.poses_file)
            if len(poses) != len(self.names):
                raise FormatError(self.poses_file, f"has {len(poses)} poses for {len(self.names)} frames in {left}")
            self.gt_poses = poses

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"KittiOdometry({str(self.seq_dir)!r}, {len(self)} frames)"

    @property
    def n_pairs(self) -> int:
        """Number of consecutive pairs, ``len(self) - 1``."""
        return max(0, len(self.names) - 1)

    def image(self, i: int, right: bool = False) -> np.ndarray:
        """Frame ``i`` as ``(H, W, 3)`` float32 RGB (left camera unless ``right``)."""
        return read_image((self.right_dir if right else self.left_dir) / f"{self.names[i]}.png")

    def pair(self, i: int) -> FrameSample:
        """Frames ``i`` and ``i+1`` (left), right frame ``i``, K and baseline; ``T_t1_t`` from GT."""
        if not 0 <= i < self.n_pairs:
            raise IndexError(f"pair index {i} out of range: sequence {self.seq} has {self.n_pairs} pairs")
        a, b = self.names[i], self.names[i + 1]
        left_t, left_t1, right_t = read_triplet(
            self.left_dir / f"{a}.png", self.left_dir / f"{b}.png", self.right_dir / f"{a}.png"
        )
        T = None if self.gt_poses is None else relative_pose(self.gt_poses[i], self.gt_poses[i + 1])
        return FrameSample(
            name=f"{self.seq}/{a}",
            left_t=left_t,
            left_t1=left_t1,
            right_t=right_t,
            K=self.calib.K.copy(),
            baseline=self.calib.baseline,
            T_t1_t=T,
        )

    def pairs(self) -> Iterator[FrameSample]:
        """All pairs in order."""
        for i in range(self.n_pairs):
            yield self.pair(i)

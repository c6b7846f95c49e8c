"""KITTI raw recordings for training: ``ROOT/YYYY_MM_DD/…_drive_XXXX_sync/image_0{2,3}/data/*.png``.

Each date folder holds ``calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``).
Every drive contributes all consecutive ``(t, t+1)`` pairs of ``image_02``
whose right frame ``image_03/data/<t>.png`` exists. No ground truth.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from os import PathLike
from pathlib import Path

from effiscene.data._load import read_triplet
from effiscene.data.sample import FrameSample
from effiscene.errors import InputError
from effiscene.io.calib import StereoCalib, read_calib

__all__ = ["KittiRaw"]

_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")


class KittiRaw:
    """Index of consecutive frame pairs over the KITTI raw drives under ``root``.

    Args:
        root: folder of date folders (``2011_09_26/``, …), or one date folder.
        drives: optional drive names (``"2011_09_26_drive_0001_sync"``) to keep,
            e.g. to exclude the Eigen test scenes.

    ``ds[i]`` is a ``FrameSample`` named ``"<date>/<drive>/<frame>"``
    (``T_t1_t`` and GT are None); ``ds.pairs`` lists ``(drive_dir, t, t+1)``.
    """

    def __init__(self, root: str | PathLike[str], drives: Iterable[str] | None = None) -> None:
        root = Path(root)
        if not root.is_dir():
            raise InputError(root, "no such folder")
        keep = None if drives is None else set(drives)
        dates = [root] if (root / "calib_cam_to_cam.txt").is_file() else sorted(
            p for p in root.iterdir() if p.is_dir() and _DATE.match(p.name)
        )
        self.root = root
        self._calib_files: dict[Path, Path] = {}
        self._calib_cache: dict[Path, StereoCalib] = {}
        self.pairs: list[tuple[Path, str, str]] = []
        for date in dates:
            calib = date / "calib_cam_to_cam.txt"
            for drive in sorted(p for p in date.glob("*_drive_*_sync") if p.is_dir()):
                if keep is not None and drive.name not in keep:
                    continue
                left = drive / "image_02" / "data"
                right = drive / "image_03" / "data"
                if not left.is_dir() or not right.is_dir():
                    continue
                if not calib.is_file():
                    raise InputError(calib, f"no such file (calibration of {drive.name})")
                self._calib_files[drive] = calib
                stems = sorted(p.stem for p in left.glob("*.png"))
                rights = {p.stem for p in right.glob("*.png")}
                for a, b in zip(stems, stems[1:]):
                    if a.isdigit() and b.isdigit() and int(b) == int(a) + 1 and a in rights:
                        self.pairs.append((drive, a, b))
        if not self.pairs:
            raise InputError(
                root,
                "no KITTI raw pairs: expected YYYY_MM_DD/calib_cam_to_cam.txt and "
                "YYYY_MM_DD/YYYY_MM_DD_drive_XXXX_sync/image_02/data/*.png + image_03/data/*.png",
            )

    def __len__(self) -> int:
        return len(self.pairs)

    def __repr__(self) -> str:
        return f"KittiRaw({str(self.root)!r}, {len(self)} pairs, {len(self._calib_files)} drives)"

    @property
    def names(self) -> list[str]:
        """``"<date>/<drive>/<frame t>"`` for every pair."""
        return [f"{d.parent.name}/{d.name}/{a}" for d, a, _ in self.pairs]

    def calib(self, drive: Path) -> StereoCalib:
        """Calibration of a drive folder (read once per date)."""
        f = self._calib_files[drive]
        if f not in self._calib_cache:
            self._calib_cache[f] = read_calib(f)
        return self._calib_cache[f]

    def __getitem__(self, index: int) -> FrameSample:
        if not isinstance(index, int):
            raise TypeError(f"KittiRaw index must be an int, got {type(index).__name__}")
        n = len(self.pairs)
        if not -n <= index < n:
            raise IndexError(f"pair index {index} out of range for {n} pairs")
        drive, a, b = self.pairs[index]
        left = drive / "image_02" / "data"
        left_t, left_t1, right_t = read_triplet(left / f"{a}.png", left / f"{b}.png", drive / "image_03" / "data" / f"{a}.png")
        c = self.calib(drive)
        return FrameSample(
            name=f"{drive.parent.name}/{drive.name}/{a}",
            left_t=left_t,
            left_t1=left_t1,
            right_t=right_t,
            K=c.K.copy(),
            baseline=c.baseline,
        )

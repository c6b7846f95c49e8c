"""KITTI 2015 / KITTI 2012 scene-flow layouts (and the synthetic layout of ``effiscene synth``).

Accepted layouts, under ``ROOT/<split>/`` (or ``ROOT`` itself when it is the split folder)::

    image_2/NNNNNN_10.png, NNNNNN_11.png   left t, t+1   (KITTI 2012: colored_0/)
    image_3/NNNNNN_10.png                  right t       (KITTI 2012: colored_1/)
    calib_cam_to_cam/NNNNNN.txt            P_rect_02/03  (KITTI 2012: calib/NNNNNN.txt with P2/P3)
    flow_occ/, flow_noc/NNNNNN_10.png      optional GT flow
    disp_occ_0/NNNNNN_10.png               optional GT disparity (KITTI 2012: disp_occ/)
    obj_map/NNNNNN_10.png                  optional, 0 = background
    pose/NNNNNN.txt                        optional (synthetic), T_t1_t, 12 numbers
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

from effiscene.data._load import check_same_size, read_labels, read_triplet
from effiscene.data.sample import FrameSample
from effiscene.errors import InputError
from effiscene.io.calib import read_calib
from effiscene.io.kitti_png import read_disp_png, read_flow_png
from effiscene.io.poses import read_pose_3x4

__all__ = ["Kitti2015"]

_LEFT = ("image_2", "colored_0")
_RIGHT = {"image_2": ("image_3", "colored_1"), "colored_0": ("colored_1", "image_3")}
_CALIB = ("calib_cam_to_cam", "calib")
_DISP = ("disp_occ_0", "disp_occ")


def _first_dir(base: Path, names) -> Path | None:
    for n in names:
        if (base / n).is_dir():
            return base / n
    return None


class Kitti2015:
    """Frames of a KITTI 2015 / 2012 / synthetic scene-flow folder as ``FrameSample``s.

    Args:
        root: dataset root (holding ``training/``) or the split folder itself.
        split: ``"training"`` or ``"testing"``.
        load_gt: load whichever ground truth exists (flow_occ, flow_noc,
            disp_occ_0, obj_map, pose); False skips it (faster for training).

    Samples are at the images' own resolution, K from the frame's calibration.
    Raises ``InputError`` naming the expected layout when ``root`` has none.
    """

    def __init__(self, root: str | PathLike[str], split: str = "training", load_gt: bool = True) -> None:
        root = Path(root)
        if not root.is_dir():
            raise InputError(root, "no such folder")
        base = None
        for cand in (root / split, root):
            if _first_dir(cand, _LEFT) is not None:
                base = cand
                break
        if base is None:
            raise InputError(
                root,
                f"not a KITTI scene-flow layout: expected {split}/image_2/NNNNNN_10.png "
                f"(KITTI 2015 / synthetic) or {split}/colored_0/NNNNNN_10.png (KITTI 2012)",
            )
        self.base = base
        self.split = split
        self.load_gt = load_gt
        self.left_dir = _first_dir(base, _LEFT)
        self.right_dir = _first_dir(base, _RIGHT[self.left_dir.name])
        if self.right_dir is None:
            raise InputError(base, f"has {self.left_dir.name}/ but no right-camera folder ({' or '.join(_RIGHT[self.left_dir.name])}/)")
        self.calib_dir = _first_dir(base, _CALIB)
        if self.calib_dir is None:
            raise InputError(base, "no calibration folder: expected calib_cam_to_cam/ (KITTI 2015) or calib/ (KITTI 2012)")
        self.names: list[str] = sorted(p.name[: -len("_10.png")] for p in self.left_dir.glob("*_10.png"))
        if not self.names:
            raise InputError(self.left_dir, "no frames: expected NNNNNN_10.png files")
        self.disp_dir = _first_dir(base, _DISP)

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"Kitti2015({str(self.base)!r}, {len(self)} frames)"

    def calib_path(self, name: str) -> Path:
        """Calibration file of frame ``name``."""
        return self.calib_dir / f"{name}.txt"

    def __getitem__(self, index: int) -> FrameSample:
        if not isinstance(index, int):
            raise TypeError(f"Kitti2015 index must be an int, got {type(index).__name__}")
        n = len(self.names)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} out of range for {n} frames")
        return self.load(self.names[index])

    def load(self, name: str) -> FrameSample:
        """Load frame ``name`` (e.g. ``"000007"``) as a ``FrameSample``."""
        left_t, left_t1, right_t = read_triplet(
            self.left_dir / f"{name}_10.png", self.left_dir / f"{name}_11.png", self.right_dir / f"{name}_10.png"
        )
        calib = read_calib(self.calib_path(name))
        s = FrameSample(name=name, left_t=left_t, left_t1=left_t1, right_t=right_t, K=calib.K.copy(), baseline=calib.baseline)
        if not self.load_gt:
            return s
        hw = left_t.shape[:2]
        for folder, fkey, vkey in (("flow_occ", "flow_occ", "valid_occ"), ("flow_noc", "flow_noc", "valid_noc")):
            p = self.base / folder / f"{name}_10.png"
            if p.is_file():
                flow, valid = read_flow_png(p)
                check_same_size(p, flow, hw, "flow")
                setattr(s, fkey, flow)
                setattr(s, vkey, valid)
        if self.disp_dir is not None:
            p = self.disp_dir / f"{name}_10.png"
            if p.is_file():
                s.disp, s.valid_disp = read_disp_png(p)
                check_same_size(p, s.disp, hw, "disparity")
        p = self.base / "obj_map" / f"{name}_10.png"
        if p.is_file():
            s.obj_map = read_labels(p)
            check_same_size(p, s.obj_map, hw, "obj_map")
        p = self.base / "pose" / f"{name}.txt"
        if p.is_file():
            s.T_t1_t = read_pose_3x4(p)
        return s

"""``FrameSample``: one stereo frame pair with its calibration and optional ground truth."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["FrameSample"]


@dataclass(eq=False)
class FrameSample:
    """A frame pair (left t, left t+1, right t) at one resolution ``(H, W)``.

    Attributes:
        name: identifier, e.g. ``"000123"`` (KITTI) or ``"2011_09_26/…_sync/0000000005"``.
        left_t, left_t1, right_t: ``(H, W, 3)`` float32 RGB in [0, 1].
        K: ``(3, 3)`` float64 intrinsics of the left camera at this sample's ``(H, W)``.
        baseline: stereo baseline, metres.
        flow_occ, flow_noc: ``(H, W, 2)`` float32 ground-truth flow t→t+1 (u, v px), or None.
        valid_occ, valid_noc: ``(H, W)`` bool masks of those flows, or None.
        disp: ``(H, W)`` float32 ground-truth disparity of the left image at t (px), or None.
        valid_disp: ``(H, W)`` bool, or None.
        obj_map: ``(H, W)`` integer labels, 0 = background / static, or None.
        T_t1_t: ``(4, 4)`` float64 pose mapping camera-t points into camera t+1, or None.

    Equality is identity (the fields are arrays); build modified copies with
    ``dataclasses.replace``.
    """

    name: str
    left_t: np.ndarray
    left_t1: np.ndarray
    right_t: np.ndarray
    K: np.ndarray
    baseline: float
    flow_occ: np.ndarray | None = None
    valid_occ: np.ndarray | None = None
    flow_noc: np.ndarray | None = None
    valid_noc: np.ndarray | None = None
    disp: np.ndarray | None = None
    valid_disp: np.ndarray | None = None
    obj_map: np.ndarray | None = None
    T_t1_t: np.ndarray | None = None

    def __post_init__(self) -> None:
        hw = np.shape(self.left_t)[:2]
        for name in ("left_t", "left_t1", "right_t"):
            shape = np.shape(getattr(self, name))
            if len(shape) != 3 or shape[2] != 3 or shape[:2] != hw:
                raise ValueError(f"FrameSample.{name} must have shape {hw + (3,)}, got {shape}")
        self.K = np.asarray(self.K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise ValueError(f"FrameSample.K must have shape (3, 3), got {self.K.shape}")
        self.baseline = float(self.baseline)
        expected = {
            "flow_occ": hw + (2,),
            "flow_noc": hw + (2,),
            "valid_occ": hw,
            "valid_noc": hw,
            "disp": hw,
            "valid_disp": hw,
            "obj_map": hw,
            "T_t1_t": (4, 4),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and np.shape(value) != shape:
                raise ValueError(f"FrameSample.{name} must have shape {shape}, got {np.shape(value)}")

    @property
    def hw(self) -> tuple[int, int]:
        """``(H, W)`` of the images."""
        return (int(self.left_t.shape[0]), int(self.left_t.shape[1]))

    @property
    def has_gt(self) -> bool:
        """Whether any ground truth (flow, disparity, obj_map or pose) is attached."""
        return any(getattr(self, f.name) is not None for f in fields(self)[6:])

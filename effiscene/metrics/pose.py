"""Per-pair relative pose error.

For each frame pair the predicted ``T_t1_t`` (4×4, maps camera-t points into
camera t+1, metres) is compared with the ground truth:

- ``rot_err_deg``  = angle of ``R_predᵀ · R_gt`` in degrees, computed as
  ``atan2(‖vee(R − Rᵀ)‖/2, (tr R − 1)/2)`` (accurate near 0° and 180°,
  unlike ``arccos``);
- ``trans_err_m``  = ‖t_pred − t_gt‖₂ in metres;
- ``trans_err_rel`` = ‖t_pred − t_gt‖₂ / ‖t_gt‖₂ (pairs with ‖t_gt‖ < 1e-9
  are left out of this mean).

Each is the mean over pairs; ``None`` when nothing was added.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PoseAccumulator", "relative_pose_error", "rotation_angle_deg"]


def _check_T(name: str, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) or (3, 4) pose, got shape {T.shape}")
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a ``(3, 3)`` rotation matrix, degrees in [0, 180]."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must be (3, 3), got shape {R.shape}")
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(np.linalg.norm(v) / 2.0, (np.trace(R) - 1.0) / 2.0)))


def relative_pose_error(T_pred: np.ndarray, T_gt: np.ndarray) -> tuple[float, float, float]:
    """``(rot_err_deg, trans_err_m, trans_err_rel)`` of one pose pair.

    Args:
        T_pred, T_gt: ``(4, 4)`` (or ``(3, 4)``) poses ``T_t1_t``, metres.

    ``trans_err_rel`` is ``nan`` when ‖t_gt‖ < 1e-9.
    """
    P = _check_T("T_pred", T_pred)
    G = _check_T("T_gt", T_gt)
    rot = rotation_angle_deg(P[:3, :3].T @ G[:3, :3])
    dt = float(np.linalg.norm(P[:3, 3] - G[:3, 3]))
    ng = float(np.linalg.norm(G[:3, 3]))
    rel = dt / ng if ng >= 1e-9 else float("nan")
    return rot, dt, rel


class PoseAccumulator:
    """Accumulates relative pose errors over frame pairs (module docstring)."""

    def __init__(self) -> None:
        self._rot: list[float] = []
        self._trans: list[float] = []
        self._rel: list[float] = []
        self.n = 0

    def add(self, T_pred: np.ndarray, T_gt: np.ndarray) -> None:
        """Add one pair: ``(4, 4)`` predicted and GT ``T_t1_t``."""
        rot, dt, rel = relative_pose_error(T_pred, T_gt)
        self._rot.append(rot)
        self._trans.append(dt)
        if np.isfinite(rel):
            self._rel.append(rel)
        self.n += 1

    def result(self) -> dict[str, Any]:
        """``{"rot_err_deg", "trans_err_m", "trans_err_rel"}`` (means over pairs)."""

        def mean(v: list[float]) -> float | None:
            return float(np.mean(v)) if v else None

        return {
            "rot_err_deg": mean(self._rot),
            "trans_err_m": mean(self._trans),
            "trans_err_rel": mean(self._rel),
        }

"""Rigid transforms (numpy, no torch).

Convention
----------
``T_ab`` is a ``(4, 4)`` float64 homogeneous matrix mapping points expressed in
frame b's camera to frame a's camera: ``P_a = R_ab · P_b + t_ab``. Hence
``T_ac = compose(T_ab, T_bc) = T_ab @ T_bc``. The pipeline's pose output is
``T_t1_t`` (docs/DESIGN.md §2, ``T_(t+1←t)``), translation in metres.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "check_T",
    "from_rt",
    "compose",
    "invert",
    "transform_points",
    "exp_so3",
    "log_so3",
    "rotation_angle_deg",
    "pose_error",
]


def check_T(T: np.ndarray, name: str = "T") -> np.ndarray:
    """Return ``T`` as a float64 ``(4, 4)`` array; ``ValueError`` naming the shape otherwise."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    return T


def _rot(R: np.ndarray, name: str = "R") -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (4, 4):
        return R[:3, :3]
    if R.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3) (or a (4, 4) pose), got {R.shape}")
    return R


def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``(4, 4)`` ``T = [[R, t], [0, 1]]`` from ``R (3, 3)`` and ``t (3,)`` (or (3, 1))."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    t = np.asarray(t, dtype=np.float64)
    if t.shape not in ((3,), (3, 1)):
        raise ValueError(f"t must have shape (3,) or (3, 1), got {t.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t.reshape(3)
    return T


def compose(T_ab: np.ndarray, T_bc: np.ndarray) -> np.ndarray:
    """``T_ac = T_ab @ T_bc`` (both ``(4, 4)``): first c→b, then b→a."""
    return check_T(T_ab, "T_ab") @ check_T(T_bc, "T_bc")


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid ``(4, 4)`` transform: ``[[Rᵀ, −Rᵀt], [0, 1]]`` (``T_ba`` from ``T_ab``)."""
    T = check_T(T)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply ``T_ab (4, 4)`` to points ``(..., 3)`` in frame b; returns ``(..., 3)`` float64 in frame a."""
    T = check_T(T)
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise ValueError(f"pts must have shape (..., 3), got {pts.shape}")
    return pts @ T[:3, :3].T + T[:3, 3]


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector ``w (3,)`` (axis · angle, radians) → ``R (3, 3)``."""
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (3,):
        raise ValueError(f"w must have shape (3,), got {w.shape}")
    th = float(np.linalg.norm(w))
    Wh = _hat(w)
    if th < 1e-8:
        # Second-order Taylor expansion; exact to float64 precision here.
        return np.eye(3) + Wh + 0.5 * Wh @ Wh
    return np.eye(3) + np.sin(th) / th * Wh + (1.0 - np.cos(th)) / th**2 * Wh @ Wh


def log_so3(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp_so3`: ``R (3, 3)`` → rotation vector ``(3,)`` with angle in [0, π]."""
    R = _rot(R)
    th = np.deg2rad(rotation_angle_deg(R))
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.sin(th)
    if th < 1e-8:
        return v
    if np.pi - th > 1e-6:
        return v * (th / s)
    # Near π: axis from the symmetric part, R + I = 2 a aᵀ (for θ = π).
    B = 0.5 * (R + np.eye(3))
    i = int(np.argmax(np.diag(B)))
    a = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
    if np.dot(a, v) < 0:
        a = -a
    return a * th


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of ``R (3, 3)`` (or the rotation block of a ``(4, 4)``) in degrees.

    Uses ``atan2(‖vee(R − Rᵀ)‖/2, (tr R − 1)/2)``, accurate for tiny angles too
    (the plain ``arccos`` loses precision below ~1e-4 rad).
    """
    R = _rot(R)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1.0)
    return float(np.degrees(np.arctan2(np.linalg.norm(v), c)))


def pose_error(T_pred: np.ndarray, T_gt: np.ndarray) -> tuple[float, float, float]:
    """Error of a predicted relative pose against the ground truth (both ``(4, 4)``, same frames).

    Returns:
        ``(rot_deg, trans_m, trans_rel)``: the angle of ``R_predᵀ·R_gt`` in
        degrees, ``‖t_pred − t_gt‖`` in metres, and that divided by ``‖t_gt‖``
        (``inf`` if ``‖t_gt‖ == 0`` and the error is not 0; 0 if both are 0).
    """
    T_pred = check_T(T_pred, "T_pred")
    T_gt = check_T(T_gt, "T_gt")
    rot = rotation_angle_deg(T_pred[:3, :3].T @ T_gt[:3, :3])
    trans = float(np.linalg.norm(T_pred[:3, 3] - T_gt[:3, 3]))
    ng = float(np.linalg.norm(T_gt[:3, 3]))
    if ng > 0:
        rel = trans / ng
    else:
        rel = 0.0 if trans == 0 else float("inf")
    return rot, trans, rel

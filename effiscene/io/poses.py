"""KITTI pose files: 12 numbers a line, the row-major top 3×4 of a 4×4 pose.

Numbers are written with ``%.16e`` (17 significant digits), which round-trips
every float64 exactly: write → read returns the same bits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from effiscene.errors import FormatError
from effiscene.io.atomic import PathArg, atomic_write_text, read_text

__all__ = ["read_poses", "write_poses", "read_pose_3x4", "write_pose_3x4", "format_pose_line"]

_BOTTOM = np.array([0.0, 0.0, 0.0, 1.0])


def _parse_line(path: PathArg, line: str, where: str) -> np.ndarray:
    parts = line.split()
    if len(parts) != 12:
        raise FormatError(path, f"{where} has {len(parts)} numbers, expected 12 (row-major 3×4)")
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError as exc:
        raise FormatError(path, f"{where} holds a non-number ({exc})") from None
    if not np.isfinite(vals).all():
        raise FormatError(path, f"{where} holds a non-finite number")
    T = np.eye(4)
    T[:3, :] = vals.reshape(3, 4)
    return T


def read_poses(path: PathArg) -> np.ndarray:
    """Read a KITTI poses file into ``(N, 4, 4)`` float64 (blank lines skipped).

    Each line holds 12 numbers, the rows of ``[R | t]``. A line with another
    count, a non-number or an empty file raises ``FormatError`` naming the
    file and the line.
    """
    poses = []
    for i, line in enumerate(read_text(path).splitlines(), start=1):
        if line.strip():
            poses.append(_parse_line(path, line, f"line {i}"))
    if not poses:
        raise FormatError(path, "no poses (empty file)")
    return np.stack(poses)


def _as_poses(poses: np.ndarray) -> np.ndarray:
    a = np.asarray(poses, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must have shape (N, 4, 4), (N, 3, 4), (4, 4) or (3, 4), got {np.shape(poses)}")
    return a


def format_pose_line(T: np.ndarray) -> str:
    """One KITTI pose line (no newline) for a ``(4, 4)`` or ``(3, 4)`` pose."""
    a = _as_poses(T)
    if a.shape[0] != 1:
        raise ValueError(f"format_pose_line takes one pose, got shape {np.shape(T)}")
    return " ".join(f"{v:.16e}" for v in a[0, :3, :].ravel())


def write_poses(path: PathArg, poses: np.ndarray) -> Path:
    """Write ``(N, 4, 4)`` (or ``(N, 3, 4)``) poses as a KITTI poses file, atomically.

    One line per pose: the 12 numbers of the top 3×4, ``%.16e`` (exact
    float64 round trip). The bottom row is not stored.
    """
    a = _as_poses(poses)
    return atomic_write_text(path, "".join(format_pose_line(T) + "\n" for T in a))


def read_pose_3x4(path: PathArg) -> np.ndarray:
    """Read a single pose file (12 numbers, possibly over several lines) as ``(4, 4)`` float64.

    16 numbers are accepted too when the last four are ``0 0 0 1``.
    """
    text = read_text(path)
    parts = text.split()
    if len(parts) == 16:
        T = _parse_line(path, " ".join(parts[:12]), "pose")
        try:
            last = np.array([float(p) for p in parts[12:]])
        except ValueError:
            last = None
        if last is None or not np.allclose(last, _BOTTOM):
            raise FormatError(path, f"4×4 pose has bottom row {parts[12:]}, expected 0 0 0 1")
        return T
    return _parse_line(path, " ".join(parts), "pose")


def write_pose_3x4(path: PathArg, T: np.ndarray) -> Path:
    """Write one ``(4, 4)`` or ``(3, 4)`` pose as a single KITTI line, atomically."""
    return atomic_write_text(path, format_pose_line(T) + "\n")

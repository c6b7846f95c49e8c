"""KITTI calibration files and the stereo calibration they describe.

Three layouts are read, detected from their keys:

- KITTI 2015 / raw ``calib_cam_to_cam.txt``: ``P_rect_02:`` and
  ``P_rect_03:`` lines (12 numbers each, row-major 3×4); other keys
  (``calib_time``, ``S_00``, ``K_00``, …) are ignored.
- KITTI 2012 and odometry ``calib.txt``: ``P2:`` and ``P3:`` (also P0, P1
  and, for odometry, ``Tr``; ignored).

The left colour camera is 2, the right one 3. ``K = P2[:, :3]`` and, with
``P = K [I | t]`` for rectified cameras, ``baseline = P3[0,3]/−fx −
P2[0,3]/−fx`` (docs/DESIGN.md §5), in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from effiscene.errors import FormatError
from effiscene.io.atomic import PathArg, atomic_write_text, read_text

__all__ = [
    "StereoCalib",
    "read_calib",
    "parse_calib_text",
    "calib_from_projections",
    "write_calib_cam_to_cam",
    "write_calib_txt",
]


@dataclass(frozen=True, eq=False)
class StereoCalib:
    """A rectified stereo pair: left camera 2, right camera 3.

    Attributes:
        K: ``(3, 3)`` float64 intrinsics of the left camera (= ``P2[:, :3]``),
            at the resolution of the images the calibration belongs to.
        baseline: distance between the two camera centres along x, metres (> 0).
        P2: ``(3, 4)`` float64 rectified projection of the left camera.
        P3: ``(3, 4)`` float64 rectified projection of the right camera.
    """

    K: np.ndarray
    baseline: float
    P2: np.ndarray
    P3: np.ndarray

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        P2 = np.asarray(self.P2, dtype=np.float64)
        P3 = np.asarray(self.P3, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if P2.shape != (3, 4) or P3.shape != (3, 4):
            raise ValueError(f"P2 and P3 must have shape (3, 4), got {P2.shape} and {P3.shape}")
        for a in (K, P2, P3):
            a.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "P2", P2)
        object.__setattr__(self, "P3", P3)
        object.__setattr__(self, "baseline", float(self.baseline))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StereoCalib):
            return NotImplemented
        return (
            self.baseline == other.baseline
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.P2, other.P2)
            and np.array_equal(self.P3, other.P3)
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    @property
    def fx(self) -> float:
        """Focal length in x, pixels."""
        return float(self.K[0, 0])

    def scaled(self, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> StereoCalib:
        """The calibration of the images resized from ``src_hw`` to ``dst_hw`` (H, W).

        K follows ``effiscene.geometry.camera.resize_intrinsics`` (cv2.resize's
        half-pixel alignment: ``fx' = sx·fx``, ``cx' = sx·(cx + 0.5) − 0.5``);
        P2, P3 get the same pixel mapping ``A = K' K⁻¹`` applied on the left.
        The baseline is a physical length and does not change.
        """
        from effiscene.geometry.camera import resize_intrinsics

        K2 = np.asarray(resize_intrinsics(self.K, tuple(src_hw), tuple(dst_hw)), dtype=np.float64)
        A = K2 @ np.linalg.inv(self.K)
        return StereoCalib(K=K2, baseline=self.baseline, P2=A @ self.P2, P3=A @ self.P3)


def parse_calib_text(text: str) -> dict[str, str]:
    """Split a KITTI calibration text into ``{key: value string}`` (``key: values`` lines)."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#") or ":" not in line:
            continue
        key, _, value = line.partition(":")
        out[key.strip()] = value.strip()
    return out


def _numbers(path: PathArg, entries: dict[str, str], key: str, count: int) -> np.ndarray:
    if key not in entries:
        raise FormatError(path, f"missing key {key!r}")
    parts = entries[key].split()
    if len(parts) != count:
        raise FormatError(path, f"key {key!r} has {len(parts)} numbers, expected {count}")
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError as exc:
        raise FormatError(path, f"key {key!r} holds a non-number ({exc})") from None
    if not np.isfinite(vals).all():
        raise FormatError(path, f"key {key!r} holds a non-finite number")
    return vals


def calib_from_projections(P2: np.ndarray, P3: np.ndarray, *, where: PathArg | None = None) -> StereoCalib:
    """Build a ``StereoCalib`` from the rectified ``(3, 4)`` projections P2 (left), P3 (right).

    ``where`` names the source in errors (a FormatError when fx <= 0 or the
    baseline is not positive).
    """
    P2 = np.asarray(P2, dtype=np.float64).reshape(3, 4)
    P3 = np.asarray(P3, dtype=np.float64).reshape(3, 4)
    fx = P2[0, 0]
    if not fx > 0:
        raise FormatError(where, f"P2 has fx = {fx}, expected a positive focal length")
    baseline = P3[0, 3] / -fx - P2[0, 3] / -fx
    if not baseline > 0:
        raise FormatError(where, f"baseline from P2/P3 is {baseline:.6g} m, expected > 0 (are P2 and P3 swapped?)")
    return StereoCalib(K=P2[:, :3].copy(), baseline=float(baseline), P2=P2, P3=P3)


def read_calib(path: PathArg) -> StereoCalib:
    """Read a KITTI calibration file and return the left/right colour stereo pair.

    Detects ``calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``) or
    ``calib.txt`` (``P2``/``P3``) from the keys present. Missing keys, a wrong
    number count or non-numbers raise ``FormatError`` naming file and key; a
    missing file ``InputError(path, "no such file")``.
    """
    entries = parse_calib_text(read_text(path))
    if "P_rect_02" in entries or "P_rect_03" in entries:
        k2, k3 = "P_rect_02", "P_rect_03"
    elif "P2" in entries or "P3" in entries:
        k2, k3 = "P2", "P3"
    else:
        raise FormatError(
            path,
            "no stereo projections found: expected P_rect_02/P_rect_03 (calib_cam_to_cam.txt) "
            "or P2/P3 (calib.txt)",
        )
    P2 = _numbers(path, entries, k2, 12).reshape(3, 4)
    P3 = _numbers(path, entries, k3, 12).reshape(3, 4)
    return calib_from_projections(P2, P3, where=path)


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).ravel())


def _as_p(P: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(P, dtype=np.float64)
    if a.shape != (3, 4):
        raise ValueError(f"{name} must have shape (3, 4), got {a.shape}")
    return a


def write_calib_cam_to_cam(
    path: PathArg,
    P2: np.ndarray,
    P3: np.ndarray,
    *,
    image_hw: tuple[int, int] | None = None,
    P0: np.ndarray | None = None,
    P1: np.ndarray | None = None,
    calib_time: str = "01-Jan-2021 00:00:00",
) -> Path:
    """Write a KITTI ``calib_cam_to_cam.txt`` for an ideal rectified rig, atomically.

    Writes the keys a KITTI reader expects for cameras 00–03: ``S_xx`` (image
    size, width height), ``K_xx``, ``D_xx`` (zero distortion), ``R_xx``
    (identity), ``T_xx`` (translation from camera-0 to camera-xx coordinates,
    ``K⁻¹·P_rect_xx[:, 3]``, KITTI's sign), ``S_rect_xx``,
    ``R_rect_xx`` (identity) and ``P_rect_xx``, plus ``calib_time`` and
    ``corner_dist``. ``P0``/``P1`` default to the reference camera
    ``[K | 0]`` (a grayscale pair is not simulated). ``image_hw`` (H, W)
    defaults to ``(round(2·cy + 1), round(2·cx + 1))``. Numbers use ``%.12e``.
    """
    P2 = _as_p(P2, "P2")
    P3 = _as_p(P3, "P3")
    K = P2[:, :3]
    P0 = np.hstack([K, np.zeros((3, 1))]) if P0 is None else _as_p(P0, "P0")
    P1 = P0 if P1 is None else _as_p(P1, "P1")
    if image_hw is None:
        image_hw = (int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1)))
    h, w = int(image_hw[0]), int(image_hw[1])
    lines = [f"calib_time: {calib_time}", f"corner_dist: {_fmt(np.array([0.0995]))}"]
    for i, P in enumerate((P0, P1, P2, P3)):
        Ki = P[:, :3]
        t = np.linalg.solve(Ki, P[:, 3])  # camera translation in the rectified frame
        lines += [
            f"S_{i:02d}: {_fmt(np.array([w, h]))}",
            f"K_{i:02d}: {_fmt(Ki)}",
            f"D_{i:02d}: {_fmt(np.zeros(5))}",
            f"R_{i:02d}: {_fmt(np.eye(3))}",
            f"T_{i:02d}: {_fmt(t)}",
            f"S_rect_{i:02d}: {_fmt(np.array([w, h]))}",
            f"R_rect_{i:02d}: {_fmt(np.eye(3))}",
            f"P_rect_{i:02d}: {_fmt(P)}",
        ]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_calib_txt(
    path: PathArg,
    P0: np.ndarray,
    P1: np.ndarray,
    P2: np.ndarray,
    P3: np.ndarray,
    Tr: np.ndarray | None = None,
) -> Path:
    """Write a KITTI 2012 / odometry ``calib.txt`` (``P0:`` … ``P3:`` [, ``Tr:``]) atomically.

    Each matrix is ``(3, 4)``, written row-major with ``%.12e``. ``Tr``
    (velodyne → camera 0, odometry only) is written when given.
    """
    mats = {"P0": P0, "P1": P1, "P2": P2, "P3": P3}
    if Tr is not None:
        mats["Tr"] = Tr
    lines = [f"{k}: {_fmt(_as_p(v, k))}" for k, v in mats.items()]
    return atomic_write_text(path, "\n".join(lines) + "\n")

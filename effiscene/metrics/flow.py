"""Optical-flow metrics: end-point error on KITTI's pixel sets and Fl-all.

Protocol (docs/DESIGN.md §4, KITTI 2015 devkit):

- **EPE** ``‖pred − gt‖₂`` in pixels. For each pixel set the EPE is the mean
  over that set's valid pixels *of one image*, and these per-image means are
  then averaged over the images whose set is non-empty (images weigh the
  same, whatever their number of valid pixels).

  ====================  =========================================  ==========
  key                   pixels                                     GT flow
  ====================  =========================================  ==========
  ``epe_all``           ``valid_occ``                              ``gt_occ``
  ``epe_noc``           ``valid_noc``                              ``gt_noc``
  ``epe_occ``           ``valid_occ & ~valid_noc`` (occluded only) ``gt_occ``
  ``epe_move``          ``valid_occ & obj_map > 0``                ``gt_occ``
  ``epe_static``        ``valid_occ & obj_map == 0``               ``gt_occ``
  ====================  =========================================  ==========

- **Fl-all** (percent): a pixel of ``valid_occ`` is an outlier when its EPE
  is > 3 px **and** > 5 % of the GT flow magnitude ``‖gt_occ‖₂``. ``fl_all``
  pools the outliers over every valid pixel of every image (outliers / valid
  pixels · 100, as the devkit does); ``fl_all_per_image`` is the mean of the
  per-image percentages.

A key whose pixel set is empty in every image (e.g. ``epe_move`` without an
``obj_map``) is ``None`` rather than NaN, so results stay JSON-safe.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "FlowAccumulator",
    "flow_epe",
    "flow_outliers",
    "interpolate_background",
    "ABS_THRESH_PX",
    "REL_THRESH",
]

#: KITTI devkit thresholds for an outlier (flow Fl and disparity D1).
ABS_THRESH_PX = 3.0
REL_THRESH = 0.05

FLOW_KEYS = ("epe_all", "epe_noc", "epe_occ", "epe_move", "epe_static", "fl_all", "fl_all_per_image")


def _check_flow(name: str, arr: np.ndarray, hw: tuple[int, int] | None = None) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim != 3 or arr.shape[2] != 2:
        raise ValueError(f"{name} must be (H, W, 2) flow, got shape {arr.shape}")
    if hw is not None and arr.shape[:2] != hw:
        raise ValueError(f"{name} must be {hw + (2,)} like pred, got shape {arr.shape}")
    return arr.astype(np.float64, copy=False)


def _check_mask(name: str, arr: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != hw:
        raise ValueError(f"{name} must be an (H, W) = {hw} mask, got shape {arr.shape}")
    return arr.astype(bool, copy=False)


def flow_epe(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-pixel end-point error ``‖pred − gt‖₂``.

    Args:
        pred: ``(H, W, 2)`` flow (u, v) in pixels.
        gt: ``(H, W, 2)`` flow of the same shape.

    Returns:
        ``(H, W)`` float64 EPE in pixels.
    """
    pred = _check_flow("pred", pred)
    gt = _check_flow("gt", gt, pred.shape[:2])
    return np.sqrt(np.sum((pred - gt) ** 2, axis=2))


def flow_outliers(epe: np.ndarray, gt_mag: np.ndarray) -> np.ndarray:
    """KITTI outlier mask: ``epe > 3`` px **and** ``epe > 0.05·|gt|``.

    Works for flow (``gt_mag`` = ‖GT flow‖) and disparity (``gt_mag`` = GT
    disparity, ``epe`` = |Δd|). Written as a product rather than a ratio so a
    zero GT magnitude needs no division (its ratio would be ∞ > 5 %).
    """
    epe = np.asarray(epe, dtype=np.float64)
    gt_mag = np.asarray(gt_mag, dtype=np.float64)
    return (epe > ABS_THRESH_PX) & (epe > REL_THRESH * np.abs(gt_mag))


def _fill_1d(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill invalid runs along axis 1 of ``values (H, W, C)``; returns (filled, valid).

    A run between two valid pixels takes the per-channel minimum of its two
    neighbours; a run touching the border copies the nearest valid pixel; a
    line with no valid pixel stays invalid.
    """
    h, w = valid.shape
    cols = np.arange(w)[None, :]
    left = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    has_l, has_r = left >= 0, right < w
    vl = np.take_along_axis(values, np.clip(left, 0, w - 1)[..., None], axis=1)
    vr = np.take_along_axis(values, np.clip(right, 0, w - 1)[..., None], axis=1)
    fill = np.where((has_l & has_r)[..., None], np.minimum(vl, vr), np.where(has_l[..., None], vl, vr))
    out = np.where(valid[..., None], values, fill)
    return out, valid | has_l | has_r


def interpolate_background(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill a prediction's invalid pixels the way the KITTI devkit does.

    ``interpolateBackground()`` of the devkit (flow and disparity): along each
    row, a run of invalid pixels between two valid ones takes the minimum of
    its two neighbours (per flow component), and runs at the left / right
    border copy the nearest valid pixel; then each column is extrapolated
    likewise to the top and bottom. (Rows with no valid pixel *between* valid
    rows, left invalid by the devkit, take the column minimum of their
    neighbours here.) No valid pixel at all → zeros.

    Args:
        values: ``(H, W)`` disparity or ``(H, W, C)`` flow.
        valid: ``(H, W)`` bool, True where the prediction is defined.

    Returns:
        Filled array of the same shape and dtype as ``values``.
    """
    v = np.asarray(values)
    m = np.asarray(valid, dtype=bool)
    if v.ndim not in (2, 3) or m.shape != v.shape[:2]:
        raise ValueError(f"values must be (H, W) or (H, W, C) with valid (H, W), got {v.shape} and {m.shape}")
    if m.all():
        return v.copy()
    if not m.any():
        return np.zeros_like(v)
    x = v[..., None] if v.ndim == 2 else v
    x, m2 = _fill_1d(x, m)
    x, _ = _fill_1d(x.transpose(1, 0, 2), m2.T)
    x = x.transpose(1, 0, 2)
    return (x[..., 0] if v.ndim == 2 else x).astype(v.dtype, copy=False)


class FlowAccumulator:
    """Accumulates flow metrics over images (see the module docstring).

    Example:
        >>> acc = FlowAccumulator()
        >>> acc.add(pred, gt_occ, valid_occ, gt_noc, valid_noc, obj_map)  # doctest: +SKIP
        >>> acc.result()["fl_all"]  # doctest: +SKIP
    """

    _SETS = ("all", "noc", "occ", "move", "static")

    def __init__(self) -> None:
        self._epe: dict[str, list[float]] = {s: [] for s in self._SETS}
        self._fl_images: list[float] = []
        self._outliers = 0
        self._valid = 0
        self.n = 0

    def add(
        self,
        pred: np.ndarray,
        gt_occ: np.ndarray,
        valid_occ: np.ndarray,
        gt_noc: np.ndarray,
        valid_noc: np.ndarray,
        obj_map: np.ndarray | None = None,
    ) -> None:
        """Add one image.

        Args:
            pred: ``(H, W, 2)`` predicted flow t→t+1 (u right, v down), pixels.
            gt_occ: ``(H, W, 2)`` GT flow of KITTI's ``flow_occ``.
            valid_occ: ``(H, W)`` bool, GT valid in ``flow_occ``.
            gt_noc: ``(H, W, 2)`` GT flow of ``flow_noc``.
            valid_noc: ``(H, W)`` bool, GT valid in ``flow_noc`` (a subset of
                ``valid_occ`` in KITTI; enforced here by intersecting).
            obj_map: optional ``(H, W)`` int object map, > 0 = moving object.
                Without it ``epe_move`` / ``epe_static`` get no pixels.
        """
        pred = _check_flow("pred", pred)
        hw = pred.shape[:2]
        gt_occ = _check_flow("gt_occ", gt_occ, hw)
        gt_noc = _check_flow("gt_noc", gt_noc, hw)
        valid_occ = _check_mask("valid_occ", valid_occ, hw)
        valid_noc = _check_mask("valid_noc", valid_noc, hw)

        epe_occ = np.sqrt(np.sum((pred - gt_occ) ** 2, axis=2))
        epe_noc = np.sqrt(np.sum((pred - gt_noc) ** 2, axis=2))
        sets: dict[str, tuple[np.ndarray, np.ndarray]] = {
            "all": (epe_occ, valid_occ),
            "noc": (epe_noc, valid_noc),
            "occ": (epe_occ, valid_occ & ~valid_noc),
        }
        if obj_map is not None:
            obj = np.asarray(obj_map)
            if obj.shape != hw:
                raise ValueError(f"obj_map must be (H, W) = {hw}, got shape {obj.shape}")
            moving = obj > 0
            sets["move"] = (epe_occ, valid_occ & moving)
            sets["static"] = (epe_occ, valid_occ & ~moving)
        for key, (epe, mask) in sets.items():
            if mask.any():
                self._epe[key].append(float(epe[mask].mean()))

        n_valid = int(valid_occ.sum())
        if n_valid:
            mag = np.sqrt(np.sum(gt_occ**2, axis=2))
            n_out = int(flow_outliers(epe_occ, mag)[valid_occ].sum())
            self._outliers += n_out
            self._valid += n_valid
            self._fl_images.append(100.0 * n_out / n_valid)
        self.n += 1

    def result(self) -> dict[str, Any]:
        """The metrics so far: keys of docs/DESIGN.md §6 (``None`` for empty sets).

        ``epe_*`` in pixels (mean of per-image means), ``fl_all`` pooled
        percent, ``fl_all_per_image`` mean of per-image percents.
        """
        out: dict[str, Any] = {}
        for key in self._SETS:
            vals = self._epe[key]
            out[f"epe_{key}"] = float(np.mean(vals)) if vals else None
        out["fl_all"] = 100.0 * self._outliers / self._valid if self._valid else None
        out["fl_all_per_image"] = float(np.mean(self._fl_images)) if self._fl_images else None
        return out

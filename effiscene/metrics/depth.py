"""Depth metrics (Eigen et al.) and KITTI's disparity outlier rate D1-all.

Protocol (docs/DESIGN.md §4): stereo is metric, so there is **no median
scaling**. On the GT-valid pixels (``valid & gt_depth > 0`` and finite), both
the prediction and the GT are clamped to ``[1e-3, 80]`` m (a non-finite
prediction counts as 80 m when +∞, else 1e-3 m), then, per image:

- ``abs_rel``  = mean(|p − g| / g)
- ``sq_rel``   = mean((p − g)² / g)
- ``rmse``     = sqrt(mean((p − g)²))                        [m]
- ``rmse_log`` = sqrt(mean((ln p − ln g)²))
- ``a1/a2/a3`` = fraction of pixels with max(p/g, g/p) < 1.25, 1.25², 1.25³
  (fractions in [0, 1], not percent)

and each metric is averaged over images. ``d1_all`` (percent) is KITTI's
D1-all: a GT-valid pixel (``valid & gt_disp > 0``) is an outlier when
``|pred_disp − gt_disp| > 3`` px **and** ``> 5 %`` of ``gt_disp``; pooled over
all pixels of all images. It is ``None`` when no disparities were given.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from effiscene.metrics.flow import flow_outliers

__all__ = ["DepthAccumulator", "depth_errors", "MIN_DEPTH", "MAX_DEPTH"]

MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _clamp(d: np.ndarray) -> np.ndarray:
    d = np.nan_to_num(np.asarray(d, dtype=np.float64), nan=MIN_DEPTH, posinf=MAX_DEPTH, neginf=MIN_DEPTH)
    return np.clip(d, MIN_DEPTH, MAX_DEPTH)


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """The seven Eigen metrics of one image's valid pixels.

    Args:
        pred: ``(N,)`` predicted depth in metres (any shape; clamped here).
        gt: GT depth in metres, same shape, all > 0 (clamped here).

    Returns:
        ``{"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"}``.
    """
    p = _clamp(pred).ravel()
    g = _clamp(gt).ravel()
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same size, got {np.shape(pred)} and {np.shape(gt)}")
    if p.size == 0:
        raise ValueError("depth_errors needs at least one pixel, got 0")
    ratio = np.maximum(p / g, g / p)
    diff = p - g
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff**2 / g)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


class DepthAccumulator:
    """Accumulates depth metrics and D1-all over images (module docstring)."""

    def __init__(self) -> None:
        self._per_image: dict[str, list[float]] = {k: [] for k in DEPTH_KEYS}
        self._d1_out = 0
        self._d1_valid = 0
        self.n = 0

    def add(
        self,
        pred_depth: np.ndarray,
        gt_depth: np.ndarray,
        valid: np.ndarray,
        pred_disp: np.ndarray | None = None,
        gt_disp: np.ndarray | None = None,
    ) -> None:
        """Add one image.

        Args:
            pred_depth: ``(H, W)`` predicted depth, metres (left camera t).
            gt_depth: ``(H, W)`` GT depth, metres (e.g. fx·B / disp_occ_0).
            valid: ``(H, W)`` bool GT validity.
            pred_disp: optional ``(H, W)`` predicted disparity, pixels.
            gt_disp: optional ``(H, W)`` GT disparity, pixels (with
                ``pred_disp``; enables D1-all).
        """
        pred_depth = np.asarray(pred_depth)
        if pred_depth.ndim != 2:
            raise ValueError(f"pred_depth must be (H, W), got shape {pred_depth.shape}")
        hw = pred_depth.shape
        gt_depth = np.asarray(gt_depth, dtype=np.float64)
        valid = np.asarray(valid)
        for name, arr in (("gt_depth", gt_depth), ("valid", valid)):
            if arr.shape != hw:
                raise ValueError(f"{name} must be (H, W) = {hw} like pred_depth, got shape {arr.shape}")
        mask = valid.astype(bool) & np.isfinite(gt_depth) & (gt_depth > 0)
        if mask.any():
            errs = depth_errors(pred_depth[mask], gt_depth[mask])
            for k, v in errs.items():
                self._per_image[k].append(v)

        if (pred_disp is None) != (gt_disp is None):
            raise ValueError("pred_disp and gt_disp must be given together")
        if pred_disp is not None:
            pd = np.asarray(pred_disp, dtype=np.float64)
            gd = np.asarray(gt_disp, dtype=np.float64)
            for name, arr in (("pred_disp", pd), ("gt_disp", gd)):
                if arr.shape != hw:
                    raise ValueError(f"{name} must be (H, W) = {hw} like pred_depth, got shape {arr.shape}")
            dmask = valid.astype(bool) & np.isfinite(gd) & (gd > 0)
            err = np.abs(np.nan_to_num(pd, nan=0.0, posinf=0.0, neginf=0.0) - gd)
            self._d1_out += int(flow_outliers(err, gd)[dmask].sum())
            self._d1_valid += int(dmask.sum())
        self.n += 1

    def result(self) -> dict[str, Any]:
        """``{"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "d1_all"}``.

        Per-image means averaged over images; ``d1_all`` pooled percent.
        ``None`` where nothing was measured.
        """
        out: dict[str, Any] = {
            k: (float(np.mean(v)) if v else None) for k, v in self._per_image.items()
        }
        out["d1_all"] = 100.0 * self._d1_out / self._d1_valid if self._d1_valid else None
        return out

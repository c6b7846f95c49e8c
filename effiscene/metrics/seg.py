"""Motion-segmentation metrics (two classes: static = 0, moving = 1).

Protocol (docs/DESIGN.md §4): GT moving = ``obj_map > 0``; prediction moving =
``S > 0.5`` at full resolution. Per image, on the ``valid`` pixels (all pixels
when ``valid`` is None), with ``n_ij`` = pixels of GT class i predicted as j,
``t_i = Σ_j n_ij`` and C = the classes present in the GT (``t_i > 0``):

- ``pixel_acc`` = Σ_i n_ii / Σ_i t_i
- ``mean_acc``  = (1/|C|) Σ_{i∈C} n_ii / t_i
- ``mean_iou``  = (1/|C|) Σ_{i∈C} n_ii / (t_i + Σ_j n_ji − n_ii)
- ``fw_iou``    = Σ_{i∈C} (t_i / Σ_k t_k) · IoU_i

(Long, Shelhamer & Darrell's definitions, restricted to the GT's classes so
that an image without moving objects is not scored on an empty class.) Each
metric is then averaged over the images that have at least one valid pixel.
All are fractions in [0, 1].
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SegAccumulator", "seg_scores"]

SEG_KEYS = ("pixel_acc", "mean_acc", "mean_iou", "fw_iou")


def seg_scores(pred_moving: np.ndarray, gt_moving: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float] | None:
    """The four metrics of one image, or ``None`` when no pixel is valid.

    Args:
        pred_moving: ``(H, W)`` bool, True = predicted moving.
        gt_moving: ``(H, W)`` bool, True = GT moving (``obj_map > 0``).
        valid: optional ``(H, W)`` bool of pixels to score.
    """
    pred = np.asarray(pred_moving)
    gt = np.asarray(gt_moving)
    if pred.ndim != 2:
        raise ValueError(f"pred_moving must be (H, W), got shape {pred.shape}")
    if gt.shape != pred.shape:
        raise ValueError(f"gt_moving must be (H, W) = {pred.shape} like pred_moving, got shape {gt.shape}")
    pred = pred.astype(bool)
    gt = gt.astype(bool)
    if valid is None:
        m = np.ones(pred.shape, dtype=bool)
    else:
        m = np.asarray(valid)
        if m.shape != pred.shape:
            raise ValueError(f"valid must be (H, W) = {pred.shape}, got shape {m.shape}")
        m = m.astype(bool)
    p = pred[m].astype(np.int64)
    g = gt[m].astype(np.int64)
    if g.size == 0:
        return None
    conf = np.bincount(2 * g + p, minlength=4).reshape(2, 2).astype(np.float64)  # [gt, pred]
    tp = np.diag(conf)
    t = conf.sum(axis=1)
    predicted = conf.sum(axis=0)
    present = t > 0
    iou = tp[present] / (t[present] + predicted[present] - tp[present])
    return {
        "pixel_acc": float(tp.sum() / t.sum()),
        "mean_acc": float(np.mean(tp[present] / t[present])),
        "mean_iou": float(np.mean(iou)),
        "fw_iou": float(np.sum(t[present] / t.sum() * iou)),
    }


class SegAccumulator:
    """Accumulates segmentation metrics over images (module docstring)."""

    def __init__(self) -> None:
        self._per_image: dict[str, list[float]] = {k: [] for k in SEG_KEYS}
        self.n = 0

    def add(self, pred_moving: np.ndarray, gt_moving: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Add one image: ``(H, W)`` bool masks (True = moving), optional valid mask."""
        scores = seg_scores(pred_moving, gt_moving, valid)
        if scores is not None:
            for k, v in scores.items():
                self._per_image[k].append(v)
        self.n += 1

    def result(self) -> dict[str, Any]:
        """``{"pixel_acc", "mean_acc", "mean_iou", "fw_iou"}`` averaged over images."""
        return {k: (float(np.mean(v)) if v else None) for k, v in self._per_image.items()}

"""Resizing samples to the working resolution with K and ground truth kept consistent.

Images use ``cv2.resize`` (INTER_AREA when shrinking both sides, INTER_LINEAR
otherwise); K follows ``effiscene.geometry.camera.resize_intrinsics``
(cv2.resize's half-pixel alignment). Sparse ground truth is never
interpolated: each output pixel copies one *valid* source pixel (the one
nearest its centre among those inside its footprint), so invalid pixels never
blend into valid ones. Flow values are scaled by ``(sx, sy) = (W'/W, H'/H)``,
disparity by ``sx``.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from effiscene.data.sample import FrameSample

__all__ = ["resize_sample", "resize_image", "resize_sparse", "resize_labels", "fit_size"]


def _check_hw(hw, name: str = "hw") -> tuple[int, int]:
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (H, W), got {hw!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"{name} must be positive, got {(h, w)}")
    return h, w


def resize_image(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize an ``(H, W)`` or ``(H, W, C)`` image to ``hw = (H', W')`` with cv2.

    INTER_AREA when both sides shrink (or stay), INTER_LINEAR otherwise.
    The dtype is kept.
    """
    a = np.asarray(img)
    if a.ndim not in (2, 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, C), got {a.shape}")
    h2, w2 = _check_hw(hw)
    h, w = a.shape[:2]
    if (h, w) == (h2, w2):
        return a.copy()
    interp = cv2.INTER_AREA if (h2 <= h and w2 <= w) else cv2.INTER_LINEAR
    out = cv2.resize(a, (w2, h2), interpolation=interp)
    if a.ndim == 3 and out.ndim == 2:  # cv2 drops a single channel axis
        out = out[:, :, None]
    return out


def _axis_candidates(n: int, n2: int) -> tuple[np.ndarray, int, list[tuple[np.ndarray, np.ndarray]]]:
    """Per output index: the source index nearest its centre and footprint offsets.

    Returns ``(base, r, cands)`` where ``cands[d + r] = (index, allowed)`` for
    offset ``d`` in ``[-r, r]``: source index ``base + d`` (clipped) and whether
    that pixel's centre lies in the output pixel's footprint (``d = 0`` is
    always allowed).
    """
    k = n / n2  # source pixels per output pixel
    x2 = np.arange(n2)
    base = np.clip(np.floor((x2 + 0.5) * k).astype(np.int64), 0, n - 1)
    r = int(math.ceil(k / 2)) if k > 1 else 0
    cands = []
    for d in range(-r, r + 1):
        j = base + d
        inside = (j >= 0) & (j < n)
        centre = j + 0.5
        allowed = inside & (centre >= x2 * k) & (centre < (x2 + 1) * k)
        if d == 0:
            allowed = np.ones(n2, bool)
        cands.append((np.clip(j, 0, n - 1), allowed))
    return base, r, cands


def resize_sparse(values: np.ndarray, valid: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize sparse ground truth without blending: ``(values', valid')`` at ``hw``.

    Args:
        values: ``(H, W)`` or ``(H, W, C)`` array (values are copied, not scaled).
        valid: ``(H, W)`` bool.
        hw: ``(H', W')``.

    Each output pixel takes the valid source pixel nearest its centre among
    those whose centres fall inside its footprint (plain nearest-neighbour
    when enlarging); none valid → invalid with value 0.
    """
    v = np.asarray(values)
    m = np.asarray(valid, dtype=bool)
    if v.ndim not in (2, 3) or m.shape != v.shape[:2]:
        raise ValueError(f"values (H, W[, C]) and valid (H, W) must match, got {v.shape} and {m.shape}")
    h2, w2 = _check_hw(hw)
    h, w = m.shape
    _, ry, cy = _axis_candidates(h, h2)
    _, rx, cx = _axis_candidates(w, w2)
    offsets = sorted(
        ((dy, dx) for dy in range(-ry, ry + 1) for dx in range(-rx, rx + 1)),
        key=lambda o: (o[0] ** 2 + o[1] ** 2, o),
    )
    choice = np.zeros((h2, w2), np.int64)  # flat source index per output pixel
    filled = np.zeros((h2, w2), bool)
    flat_valid = m.ravel()
    for dy, dx in offsets:
        iy, ay = cy[dy + ry]
        ix, ax = cx[dx + rx]
        idx = iy[:, None] * w + ix[None, :]
        take = flat_valid[idx] & ay[:, None] & ax[None, :] & ~filled
        choice[take] = idx[take]
        filled |= take
        if filled.all():
            break
    out = v.reshape((h * w,) + v.shape[2:])[choice]
    out[~filled] = 0
    return out, filled


def resize_labels(labels: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an ``(H, W)`` label map (pixel-centre aligned)."""
    a = np.asarray(labels)
    if a.ndim != 2:
        raise ValueError(f"labels must have shape (H, W), got {a.shape}")
    h2, w2 = _check_hw(hw)
    by, _, _ = _axis_candidates(a.shape[0], h2)
    bx, _, _ = _axis_candidates(a.shape[1], w2)
    return a[by[:, None], bx[None, :]]


def resize_sample(sample: FrameSample, hw: tuple[int, int]) -> FrameSample:
    """Return ``sample`` resized to ``hw = (H', W')`` with K and ground truth consistent.

    Images: ``resize_image``. K: ``resize_intrinsics(K, (H, W), (H', W'))``.
    Flow: ``resize_sparse`` then values × ``(sx, sy)``; disparity × ``sx``;
    valid masks from ``resize_sparse``; obj_map nearest. Baseline and
    ``T_t1_t`` are unchanged. The input is not modified.
    """
    from effiscene.geometry.camera import resize_intrinsics

    h2, w2 = _check_hw(hw)
    h, w = sample.hw
    if (h, w) == (h2, w2):
        return dataclasses.replace(sample)
    sx, sy = w2 / w, h2 / h
    changes: dict[str, object] = {
        "left_t": resize_image(sample.left_t, (h2, w2)),
        "left_t1": resize_image(sample.left_t1, (h2, w2)),
        "right_t": resize_image(sample.right_t, (h2, w2)),
        "K": resize_intrinsics(sample.K, (h, w), (h2, w2)),
    }
    scale = np.array([sx, sy], dtype=np.float32)
    for f, vname in (("flow_occ", "valid_occ"), ("flow_noc", "valid_noc")):
        flow = getattr(sample, f)
        if flow is None:
            continue
        valid = getattr(sample, vname)
        valid = np.isfinite(flow).all(axis=2) if valid is None else valid
        f2, v2 = resize_sparse(flow, valid, (h2, w2))
        changes[f] = (f2 * scale).astype(np.float32)
        changes[vname] = v2
    if sample.disp is not None:
        valid = sample.valid_disp if sample.valid_disp is not None else sample.disp > 0
        d2, v2 = resize_sparse(sample.disp, valid, (h2, w2))
        changes["disp"] = (d2 * np.float32(sx)).astype(np.float32)
        changes["valid_disp"] = v2
    if sample.obj_map is not None:
        changes["obj_map"] = resize_labels(sample.obj_map, (h2, w2))
    return dataclasses.replace(sample, **changes)


def fit_size(h: int, w: int, target_hw: tuple[int, int] = (256, 832), divisor: int = 64) -> tuple[int, int]:
    """A working size for an ``h × w`` image: about the area of ``target_hw``, same aspect.

    The image is scaled by ``s = sqrt(tH·tW / (h·w))`` and each side rounded to
    the nearest multiple of ``divisor`` (at least ``divisor``). KITTI's
    375×1242 gives (256, 832). Returns ``(H', W')``.
    """
    h, w = _check_hw((h, w), "image size")
    th, tw = _check_hw(target_hw, "target_hw")
    if int(divisor) <= 0:
        raise ValueError(f"divisor must be positive, got {divisor}")
    d = int(divisor)
    s = math.sqrt(th * tw / (h * w))
    return (max(d, int(round(h * s / d)) * d), max(d, int(round(w * s / d)) * d))

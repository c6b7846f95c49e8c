"""KITTI flow and disparity PNGs (docs/DESIGN.md §5).

Flow PNG: uint16, 3 channels. In OpenCV's BGR order B = valid (0/1),
G = v, R = u, with value = flow·64 + 2¹⁵. Representable flow is therefore
[-512, 511.984375] px in steps of 1/64 px.

Disparity PNG: uint16, 1 channel, value = disp·256, 0 = invalid.
Representable disparity is (0, 255.996] px in steps of 1/256 px.

Writers round to nearest and clip to the uint16 range; readers give exact
values (every uint16 code maps to a float32 exactly), so write → read →
write produces identical bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from effiscene.errors import FormatError
from effiscene.io.atomic import PathArg, atomic_write_bytes
from effiscene.io.images import decode_unchanged, describe_array, encode_image

__all__ = ["read_flow_png", "write_flow_png", "read_disp_png", "write_disp_png"]

_FLOW_SCALE = 64.0
_FLOW_OFFSET = 32768.0
_DISP_SCALE = 256.0


def read_flow_png(path: PathArg) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI flow PNG.

    Returns ``(flow, valid)``: flow ``(H, W, 2)`` float32 (u right, v down, in
    pixels), valid ``(H, W)`` bool. Invalid pixels get flow 0. A file that is
    not 16-bit 3-channel raises ``FormatError`` naming what was found.
    """
    img = decode_unchanged(path)
    if img.dtype != np.uint16 or img.ndim != 3 or img.shape[2] != 3:
        raise FormatError(path, f"not a 16-bit 3-channel KITTI flow PNG (got {describe_array(img)})")
    valid = img[:, :, 0] > 0
    flow = np.empty(img.shape[:2] + (2,), dtype=np.float32)
    flow[:, :, 0] = (img[:, :, 2].astype(np.float32) - np.float32(_FLOW_OFFSET)) / np.float32(_FLOW_SCALE)
    flow[:, :, 1] = (img[:, :, 1].astype(np.float32) - np.float32(_FLOW_OFFSET)) / np.float32(_FLOW_SCALE)
    flow[~valid] = 0.0
    return flow, valid


def _check_mask(valid: np.ndarray | None, hw: tuple[int, int], name: str) -> np.ndarray | None:
    if valid is None:
        return None
    v = np.asarray(valid)
    if v.shape != hw:
        raise ValueError(f"{name} must have shape {hw} to match the data, got {v.shape}")
    return v.astype(bool)


def encode_flow_png(flow: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Encode flow ``(H, W, 2)`` into the KITTI uint16 ``(H, W, 3)`` BGR array.

    ``valid`` ``(H, W)`` bool or None (= all valid); non-finite flow is always
    invalid. Invalid pixels are stored as flow 0 (code 2¹⁵) with B = 0.
    """
    f = np.asarray(flow)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {f.shape}")
    f = f.astype(np.float64)
    finite = np.isfinite(f).all(axis=2)
    v = _check_mask(valid, f.shape[:2], "valid")
    ok = finite if v is None else (finite & v)
    codes = np.clip(np.round(np.where(ok[:, :, None], f, 0.0) * _FLOW_SCALE + _FLOW_OFFSET), 0, 65535)
    out = np.empty(f.shape[:2] + (3,), dtype=np.uint16)
    out[:, :, 0] = ok
    out[:, :, 1] = codes[:, :, 1]
    out[:, :, 2] = codes[:, :, 0]
    return out


def write_flow_png(path: PathArg, flow: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """Write flow ``(H, W, 2)`` (u, v pixels) as a KITTI flow PNG, atomically.

    ``valid`` ``(H, W)`` bool, or None for all valid; non-finite flow is
    written as invalid either way. Values are rounded to 1/64 px and clipped
    to the uint16 range. Returns the path written.
    """
    return atomic_write_bytes(path, encode_image(encode_flow_png(flow, valid), ".png"))


def read_disp_png(path: PathArg) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI disparity PNG.

    Returns ``(disp, valid)``: disp ``(H, W)`` float32 pixels (0 where
    invalid), valid ``(H, W)`` bool (code > 0). A file that is not 16-bit
    single-channel raises ``FormatError`` naming what was found.
    """
    img = decode_unchanged(path)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise FormatError(path, f"not a 16-bit 1-channel KITTI disparity PNG (got {describe_array(img)})")
    valid = img > 0
    disp = img.astype(np.float32) / np.float32(_DISP_SCALE)
    return disp, valid


def encode_disp_png(disp: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Encode disparity ``(H, W)`` into the KITTI uint16 array (0 = invalid).

    Valid pixels (``valid`` and finite and > 0) are rounded to 1/256 px and
    clipped to [1, 65535], so a tiny positive disparity stays valid.
    """
    d = np.asarray(disp)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise ValueError(f"disparity must have shape (H, W), got {np.asarray(disp).shape}")
    d = d.astype(np.float64)
    v = _check_mask(valid, d.shape, "valid")
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
    if v is not None:
        ok &= v
    codes = np.clip(np.round(np.where(ok, d, 0.0) * _DISP_SCALE), 1, 65535)
    return np.where(ok, codes, 0).astype(np.uint16)


def write_disp_png(path: PathArg, disp: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """Write disparity ``(H, W)`` pixels as a KITTI disparity PNG, atomically.

    ``valid`` ``(H, W)`` bool or None; pixels that are non-finite or <= 0 are
    always written invalid (0). Returns the path written.
    """
    return atomic_write_bytes(path, encode_image(encode_disp_png(disp, valid), ".png"))

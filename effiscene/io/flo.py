"""Middlebury ``.flo`` optical flow files.

Layout (little-endian): float32 magic 202021.25 (the bytes ``PIEH``), int32
width, int32 height, then ``height × width × 2`` float32 (u, v interleaved,
rows top to bottom). The data bytes are copied as they are, so a round trip
is bit-exact (NaN payloads included).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from effiscene.errors import FormatError
from effiscene.io.atomic import PathArg, atomic_write_bytes, read_bytes

__all__ = ["read_flo", "write_flo", "FLO_MAGIC"]

FLO_MAGIC = np.float32(202021.25)
_MAX_SIDE = 1 << 20


def read_flo(path: PathArg) -> np.ndarray:
    """Read a ``.flo`` file as ``(H, W, 2)`` float32 flow (u, v pixels).

    Wrong magic, absurd sizes, a truncated file or trailing bytes raise
    ``FormatError`` naming the file.
    """
    data = read_bytes(path)
    if len(data) < 12:
        raise FormatError(path, f"truncated .flo file ({len(data)} bytes, the header alone is 12)")
    magic = np.frombuffer(data, dtype="<f4", count=1)[0]
    if magic != FLO_MAGIC:
        raise FormatError(path, f"not a .flo file (magic {data[:4]!r}, expected b'PIEH' = 202021.25)")
    w, h = (int(x) for x in np.frombuffer(data, dtype="<i4", count=2, offset=4))
    if not (0 < w < _MAX_SIDE and 0 < h < _MAX_SIDE):
        raise FormatError(path, f"implausible .flo size {w}×{h}")
    need = 12 + w * h * 8
    if len(data) < need:
        raise FormatError(path, f"truncated .flo file: {w}×{h} needs {need} bytes, got {len(data)}")
    if len(data) > need:
        raise FormatError(path, f".flo file has {len(data) - need} trailing bytes after {w}×{h} flow")
    flow = np.frombuffer(data, dtype="<f4", count=w * h * 2, offset=12).reshape(h, w, 2)
    return flow.astype(np.float32)  # native order, writable copy


def write_flo(path: PathArg, flow: np.ndarray) -> Path:
    """Write ``(H, W, 2)`` flow (u, v) as a little-endian ``.flo`` file, atomically."""
    f = np.asarray(flow)
    if f.ndim != 3 or f.shape[2] != 2 or f.shape[0] == 0 or f.shape[1] == 0:
        raise ValueError(f"flow must have shape (H, W, 2) with H, W > 0, got {f.shape}")
    h, w = f.shape[:2]
    header = FLO_MAGIC.astype("<f4").tobytes() + np.array([w, h], dtype="<i4").tobytes()
    return atomic_write_bytes(path, header + np.ascontiguousarray(f, dtype="<f4").tobytes())

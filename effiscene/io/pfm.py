"""Portable Float Map (``.pfm``) files, as used by Middlebury and FlyingThings3D.

Header: ``PF`` (3 channels) or ``Pf`` (1 channel), then ``W H``, then a scale
whose sign gives the byte order (negative = little-endian), each followed
by one whitespace character; then float32 samples with rows stored **bottom
to top**. Arrays here are top to bottom. Both byte orders are read; files are
written little-endian with scale ``-1.0``. Round trips are bit-exact.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from effiscene.errors import FormatError
from effiscene.io.atomic import PathArg, atomic_write_bytes, read_bytes

__all__ = ["read_pfm", "write_pfm"]

_HEADER = re.compile(rb"\A(P[Ff])\s(\d+)\s+(\d+)\s([-+0-9.eE]+)\s", re.ASCII)


def read_pfm(path: PathArg) -> np.ndarray:
    """Read a PFM file: ``(H, W)`` float32 for ``Pf``, ``(H, W, 3)`` for ``PF``, top row first.

    A bad header, a zero scale, a truncated file or trailing bytes raise
    ``FormatError`` naming the file.
    """
    data = read_bytes(path)
    m = _HEADER.match(data[:256])
    if m is None:
        raise FormatError(path, f"not a PFM file (header starts {data[:16]!r}, expected 'PF' or 'Pf')")
    kind, w, h = m.group(1), int(m.group(2)), int(m.group(3))
    try:
        scale = float(m.group(4))
    except ValueError:
        raise FormatError(path, f"PFM scale {m.group(4)!r} is not a number") from None
    if scale == 0 or not np.isfinite(scale):
        raise FormatError(path, f"PFM scale is {scale}, expected a non-zero number")
    if w <= 0 or h <= 0:
        raise FormatError(path, f"implausible PFM size {w}×{h}")
    ch = 3 if kind == b"PF" else 1
    start = m.end()
    need = w * h * ch * 4
    have = len(data) - start
    if have < need:
        raise FormatError(path, f"truncated PFM file: {w}×{h}×{ch} needs {need} data bytes, got {have}")
    if have > need:
        raise FormatError(path, f"PFM file has {have - need} trailing bytes after {w}×{h}×{ch} data")
    dtype = "<f4" if scale < 0 else ">f4"
    arr = np.frombuffer(data, dtype=dtype, count=w * h * ch, offset=start)
    arr = arr.reshape((h, w, ch) if ch == 3 else (h, w))[::-1]
    return arr.astype(np.float32)  # native byte order, contiguous copy


def write_pfm(path: PathArg, array: np.ndarray) -> Path:
    """Write ``(H, W)`` or ``(H, W, 3)`` (``(H, W, 1)`` too) float data as a little-endian PFM.

    Rows are stored bottom to top as the format requires. Written atomically.
    """
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"PFM data must have shape (H, W) or (H, W, 3), got {np.shape(array)}")
    h, w = a.shape[:2]
    kind = "PF" if a.ndim == 3 else "Pf"
    header = f"{kind}\n{w} {h}\n-1.0\n".encode("ascii")
    body = np.ascontiguousarray(a[::-1], dtype="<f4").tobytes()
    return atomic_write_bytes(path, header + body)

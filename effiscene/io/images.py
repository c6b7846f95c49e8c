"""Reading and writing images (PNG, JPEG, … through OpenCV).

Inside effiscene an image is ``(H, W, 3)`` float32 RGB in [0, 1]; OpenCV's BGR
order is converted here, once, at the edge (docs/DESIGN.md §2). Files are decoded from
bytes (``cv2.imdecode``), so paths with any characters work and a corrupt file
is reported as a ``FormatError`` naming it instead of OpenCV's silent ``None``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from effiscene.errors import FormatError
from effiscene.io.atomic import PathArg, atomic_write_bytes, read_bytes

__all__ = ["read_image", "write_image", "decode_unchanged", "encode_image", "describe_array", "gray_u8"]


def describe_array(img: np.ndarray) -> str:
    """Short description of a decoded image for error messages: ``"uint8, 3 channels"``."""
    ch = 1 if img.ndim == 2 else img.shape[2]
    return f"{img.dtype}, {ch} channel{'s' if ch != 1 else ''}"


def decode_unchanged(path: PathArg) -> np.ndarray:
    """Decode an image file exactly as stored (``cv2.IMREAD_UNCHANGED``).

    Returns ``(H, W)`` or ``(H, W, C)`` in the file's own dtype, channels in
    OpenCV's order (BGR / BGRA). Missing file → ``InputError(path, "no such
    file")``; empty, truncated or non-image content → ``FormatError`` naming
    the file.
    """
    data = read_bytes(path)
    if len(data) == 0:
        raise FormatError(path, "empty file, not an image")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise FormatError(path, f"not a readable image (corrupt, truncated or unsupported; {len(data)} bytes)")
    return img


def read_image(path: PathArg) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` float32 RGB in [0, 1].

    8-bit files are divided by 255, 16-bit ones by 65535; grayscale is
    expanded to 3 equal channels; an alpha channel is dropped. Other sample
    types (float TIFF/EXR, …) raise ``FormatError``.
    """
    img = decode_unchanged(path)
    if img.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif img.dtype == np.uint16:
        scale = 1.0 / 65535.0
    else:
        raise FormatError(path, f"not an 8- or 16-bit image (got {describe_array(img)})")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    elif img.shape[2] == 3:
        img = img[:, :, ::-1]
    elif img.shape[2] == 4:
        img = img[:, :, 2::-1]
    else:
        raise FormatError(path, f"unsupported channel count (got {describe_array(img)})")
    return np.ascontiguousarray(img, dtype=np.float32) * np.float32(scale)


def encode_image(arr: np.ndarray, ext: str = ".png") -> bytes:
    """Encode an array already in OpenCV channel order with ``cv2.imencode``."""
    ok, buf = cv2.imencode(ext, arr)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {arr.dtype} array of shape {arr.shape} as {ext}")
    return buf.tobytes()


def gray_u8(img: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 grey of an RGB ``(H, W, 3)`` or grey ``(H, W)`` image, for OpenCV's
    8-bit matchers (DIS, Lucas–Kanade): float values are clipped to [0, 1], scaled by 255 and
    rounded as :func:`write_image` rounds them; uint8 is taken as it is."""
    import cv2

    a = np.asarray(img)
    if a.dtype != np.uint8:  # OpenCV's saturating round: the same bytes as np.round(np.clip(a, 0, 1) * 255)
        a = cv2.convertScaleAbs(cv2.max(a.astype(np.float32, copy=False), 0.0), alpha=255.0)
    return cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.ndim == 3 else a


def write_image(path: PathArg, rgb: np.ndarray) -> Path:
    """Write an RGB image (or a single-channel one) atomically.

    ``rgb``: ``(H, W, 3)`` RGB or ``(H, W)`` grayscale; float (clipped to
    [0, 1], scaled by 255 and rounded to uint8), uint8, or uint16 (written as
    a 16-bit PNG). The format follows the file's suffix (``.png`` when there
    is none). Returns the path written.
    """
    a = np.asarray(rgb)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 3))):
        raise ValueError(f"write_image expects (H, W, 3) or (H, W), got shape {a.shape}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if np.issubdtype(a.dtype, np.floating):
        a = np.round(np.clip(np.nan_to_num(a, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    elif a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    elif a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"write_image expects float, bool, uint8 or uint16 data, got {a.dtype}")
    if a.ndim == 3:
        a = a[:, :, ::-1]
    p = Path(path)
    ext = p.suffix.lower() or ".png"
    if a.dtype == np.uint16 and ext not in (".png", ".tif", ".tiff"):
        raise ValueError(f"{p.name}: 16-bit data needs .png or .tif, not {ext}")
    return atomic_write_bytes(p, encode_image(np.ascontiguousarray(a), ext))

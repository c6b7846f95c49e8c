"""Helpers shared by the dataset readers (private)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from effiscene.errors import FormatError
from effiscene.io.images import decode_unchanged, describe_array, read_image


def check_same_size(path: Path, arr: np.ndarray, hw: tuple[int, int], what: str) -> None:
    """FormatError naming ``path`` when ``arr``'s ``(H, W)`` differs from ``hw``."""
    if tuple(arr.shape[:2]) != tuple(hw):
        raise FormatError(path, f"{what} is {arr.shape[1]}×{arr.shape[0]} (W×H), the left image is {hw[1]}×{hw[0]}")


def read_triplet(left_t: Path, left_t1: Path, right_t: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read three RGB images and check that they share one size."""
    a = read_image(left_t)
    b = read_image(left_t1)
    c = read_image(right_t)
    check_same_size(left_t1, b, a.shape[:2], "image t+1")
    check_same_size(right_t, c, a.shape[:2], "right image")
    return a, b, c


def read_labels(path: Path) -> np.ndarray:
    """Read a single-channel 8- or 16-bit label PNG (KITTI obj_map) as ``(H, W)``."""
    img = decode_unchanged(path)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise FormatError(path, f"not a 1-channel 8/16-bit label map (got {describe_array(img)})")
    return img

"""Rigidity-from-Motion math (numpy, torch-free).

The torch twins live in :mod:`effiscene.rfm.torch_ops` and must be imported
explicitly (this package never imports torch); the constants in
:mod:`effiscene.rfm.constants`.
"""

from .constants import N_BINS
from .numpy_ops import (
    BoundaryMLP,
    RfmResult,
    fuse,
    otsu_boundary,
    residual_map,
    rfm_fuse,
    rigid_map,
    soft_histogram,
)

__all__ = [
    "residual_map",
    "soft_histogram",
    "rigid_map",
    "fuse",
    "rfm_fuse",
    "RfmResult",
    "otsu_boundary",
    "BoundaryMLP",
    "N_BINS",
]

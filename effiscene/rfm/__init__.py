"""Rigidity-from-Motion math (numpy, torch-free).

The torch twins live in :mod:`effiscene.rfm.torch_ops` and must be imported
explicitly (this package never imports torch).
"""

from .numpy_ops import (
    N_BINS,
    BoundaryMLP,
    RfmResult,
    RfmWorkspace,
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
    "RfmWorkspace",
    "otsu_boundary",
    "BoundaryMLP",
    "N_BINS",
]

"""Rigidity-from-Motion math (numpy, torch-free).

The torch twins live in :mod:`effiscene.rfm.torch_ops` and must be imported
explicitly (this package never imports torch).
"""

from .numpy_ops import N_BINS, BoundaryMLP, fuse, residual_map, rigid_map, soft_histogram

__all__ = ["residual_map", "soft_histogram", "rigid_map", "fuse", "BoundaryMLP", "N_BINS"]

"""The constants of the Rigidity-from-Motion layer and its motion-evidence rule: one home.

Training (``effiscene.nn.rfm``, ``effiscene.train``), export (the metadata of
``rfm_boundary.onnx``) and the runtime (``effiscene.rfm.numpy_ops``) all read
these names; a model file may override α, q, floor and the evidence rule in its
metadata, and these are the values used when it does not.

- ``ALPHA``: steepness of ``M_R = 1 − sigmoid(α (C_F − g))``.
- ``RESIDUAL_Q`` / ``FLOOR_PX``: the residual scale ``s = max(quantile_q(r), floor)``
  of ``C_F = r / (r + s)`` (q = 0.5: the image's median residual, at least 0.5 px).
- ``N_BINS``: bins of the soft histogram h_F that the boundary MLP reads.
- ``BOUNDARY_HIDDEN``: hidden width of that MLP (100 → 32 → 1).
- ``EVIDENCE_TAU`` / ``EVIDENCE_DELTA``: the motion-evidence rule (see
  :mod:`effiscene.rfm.evidence`): F^o explains a pixel when its luma error is
  below τ, and explains it better than F^r by δ.
- ``NOWHERE_PX``: where the evidence twins send a non-finite flow (far outside every
  image), so both count such a pixel as leaving the frame.
"""

from __future__ import annotations

__all__ = ["ALPHA", "RESIDUAL_Q", "FLOOR_PX", "N_BINS", "BOUNDARY_HIDDEN", "EVIDENCE_TAU", "EVIDENCE_DELTA", "NOWHERE_PX"]

ALPHA = 20.0
RESIDUAL_Q = 0.5
FLOOR_PX = 0.5
N_BINS = 100
BOUNDARY_HIDDEN = 32
EVIDENCE_TAU = 0.03
EVIDENCE_DELTA = 0.01
NOWHERE_PX = -1.0e6

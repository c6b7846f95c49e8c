"""RfM layer: Rigidity from Motion as an ``nn.Module`` (paper §3.2, docs/DESIGN.md §3).

Interface:

- ``BoundaryNet()`` = ``nn.Sequential(Linear(100, 32), ReLU, Linear(32, 1), Sigmoid)``
  (3,265 parameters): ``hist (B, 100) -> g (B, 1)`` in (0, 1). This MLP alone
  is what gets exported to ONNX (input ``hist``, output ``g``); its state-dict
  names (``0.weight`` …) are the ones :class:`effiscene.rfm.numpy_ops.BoundaryMLP`
  reads.
- ``RfMLayer(alpha, q, floor_px, bins)`` (defaults: :mod:`effiscene.rfm.constants`);
  ``forward(flow_o, flow_r, valid) -> (M_R (B, 1, H, W), g (B, 1), C_F (B, 1, H, W))``
  with ``flow_o, flow_r (B, 2, H, W)`` (pixels) and ``valid (B, 1, H, W)``
  (where the rigid flow is defined; ``None`` = everywhere):
  ``C_F = residual_map(F^o, F^r, valid)`` = ``r / (r + s)`` with
  ``r = ‖F^o − F^r‖`` and ``s = max(quantile_q(r), floor_px)`` (q = 0.5: the
  image's median residual), ``h = soft_histogram(C_F, valid)``,
  ``g = BoundaryNet(h)``, ``M_R = 1 − sigmoid(α (C_F − g))`` — the math of
  :mod:`effiscene.rfm.torch_ops`. M_R = 1 means static.
  With ``evidence`` (``torch_ops.motion_evidence``; see :mod:`effiscene.rfm.evidence`)
  only pixels where F^o is evidence of motion enter C_F's statistics; the others
  are static (M_R = 1) and fuse to F^r; where F^r is undefined M_R = 1 too. ``forward``
  is ``stage`` = :func:`effiscene.rfm.torch_ops.rfm_fuse`, the torch twin of the
  runtime's ``numpy_ops.rfm_fuse``, with this layer's boundary: one implementation for
  training, validation and (through the exported boundary) the runtime.
- ``fuse(M_R, flow_r, flow_o)``: the fused flow ``M_R·F^r + (1 − M_R)·F^o``.
"""

from __future__ import annotations

from torch import Tensor, nn

from effiscene.rfm.constants import ALPHA, BOUNDARY_HIDDEN, EVIDENCE_DELTA, FLOOR_PX, N_BINS, RESIDUAL_Q

__all__ = ["BoundaryNet", "RfMLayer", "N_BINS"]


class BoundaryNet(nn.Sequential):
    """The learned boundary g: ``hist (B, 100) -> g (B, 1)``; 3,265 parameters."""

    def __init__(self, bins: int = N_BINS, hidden: int = BOUNDARY_HIDDEN) -> None:
        super().__init__(nn.Linear(bins, hidden), nn.ReLU(), nn.Linear(hidden, 1), nn.Sigmoid())
        self.bins = bins

    def forward(self, hist: Tensor) -> Tensor:  # noqa: D102 - shape check, then the Sequential
        if hist.dim() != 2 or hist.shape[1] != self.bins:
            raise ValueError(f"BoundaryNet: expected hist (B, {self.bins}), got {tuple(hist.shape)}")
        return super().forward(hist)


class RfMLayer(nn.Module):
    """Residual map → soft histogram → learned boundary → rigid map; see the module docstring."""

    def __init__(
        self,
        alpha: float = ALPHA,
        q: float = RESIDUAL_Q,
        floor_px: float = FLOOR_PX,
        bins: int = N_BINS,
        evidence_tau: float = 0.0,
        evidence_delta: float = EVIDENCE_DELTA,
    ) -> None:
        super().__init__()
        #: the motion-evidence rule the layer is trained with (tau 0 = off); the caller
        #: computes the mask (``torch_ops.motion_evidence``), the exporter records both
        self.evidence_tau = float(evidence_tau)
        self.evidence_delta = float(evidence_delta)
        if alpha <= 0:
            raise ValueError(f"RfMLayer: alpha must be > 0, got {alpha}")
        self.alpha = float(alpha)
        self.q = float(q)
        self.floor_px = float(floor_px)
        self.bins = int(bins)
        self.boundary = BoundaryNet(self.bins)

    def stage(self, flow_o: Tensor, flow_r: Tensor, valid: Tensor | None = None, evidence: Tensor | None = None):
        """The whole RfM + fusion stage, as the runtime runs it: ``RfmResult(C, hist, g, M_R, fused)``
        of :func:`effiscene.rfm.torch_ops.rfm_fuse` with this layer's boundary and constants.

        ``evidence`` ``(B, 1, H, W)`` 0/1 (``torch_ops.motion_evidence``): valid pixels without it
        are left out of the residual statistics (C_F = 0), get M_R = 1 and fuse to F^r. Where
        the rigid flow is undefined (``valid`` 0) M_R = 1 and the fused flow is F^o.
        """
        from effiscene.rfm import torch_ops

        return torch_ops.rfm_fuse(flow_o, flow_r, valid, self.boundary, alpha=self.alpha, q=self.q,
                                  floor_px=self.floor_px, bins=self.bins, evidence=evidence)

    def forward(
        self, flow_o: Tensor, flow_r: Tensor, valid: Tensor | None = None, evidence: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(M_R, g, C_F)`` of :meth:`stage` (what the training losses use)."""
        res = self.stage(flow_o, flow_r, valid, evidence)
        return res.M_R, res.g, res.C

    @staticmethod
    def fuse(M_R: Tensor, flow_r: Tensor, flow_o: Tensor) -> Tensor:
        """``M_R·F^r + (1 − M_R)·F^o`` (``(B, 1, H, W)``, ``(B, 2, H, W)`` ×2 → ``(B, 2, H, W)``)."""
        from effiscene.rfm import torch_ops

        return torch_ops.fuse(M_R, flow_r, flow_o)

"""The energy E = Σ λ·L of paper eq. (8), with each stage's default weights.

Six terms of the paper, named as in the logs: ``L_f`` (flow photometric), ``L_s`` (flow
smoothness), ``L_d`` (stereo depth), ``L_r`` (rigid / fused photometric),
``L_bnd`` (boundary), ``L_unc`` (uncover); and one of ours beside the paper's,
``L_t`` (distillation of a frozen teacher FlowCNN), ``L_p`` (PoseNet regressing
the pipeline's PnP pose) and ``L_z`` (zero motion on the still pairs), all
:mod:`effiscene.losses.distill` and 0 in every stage by default. Paper §4.1 defaults:

=====  =========================================  ======================
stage  trains                                     non-zero λ
=====  =========================================  ======================
1      FlowCNN and DepthCNN (disjoint terms)      λf = 1, λs = 0.5, λd = 1
2      RfM only                                   λr = 1, λbnd = 0.023
3      all, on the fused flow                     λr = 1, λd = 1, λbnd = 0.023, λunc = 1
=====  =========================================  ======================
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace

import torch

__all__ = ["TERMS", "LossWeights", "STAGE_WEIGHTS", "Energy"]

TERMS = ("L_f", "L_s", "L_d", "L_r", "L_bnd", "L_unc", "L_t", "L_p", "L_z")


@dataclass(frozen=True)
class LossWeights:
    """The λ of the energy (field ``lambda_x`` weights term ``L_x``)."""

    lambda_f: float = 0.0
    lambda_s: float = 0.0
    lambda_d: float = 0.0
    lambda_r: float = 0.0
    lambda_bnd: float = 0.0
    lambda_unc: float = 0.0
    lambda_t: float = 0.0
    lambda_p: float = 0.0
    lambda_z: float = 0.0

    def weight(self, term: str) -> float:
        """λ of term ``"L_x"``."""
        if term not in TERMS:
            raise ValueError(f"unknown loss term {term!r}; expected one of {TERMS}")
        return float(getattr(self, "lambda_" + term[2:]))

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


STAGE_WEIGHTS: dict[int, LossWeights] = {
    1: LossWeights(lambda_f=1.0, lambda_s=0.5, lambda_d=1.0),
    2: LossWeights(lambda_r=1.0, lambda_bnd=0.023),
    3: LossWeights(lambda_r=1.0, lambda_d=1.0, lambda_bnd=0.023, lambda_unc=1.0),
}


class Energy:
    """Weighted sum of loss terms.

    Example:
        >>> e = Energy.for_stage(2)
        >>> out = e({"L_r": torch.tensor(0.2), "L_bnd": torch.tensor(1.0)})
        >>> round(float(out["loss"]), 3)
        0.223
    """

    def __init__(self, weights: LossWeights) -> None:
        self.weights = weights

    @classmethod
    def for_stage(cls, stage: int, **overrides: float) -> "Energy":
        """The paper's weights of ``stage`` (1, 2, 3), with ``lambda_x=`` overrides."""
        if stage not in STAGE_WEIGHTS:
            raise ValueError(f"stage must be 1, 2 or 3, got {stage}")
        return cls(replace(STAGE_WEIGHTS[stage], **overrides))

    def active_terms(self) -> tuple[str, ...]:
        """Terms with a non-zero weight."""
        return tuple(t for t in TERMS if self.weights.weight(t) != 0.0)

    def __call__(self, terms: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Combine ``terms`` (scalar tensors keyed ``"L_x"``) into ``{**terms, "loss"}``.

        Every active term must be present; extra entries (parts such as
        ``L_d_photo``, or inactive terms) are passed through, not added.
        """
        missing = [t for t in self.active_terms() if t not in terms]
        if missing:
            raise ValueError(f"missing loss terms {missing} (have {sorted(terms)})")
        total = None
        for t in self.active_terms():
            v = terms[t]
            if v.dim() != 0:
                raise ValueError(f"loss term {t} must be a scalar, got shape {tuple(v.shape)}")
            total = self.weights.weight(t) * v if total is None else total + self.weights.weight(t) * v
        out = dict(terms)
        out["loss"] = total if total is not None else torch.zeros(())
        return out

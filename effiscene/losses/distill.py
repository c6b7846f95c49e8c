"""L_t and L_p: distillation of a frozen teacher's flow into FlowCNN, of the PnP pose into PoseNet; L_z on still pairs.

No ground truth is involved in either: the teachers were trained, or computed, without it.

The teacher is another FlowCNN trained without ground truth (for the CPU-shaped
FastFlowCNN: the shipped RAFT-small FlowCNN). It sees the same augmented batch,
forward and backward, and its flows are pseudo-labels where they pass its own
forward-backward check (:func:`effiscene.geometry.torch_ops.fb_consistency`),
as in SMURF's self-supervision term. The pixels that fail it (occluded or
inconsistent) weigh ``occluded_weight`` (``loss.teacher_occluded``; 0 =
SMURF's mask, where they teach nothing):

    L_t = Σ_i w_i · Σ_p m(p) (‖F_i(p) − F_teacher(p)‖₁ + 0.01)^0.4 / Σ_p m(p),
    m(p) = 1 where the teacher is consistent, ``occluded_weight`` elsewhere

over the student's sequence of estimates (``w_i = γ^(n−1−i)`` normalised,
:func:`effiscene.losses.flow.sequence_weights`), averaged over the forward and
the backward direction. The exponent 0.4 makes large teacher errors cost
little, so the photometric terms keep the last word where the teacher is wrong.

SMURF's student also has photometric and smoothness terms that shape its
occluded pixels; a student trained by L_t alone (the FastFlowCNN) has nothing
there under the mask, and on the street scenes a fifth of the pixels are
occluded (the image borders of a forward-moving camera): the teacher's guess
there is the better label (models/README.md, FastFlowCNN).

L_z is the squared flow on the still pairs (:func:`effiscene.train.dataset.make_still`:
a frame and its own copy, or a textureless field twice), whose motion is zero by
construction:

    L_z = Σ_i w_i · ½ (mean_p ‖F_i^fw(p)‖² + mean_p ‖F_i^bw(p)‖²)   over the still samples

L_t already asks for zero there (the teacher's flows are zeroed), but its robust
distance costs a 2 px error in an image corner little more than a 0.5 px one, and
a corner is a few hundred of the frame's pixels: a student trained by L_t keeps
inventing 2 px of motion near the borders of a textureless pair. The square
makes the largest errors cost most.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from effiscene.geometry.torch_ops import fb_consistency
from effiscene.losses.flow import sequence_weights
from effiscene.losses.photometric import masked_mean

__all__ = ["DISTILL_EPS", "DISTILL_Q", "POSE_ROT_WEIGHT", "teacher_masks", "distillation_loss", "pose_distillation_loss",
           "still_loss"]

#: ε and q of the robust distance (‖d‖₁ + ε)^q (SMURF's self-supervision loss).
DISTILL_EPS = 0.01
DISTILL_Q = 0.4


def _check_sequences(flows_fw: Sequence[torch.Tensor], flows_bw: Sequence[torch.Tensor]) -> None:
    """Raise ``ValueError`` unless the forward and backward sequences are equally long and not empty."""
    if len(flows_fw) != len(flows_bw) or not flows_fw:
        raise ValueError(f"need equally many forward and backward flows, got {len(flows_fw)} and {len(flows_bw)}")


def teacher_masks(t_fw: torch.Tensor, t_bw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mask_t, mask_t1)`` ``(B, 1, H, W)`` 0/1: where the teacher's forward / backward flow passes its own check."""
    return fb_consistency(t_fw, t_bw), fb_consistency(t_bw, t_fw)


def distillation_loss(
    flows_fw: Sequence[torch.Tensor],
    flows_bw: Sequence[torch.Tensor],
    t_fw: torch.Tensor,
    t_bw: torch.Tensor,
    gamma: float = 0.8,
    occluded_weight: float = 0.0,
) -> torch.Tensor:
    """L_t of the student's sequences ``flows_fw`` / ``flows_bw`` (each ``(B, 2, H, W)``) against the teacher's flows.

    ``t_fw`` / ``t_bw`` are the teacher's final forward and backward flows on the
    same images (no gradient is taken through them); ``occluded_weight`` in
    [0, 1]: the weight of the pixels where they fail their own check. Returns a scalar.
    """
    if not 0.0 <= occluded_weight <= 1.0:
        raise ValueError(f"occluded_weight must lie in [0, 1], got {occluded_weight}")
    _check_sequences(flows_fw, flows_bw)
    if t_fw.shape != flows_fw[-1].shape or t_bw.shape != t_fw.shape:
        raise ValueError(f"teacher flows {tuple(t_fw.shape)} / {tuple(t_bw.shape)} do not match the student's {tuple(flows_fw[-1].shape)}")
    t_fw, t_bw = t_fw.detach(), t_bw.detach()
    m_fw, m_bw = teacher_masks(t_fw, t_bw)
    if occluded_weight:
        m_fw = m_fw + occluded_weight * (1.0 - m_fw)
        m_bw = m_bw + occluded_weight * (1.0 - m_bw)
    total = t_fw.new_zeros(())
    for w, fw, bw in zip(sequence_weights(len(flows_fw), gamma), flows_fw, flows_bw):
        d_fw = ((fw - t_fw).abs().sum(1, keepdim=True) + DISTILL_EPS) ** DISTILL_Q
        d_bw = ((bw - t_bw).abs().sum(1, keepdim=True) + DISTILL_EPS) ** DISTILL_Q
        total = total + w * 0.5 * (masked_mean(d_fw, m_fw) + masked_mean(d_bw, m_bw))
    return total


def still_loss(
    flows_fw: Sequence[torch.Tensor], flows_bw: Sequence[torch.Tensor], still: torch.Tensor, gamma: float = 0.8
) -> torch.Tensor:
    """L_z of the sequences ``flows_fw`` / ``flows_bw`` (each ``(B, 2, H, W)``, pixels) on the samples flagged ``still``.

    ``still``: ``(B,)``, 1 for a still pair and 0 otherwise (the batch key ``"still"``).
    Returns a scalar: 0, with a gradient, when the batch holds no still pair.
    """
    _check_sequences(flows_fw, flows_bw)
    b = flows_fw[-1].shape[0]
    if still.shape != (b,):
        raise ValueError(f"still must be (B,) = ({b},), got {tuple(still.shape)}")
    m = still.to(flows_fw[-1].dtype)
    n = m.sum().clamp(min=1.0)
    total = flows_fw[-1].new_zeros(())
    for w, fw, bw in zip(sequence_weights(len(flows_fw), gamma), flows_fw, flows_bw):
        per = 0.5 * (fw.square().sum(1).mean(dim=(1, 2)) + bw.square().sum(1).mean(dim=(1, 2)))  # (B,)
        total = total + w * (per * m).sum() / n
    return total


#: Weight of the rotation (radians) against the translation (metres) in L_p: a street
#: frame turns by about 0.01–0.05 rad while it moves by about 0.5–1.5 m.
POSE_ROT_WEIGHT = 10.0


def pose_distillation_loss(pred6: torch.Tensor, target6: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """L_p: ``mean_valid(w_r·‖r − r*‖₁ + ‖t − t*‖₁)`` of PoseNet's ``(B, 6)`` output against pose targets.

    ``target6`` ``(B, 6)``: ``(rx, ry, rz, tx, ty, tz)`` of the pipeline's PnP pose
    (:func:`effiscene.train.teacher.ensure_pose_targets`; no ground truth); ``valid``
    ``(B,)``: which targets exist (PnP can fail); ``w_r`` = :data:`POSE_ROT_WEIGHT`.
    Returns a scalar (0 when no target is valid).
    """
    if pred6.dim() != 2 or pred6.shape[1] != 6 or target6.shape != pred6.shape:
        raise ValueError(f"pred6 and target6 must be (B, 6) alike, got {tuple(pred6.shape)}, {tuple(target6.shape)}")
    d = (pred6 - target6.detach()).abs()
    per = POSE_ROT_WEIGHT * d[:, :3].sum(1) + d[:, 3:].sum(1)
    w = torch.ones_like(per) if valid is None else valid.to(per.dtype)
    return (per * w).sum() / w.sum().clamp(min=1.0)

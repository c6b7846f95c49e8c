"""Validation on held-aside pairs: the stage's losses and the full inference chain's metrics.

For every held-aside pair (full-resolution ``FrameSample`` with whatever
ground truth the dataset has) :func:`validate`:

1. prepares the inputs at the working size (resize only, no augmentation);
2. computes the stage's loss terms (``model(batch)`` under ``no_grad``) —
   the only signal on data without ground truth (KITTI raw);
3. runs the inference chain: F^o (and F^b for the occlusion mask), the left
   disparity, D, the pose (PnP on F^o and D, or PoseNet), F^r, M_R and the
   fused flow F;
4. resizes the predictions back to the sample's own resolution (bilinear,
   half-pixel aligned like ``cv2.resize``; flow × (sx, sy), disparity × sx)
   and scores them with :class:`~effiscene.metrics.FlowAccumulator` (F, F^o,
   F^r), :class:`~effiscene.metrics.DepthAccumulator` (depth = fx·B/disp at
   full resolution, D1-all from disparities),
   :class:`~effiscene.metrics.SegAccumulator` (moving = 1 − M_R > 0.5 vs
   obj_map > 0) and :class:`~effiscene.metrics.PoseAccumulator` (when the
   pair carries ``T_t1_t``).

Returns one JSON-safe dict (keys of docs/DESIGN.md §6 per task, absent when the
data has no such ground truth, plus ``n`` and ``loss``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from effiscene.metrics import DepthAccumulator, FlowAccumulator, PoseAccumulator, SegAccumulator
from effiscene.train.dataset import prepare_sample, sample_tensors

__all__ = ["validate"]


def _up(t: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    if tuple(t.shape[-2:]) == tuple(hw):
        return t
    return F.interpolate(t, size=hw, mode="bilinear", align_corners=False)


@torch.no_grad()
def validate(
    model: Any,
    samples: Any,
    indices: Sequence[int],
    size: Sequence[int],
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """Score ``model`` (a :class:`~effiscene.train.stages.StageModel`) on ``samples[i]`` for i in ``indices``.

    Args:
        samples: a reader with ground truth (``Kitti2015(root, load_gt=True)``) or any
            sequence of ``FrameSample``.
        indices: the held-aside pairs.
        size: working ``(H, W)``.
        device: where the networks are.

    Returns:
        ``{"n", "loss": {term: mean}, "flow", "flow_optical", "flow_rigid", "depth", "seg", "pose"}``
        (task keys only when some pair has that ground truth).
    """
    was_training = model.training
    model.eval()
    accs = {"flow": FlowAccumulator(), "flow_optical": FlowAccumulator(), "flow_rigid": FlowAccumulator()}
    depth_acc, seg_acc, pose_acc = DepthAccumulator(), SegAccumulator(), PoseAccumulator()
    seen = {"flow": False, "depth": False, "seg": False, "pose": False}
    sums: dict[str, float] = {}
    n = 0
    try:
        for i in indices:
            s = samples[int(i)]
            imgs, K = prepare_sample(s, size, None)
            batch = {k: v.unsqueeze(0).to(device) for k, v in sample_tensors(imgs, K, s.baseline, int(i)).items()}
            for k, v in model(batch).items():
                if torch.is_tensor(v) and v.dim() == 0:
                    sums[k] = sums.get(k, 0.0) + float(v)
            pred = model.infer(batch)
            H0, W0 = s.hw
            h, w = int(size[0]), int(size[1])
            sx, sy = W0 / w, H0 / h
            scale = torch.tensor([sx, sy], device=pred["flow"].device).view(1, 2, 1, 1)
            if s.flow_occ is not None:
                seen["flow"] = True
                gt_noc = s.flow_noc if s.flow_noc is not None else s.flow_occ
                v_noc = s.valid_noc if s.valid_noc is not None else s.valid_occ
                for key in accs:
                    f = (_up(pred[key], (H0, W0)) * scale)[0].permute(1, 2, 0).cpu().numpy()
                    accs[key].add(f, s.flow_occ, s.valid_occ, gt_noc, v_noc, s.obj_map)
            if s.disp is not None:
                seen["depth"] = True
                fx0 = float(s.K[0, 0])
                pd = (_up(pred["disp"], (H0, W0)) * sx)[0, 0].cpu().numpy().astype(np.float64)
                valid = s.valid_disp if s.valid_disp is not None else s.disp > 0
                gd = s.disp.astype(np.float64)
                gt_depth = np.where(valid & (gd > 0), fx0 * s.baseline / np.maximum(gd, 1e-6), 0.0)
                pred_depth = fx0 * s.baseline / np.maximum(pd, 1e-6)
                depth_acc.add(pred_depth, gt_depth, valid, pd, gd)
            if s.obj_map is not None:
                seen["seg"] = True
                moving = (1.0 - _up(pred["rigidity"], (H0, W0)))[0, 0].cpu().numpy() > 0.5
                seg_acc.add(moving, np.asarray(s.obj_map) > 0)
            if s.T_t1_t is not None:
                seen["pose"] = True
                pose_acc.add(pred["T"][0].double().cpu().numpy(), s.T_t1_t)
            n += 1
    finally:
        model.train(was_training)
    out: dict[str, Any] = {"n": n, "loss": {k: v / max(n, 1) for k, v in sums.items()}}
    if seen["flow"]:
        out.update({k: a.result() for k, a in accs.items()})
    if seen["depth"]:
        out["depth"] = depth_acc.result()
    if seen["seg"]:
        out["seg"] = seg_acc.result()
    if seen["pose"]:
        out["pose"] = pose_acc.result()
    return out

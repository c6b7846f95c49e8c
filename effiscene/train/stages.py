"""What each training stage computes: networks, trainable sets and the energy.

:class:`StageModel` holds the four networks (FlowCNN ``flow``, DepthCNN
``depth``, RfM layer ``rfm``, and ``pose`` = PoseNet in the −dnn variant)
and computes one stage's loss terms on a batch in ``forward`` — it is the
module that ``DistributedDataParallel`` wraps.

Stages (paper §4.1; weights from the config, defaults in
:data:`effiscene.losses.STAGE_WEIGHTS`):

1. **FlowCNN and DepthCNN, in the same run with disjoint terms**:
   ``λf·L_f + λs·L_s`` reach only the flow net, ``λd·L_d`` only the depth
   net, so one AdamW step on the sum equals two separate trainings (AdamW is
   per-parameter; gradient clipping is applied per network). The flow net
   runs both ways in one batch of 2B (t→t+1 and t+1→t) for the
   forward-backward occlusion check. With ``pose="posenet"`` PoseNet is
   trained here too with the rigid photometric term (M_R ≡ 1). With
   ``loss.lambda_t > 0`` the flow net also learns from a frozen teacher
   FlowCNN's flows on the same batch (``L_t``, :mod:`effiscene.losses.distill`);
   with ``loss.lambda_z > 0`` the still pairs' flows are pulled to zero (``L_z``);
   with ``loss.lambda_p > 0`` and every other λ 0, PoseNet alone learns the
   pipeline's PnP poses (``L_p``).
2. **RfM only**: F^o (both ways, final iteration) and the disparity come
   from the frozen networks under ``no_grad``; the pose from PnP-RANSAC on
   the detached F^o and D (:func:`pnp_poses`; not differentiated, as in the
   paper) or from the frozen PoseNet; ``F^r = rigid_flow(D, T, K)``;
   ``(M_R, g, C_F) = rfm(F^o, F^r, valid_r)``;
   ``λr·L_r(F^r weighted by M_R) + λbnd·L_bnd(M_R)``.
3. **All networks jointly on the fused flow** ``F = M_R·F^r + (1−M_R)·F^o``:
   ``λr·L_r + λd·L_d + λbnd·L_bnd + λunc·L_unc`` where here L_r is the
   photometric error of the *fused* flow on the non-occluded pixels
   (gradients reach the flow net through (1−M_R)·F^o, the depth net through
   F^r, RfM through M_R), L_d the stereo loss, and L_unc supervises F^o by
   F^r on the uncover region (:mod:`effiscene.losses.rigid`). The pose is
   still PnP on detached tensors (or PoseNet, then trained too). λf and λs
   may be set non-zero in stage 3 to add the stage-1 flow terms on F^o.

Batch keys: ``img1, img2, right (B, 3, H, W)``, ``K (B, 3, 3)`` at (H, W),
``baseline (B,)`` — see :mod:`effiscene.train.dataset`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from effiscene.geometry.torch_ops import disp_to_depth, rigid_flow
from effiscene.losses import (
    Energy,
    boundary_loss,
    depth_losses,
    distillation_loss,
    flow_losses,
    pose_distillation_loss,
    still_loss,
    noc_mask,
    rigid_photometric_loss,
    uncover_loss,
    uncover_region,
)
from effiscene.rfm.torch_ops import fuse

__all__ = [
    "NET_NAMES",
    "trainable_names",
    "build_nets",
    "StageModel",
    "pnp_poses",
    "MIN_DISP_PX",
]

NET_NAMES = ("flow", "depth", "rfm", "pose")

#: Disparities are clamped to at least this (pixels) before depth = fx·B/disp
#: for the rigid flow, so the depth (and its gradient) stays finite.
MIN_DISP_PX = 0.1


def trainable_names(stage: int, pose: str = "pnp") -> tuple[str, ...]:
    """Networks trained in ``stage``: 1 → flow, depth (+pose); 2 → rfm; 3 → all."""
    with_pose = pose == "posenet"
    if stage == 1:
        return ("flow", "depth", "pose") if with_pose else ("flow", "depth")
    if stage == 2:
        return ("rfm",)
    if stage == 3:
        return ("flow", "depth", "rfm", "pose") if with_pose else ("flow", "depth", "rfm")
    raise ValueError(f"stage must be 1, 2 or 3, got {stage}")


def build_nets(model_cfg: Any) -> dict[str, nn.Module]:
    """The networks of a :class:`~effiscene.train.config.ModelConfig` (fresh weights).

    The builder arguments follow from the config's declarations
    (:meth:`~effiscene.train.config.ModelConfig.builder_args`), which also refuse
    values that do not fit (``InputError``, a ``ValueError``).
    """
    from effiscene.nn.factory import build_depth_net, build_flow_net, build_pose_net, build_rfm

    (fc, fkw), (dc, dkw), (_rc, rkw) = (model_cfg.builder_args(n) for n in ("flow", "depth", "rfm"))
    nets: dict[str, nn.Module] = {
        "flow": build_flow_net(fc["kind"], fc["preset"], **fkw),
        "depth": build_depth_net(dc["preset"], dc["kind"], **dkw),
        "rfm": build_rfm(**rkw),
    }
    if model_cfg.pose == "posenet":
        nets["pose"] = build_pose_net(**model_cfg.builder_args("pose")[1])
    return nets


def pnp_poses(
    flow: Tensor, depth: Tensor, K: Tensor, mask: Tensor | None, model_cfg: Any,
    img1: Tensor | None = None, img2: Tensor | None = None,
    right: Tensor | None = None, baseline: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-sample PnP-RANSAC + LM (numpy/OpenCV) on detached tensors, as the runtime's pose stage.

    Args:
        flow: ``(B, 2, H, W)`` F^o t→t+1; depth: ``(B, 1, H, W)`` metres;
        K: ``(B, 3, 3)``; mask: ``(B, 1, H, W)`` usable pixels (fb-consistent) or None.
        model_cfg: its ``pnp_*`` keys; with ``pnp_refine`` ``"lk"`` or ``"stereo"`` the PnP points
            are first refined by Lucas–Kanade on ``img1`` / ``img2`` (and ``right``, with the
            ``baseline (B,)`` metres, for ``"stereo"``) ``(B, 3, H, W)`` in [0, 1]
            (:func:`effiscene.geometry.lk.refine_pnp_inputs`, the runtime's own); the grid
            (:func:`effiscene.runtime.pipeline.pnp_grid_step`) and its point cap
            (``PNP_MAX_POINTS``) are the runtime's either way.

    Returns:
        ``(T (B, 4, 4) float32 T_t1_t on flow's device, valid (B,) bool)``;
        identity where PnP failed.

    Raises:
        ValueError: a refinement without the images it reads.
    """
    from effiscene.geometry.lk import refine_pnp_inputs
    from effiscene.geometry.pnp import pnp_from_flow
    from effiscene.runtime.pipeline import PNP_MAX_POINTS, pnp_grid_step

    refine = model_cfg.pnp_refine
    if refine != "none" and (img1 is None or img2 is None):
        raise ValueError(f"pnp_refine {refine!r} needs the images of the pair (img1, img2)")
    if refine == "stereo" and (right is None or baseline is None):
        raise ValueError("pnp_refine 'stereo' needs the right view and the baseline")
    np_img = lambda x: None if x is None else x.detach().float().cpu().numpy().transpose(0, 2, 3, 1)  # noqa: E731
    f = flow.detach().float().cpu().numpy()
    d = depth.detach().float().cpu().numpy()
    k = K.detach().double().cpu().numpy()
    m = None if mask is None else (mask.detach().cpu().numpy() > 0.5)
    # the images leave the device only for the refinement that reads them
    a, b2 = (np_img(img1), np_img(img2)) if refine != "none" else (None, None)
    r = np_img(right) if refine == "stereo" else None
    bl = baseline.detach().double().cpu().numpy().reshape(-1) if refine == "stereo" else None
    step = pnp_grid_step(f.shape[2:], int(model_cfg.pnp_step), PNP_MAX_POINTS)
    Ts, ok = [], []
    for b in range(f.shape[0]):
        fb, db = f[b].transpose(1, 2, 0), d[b, 0]
        mb = None if m is None else m[b, 0]
        if refine != "none":
            fb, db, mb = refine_pnp_inputs(
                refine, a[b], b2[b], None if r is None else r[b], fb, db, k[b][0, 0],
                1.0 if bl is None else bl[b], step, mb,
            )
        res = pnp_from_flow(
            fb,
            db,
            k[b],
            mask=mb,
            step=step,
            reproj_px=float(model_cfg.pnp_reproj_px),
            iterations=int(model_cfg.pnp_iterations),
            max_points=PNP_MAX_POINTS,
            rival=bool(model_cfg.pnp_rival),
        )
        Ts.append(res.T_t1_t)
        ok.append(bool(res.valid))
    T = torch.from_numpy(np.stack(Ts).astype(np.float32)).to(flow.device)
    return T, torch.tensor(ok, device=flow.device)


class StageModel(nn.Module):
    """The networks plus one stage's energy; ``forward(batch) -> dict`` of scalar tensors.

    Args:
        config: a :class:`~effiscene.train.config.TrainConfig` (stage, model, loss).
        nets: prebuilt networks (default: :func:`build_nets`).

    The returned dict holds every loss term (``L_*``, parts such as
    ``L_d_photo``), diagnostics (``pnp_valid``: fraction of samples with a
    PnP pose, ``m_r_mean``) and ``loss`` (the weighted total to minimise).
    Parameters outside the stage's trainable set have ``requires_grad=False``
    and their modules stay in eval mode.
    """

    def __init__(self, config: Any, nets: dict[str, nn.Module] | None = None) -> None:
        super().__init__()
        self.stage = int(config.stage)
        self.model_cfg = config.model
        self.loss_cfg = config.loss
        nets = build_nets(config.model) if nets is None else nets
        self.flow = nets["flow"]
        self.depth = nets["depth"]
        self.rfm = nets["rfm"]
        self.pose = nets.get("pose") if config.model.pose == "posenet" else None  # pnp: PoseNet unused
        self.energy = Energy(config.loss.weights())
        # the frozen teacher of L_t, kept out of the module tree: not trained, not checkpointed
        self.__dict__["_teacher"] = self._load_teacher(config)
        #: optimiser steps done so far (set by the trainer; switches the occlusion mask on)
        self.step = 0
        self.trainable = trainable_names(self.stage, config.model.pose)
        for name in NET_NAMES:
            net = getattr(self, name)
            if net is not None:
                net.requires_grad_(name in self.trainable)
        #: parameter-name prefixes the trainable set is restricted to (config ``train_only``)
        self.train_only = tuple(getattr(config, "train_only", None) or ())
        if self.train_only:
            inside = lambda n: any(n == p or n.startswith(p + ".") for p in self.train_only)  # noqa: E731
            kept = 0
            for pname, p in self.named_parameters():
                if p.requires_grad and not inside(pname):
                    p.requires_grad_(False)
                kept += int(p.requires_grad)
            if not kept:
                raise ValueError(
                    f"train_only {list(self.train_only)} names no parameter of stage {self.stage}'s "
                    f"networks {list(self.trainable)}"
                )
        self.train()

    def nets(self) -> dict[str, nn.Module]:
        """``{"flow", "depth", "rfm"[, "pose"]}``."""
        return {n: getattr(self, n) for n in NET_NAMES if getattr(self, n) is not None}

    def train(self, mode: bool = True) -> "StageModel":
        super().train(mode)
        for name, net in self.nets().items():
            net.train(mode and name in self.trainable and not self.train_only)
        if mode and self.train_only:  # only the named subtrees train (frozen BatchNorms keep their statistics)
            for mname, module in self.named_modules():
                if any(mname == p or mname.startswith(p + ".") for p in self.train_only):
                    module.train(True)
        return self

    @staticmethod
    def _load_teacher(config: Any) -> nn.Module | None:
        """The live teacher FlowCNN, or None: no L_t, or its flows come with the batch (``data.teacher_cache``)."""
        loss_cfg = config.loss
        if not float(getattr(loss_cfg, "lambda_t", 0.0)) or getattr(config.data, "teacher_cache", ""):
            return None
        from effiscene.train.checkpoint import load_nets

        teacher = load_nets(loss_cfg.teacher, require=("flow",))["flow"].eval()
        return teacher.requires_grad_(False)

    def teacher_flows(self, img1: Tensor, img2: Tensor) -> tuple[Tensor, Tensor]:
        """The teacher's final forward and backward flows ``(B, 2, H, W)`` (no gradient)."""
        teacher = self._teacher
        if next(teacher.parameters()).device != img1.device:
            teacher.to(img1.device)
        B = img1.shape[0]
        with torch.no_grad():
            f = teacher(torch.cat([img1, img2]), torch.cat([img2, img1]))
        return f[:B], f[B:]

    # ------------------------------------------------------------ pieces

    def _occ_kw(self) -> dict[str, Any]:
        return {"occlusion": self.step >= int(self.loss_cfg.occ_after), "min_fraction": float(self.loss_cfg.min_noc)}

    def _flows_train(self, img1: Tensor, img2: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """All iterations of F_fw and F_bw from one 2B-batch call."""
        B = img1.shape[0]
        seq = self.flow.forward_train(torch.cat([img1, img2]), torch.cat([img2, img1]))
        return [f[:B] for f in seq], [f[B:] for f in seq]

    def sequence_loss_inputs(self, fw: list[Tensor], bw: list[Tensor]) -> tuple[list[Tensor], list[Tensor], float]:
        """Every ``loss.seq_stride``-th iteration back from the last, and the γ that keeps γ^(n−1−i)."""
        k = int(self.loss_cfg.seq_stride)
        if k < 1:
            raise ValueError(f"loss.seq_stride must be >= 1, got {k}")
        idx = list(range(len(fw) - 1, -1, -k))[::-1]
        return [fw[i] for i in idx], [bw[i] for i in idx], float(self.loss_cfg.gamma) ** k

    def _evidence(self, b: dict[str, Tensor], flow_o: Tensor, flow_r: Tensor) -> Tensor | None:
        """The motion-evidence mask of the RfM layer's rule (τ > 0), or None (τ = 0: the paper's layer).

        The rule is read from the layer (built from ``model.rfm_evidence_*``), the
        values the export writes into ``rfm_boundary.onnx`` for the runtime.
        """
        tau = float(self.rfm.evidence_tau)
        if not tau > 0:
            return None
        from effiscene.rfm.torch_ops import motion_evidence

        return motion_evidence(b["img1"], b["img2"], flow_o, flow_r, tau, float(self.rfm.evidence_delta))

    def _disp_both(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        return self.depth.forward_both(left, right)

    def _depth_terms(self, b: dict[str, Tensor], disp_l: Tensor, disp_r: Tensor) -> dict[str, Tensor]:
        """L_d and its parts for the batch's stereo pair, with the loss config's weights."""
        lc = self.loss_cfg
        return depth_losses(
            b["img1"], b["right"], disp_l, disp_r, lambda_rho=lc.lambda_rho, smooth_weight=lc.depth_smooth,
            lr_weight=lc.depth_lr, smooth_beta=lc.smooth_beta, occlusion=lc.depth_occlusion,
        )

    def depth_from_disp(self, disp: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """Metric depth ``fx·B / max(disp, MIN_DISP_PX)`` ``(B, 1, H, W)`` for the batch's cameras."""
        return disp_to_depth(disp.clamp(min=MIN_DISP_PX), batch["K"][:, 0, 0], batch["baseline"])

    def camera_pose(self, batch: dict[str, Tensor], flow_o: Tensor, depth: Tensor, noc: Tensor | None) -> tuple[Tensor, Tensor]:
        """``(T_t1_t (B, 4, 4), valid (B,))``: PoseNet in the −dnn variant (``noc`` unused, may be
        None), else PnP on (F^o, D) over ``noc``."""
        if self.pose is not None:
            T = self.pose.forward_matrix(batch["img1"], batch["img2"])
            return T, torch.ones(T.shape[0], dtype=torch.bool, device=T.device)
        return pnp_poses(
            flow_o, depth, batch["K"], noc, self.model_cfg, batch["img1"], batch["img2"], batch["right"],
            batch["baseline"],
        )

    # ------------------------------------------------------------ stages

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        img1, img2, right = batch["img1"], batch["img2"], batch["right"]
        if img1.dim() != 4 or img1.shape[1] != 3 or img2.shape != img1.shape or right.shape != img1.shape:
            raise ValueError(
                f"img1, img2, right must be (B, 3, H, W) alike, got {tuple(img1.shape)}, {tuple(img2.shape)}, {tuple(right.shape)}"
            )
        if self.stage == 1:
            terms = self._stage1(batch)
        elif self.stage == 2:
            terms = self._stage2(batch)
        else:
            terms = self._stage3(batch)
        return self.energy(terms)

    def _stage1(self, b: dict[str, Tensor]) -> dict[str, Tensor]:
        lc = self.loss_cfg
        if lc.lambda_p:  # PoseNet alone, against the pipeline's PnP poses (validate: every other λ is 0)
            return {"L_p": pose_distillation_loss(self.pose(b["img1"], b["img2"]), b["teacher_pose"], b["teacher_pose_valid"])}
        if not (lc.lambda_f or lc.lambda_s or lc.lambda_t or lc.lambda_z) and self.pose is None:  # DepthCNN alone: skip the flow net
            disp_l, disp_r = self._disp_both(b["img1"], b["right"])
            return self._depth_terms(b, disp_l, disp_r)
        fw, bw = self._flows_train(b["img1"], b["img2"])
        fw_l, bw_l, gamma = self.sequence_loss_inputs(fw, bw)
        if lc.lambda_f or lc.lambda_s:
            out = flow_losses(
                b["img1"], b["img2"], fw_l, bw_l, lambda_rho=lc.lambda_rho, gamma=gamma, smooth_beta=lc.smooth_beta,
                census=lc.census, occlusion=self._occ_kw()["occlusion"], min_noc=lc.min_noc, scales=lc.photo_scales,
            )
            noc = out.pop("noc")
        else:  # distillation alone: the photometric terms (most of a step's cost) are not computed
            out, noc = {}, None
        if "teacher_fw" in b:  # cached teacher flows (effiscene.train.teacher)
            out["L_t"] = distillation_loss(fw_l, bw_l, b["teacher_fw"], b["teacher_bw"], gamma=gamma,
                                           occluded_weight=lc.teacher_occluded)
        elif self._teacher is not None:
            out["L_t"] = distillation_loss(fw_l, bw_l, *self.teacher_flows(b["img1"], b["img2"]), gamma=gamma,
                                           occluded_weight=lc.teacher_occluded)
        if lc.lambda_z:  # the still pairs: zero motion by construction
            out["L_z"] = still_loss(fw_l, bw_l, b["still"], gamma=gamma)
        if not lc.lambda_d and self.pose is None:  # FlowCNN alone: skip the depth net
            return out
        disp_l, disp_r = self._disp_both(b["img1"], b["right"])
        out.update(self._depth_terms(b, disp_l, disp_r))
        if self.pose is not None:  # −dnn: PoseNet + depth by the rigid photometric term, M_R ≡ 1
            depth = self.depth_from_disp(disp_l, b)
            T, _ = self.camera_pose(b, fw[-1], depth, noc)  # PoseNet: noc is not read
            flow_r, valid_r = rigid_flow(depth, T, b["K"])
            out["L_r"] = rigid_photometric_loss(b["img1"], b["img2"], flow_r, None, valid_r, lambda_rho=lc.lambda_rho)
        return out

    def _rigid_inputs(self, b: dict[str, Tensor], flow_o: Tensor, flow_bw: Tensor, disp_l: Tensor, occlusion: bool | None = None):
        kw = self._occ_kw()
        if occlusion is not None:
            kw["occlusion"] = occlusion
        noc = noc_mask(flow_o, flow_bw, **kw)
        depth = self.depth_from_disp(disp_l, b)
        T, ok = self.camera_pose(b, flow_o, depth, noc)
        flow_r, valid_r = rigid_flow(depth, T, b["K"])
        return noc, depth, T, flow_r, valid_r, ok

    def rigidity(self, b: dict[str, Tensor], flow_o: Tensor, flow_r: Tensor, valid_r: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(M_R, g, C_F)`` of the RfM layer, with its motion-evidence rule when it has one.

        The layer computes them with :meth:`~effiscene.nn.rfm.RfMLayer.stage`, the torch twin
        of the runtime's ``rfm_fuse``, which :meth:`infer` (validation) calls directly.
        """
        return self.rfm(flow_o, flow_r, valid_r, self._evidence(b, flow_o, flow_r))

    @torch.no_grad()
    def infer(self, b: dict[str, Tensor]) -> dict[str, Tensor]:
        """The inference chain on a batch at the working size, as the runtime runs it.

        F^o and F^b (final iteration), the left disparity, D, the pose (PnP on F^o
        and D over the forward-backward consistent pixels, or PoseNet), F^r, the RfM
        layer (:meth:`rigidity`) and the fused flow. Returns ``flow, flow_optical,
        flow_rigid (B, 2, H, W)``, ``disp, depth, rigidity (B, 1, H, W)``,
        ``T (B, 4, 4)``, ``pose_valid (B,)``.
        """
        B = b["img1"].shape[0]
        flows = self.flow(torch.cat([b["img1"], b["img2"]]), torch.cat([b["img2"], b["img1"]]))
        flow_o, flow_bw = flows[:B], flows[B:]
        disp = self.depth(b["img1"], b["right"])
        _noc, depth, T, flow_r, valid_r, ok = self._rigid_inputs(b, flow_o, flow_bw, disp, occlusion=True)
        res = self.rfm.stage(flow_o, flow_r, valid_r, self._evidence(b, flow_o, flow_r))
        m_r = res.M_R
        return {
            "flow": res.fused,
            "flow_optical": flow_o,
            "flow_rigid": flow_r,
            "disp": disp,
            "depth": depth,
            "rigidity": m_r,
            "T": T,
            "pose_valid": ok,
        }

    def _stage2(self, b: dict[str, Tensor]) -> dict[str, Tensor]:
        lc = self.loss_cfg
        B = b["img1"].shape[0]
        with torch.no_grad():
            flows = self.flow(torch.cat([b["img1"], b["img2"]]), torch.cat([b["img2"], b["img1"]]))
            flow_o, flow_bw = flows[:B], flows[B:]
            disp_l = self.depth(b["img1"], b["right"])
            _noc, _depth, _T, flow_r, valid_r, ok = self._rigid_inputs(b, flow_o, flow_bw, disp_l)
        m_r, _g, _c = self.rigidity(b, flow_o, flow_r, valid_r)
        return {
            "L_r": rigid_photometric_loss(b["img1"], b["img2"], flow_r, m_r, valid_r, lambda_rho=lc.lambda_rho),
            "L_bnd": boundary_loss(m_r, valid_r),
            "pnp_valid": ok.float().mean(),
            "m_r_mean": m_r.detach().mean(),
        }

    def _stage3(self, b: dict[str, Tensor]) -> dict[str, Tensor]:
        lc = self.loss_cfg
        fw, bw = self._flows_train(b["img1"], b["img2"])
        flow_o, flow_bw = fw[-1], bw[-1]
        disp_l, disp_r = self._disp_both(b["img1"], b["right"])
        noc, _depth, _T, flow_r, valid_r, ok = self._rigid_inputs(b, flow_o, flow_bw, disp_l)
        m_r, _g, _c = self.rigidity(b, flow_o, flow_r, valid_r)
        fused = fuse(m_r, flow_r, flow_o)
        out: dict[str, Tensor] = {
            "L_r": rigid_photometric_loss(b["img1"], b["img2"], fused, None, noc, lambda_rho=lc.lambda_rho),
            "L_bnd": boundary_loss(m_r, valid_r),
            "L_unc": uncover_loss(flow_o, flow_r, m_r, uncover_region(noc, flow_o, valid_r, flow_r)),
        }
        out.update(self._depth_terms(b, disp_l, disp_r))
        if lc.lambda_f or lc.lambda_s:
            fw_l, bw_l, gamma = self.sequence_loss_inputs(fw, bw)
            fl = flow_losses(
                b["img1"], b["img2"], fw_l, bw_l, lambda_rho=lc.lambda_rho, gamma=gamma, smooth_beta=lc.smooth_beta,
                census=lc.census, occlusion=self._occ_kw()["occlusion"], min_noc=lc.min_noc, scales=lc.photo_scales,
            )
            out["L_f"], out["L_s"] = fl["L_f"], fl["L_s"]
        out["pnp_valid"] = ok.float().mean()
        out["m_r_mean"] = m_r.detach().mean()
        return out

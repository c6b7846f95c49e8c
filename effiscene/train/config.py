"""Training configuration: a dataclass tree loadable from TOML, dumped next to every run.

``TrainConfig`` holds the run (stage, steps, cadences, seed, device) and four
sections — ``model``, ``loss``, ``optim``, ``data``. :func:`default_config`
gives the paper's schedule for a stage (§4.1): AdamW β = (0.9, 0.99),
weight decay 1e-5, lr 1e-4 in stages 1–2 and 1.25e-5 in stage 3, halved every
50 k batches, batch 4, 256×832, and the stage's λ weights
(:data:`effiscene.losses.STAGE_WEIGHTS`).

A TOML file (``configs/stage1.toml`` …) is read with :mod:`tomllib` on top
of ``default_config(stage)``: keys it omits keep the stage defaults, unknown
keys are an error. :func:`dump_config` writes the complete tree back (keys
whose value is ``None`` are omitted, as TOML has no null).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

from effiscene.errors import FormatError, InputError
from effiscene.io.atomic import atomic_write_text, read_text
from effiscene.losses.energy import STAGE_WEIGHTS, LossWeights
from effiscene.rfm.constants import ALPHA, EVIDENCE_DELTA

__all__ = [
    "ModelConfig",
    "LossConfig",
    "OptimConfig",
    "DataConfig",
    "TrainConfig",
    "default_config",
    "load_config",
    "dump_config",
    "config_to_toml",
    "config_from_dict",
    "NET_CONFIG_KEYS",
    "NET_BUILDER_KEYS",
    "model_choices",
    "STAGE_LR",
]

#: Paper learning rates per stage.
STAGE_LR = {1: 1e-4, 2: 1e-4, 3: 1.25e-5}


def _knob(
    default: Any,
    net: str,
    doc: str,
    *,
    arg: str | None = None,
    choices: tuple[Any, ...] | None = None,
    minimum: float | None = None,
    only: tuple[str, str | tuple[str, ...]] | None = None,
    strict: bool = True,
) -> Any:
    """One model-config key, declared once (see :class:`ModelConfig`).

    ``net``: the network the key belongs to (merged with it, :data:`NET_CONFIG_KEYS`);
    ``arg``: the builder keyword it becomes (``"kind"`` / ``"preset"``: the builder's
    positional choice; None: not a builder argument); ``choices`` / ``minimum``: the
    allowed values; ``only = (key, value)``: the key configures the network only when
    ``key`` has ``value`` (or one of a tuple of values) — elsewhere a value other than
    None is refused (``strict``) or ignored.
    """
    if only is not None and isinstance(only[1], str):
        only = (only[0], (only[1],))
    meta = {"net": net, "doc": doc, "arg": arg, "choices": choices, "minimum": minimum, "only": only, "strict": strict}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class ModelConfig:
    """Which networks, and how the pose is obtained: one flat table of keys.

    Each field is declared once, with its network, builder argument and allowed
    values (:func:`_knob`); building the networks (:meth:`builder_args`), the
    keys merged with a network (:data:`NET_CONFIG_KEYS`) and validation
    (:meth:`check`) all follow from these declarations. The keys stay flat
    (``model.flow_kind``, ``model.rfm_alpha`` …) as in every saved TOML file and
    checkpoint. ``None`` means the preset's value. RfM defaults come from
    :mod:`effiscene.rfm.constants`.
    """

    flow_kind: str = _knob(
        "raft", "flow", "FlowCNN: RAFT-style, PWC-style or fast (CPU-shaped, effiscene.nn.flow_fast)", arg="kind",
        choices=("raft", "pwc", "fast"),
    )
    flow_preset: str = _knob(
        "small", "flow", "network size (wide: the fast FlowCNN only)", arg="preset", choices=("small", "wide", "full")
    )
    flow_iters: int | None = _knob(
        None, "flow", "refinements (RAFT: GRU steps; fast: 1/8 refinements)", arg="iters", minimum=1,
        only=("flow_kind", ("raft", "fast")), strict=False,
    )
    flow_match_prior: float | None = _knob(
        None, "flow", "zero-motion prior of the fast FlowCNN's 1/16 match: lambda |d|^2 off each logit (preset 0)",
        arg="match_prior", minimum=0, only=("flow_kind", "fast"),
    )
    flow_pad: str | None = _knob(
        None, "flow", "the fast FlowCNN's border (preset: zeros; edge: edge-padded convolutions, candidates "
        "outside the image scored with the mean of those inside)", arg="pad", choices=("zeros", "edge"),
        only=("flow_kind", "fast"),
    )
    flow_upsample: str | None = _knob(
        None, "flow", "x8 upsampling (RAFT small, fast small: bilinear; full presets: convex)", arg="upsample",
        choices=("bilinear", "convex"), only=("flow_kind", ("raft", "fast")),
    )
    flow_mask_dim: int | None = _knob(
        None, "flow", "width of the convex mask head", arg="mask_dim", minimum=1,
        only=("flow_kind", ("raft", "fast")),
    )
    depth_kind: str = _knob(
        "pwc", "depth", "DepthCNN: PWC-style (DepthCNN) or cost volume (VolumeDepthCNN)", arg="kind",
        choices=("pwc", "volume"),
    )
    depth_preset: str = _knob("small", "depth", "network size", arg="preset", choices=("small", "full"))
    depth_max_disp: int | None = _knob(
        None, "depth", "largest disparity of the volume, 1/4-level px (preset: 32)", arg="max_disp", minimum=1,
        only=("depth_kind", "volume"),
    )
    depth_guide: list[int] | None = _knob(
        None, "depth", "widths of the image-guided refinement at 1/2 (preset: none)", arg="guide",
        only=("depth_kind", "volume"),
    )
    depth_out_level: int | None = _knob(
        None, "depth", "finest pyramid level estimated (preset 2 = 1/4; 1 = 1/2)", arg="out_level", minimum=1,
        only=("depth_kind", "pwc"),
    )
    depth_pyramid: list[int] | None = _knob(
        None, "depth", "feature channels per pyramid level (preset: 5 levels)", arg="pyramid",
        only=("depth_kind", "pwc"),
    )
    depth_coarse_disp: int | None = _knob(
        None, "depth", "largest disparity of the coarsest level, in its px (preset: 10)", arg="coarse_disp",
        minimum=1, only=("depth_kind", "pwc"),
    )
    depth_update: str | None = _knob(
        None, "depth", "residual updates (preset: softplus)", arg="update", choices=("softplus", "linear"),
        only=("depth_kind", "pwc"),
    )
    depth_corr: str | None = _knob(
        None, "depth", "cost volume (preset: mean)", arg="corr", choices=("mean", "cosine"), only=("depth_kind", "pwc")
    )
    rfm_alpha: float = _knob(ALPHA, "rfm", "hardness alpha of M_R", arg="alpha", minimum=0.0)
    rfm_evidence_tau: float = _knob(
        0.0, "rfm", "motion-evidence tau (0 = off, the paper's layer; effiscene.rfm.evidence)", arg="evidence_tau",
        minimum=0.0,
    )
    rfm_evidence_delta: float = _knob(EVIDENCE_DELTA, "rfm", "motion-evidence delta", arg="evidence_delta", minimum=0.0)
    pose: str = _knob(
        "pnp", "pose", "pnp: PnP-RANSAC on detached F^o and D (paper); posenet: the -dnn variant", choices=("pnp", "posenet")
    )
    pose_arch: str = _knob(
        "corr", "pose", "PoseNet: corr (siamese + correlation) or stack (SfMLearner's)", arg="arch",
        choices=("corr", "stack"), only=("pose", "posenet"), strict=False,
    )
    pnp_step: int = _knob(4, "pose", "PnP sampling step (px)", minimum=1)
    pnp_reproj_px: float = _knob(1.0, "pose", "PnP inlier threshold (px)", minimum=0.0)
    pnp_iterations: int = _knob(100, "pose", "RANSAC iterations (the runtime's: 300 since 2026-12-24, "
                                "effiscene.geometry.pnp.PNP_ITERATIONS; 100 here, as the shipped runs had)", minimum=1)
    pnp_rival: bool = _knob(
        False, "pose", "PnP's rival pose on the first pose's outliers, kept where it explains more of the image "
        "(effiscene.geometry.pnp.pnp_from_flow: the runtime's default since 2026-12-24; off here, as the shipped "
        "runs had it)",
    )
    pnp_refine: str = _knob(
        "lk", "pose", "PnP points: lk (Lucas-Kanade refinement of F^o at them), stereo (of the disparity "
        "too: the runtime's default since 2026-12-24; lk stays the default here, the stage-2 runs of the "
        "shipped weights used it) or none", choices=("lk", "stereo", "none"),
    )

    def check(self) -> "ModelConfig":
        """Every key against its declaration; ``InputError`` naming ``config model.KEY``."""
        for f in dataclasses.fields(self):
            m, value = f.metadata, getattr(self, f.name)
            key = f"config model.{f.name}"
            only = m["only"]
            if only is not None and value is not None and getattr(self, only[0]) not in only[1] and m["strict"]:
                raise InputError(
                    key, f"configures the {only[0]} = {' or '.join(map(repr, only[1]))} network; it has no "
                    f"meaning with {only[0]} = {getattr(self, only[0])!r}"
                )
            if value is None:
                continue
            if m["choices"] is not None and value not in m["choices"]:
                raise InputError(key, f"must be one of {', '.join(map(str, m['choices']))}, got {value!r}")
            if m["minimum"] is not None and not (
                isinstance(value, (int, float)) and not isinstance(value, bool) and value >= m["minimum"]
            ):
                raise InputError(key, f"must be a number >= {m['minimum']:g}, got {value!r}")
        if self.flow_kind in ("raft", "pwc", "fast"):  # each kind has its own presets (the fast one has "wide")
            from effiscene.nn.factory import flow_config

            try:
                flow_config(self.flow_kind, self.flow_preset)
            except ValueError as exc:
                raise InputError("config model.flow_preset", str(exc)) from None
        if self.depth_pyramid is not None and (
            not self.depth_pyramid or not all(isinstance(c, int) and c > 0 for c in self.depth_pyramid)
        ):
            raise InputError("config model.depth_pyramid", f"must be a list of positive channel counts, got {self.depth_pyramid!r}")
        return self

    def builder_args(self, net: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(choice, overrides)`` for building ``net`` after :meth:`check`.

        ``choice``: the ``kind`` / ``preset`` keys; ``overrides``: the builder keywords
        of the keys that are set (None = the preset's) and apply to the chosen kind.
        """
        self.check()
        choice: dict[str, Any] = {}
        kw: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            m, value = f.metadata, getattr(self, f.name)
            if m["net"] != net or m["arg"] is None or value is None:
                continue
            if m["only"] is not None and getattr(self, m["only"][0]) not in m["only"][1]:
                continue
            if m["arg"] in ("kind", "preset"):
                choice[m["arg"]] = value
            else:
                kw[m["arg"]] = tuple(value) if isinstance(value, list) else value
        return choice, kw


def model_choices(key: str) -> tuple[Any, ...]:
    """The allowed values of model-config ``key`` as declared (e.g. for a CLI option's check)."""
    f = {f.name: f for f in dataclasses.fields(ModelConfig)}[key]
    return tuple(f.metadata["choices"] or ())


#: Model-config keys that belong to each network.
NET_CONFIG_KEYS: dict[str, tuple[str, ...]] = {
    net: tuple(f.name for f in dataclasses.fields(ModelConfig) if f.metadata["net"] == net)
    for net in ("flow", "depth", "rfm", "pose")
}
#: The keys among them that shape the network (builder arguments): a merge copies these with
#: the network's weights. The others choose how the pipeline works (``model.pose``: PnP or
#: PoseNet; the PnP settings) and stay the base checkpoint's.
NET_BUILDER_KEYS: dict[str, tuple[str, ...]] = {
    net: tuple(f.name for f in dataclasses.fields(ModelConfig) if f.metadata["net"] == net and f.metadata["arg"])
    for net in ("flow", "depth", "rfm", "pose")
}


@dataclass
class LossConfig:
    """λ weights of the energy and the losses' own parameters.

    ``lambda_*``: the six weights (defaults: the stage's, paper §4.1);
    ``lambda_rho``: L1 weight of ρ (paper 0.003, peers 0.15); ``census``:
    census distance instead of ρ for L_f; ``gamma``: sequence decay over
    RAFT iterations; ``smooth_beta``: edge sensitivity β; ``depth_smooth`` /
    ``depth_lr``: weights of the disparity smoothness and left-right parts
    inside L_d; ``depth_occlusion``: L_d's photometric terms leave out what the
    other view does not see (:func:`effiscene.losses.depth.visibility`); ``occ_after``: steps before the forward-backward occlusion
    mask is used (until then, and for any image where fewer than ``min_noc``
    of the pixels pass the check, the loss uses every pixel whose target is
    inside the image — an untrained net's flows are not yet consistent);
    ``photo_scales``: pyramid factors at which L_f is averaged (``[1]`` = the
    paper's full-resolution loss; see :func:`effiscene.losses.flow_losses`);
    ``seq_stride``: L_f's sequence loss uses every ``seq_stride``-th RAFT
    iteration counted back from the last (1 = all, as in RAFT/SMURF), each
    still weighted γ^(n−1−i) — the loss is most of a CPU training step.
    ``lambda_t`` / ``teacher``: weight of L_t (:mod:`effiscene.losses.distill`) and the
    checkpoint (or ``weights.pt``) whose FlowCNN, frozen, is the teacher; stage 1 only.
    ``teacher_occluded``: weight in L_t of the pixels where the teacher fails its own
    forward-backward check (0 = SMURF's mask: they teach nothing).
    ``lambda_p`` / ``pose_teacher``: weight of L_p (PoseNet against the PnP poses of the
    models folder ``pose_teacher``, computed once into ``data.pose_targets``).
    ``lambda_z``: weight of L_z, the squared flow on the still pairs (``data.still_pairs``;
    :func:`effiscene.losses.distill.still_loss`); stage 1, FlowCNN only.
    """

    lambda_f: float = 0.0
    lambda_s: float = 0.0
    lambda_d: float = 0.0
    lambda_r: float = 0.0
    lambda_bnd: float = 0.0
    lambda_unc: float = 0.0
    lambda_t: float = 0.0
    teacher: str = ""
    teacher_occluded: float = 0.0
    lambda_p: float = 0.0
    pose_teacher: str = ""
    lambda_z: float = 0.0
    lambda_rho: float = 0.003
    census: bool = False
    gamma: float = 0.8
    smooth_beta: float = 10.0
    depth_smooth: float = 0.1
    depth_lr: float = 1.0
    depth_occlusion: bool = False
    occ_after: int = 1000
    min_noc: float = 0.05
    photo_scales: list[int] = field(default_factory=lambda: [1])
    seq_stride: int = 1

    def weights(self) -> LossWeights:
        """The λ as a :class:`~effiscene.losses.LossWeights`."""
        return LossWeights(**{f.name: getattr(self, f.name) for f in dataclasses.fields(LossWeights)})


@dataclass
class OptimConfig:
    """AdamW and the step schedule (lr × ``lr_decay`` every ``lr_step`` batches).

    ``warmup``: the lr rises linearly from lr/warmup to lr over the first
    ``warmup`` batches (0 = none). Meant for runs started by ``--init`` from
    trained weights: a fresh Adam state at full lr takes a first step of about
    lr in every weight and sets a trained network back.
    """

    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.99
    weight_decay: float = 1e-5
    lr_step: int = 50_000
    lr_decay: float = 0.5
    grad_clip: float = 1.0
    warmup: int = 0


@dataclass
class DataConfig:
    """Training data and augmentation.

    ``root``: dataset folder; ``format``: ``"auto"`` | ``"kitti2015"``
    (KITTI 2015 / 2012 / synthetic layout) | ``"raw"`` (KITTI raw);
    ``size``: working ``[H, W]``; ``batch``: per-process batch;
    ``workers``: DataLoader workers; ``val_count``: pairs held aside for
    validation (the last ones of the set); ``crop_scale``: images are resized
    to ``crop_scale × size`` and randomly cropped to ``size`` (1 = no crop);
    ``photometric``: random brightness / contrast / gamma, the same for all
    images of a sample, with ranges ``brightness`` (±, multiplicative),
    ``contrast`` (±) and ``gamma`` (±, on the exponent's log);
    ``still_pairs``: fraction of training samples turned into pairs in which nothing
    moves (:func:`effiscene.train.dataset.make_still`): a share ``still_textureless`` of
    them a textureless frame (flat colour, faint ramp) twice, the others the sample's first
    frame twice, each copy with its own sensor noise; their flow targets (teacher flows,
    PnP pose) are zero.
    ``teacher_size``: the ``[H, W]`` whose crop canvas the teacher cache holds when it
    is not ``size`` (None): a cache made for a 128×416 run serves a 192×624 one, its
    flows resized to this run's canvas with their values scaled
    (:meth:`effiscene.train.teacher.TeacherCache.crop`), so that a network can be
    trained at the size it runs at from a teacher that is best at its own.
    """

    root: str = ""
    format: str = "auto"
    size: list[int] = field(default_factory=lambda: [256, 832])
    batch: int = 4
    workers: int = 2
    val_count: int = 0
    teacher_cache: str = ""
    teacher_size: list[int] | None = None
    pose_targets: str = ""
    crop_scale: float = 1.1
    photometric: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    gamma: float = 0.2
    still_pairs: float = 0.0
    still_textureless: float = 0.5


@dataclass
class TrainConfig:
    """One training run.

    ``stage``: 1, 2 or 3; ``steps``: total optimiser steps (a resumed run
    continues up to it); ``log_every`` / ``val_every`` / ``ckpt_every``:
    cadences in steps (0 = never, except the final checkpoint); ``seed``:
    initialisation, data order and augmentation; ``device``: ``"auto"``
    (cuda if available), ``"cpu"`` or ``"cuda"``; ``init``: checkpoint of the
    previous stage to start the networks from; ``train_only``: parameter-name
    prefixes (e.g. ``["flow.update.mask_head"]``) that restrict the stage's
    trainable set to them — everything else is frozen and kept in eval mode
    (None = the stage's whole set); ``threads``: torch CPU
    threads (0 = leave torch's default).
    """

    stage: int = 1
    steps: int = 100_000
    log_every: int = 10
    val_every: int = 5000
    ckpt_every: int = 5000
    seed: int = 0
    device: str = "auto"
    init: str | None = None
    init_partial: bool = False
    train_only: list[str] | None = None
    threads: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def validate(self) -> "TrainConfig":
        """Check values; raises ``InputError`` naming the offending key."""
        def bad(key: str, problem: str) -> None:
            raise InputError(f"config {key}", problem)

        if self.stage not in (1, 2, 3):
            bad("stage", f"must be 1, 2 or 3, got {self.stage}")
        if self.steps < 0:
            bad("steps", f"must be >= 0, got {self.steps}")
        if self.device not in ("auto", "cpu", "cuda"):
            bad("device", f"must be auto, cpu or cuda, got {self.device!r}")
        if self.train_only is not None and (not self.train_only or not all(isinstance(p, str) and p for p in self.train_only)):
            bad("train_only", f"must be a non-empty list of parameter-name prefixes, got {self.train_only!r}")
        self.model.check()
        if self.data.format not in ("auto", "kitti2015", "raw"):
            bad("data.format", f"must be auto, kitti2015 or raw, got {self.data.format!r}")
        if len(self.data.size) != 2 or min(self.data.size) <= 0:
            bad("data.size", f"must be [H, W] with positive sides, got {self.data.size}")
        ts = self.data.teacher_size
        if ts is not None and (len(ts) != 2 or not all(isinstance(v, int) and v > 0 for v in ts)):
            bad("data.teacher_size", f"must be [H, W] with positive sides, got {ts}")
        if ts is not None and not self.data.teacher_cache:
            bad("data.teacher_size", "names the size of a teacher cache: set data.teacher_cache too")
        if self.data.batch <= 0:
            bad("data.batch", f"must be positive, got {self.data.batch}")
        if self.data.crop_scale < 1.0:
            bad("data.crop_scale", f"must be >= 1, got {self.data.crop_scale}")
        if not 0.0 <= self.data.still_pairs < 1.0:
            bad("data.still_pairs", f"must be in [0, 1), got {self.data.still_pairs}")
        if not 0.0 <= self.data.still_textureless <= 1.0:
            bad("data.still_textureless", f"must lie in [0, 1], got {self.data.still_textureless}")
        if not 0.0 <= self.loss.lambda_rho <= 1.0:
            bad("loss.lambda_rho", f"must lie in [0, 1], got {self.loss.lambda_rho}")
        if self.loss.lambda_t < 0 or (self.loss.lambda_t > 0) != bool(self.loss.teacher):
            bad("loss.teacher", "loss.lambda_t > 0 needs loss.teacher (a checkpoint with a FlowCNN), and a teacher needs lambda_t > 0")
        if not 0.0 <= self.loss.teacher_occluded <= 1.0:
            bad("loss.teacher_occluded", f"must lie in [0, 1], got {self.loss.teacher_occluded}")
        if self.loss.lambda_t > 0 and self.stage != 1:
            bad("loss.lambda_t", f"distillation is a stage-1 term, got stage {self.stage}")
        if self.loss.lambda_p > 0 and not (self.loss.pose_teacher and self.data.pose_targets):
            bad("loss.pose_teacher", "loss.lambda_p > 0 needs loss.pose_teacher (a models folder) and data.pose_targets")
        if self.loss.lambda_p > 0 and self.model.pose != "posenet":
            bad("loss.lambda_p", "L_p trains PoseNet: set model.pose = \"posenet\"")
        if self.loss.lambda_z < 0:
            bad("loss.lambda_z", f"must be >= 0, got {self.loss.lambda_z}")
        if self.loss.lambda_z > 0 and self.stage != 1:
            bad("loss.lambda_z", f"L_z is a stage-1 FlowCNN term, got stage {self.stage}")
        if self.loss.lambda_z > 0 and not self.data.still_pairs:
            bad("loss.lambda_z", "L_z weighs the still pairs: set data.still_pairs > 0")
        others = ("lambda_f", "lambda_s", "lambda_d", "lambda_r", "lambda_t", "lambda_z")
        if self.loss.lambda_p > 0 and any(getattr(self.loss, k) for k in others):
            bad("loss.lambda_p", f"L_p trains PoseNet alone: set {', '.join('loss.' + k for k in others)} to 0")
        if self.loss.teacher and not Path(self.loss.teacher).is_file():
            bad("loss.teacher", f"{self.loss.teacher}: no such checkpoint")
        if self.optim.lr <= 0 or not math.isfinite(self.optim.lr):
            bad("optim.lr", f"must be positive, got {self.optim.lr}")
        if self.optim.lr_step <= 0:
            bad("optim.lr_step", f"must be positive, got {self.optim.lr_step}")
        if self.optim.warmup < 0:
            bad("optim.warmup", f"must be >= 0, got {self.optim.warmup}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON/TOML friendly)."""
        return dataclasses.asdict(self)


def default_config(stage: int = 1, pose: str = "pnp") -> TrainConfig:
    """The paper's schedule for ``stage`` (λ, lr; see the module docstring).

    Stages 2–3 use the occlusion mask from step 0 (``loss.occ_after = 0``).
    With ``pose="posenet"`` stage 1 also trains PoseNet (and DepthCNN) with the
    rigid photometric term, λr = 1 (M_R ≡ 1 there; RfM comes in stage 2).
    """
    if stage not in STAGE_WEIGHTS:
        raise InputError("config stage", f"must be 1, 2 or 3, got {stage}")
    w = STAGE_WEIGHTS[stage]
    loss = LossConfig(**{f.name: getattr(w, f.name) for f in dataclasses.fields(LossWeights)})
    if pose == "posenet" and stage == 1:
        loss.lambda_r = 1.0
    if stage > 1:
        loss.occ_after = 0  # the flow net is pretrained: occlusion masking from the start
    return TrainConfig(stage=stage, model=ModelConfig(pose=pose), loss=loss, optim=OptimConfig(lr=STAGE_LR[stage]))


_SECTIONS = {"model": ModelConfig, "loss": LossConfig, "optim": OptimConfig, "data": DataConfig}


def _coerce(key: str, value: Any, current: Any, ftype: Any) -> Any:
    """Accept ints for floats; check bool/str/list kinds against the field's default."""
    if isinstance(current, bool) or ftype in (bool, "bool"):
        if not isinstance(value, bool):
            raise InputError(f"config {key}", f"must be true or false, got {value!r}")
        return value
    if isinstance(current, float) or ftype in (float, "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"config {key}", f"must be a number, got {value!r}")
        return float(value)
    if isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"config {key}", f"must be an integer, got {value!r}")
        return value
    if isinstance(current, list):
        if not isinstance(value, list):
            raise InputError(f"config {key}", f"must be a list, got {value!r}")
        return list(value)
    return value


def _overlay(obj: Any, values: dict[str, Any], prefix: str) -> None:
    names = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in values.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise InputError(f"config {full}", f"unknown key (expected one of {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise InputError(f"config {full}", "must be a table")
            _overlay(current, value, f"{full}.")
        else:
            setattr(obj, key, _coerce(full, value, current, names[key].type))


def config_from_dict(values: dict[str, Any], stage: int | None = None) -> TrainConfig:
    """``default_config(stage)`` overlaid with a nested dict (e.g. parsed TOML).

    ``stage`` (if given) must agree with ``values["stage"]`` when both exist.
    """
    file_stage = values.get("stage")
    if stage is not None and file_stage is not None and int(file_stage) != int(stage):
        raise InputError("config stage", f"the file says stage {file_stage} but stage {stage} was asked for")
    st = int(stage if stage is not None else (file_stage if file_stage is not None else 1))
    pose = values.get("model", {}).get("pose", "pnp") if isinstance(values.get("model"), dict) else "pnp"
    cfg = default_config(st, pose=pose)
    _overlay(cfg, {k: v for k, v in values.items() if k != "stage"}, "")
    return cfg.validate()


def load_config(path: str | PathLike[str], stage: int | None = None) -> TrainConfig:
    """Read a TOML config on top of the stage defaults (``FormatError`` on bad TOML)."""
    text = read_text(path)
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(path, f"not valid TOML ({exc})") from None
    return config_from_dict(values, stage)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf") if not math.isnan(v) else "nan"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def config_to_toml(cfg: TrainConfig) -> str:
    """The complete config as TOML text (``None`` values omitted)."""
    d = cfg.to_dict()
    lines = ["# effiscene training config (written by effiscene train)"]
    for k, v in d.items():
        if not isinstance(v, dict) and v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    for sec, vals in d.items():
        if isinstance(vals, dict):
            lines.append("")
            lines.append(f"[{sec}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in vals.items() if v is not None)
    return "\n".join(lines) + "\n"


def dump_config(cfg: TrainConfig, path: str | PathLike[str]) -> Path:
    """Write ``cfg`` as TOML to ``path`` atomically; returns the path."""
    return atomic_write_text(Path(path), config_to_toml(cfg))

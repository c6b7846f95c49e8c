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
    "parse_size",
    "STAGE_LR",
]

#: Paper learning rates per stage.
STAGE_LR = {1: 1e-4, 2: 1e-4, 3: 1.25e-5}


@dataclass
class ModelConfig:
    """Which networks, and how the pose is obtained.

    ``flow_kind``: ``"raft"`` or ``"pwc"``; ``flow_preset`` / ``depth_preset``:
    ``"small"`` or ``"full"``; ``flow_iters``: RAFT refinements (None = the
    preset's); ``flow_upsample`` / ``flow_mask_dim``: RAFT's ``"bilinear"`` or
    ``"convex"`` ×8 upsampling and the convex mask head's width (None = the
    preset's: small bilinear, full convex with 256); ``depth_out_level``: finest pyramid level DepthCNN estimates
    (None = the preset's 2 = 1/4 resolution; 1 = 1/2); ``depth_pyramid`` /
    ``depth_coarse_disp``: DepthCNN's feature channels per level and the largest
    disparity of its coarsest level, in that level's pixels (None = the preset's
    5 levels, 10); ``depth_update``: ``"softplus"`` / ``"linear"`` residual updates
    (:class:`effiscene.nn.depth_pwc.DepthConfig`; None = softplus); ``depth_corr``:
    ``"mean"`` / ``"cosine"`` cost volume (None = mean); ``depth_kind``: ``"pwc"``
    (:class:`~effiscene.nn.depth_pwc.DepthCNN`, which the ``depth_*`` keys above
    configure) or ``"volume"`` (:class:`~effiscene.nn.depth_volume.VolumeDepthCNN`,
    configured by ``depth_max_disp``, None = 32); ``rfm_alpha``: hardness α of M_R; ``rfm_evidence_tau`` /
    ``rfm_evidence_delta``: the motion-evidence rule of :mod:`effiscene.rfm.evidence`
    (tau 0 = off, the paper's layer; the second-round models use 0.03 / 0.01); ``pose``: ``"pnp"`` (PnP-RANSAC
    on detached F^o and D, as in the paper) or ``"posenet"`` (the −dnn
    variant: PoseNet, trained jointly); ``pnp_*``: PnP sampling step,
    inlier threshold (px) and RANSAC iterations.
    """

    flow_kind: str = "raft"
    flow_preset: str = "small"
    flow_iters: int | None = None
    flow_upsample: str | None = None
    flow_mask_dim: int | None = None
    depth_kind: str = "pwc"
    depth_preset: str = "small"
    depth_max_disp: int | None = None
    depth_out_level: int | None = None
    depth_pyramid: list[int] | None = None
    depth_coarse_disp: int | None = None
    depth_update: str | None = None
    depth_corr: str | None = None
    rfm_alpha: float = 20.0
    rfm_evidence_tau: float = 0.0
    rfm_evidence_delta: float = 0.01
    pose: str = "pnp"
    pnp_step: int = 4
    pnp_reproj_px: float = 1.0
    pnp_iterations: int = 100


@dataclass
class LossConfig:
    """λ weights of the energy and the losses' own parameters.

    ``lambda_*``: the six weights (defaults: the stage's, paper §4.1);
    ``lambda_rho``: L1 weight of ρ (paper 0.003, peers 0.15); ``census``:
    census distance instead of ρ for L_f; ``gamma``: sequence decay over
    RAFT iterations; ``smooth_beta``: edge sensitivity β; ``depth_smooth`` /
    ``depth_lr``: weights of the disparity smoothness and left-right parts
    inside L_d; ``occ_after``: steps before the forward-backward occlusion
    mask is used (until then, and for any image where fewer than ``min_noc``
    of the pixels pass the check, the loss uses every pixel whose target is
    inside the image — an untrained net's flows are not yet consistent);
    ``photo_scales``: pyramid factors at which L_f is averaged (``[1]`` = the
    paper's full-resolution loss; see :func:`effiscene.losses.flow_losses`);
    ``seq_stride``: L_f's sequence loss uses every ``seq_stride``-th RAFT
    iteration counted back from the last (1 = all, as in RAFT/SMURF), each
    still weighted γ^(n−1−i) — the loss is most of a CPU training step.
    """

    lambda_f: float = 0.0
    lambda_s: float = 0.0
    lambda_d: float = 0.0
    lambda_r: float = 0.0
    lambda_bnd: float = 0.0
    lambda_unc: float = 0.0
    lambda_rho: float = 0.003
    census: bool = False
    gamma: float = 0.8
    smooth_beta: float = 10.0
    depth_smooth: float = 0.1
    depth_lr: float = 1.0
    occ_after: int = 1000
    min_noc: float = 0.05
    photo_scales: list[int] = field(default_factory=lambda: [1])
    seq_stride: int = 1

    def weights(self) -> LossWeights:
        """The six λ as a :class:`~effiscene.losses.LossWeights`."""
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
    ``contrast`` (±) and ``gamma`` (±, on the exponent's log).
    """

    root: str = ""
    format: str = "auto"
    size: list[int] = field(default_factory=lambda: [256, 832])
    batch: int = 4
    workers: int = 2
    val_count: int = 0
    crop_scale: float = 1.1
    photometric: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    gamma: float = 0.2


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
        if self.model.flow_kind not in ("raft", "pwc"):
            bad("model.flow_kind", f"must be raft or pwc, got {self.model.flow_kind!r}")
        for key in ("flow_preset", "depth_preset"):
            if getattr(self.model, key) not in ("small", "full"):
                bad(f"model.{key}", f"must be small or full, got {getattr(self.model, key)!r}")
        if self.model.flow_upsample not in (None, "bilinear", "convex"):
            bad("model.flow_upsample", f"must be bilinear or convex, got {self.model.flow_upsample!r}")
        if (self.model.flow_upsample is not None or self.model.flow_mask_dim is not None) and self.model.flow_kind != "raft":
            bad("model.flow_upsample", "configures the RAFT FlowCNN; it has no meaning with flow_kind = 'pwc'")
        if self.model.flow_mask_dim is not None and self.model.flow_mask_dim <= 0:
            bad("model.flow_mask_dim", f"must be positive, got {self.model.flow_mask_dim}")
        if self.train_only is not None and (not self.train_only or not all(isinstance(p, str) and p for p in self.train_only)):
            bad("train_only", f"must be a non-empty list of parameter-name prefixes, got {self.train_only!r}")
        if self.model.depth_kind not in ("pwc", "volume"):
            bad("model.depth_kind", f"must be pwc or volume, got {self.model.depth_kind!r}")
        if self.model.pose not in ("pnp", "posenet"):
            bad("model.pose", f"must be pnp or posenet, got {self.model.pose!r}")
        if self.data.format not in ("auto", "kitti2015", "raw"):
            bad("data.format", f"must be auto, kitti2015 or raw, got {self.data.format!r}")
        if len(self.data.size) != 2 or min(self.data.size) <= 0:
            bad("data.size", f"must be [H, W] with positive sides, got {self.data.size}")
        if self.data.batch <= 0:
            bad("data.batch", f"must be positive, got {self.data.batch}")
        if self.data.crop_scale < 1.0:
            bad("data.crop_scale", f"must be >= 1, got {self.data.crop_scale}")
        if not 0.0 <= self.loss.lambda_rho <= 1.0:
            bad("loss.lambda_rho", f"must lie in [0, 1], got {self.loss.lambda_rho}")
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


def parse_size(text: str) -> list[int]:
    """``"256x832"`` → ``[256, 832]`` (H×W); ``InputError`` otherwise."""
    parts = str(text).lower().replace("×", "x").split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"size {text!r}", "expected HxW, e.g. 256x832") from None
    if h <= 0 or w <= 0:
        raise InputError(f"size {text!r}", "sides must be positive")
    return [h, w]

"""DepthCNN: PWC-Net-style stereo disparity network (EffiScene's D network, paper §4.1).

Interface (the trainer, the exporter and the runtime call exactly these):

- ``DepthCNN(config: DepthConfig | None = None)``; presets in :data:`PRESETS`.
- ``size_divisor = 2 ** len(config.pyramid)`` (32 with the default 5 levels);
  ``forward`` raises ``ValueError`` naming the shape otherwise.
- ``forward(left, right) -> disp_left (B, 1, H, W)``: rectified RGB float32
  in [0, 1] ``(B, 3, H, W)`` in; positive disparity of the left image in
  pixels of the input out (left pixel x matches right pixel x − d;
  depth = fx·B / d).
- ``forward_both(left, right) -> (disp_left, disp_right)`` for the
  left-right consistency loss: the right disparity comes from the
  horizontal-flip trick ``disp_r = flip(net(flip(right), flip(left)))``
  (right pixel x matches left pixel x + d), computed in the same batch.
- ``forward_train(left, right) -> list[Tensor]``: the left disparity of
  every level (coarsest first, last = final), each ``(B, 1, H, W)`` in input
  pixels, for a multi-scale loss.

Architecture: shared feature pyramid (stride-2 3×3 convs, LeakyReLU 0.1);
at the coarsest level a 1-D horizontal cost volume over disparities
``0..coarse_disp``; at each finer level the right features are warped by the
upsampled disparity (1-D linear gather, :func:`effiscene.nn.common.linear_sample_x`)
and a local 1-D cost volume of ±``search_radius`` is computed
(:func:`effiscene.nn.common.correlation_1d`: stacked shifted views, one
multiply-reduce, no loop doing arithmetic per displacement); a per-level
estimator predicts a disparity residual; a dilated context network refines
the finest estimate from the estimator's features; the last layer has 1 channel; upsampling between levels
and to full resolution is bilinear (no deconvolution). Disparities stay
positive through a softplus after each update.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import (
    coords_x,
    correlation_1d,
    linear_sample_x,
    stereo_both,
    upsample_bilinear,
)
from .flow_pwc import ContextNetwork, FeaturePyramid, FlowEstimator, coarse_to_fine, pyramid_pairs

__all__ = ["DepthConfig", "PRESETS", "DepthCNN"]


@dataclass(frozen=True)
class DepthConfig:
    """Hyper-parameters of :class:`DepthCNN`.

    ``pyramid``: channels at levels 1..L; ``out_level``: finest level
    estimated (2 = 1/4); ``coarse_disp``: largest disparity searched at the
    coarsest level, in that level's pixels (8 at 1/32 = 256 input pixels);
    ``search_radius``: ± residual search at finer levels; ``update``: how a level's
    residual is applied, ``"softplus"`` (``softplus(d + Δ)`` at every level) or
    ``"linear"`` (``d + Δ``; only the output goes through the softplus). ``softplus``
    is at least 0.69 level pixels and its gradient vanishes below that, so small (far)
    disparities are reached only through saturated units; ``linear`` keeps a unit
    gradient through the levels. ``corr``: the cost volume, ``"mean"`` (mean over
    channels of fl·fr) or ``"cosine"`` (features L2-normalised first, so costs lie in
    [−1, 1] whatever the features' scale). The defaults are the PWC DepthCNN of the
    first shipped models; models/README.md gives what each variant measured.

    Channel counts are chosen so every convolution's input is a multiple of 4
    (``coarse_disp + 1 + C + 1`` and ``2·search_radius + 1 + C + 1`` with C a
    multiple of 4): onnxruntime runs only those in its fast blocked (NCHWc)
    layout; a 42-channel input fell back to a plain convolution.
    """

    pyramid: tuple[int, ...] = (16, 32, 48, 64, 96)
    out_level: int = 2
    coarse_disp: int = 10
    search_radius: int = 5
    estimator: tuple[int, ...] = (48, 32, 32)
    context: tuple[int, ...] = (32, 32, 32)
    context_dilations: tuple[int, ...] = (1, 2, 4)
    update: str = "softplus"
    corr: str = "mean"
    preset: str = field(default="small", compare=False)

    @staticmethod
    def small(**kw) -> "DepthConfig":
        return replace(DepthConfig(), **kw)

    @staticmethod
    def full(**kw) -> "DepthConfig":
        base = DepthConfig(
            pyramid=(16, 32, 64, 96, 128, 196),
            coarse_disp=6,
            estimator=(128, 96, 64, 32),
            context=(96, 96, 64, 32),
            context_dilations=(1, 2, 4, 8),
            preset="full",
        )
        return replace(base, **kw)

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {"small": DepthConfig.small, "full": DepthConfig.full}


class DepthCNN(nn.Module):
    """PWC-style stereo network; see the module docstring for the interface."""

    def __init__(self, config: DepthConfig | None = None) -> None:
        super().__init__()
        cfg = config or DepthConfig.small()
        self.config = cfg
        n = len(cfg.pyramid)
        self.levels = coarse_to_fine("DepthCNN", n, cfg.out_level)
        self.size_divisor = 2**n
        self.pyramid = FeaturePyramid(cfg.pyramid)
        self.coarse_disps = list(range(0, cfg.coarse_disp + 1))
        self.fine_disps = list(range(-cfg.search_radius, cfg.search_radius + 1))
        ests = []
        for i, lvl in enumerate(self.levels):
            nd = len(self.coarse_disps) if i == 0 else len(self.fine_disps)
            ests.append(FlowEstimator(nd + cfg.pyramid[lvl - 1] + 1, cfg.estimator, out=1))
        self.estimators = nn.ModuleList(ests)
        # the context net sees the estimator's features only (their width keeps
        # the input a multiple of 4; the disparity is encoded in them)
        self.context = ContextNetwork(self.estimators[-1].out_channels, cfg.context, cfg.context_dilations, out=1)

    def _levels(self, left: Tensor, right: Tensor) -> list[Tensor]:
        feats = pyramid_pairs("DepthCNN", self.pyramid, left, right, self.size_divisor)
        disps: list[Tensor] = []
        disp = None
        feat = None
        for i, lvl in enumerate(self.levels):
            fl, fr = feats[lvl - 1]
            cl, cr = (F.normalize(fl, dim=1), F.normalize(fr, dim=1)) if self.config.corr == "cosine" else (fl, fr)
            k = float(fl.shape[1]) if self.config.corr == "cosine" else 1.0  # mean → sum: the cosine
            if disp is None:
                cost = correlation_1d(cl, cr, self.coarse_disps) * k
                disp_in = torch.zeros_like(fl[:, :1])
            else:
                disp_in = upsample_bilinear(disp, 2)
                warped = linear_sample_x(cr, coords_x(fl) - disp_in)
                cost = correlation_1d(cl, warped, self.fine_disps) * k
            cost = F.leaky_relu(cost, 0.1)
            feat, delta = self.estimators[i](torch.cat([cost, fl, disp_in], dim=1))
            disp = self._update(disp_in + delta, last=False)
            disps.append(disp)
        disp = self._update(disp + self.context(feat), last=True)
        disps.append(disp)
        return disps

    def _update(self, x: Tensor, last: bool) -> Tensor:
        if self.config.update == "softplus":
            return F.softplus(x)
        return F.softplus(x) if last else x

    def forward_train(self, left: Tensor, right: Tensor) -> list[Tensor]:
        """Left disparity of every level (coarsest first, last = final), each ``(B, 1, H, W)``, input pixels."""
        d = self._levels(left, right)
        lv = self.levels + [self.config.out_level]
        return [upsample_bilinear(x, 2**l) for x, l in zip(d, lv)]

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """Left disparity ``(B, 1, H, W)`` in input pixels, > 0 (the export path)."""
        return upsample_bilinear(self._levels(left, right)[-1], 2**self.config.out_level)

    def forward_both(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """``(disp_left, disp_right)``, each ``(B, 1, H, W)``; the right one by the flip trick, one batched pass."""
        return stereo_both(self, left, right)

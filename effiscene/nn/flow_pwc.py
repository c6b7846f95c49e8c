"""PWCFlowCNN: PWC-Net-style optical flow (the paper's −pwc variant).

Same interface as :class:`effiscene.nn.flow_raft.FlowCNN`
(:class:`effiscene.nn.common.FlowNetBase`):

- ``size_divisor = 2 ** levels`` (64 for 6 levels); ``forward`` raises
  ``ValueError`` naming the shape otherwise.
- ``forward(image1, image2) -> flow (B, 2, H, W)``: RGB float32 in [0, 1]
  ``(B, 3, H, W)`` in, flow from image1 to image2 out (pixels of the input).
- ``forward_train(image1, image2, iters=None) -> list[Tensor]``: the flow of
  every pyramid level from the coarsest to the last (after the context
  network), each bilinearly upsampled to ``(B, 2, H, W)`` with values scaled
  to input pixels, for a multi-scale loss. ``iters`` is accepted for
  interface compatibility and ignored.

Architecture (Sun et al., CVPR 2018): a shared feature pyramid (stride-2
3×3 convs, LeakyReLU 0.1), at each level from the coarsest to ``out_level``:
warp image 2's features by the upsampled flow (gather-based bilinear
sampling, :func:`effiscene.nn.common.bilinear_sample`), local cost volume of
radius ``search_radius`` (:func:`effiscene.nn.common.local_correlation`),
a per-level estimator predicting a flow *residual* from ``[cost, f1, flow]``;
then a dilated context network refines the flow at ``out_level``, which is
upsampled bilinearly to full resolution (no deconvolution).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
from torch import Tensor, nn

from .common import (
    FlowNetBase,
    bilinear_sample,
    check_divisible,
    check_pair,
    conv,
    coords_x,
    coords_y,
    local_correlation,
    upsample_bilinear,
)

__all__ = ["PWCConfig", "PRESETS", "FeaturePyramid", "FlowEstimator", "ContextNetwork", "PWCFlowCNN"]


@dataclass(frozen=True)
class PWCConfig:
    """Hyper-parameters of :class:`PWCFlowCNN`.

    ``pyramid``: channels at levels 1..L (level l is 1/2^l); ``out_level``:
    finest level estimated (2 = 1/4); ``search_radius``: cost-volume radius
    (``(2r+1)²`` channels); ``estimator`` / ``context``: conv widths;
    ``context_dilations``: one per context conv.
    """

    pyramid: tuple[int, ...] = (16, 32, 48, 64, 96, 128)
    out_level: int = 2
    search_radius: int = 4
    estimator: tuple[int, ...] = (96, 64, 48, 32)
    context: tuple[int, ...] = (64, 64, 48, 32)
    context_dilations: tuple[int, ...] = (1, 2, 4, 8)
    preset: str = field(default="small", compare=False)

    @staticmethod
    def small(**kw) -> "PWCConfig":
        return replace(PWCConfig(), **kw)

    @staticmethod
    def full(**kw) -> "PWCConfig":
        """PWC-Net widths (without its dense connections)."""
        base = PWCConfig(
            pyramid=(16, 32, 64, 96, 128, 196),
            estimator=(128, 128, 96, 64, 32),
            context=(128, 128, 128, 96, 64, 32),
            context_dilations=(1, 2, 4, 8, 16, 1),
            preset="full",
        )
        return replace(base, **kw)

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {"small": PWCConfig.small, "full": PWCConfig.full}


class FeaturePyramid(nn.Module):
    """``(B, 3, H, W) -> [f_1 (1/2), ..., f_L (1/2^L)]``; two 3×3 convs per level, the first stride 2."""

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        levels = []
        c = 3
        for ch in channels:
            levels.append(nn.Sequential(conv(c, ch, 3, 2, act="leaky"), conv(ch, ch, 3, 1, act="leaky")))
            c = ch
        self.levels = nn.ModuleList(levels)

    def forward(self, x: Tensor) -> list[Tensor]:
        feats = []
        for level in self.levels:
            x = level(x)
            feats.append(x)
        return feats


class FlowEstimator(nn.Module):
    """``x (B, c_in, h, w) -> (features (B, widths[-1], h, w), residual (B, out, h, w))``."""

    def __init__(self, c_in: int, widths: tuple[int, ...], out: int = 2) -> None:
        super().__init__()
        layers = []
        c = c_in
        for wd in widths:
            layers.append(conv(c, wd, 3, act="leaky"))
            c = wd
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(c, out, 3, padding=1)
        self.out_channels = c

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        f = self.body(x)
        return f, self.head(f)


class ContextNetwork(nn.Module):
    """Dilated convolutions refining a prediction: ``x (B, c_in, h, w) -> residual (B, out, h, w)``."""

    def __init__(self, c_in: int, widths: tuple[int, ...], dilations: tuple[int, ...], out: int = 2) -> None:
        super().__init__()
        if len(widths) != len(dilations):
            raise ValueError(f"ContextNetwork: {len(widths)} widths but {len(dilations)} dilations")
        layers = []
        c = c_in
        for wd, d in zip(widths, dilations):
            layers.append(conv(c, wd, 3, dilation=d, act="leaky"))
            c = wd
        layers.append(nn.Conv2d(c, out, 3, padding=1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def coarse_to_fine(name: str, n_levels: int, out_level: int) -> list[int]:
    """The pyramid levels a PWC-style network estimates, coarsest first: ``n_levels .. out_level``."""
    if not 1 <= out_level <= n_levels:
        raise ValueError(f"{name}: out_level {out_level} outside 1..{n_levels}")
    return list(range(n_levels, out_level - 1, -1))


def pyramid_pairs(name: str, pyramid: nn.Module, a: Tensor, b: Tensor, divisor: int) -> list[tuple[Tensor, Tensor]]:
    """Both images through one shared feature pyramid in one batch: ``(features of a, of b)`` per level.

    Inputs are RGB in [0, 1], checked to be a same-shape pair with sides that are
    multiples of ``divisor``; the pyramid sees them in [-1, 1].
    """
    check_pair(name, a, b)
    check_divisible(name, a, divisor)
    x = torch.cat([a, b], dim=0) * 2.0 - 1.0
    return [torch.chunk(f, 2, dim=0) for f in pyramid(x)]


class PWCFlowCNN(FlowNetBase):
    """PWC-Net-style FlowCNN; see the module docstring for the interface."""

    def __init__(self, config: PWCConfig | None = None, *, pyramid: nn.Module | None = None) -> None:
        super().__init__()
        cfg = config or PWCConfig.small()
        self.config = cfg
        n_levels = len(cfg.pyramid)
        # estimators for levels L..out_level, coarsest first
        self.levels = coarse_to_fine("PWCFlowCNN", n_levels, cfg.out_level)
        self.size_divisor = 2**n_levels
        self.iters = 1  # no recurrence; kept so every FlowCNN reports an iteration count
        self.pyramid = pyramid or FeaturePyramid(cfg.pyramid)
        nd = (2 * cfg.search_radius + 1) ** 2
        self.estimators = nn.ModuleList(
            [FlowEstimator(nd + cfg.pyramid[lvl - 1] + 2, cfg.estimator) for lvl in self.levels]
        )
        self.context = ContextNetwork(self.estimators[-1].out_channels + 2, cfg.context, cfg.context_dilations)

    def _levels(self, image1: Tensor, image2: Tensor) -> list[Tensor]:
        feats = pyramid_pairs("PWCFlowCNN", self.pyramid, image1, image2, self.size_divisor)
        flows: list[Tensor] = []
        flow = None
        feat = None
        for i, lvl in enumerate(self.levels):
            f1, f2 = feats[lvl - 1]
            if flow is None:
                flow = torch.zeros_like(f1[:, :2])
                warped = f2
            else:
                flow = upsample_bilinear(flow, 2)
                gx = coords_x(f1) + flow[:, :1]
                gy = coords_y(f1) + flow[:, 1:]
                warped = bilinear_sample(f2, gx, gy)
            cost = torch.nn.functional.leaky_relu(
                local_correlation(f1, warped, self.config.search_radius), 0.1
            )
            feat, delta = self.estimators[i](torch.cat([cost, f1, flow], dim=1))
            flow = flow + delta
            flows.append(flow)
        flow = flow + self.context(torch.cat([feat, flow], dim=1))
        flows.append(flow)
        return flows

    def _to_full(self, flow: Tensor, level: int) -> Tensor:
        return upsample_bilinear(flow, 2**level)

    def forward_train(self, image1: Tensor, image2: Tensor, iters: int | None = None) -> list[Tensor]:
        """Per-level flows (coarsest first, then after the context net), each ``(B, 2, H, W)`` in pixels."""
        flows = self._levels(image1, image2)
        lv = self.levels + [self.config.out_level]
        return [self._to_full(f, l) for f, l in zip(flows, lv)]

    def forward(self, image1: Tensor, image2: Tensor) -> Tensor:
        """Final flow ``(B, 2, H, W)`` (the export path)."""
        return self._to_full(self._levels(image1, image2)[-1], self.config.out_level)

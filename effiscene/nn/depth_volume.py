"""VolumeDepthCNN: a cost-volume stereo network whose disparity is a soft-argmin over matching costs.

Why it exists: every PWC-style :class:`~effiscene.nn.depth_pwc.DepthCNN` trained
here with the unsupervised stereo loss learned a *monocular* prior and ignored the
right image (right = left changed its disparity by 0.01 px; at random
initialisation its output's gradient with respect to the right image was 330×
smaller than with respect to the left). Here the stereo path is the only path to
the disparity:

- a shared feature extractor to 1/4 resolution (stride-2 3×3 convs, LeakyReLU 0.1,
  two dilated layers); each channel's spatial mean is removed (per image) and the
  result L2-normalised over channels — without the centring an untrained net's
  features are dominated by the biases, every cosine is ≈ 1 and the soft-argmin
  is uniform (measured: 62 px everywhere for any shift);
- a full 1-D cosine cost volume at 1/4 over disparities ``0..max_disp−1`` (level
  pixels): ``c_d(x) = <f_l(x), f_r(x − d)>`` (:func:`~effiscene.nn.common.correlation_1d_band`,
  one matmul per row; 0 where ``x − d`` leaves the image);
- cost aggregation by dilated 2-D convolutions that see **only the cost volume**
  (no image features, so no monocular route), added to ``β·c`` (β learned, started
  at 10); the last layer starts at zero, so an untrained net is a plain
  winner-take-all matcher;
- ``d_1/4 = Σ_d softmax(logits)_d · d`` (soft-argmin: sub-pixel, differentiable);
- a bounded multiplicative refinement from the left features, the soft-argmin's
  confidence (max probability), the entropy and the feature matching error at
  ``d_1/4``: ``d = d_1/4 · exp(0.5·tanh(r))`` (positive, started at identity);
- bilinear ×4 upsampling to the input (values scaled by 4); with a ``guide`` stack
  (``VolumeDepthConfig.guide``, off by default) plus a residual: convolutions at 1/2 read the left
  image's 1/2 features, the disparity brought to 1/2 and the features' matching error there, and
  their output, brought up ×2, is added at the input size (kept ≥ 0; the last layer starts at zero, so the
  guided net starts as the unguided one). The cost aggregation sees no image, so it spreads each
  surface's disparity past its edges; the guide can stop it where the left image has an edge.

Interface: the same as :class:`~effiscene.nn.depth_pwc.DepthCNN` (``forward``,
``forward_both``, ``forward_train`` → [soft-argmin, refined], ``size_divisor`` = 4).
Disparities up to ``4·(max_disp−1)`` input pixels are representable (124 with the
default 32; the synthetic scenes reach 97 px at 256×832).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import (
    check_divisible,
    check_pair,
    conv,
    coords_x,
    correlation_1d_band,
    linear_sample_x,
    stereo_both,
    upsample_bilinear,
)

__all__ = ["VolumeDepthConfig", "VOLUME_PRESETS", "VolumeDepthCNN"]


@dataclass(frozen=True)
class VolumeDepthConfig:
    """Hyper-parameters of :class:`VolumeDepthCNN`.

    ``features``: channels at 1/2 and 1/4; ``max_disp``: disparities searched at
    1/4 (level pixels, a multiple of 4 so the aggregation's input stays in
    onnxruntime's blocked layout); ``aggregation`` / ``aggregation_dilations``: the
    cost-only 2-D convs; ``refine`` / ``refine_dilations``: the refinement convs;
    ``beta``: the cost's starting weight in the logits; ``guide`` / ``guide_dilations``: the
    image-guided refinement at 1/2 (empty: none, the net ends at 1/4; the dilations are the
    first ``len(guide)`` of ``guide_dilations``).
    """

    features: tuple[int, int] = (16, 32)
    max_disp: int = 32
    aggregation: tuple[int, ...] = (32, 32, 32)
    aggregation_dilations: tuple[int, ...] = (1, 2, 4)
    refine: tuple[int, ...] = (32, 32)
    refine_dilations: tuple[int, ...] = (1, 2)
    beta: float = 10.0
    guide: tuple[int, ...] = ()
    guide_dilations: tuple[int, ...] = (1, 2, 4)
    preset: str = field(default="small", compare=False)

    @staticmethod
    def small(**kw) -> "VolumeDepthConfig":
        return replace(VolumeDepthConfig(), **kw)

    @staticmethod
    def full(**kw) -> "VolumeDepthConfig":
        base = VolumeDepthConfig(
            features=(32, 64),
            max_disp=48,
            aggregation=(64, 64, 64, 64),
            aggregation_dilations=(1, 2, 4, 8),
            refine=(64, 64, 32),
            refine_dilations=(1, 2, 4),
            preset="full",
        )
        return replace(base, **kw)

    def to_dict(self) -> dict:
        return asdict(self)


VOLUME_PRESETS = {"small": VolumeDepthConfig.small, "full": VolumeDepthConfig.full}


def _stack(c_in: int, widths: tuple[int, ...], dilations: tuple[int, ...], out: int) -> nn.Sequential:
    if len(widths) != len(dilations):
        raise ValueError(f"VolumeDepthCNN: {len(widths)} widths but {len(dilations)} dilations")
    layers: list[nn.Module] = []
    c = c_in
    for wd, d in zip(widths, dilations):
        layers.append(conv(c, wd, 3, dilation=d, act="leaky"))
        c = wd
    last = nn.Conv2d(c, out, 3, padding=1)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


def _match_error(fl: Tensor, fr: Tensor, d: Tensor) -> Tensor:
    """``(B, 1, H, W)``: the channel mean of ``|fl(x) − fr(x − d)|``, how badly the left features
    match the right ones at the disparity ``d`` (level pixels)."""
    return (fl - linear_sample_x(fr, coords_x(fl) - d)).abs().mean(dim=1, keepdim=True)


class VolumeDepthCNN(nn.Module):
    """Cost-volume stereo network; see the module docstring for the interface."""

    size_divisor = 4

    def __init__(self, config: VolumeDepthConfig | None = None) -> None:
        super().__init__()
        cfg = config or VolumeDepthConfig.small()
        if cfg.max_disp < 2:
            raise ValueError(f"VolumeDepthCNN: max_disp must be >= 2, got {cfg.max_disp}")
        self.config = cfg
        c1, c2 = cfg.features
        self.features = nn.Sequential(
            conv(3, c1, 3, 2, act="leaky"),
            conv(c1, c1, 3, 1, act="leaky"),
            conv(c1, c2, 3, 2, act="leaky"),
            conv(c2, c2, 3, 1, act="leaky"),
            conv(c2, c2, 3, 1, dilation=2, act="leaky"),
            conv(c2, c2, 3, 1, dilation=4, act="leaky"),
            nn.Conv2d(c2, c2, 3, padding=1),
        )
        # He initialisation (LeakyReLU 0.1), zero biases: with PyTorch's default init the
        # activations shrink ~10× per layer (feature std 0.004 at 1/4) and the untrained
        # matcher is blind; with it the untrained net already finds a 12 px shift (12.7 px)
        for m in self.features.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
                nn.init.zeros_(m.bias)
        self.aggregate = _stack(cfg.max_disp, cfg.aggregation, cfg.aggregation_dilations, cfg.max_disp)
        self.log_beta = nn.Parameter(torch.tensor(float(cfg.beta)).log())
        self.refine = _stack(c2 + 4, cfg.refine, cfg.refine_dilations, 1)
        guide = tuple(int(w) for w in cfg.guide)
        if len(guide) > len(cfg.guide_dilations):
            raise ValueError(f"VolumeDepthCNN: {len(guide)} guide widths but {len(cfg.guide_dilations)} dilations")
        # the left image's 1/2 features, the disparity there and the features' matching error
        self.guide = _stack(c1 + 2, guide, tuple(cfg.guide_dilations[:len(guide)]), 1) if guide else None
        self.register_buffer(
            "disp_values", torch.arange(cfg.max_disp, dtype=torch.float32).view(1, -1, 1, 1), persistent=False
        )

    def _levels(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(soft-argmin, refined)`` at 1/4 and the 1/2 features of both images (stacked)."""
        check_pair("VolumeDepthCNN", left, right)
        check_divisible("VolumeDepthCNN", left, self.size_divisor)
        x = torch.cat([left, right], dim=0) * 2.0 - 1.0
        half = self.features[:2](x)
        f = self.features[2:](half)
        f = f - f.mean(dim=(2, 3), keepdim=True)
        fl, fr = torch.chunk(F.normalize(f, dim=1), 2, dim=0)
        cost = correlation_1d_band(fl, fr, self.config.max_disp, mean=False)  # the cosine
        logits = self.log_beta.exp() * cost + self.aggregate(cost)
        prob = torch.softmax(logits, dim=1)
        d4 = (prob * self.disp_values).sum(dim=1, keepdim=True)
        conf = prob.max(dim=1, keepdim=True).values
        entropy = -(prob * torch.log(prob.clamp_min(1e-6))).sum(dim=1, keepdim=True) * (1.0 / float(self.config.max_disp))
        err = _match_error(fl, fr, d4)
        r = self.refine(torch.cat([fl, d4 * (1.0 / float(self.config.max_disp)), conf, entropy, err], dim=1))
        return d4, d4 * torch.exp(0.5 * torch.tanh(r)), half

    def _guided(self, d: Tensor, half: Tensor) -> Tensor:
        """The refined 1/4 disparity ``d`` at the input size, corrected by :attr:`guide`: its
        residual, read at 1/2 from the left 1/2 features (of ``half``, both images stacked), the
        disparity there and the features' matching error, is brought up ×2 and added; ≥ 0."""
        hl, hr = torch.chunk(half, 2, dim=0)
        d2 = upsample_bilinear(d, 2)
        err = _match_error(F.normalize(hl, dim=1), F.normalize(hr, dim=1), d2)
        g = self.guide(torch.cat([hl, d2 * (1.0 / float(2 * self.config.max_disp)), err], dim=1))
        return torch.clamp(upsample_bilinear(d, 4) + upsample_bilinear(g, 2), min=0.0)

    def forward_train(self, left: Tensor, right: Tensor) -> list[Tensor]:
        """``[soft-argmin, refined]`` left disparities (and the guided one where there is a
        guide), each ``(B, 1, H, W)`` in input pixels."""
        d4, dr, half = self._levels(left, right)
        out = [upsample_bilinear(d4, 4), upsample_bilinear(dr, 4)]
        if self.guide is not None:
            out.append(self._guided(dr, half))
        return out

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """Left disparity ``(B, 1, H, W)`` in input pixels, ≥ 0 (the export path)."""
        _, dr, half = self._levels(left, right)
        if self.guide is None:
            return upsample_bilinear(dr, 4)
        return self._guided(dr, half)

    def forward_both(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """``(disp_left, disp_right)``; the right one by the flip trick, one batched pass."""
        return stereo_both(self, left, right)

"""FastFlowCNN: a FlowCNN shaped for CPU inference, beside the RAFT-small one (``model.flow_kind = "fast"``).

Interface (the one :class:`effiscene.nn.flow_raft.FlowCNN` has, so the trainer,
the exporter and the runtime take either):

- ``FastFlowCNN(config: FastFlowConfig | None = None)``; presets
  ``FastFlowConfig.small()`` / ``.wide()`` / ``.full()`` (:data:`PRESETS`).
- ``size_divisor = 16``: H and W must be multiples of 16 (``forward`` raises
  ``ValueError`` naming the shape otherwise; pad with
  :func:`effiscene.nn.common.pad_to`).
- ``forward(image1, image2) -> flow (B, 2, H, W)``: RGB float32 in [0, 1] in,
  final flow image1 → image2 in input pixels, after ``self.iters`` refinements
  (the ONNX export path).
- ``forward_train(image1, image2, iters=None) -> list[Tensor]``: the coarse
  match's flow, then every refinement's, each ``(B, 2, H, W)`` at full
  resolution, first to last, for the sequence loss. The flow is detached
  between refinements, as in RAFT; the match's enters the first refinement
  with its gradient.

Architecture (ideas of NeuFlow v2 and RAPIDFlow, written for onnxruntime-CPU
and static int8):

- **Encoder** (:class:`FastEncoder`), run once on both images stacked in the
  batch (RGB [0, 1] straight into the first convolution): strided 3×3
  convolutions to 1/2, 1/8 and 1/16, a depthwise-separable one to 1/4, and
  :class:`SepBlock` residual blocks (depthwise 1×k then k×1, pointwise 1×1)
  at 1/8 and 1/16. Batch norm folds into the convolutions at export.
- **Coarse matching at 1/16** (:class:`Matcher`): a correlation of the 1/16
  features, then a softmax over the candidate displacements and the expected
  displacement. ``match="local"`` (the default) correlates a ``(2R+1)²``
  window (:func:`effiscene.nn.common.local_correlation_band`: a MatMul per
  row offset) and takes the expectation with a fixed offsets matrix: an
  untrained matcher outputs zero flow, RAFT's start, which a photometric
  loss needs. ``match="global"`` correlates all
  pairs by one ``MatMul`` (any displacement; the expectation is a second
  ``MatMul`` with the pixel grid).
- **Refinement at 1/8** (:class:`Refiner`), ``iters`` times with shared
  weights: warp image 2's 1/8 features by the current flow (gather-based
  bilinear sampling, :func:`effiscene.nn.common.bilinear_sample`), a local
  correlation of radius ``corr_radius`` with image 1's features
  (:func:`~effiscene.nn.common.local_correlation_band`), then plain
  convolutions (no GRU): ``x = conv([h, corr]) + conv(flow) + c_ctx``,
  ``refine_blocks`` :class:`SepBlock` s, the new state ``h = relu(conv(x))``
  (the state is carried as channels) and ``Δflow = conv(h)``. The context
  term ``c_ctx`` is constant over the iterations and computed once.
- **Beyond the border** (``pad``): zeros (the first rounds'), or edge values for the
  convolutions and "no evidence" (the mean score of the candidates inside) for the
  correlations' candidates outside the image (``"edge"``). With zeros a flat
  frame's features differ within a receptive field of the border and the window's
  inside candidates outscore the outside ones, and the match and the refinements
  read both as motion (up to 2 px in the corners of a uniform pair after L_z); with
  ``"edge"`` a uniform pair gives one flow vector at every pixel. It costs an
  edge Pad per padded convolution (one per :class:`SepBlock`).
- **Upsampling ×8**: bilinear (default) or RAFT's convex combination with a
  mask predicted from the last state (``upsample="convex"``; the same
  :class:`~effiscene.nn.flow_raft.ConvexUpsampler`, initialised to bilinear).

Operators of the exported graph: Conv, Relu, Add, Mul, Concat, MatMul,
Softmax, Resize, Pad (mode edge too, with ``pad="edge"``) / Slice / Reshape / small Transposes (the band
correlations) and the warp's GatherElements with its Floor / Cast index
arithmetic. No GridSample, no GRU gates, no elementwise op on a big tensor whose
last dimension is 1. Static QDQ int8 covers every convolution (encoder,
context, refinement, mask head) and the refinement's Add / Concat; the
gather indices stay float (:func:`effiscene.nn.common.quantization_exclude`),
and so does the matcher, which feeds them.

Its size and speed against RAFT-small are measured by ``benchmarks/bench_flow_nets.py``
(figures in docs/HISTORY.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import (
    OUTSIDE,
    FlowNetBase,
    bilinear_sample,
    check_divisible,
    check_pair,
    conv,
    coords_grid,
    coords_x,
    coords_y,
    local_correlation_band,
    upsample_bilinear,
)
from .flow_raft import MASK_SCALE, BilinearUpsampler, ConvexUpsampler, bilinear_mask_logits

__all__ = ["FastFlowConfig", "PRESETS", "PADS", "SepBlock", "FastEncoder", "Matcher", "Refiner", "FastFlowCNN", "widen_state_dict"]


@dataclass(frozen=True)
class FastFlowConfig:
    """Hyper-parameters of :class:`FastFlowCNN`.

    ``enc_channels``: widths at 1/2, 1/4, 1/8, 1/16; ``enc_blocks``:
    :class:`SepBlock` s at 1/8 and at 1/16; ``block_kernel``: their k (1×k
    and k×1 depthwise); ``norm``: the encoder's (``"batch"`` folds at export);
    ``feat_dim`` / ``match_dim``: channels of the 1/8 (refinement) and 1/16
    (matching) features; ``match``: ``"local"`` or ``"global"``;
    ``match_radius``: R of the local matching window at 1/16 (``(2R+1)²``
    candidates, ±16·R input pixels); ``match_prior``: λ of the local match's
    zero-motion prior (λ·|d|² off each candidate's logit, d in 1/16 cells; 0:
    none), which decides where the correlation cannot (a uniform wall, the
    sky) instead of the features' norms; ``corr_radius``: r of the refinement's
    correlation at 1/8; ``hidden_dim`` / ``context_dim``: refinement state and
    context channels; ``refine_dim`` / ``refine_blocks``: the refinement's
    width and :class:`SepBlock` count; ``upsample``: ``"bilinear"`` or
    ``"convex"``; ``mask_dim``: hidden width of the convex mask head;
    ``iters``: refinements at 1/8 run by ``forward``; ``pad``: the border,
    ``"zeros"`` (the first rounds': zero-padded convolutions, candidates outside
    the image scored 0) or ``"edge"`` (edge-padded convolutions, candidates
    outside scored with the mean of those inside,
    :func:`~effiscene.nn.common.local_correlation_band`'s ``outside="mean"``): with it
    a uniform pair gives the same flow at every pixel, so a net trained to answer
    zero on flat frames answers it in the corners too. The warp reads zeros outside
    in both.
    """

    # encoder
    enc_channels: tuple[int, int, int, int] = (16, 32, 48, 96)
    enc_blocks: tuple[int, int] = (1, 2)
    block_kernel: int = 7
    norm: str = "batch"
    # matching at 1/16 and correlation at 1/8
    feat_dim: int = 32
    match_dim: int = 96
    match: str = "local"
    match_radius: int = 4
    match_prior: float = 0.0
    corr_radius: int = 2
    # refinement at 1/8 and upsampling
    hidden_dim: int = 64
    context_dim: int = 64
    refine_dim: int = 64
    refine_blocks: int = 2
    upsample: str = "bilinear"
    mask_dim: int = 64
    iters: int = 3
    pad: str = "zeros"
    preset: str = field(default="small", compare=False)

    def to_dict(self) -> dict:
        """Plain-dict form (for checkpoints and ONNX metadata)."""
        return asdict(self)

    @staticmethod
    def small(**kw) -> "FastFlowConfig":
        """CPU preset: 0.12 M parameters, 3 refinements, bilinear ×8 (sized for ≤ 35 ms at 256×832, 2 threads)."""
        return replace(FastFlowConfig(), **kw)

    @staticmethod
    def wide(**kw) -> "FastFlowConfig":
        """Small with the encoder's trunk widened (16/32/64/128 channels, 2 + 3 blocks), 0.20 M parameters.

        The encoder runs once per pair and onnxruntime's NCHWc convolutions make its
        width cheap (about +4 ms at 256×832, 2 threads); the refinement, run once per
        iteration, keeps the small preset's widths (each of its convs costs about 1 ms
        per iteration there), and so do the correlated features, so that a trained
        small net's weights carry over exactly (:func:`widen_state_dict`).
        Figures: docs/HISTORY.md.
        """
        return replace(FastFlowConfig(), **{**_WIDE, **kw})

    @staticmethod
    def full(**kw) -> "FastFlowConfig":
        """Wider preset: 24/48/96/128 encoder, 64-d correlation features, 128-d refinement, 4 refinements, convex ×8."""
        return replace(FastFlowConfig(), **{**_FULL, **kw})


#: What the wide preset changes.
_WIDE = dict(enc_channels=(16, 32, 64, 128), enc_blocks=(2, 3), preset="wide")

#: What the full preset changes.
_FULL = dict(
    enc_channels=(24, 48, 96, 128), enc_blocks=(2, 2), feat_dim=64, match_dim=128, hidden_dim=96, context_dim=96,
    refine_dim=128, refine_blocks=3, upsample="convex", iters=4, preset="full",
)

#: The values of :attr:`FastFlowConfig.pad`.
PADS = ("zeros", "edge")

PRESETS = {"small": FastFlowConfig.small, "wide": FastFlowConfig.wide, "full": FastFlowConfig.full}


class SepBlock(nn.Module):
    """Residual separable block: ``relu(x + pw(dw_k×1(dw_1×k(x))))``, ``(B, C, H, W)`` → same.

    Two depthwise convolutions (1×k, then k×1: a k×k receptive field for 2k
    multiply-adds per channel) and one pointwise 1×1 (with ``norm``).
    """

    def __init__(self, channels: int, kernel: int = 7, norm: str = "none") -> None:
        super().__init__()
        c, p = channels, kernel // 2
        self.dw = nn.Sequential(
            nn.Conv2d(c, c, (1, kernel), padding=(0, p), groups=c, bias=False),
            nn.Conv2d(c, c, (kernel, 1), padding=(p, 0), groups=c, bias=False),
        )
        self.pw = conv(c, c, 1, act=None, norm=norm)
        self.act = nn.ReLU(inplace=True)
        self.edge_pad = 0

    def pad_edges(self) -> None:
        """Edge values beyond the border instead of zeros, by one Pad of both axes before the
        two depthwise convolutions (which then pad nothing): the rows the first adds are copies
        of its border rows, so this equals edge-padding each in turn, with one copy fewer."""
        self.edge_pad = self.dw[0].padding[1]
        self.dw[0].padding = (0, 0)
        self.dw[1].padding = (0, 0)

    def forward(self, x: Tensor) -> Tensor:
        p = self.edge_pad
        y = self.dw(F.pad(x, (p, p, p, p), mode="replicate") if p else x)
        return self.act(x + self.pw(y))


class FastEncoder(nn.Module):
    """Shared encoder: ``(B, 3, H, W)`` → ``(trunk8 (B, c8, H/8, W/8), feat8 (B, feat_dim, ·), feat16 (B, match_dim, H/16, W/16))``.

    ``trunk8`` (after ReLU) feeds the context head; ``feat8`` / ``feat16`` are
    linear 1×1 projections of the 1/8 and 1/16 trunks, the features correlated.
    """

    def __init__(self, cfg: FastFlowConfig) -> None:
        super().__init__()
        c2, c4, c8, c16 = cfg.enc_channels
        n8, n16 = cfg.enc_blocks
        k, nm = cfg.block_kernel, cfg.norm
        self.to8 = nn.Sequential(
            conv(3, c2, 3, 2, norm=nm),
            # 1/2 -> 1/4 depthwise-separable: a full 3x3 here is the encoder's most expensive conv
            nn.Conv2d(c2, c2, 3, 2, padding=1, groups=c2, bias=False),
            conv(c2, c4, 1, norm=nm),
            conv(c4, c8, 3, 2, norm=nm),
            *(SepBlock(c8, k, nm) for _ in range(n8)),
        )
        self.to16 = nn.Sequential(conv(c8, c16, 3, 2, norm=nm), *(SepBlock(c16, k, nm) for _ in range(n16)))
        self.proj8 = nn.Conv2d(c8, cfg.feat_dim, 1)
        self.proj16 = nn.Conv2d(c16, cfg.match_dim, 1)
        self.trunk_dim = c8

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        t8 = self.to8(x)
        t16 = self.to16(t8)
        return t8, self.proj8(t8), self.proj16(t16)


class Matcher(nn.Module):
    """Coarse matching at 1/16: ``(f1, f2 (B, C, h, w)) -> flow (B, 2, h, w)`` in 1/16 pixels.

    Softmax over the candidates of the scaled correlation (``f1·f2/√C``), then
    the expected displacement. ``"local"``: the ``(2R+1)²`` window around each
    pixel (zeros outside the image), expectation by a MatMul of the
    probabilities with the fixed ``(K², 2)`` offsets — 0 for uniform
    probabilities. ``"global"``: all pairs by one MatMul (queries as rows), expectation of the
    target grid by a second MatMul, minus the query's own position.

    ``outside``: the local window's score for a candidate outside the image, ``"zeros"``
    or ``"mean"`` (of the candidates inside; see :attr:`FastFlowConfig.pad`).

    ``prior`` λ > 0 (local only) subtracts λ·|d|² from the logit of candidate d:
    a zero-motion prior. With a dot-product correlation a uniform region does not
    score its own position highest (the candidate with the larger feature norm
    wins, and the norms vary with the distance to the image border), so without
    it a textureless pair gets a flow the pixels never showed; the prior makes
    "no motion" the answer where the correlation is flat, and costs the true
    match little where it is peaked (figures: docs/HISTORY.md).
    """

    def __init__(self, mode: str = "local", radius: int = 4, prior: float = 0.0, outside: str = "zeros") -> None:
        super().__init__()
        if mode not in ("local", "global"):
            raise ValueError(f"unknown match {mode!r}; expected 'local' or 'global'")
        if outside not in OUTSIDE:
            raise ValueError(f"unknown outside {outside!r}; expected one of {', '.join(OUTSIDE)}")
        self.outside = outside
        if not prior >= 0.0 or (prior > 0.0 and mode != "local"):
            raise ValueError(f"match prior must be >= 0 and only with the local match, got {prior!r} ({mode})")
        self.mode = mode
        self.radius = int(radius)
        self.prior = float(prior)
        d = torch.arange(-self.radius, self.radius + 1, dtype=torch.float32)
        dy, dx = torch.meshgrid(d, d, indexing="ij")  # channel order (dy, dx) of local_correlation
        offsets = torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=1)
        self.register_buffer("offsets", offsets, persistent=False)
        self.register_buffer("prior_bias", -self.prior * (offsets**2).sum(dim=1), persistent=False)  # (K²,)

    def forward(self, f1: Tensor, f2: Tensor) -> Tensor:
        b, c, h, w = f1.shape
        if self.mode == "local":
            # the band correlation averages over channels: ×√C makes it f1·f2/√C. Softmax and
            # expectation in its own (B, h, w, K²) layout: over the innermost axis, no transpose
            corr = local_correlation_band(
                f1 * float(c) ** 0.5, f2, self.radius, channels_last=True, outside=self.outside
            )
            if self.prior > 0.0:
                corr = corr + self.prior_bias
            disp = torch.matmul(torch.softmax(corr, dim=-1), self.offsets)  # (B, h, w, 2)
            return disp.permute(0, 3, 1, 2)
        q = f1.permute(0, 2, 3, 1).reshape(b, -1, c) * (1.0 / float(c) ** 0.5)  # (B, N, C)
        prob = torch.softmax(torch.matmul(q, f2.reshape(b, c, -1)), dim=-1)  # (B, N, N)
        grid = coords_grid(f1[:1, :1])  # (1, 2, h, w)
        target = torch.matmul(prob, grid.reshape(1, 2, -1).transpose(1, 2))  # (B, N, 2)
        return target.transpose(1, 2).reshape(b, 2, h, w) - grid


class Refiner(nn.Module):
    """One plain-convolution refinement at 1/8 (no GRU; the state is carried as channels).

    ``context(ctx (B, Cctx, h, w)) -> c_ctx (B, refine_dim, h, w)`` once per pair;
    ``forward(h, c_ctx, corr, flow) -> (h', delta_flow (B, 2, h, w))`` with
    ``x = conv1x1([h, corr]) + conv3x3(flow) + c_ctx`` → ReLU → SepBlocks,
    ``h' = relu(conv1x1(x))``, ``Δflow = conv1x1(h')`` (as RAFT's flow head reads the
    new GRU state: every weight has a gradient from each step). The flow enters through
    its own convolution (not a concatenation), so in int8 it keeps its own scale.
    ``mask(h) -> (B, 9·64, h, w)`` convex-upsampling logits when ``with_mask``.
    """

    def __init__(self, cfg: FastFlowConfig, corr_channels: int, with_mask: bool) -> None:
        super().__init__()
        d, hd = cfg.refine_dim, cfg.hidden_dim
        self.context_conv = nn.Conv2d(cfg.context_dim, d, 1)
        self.in_conv = nn.Conv2d(hd + corr_channels, d, 1, bias=False)
        self.flow_conv = nn.Conv2d(2, d, 3, padding=1, bias=False)
        self.act = nn.ReLU(inplace=True)
        self.blocks = nn.Sequential(*(SepBlock(d, cfg.block_kernel) for _ in range(cfg.refine_blocks)))
        self.state_head = conv(d, hd, 1)
        # 1×1: onnxruntime pads the 2 output channels to 8 (NCHWc), work a 3×3 kernel would multiply by 9
        self.flow_head = nn.Conv2d(hd, 2, 1)
        with torch.no_grad():  # small first steps: an untrained refiner keeps the matcher's flow
            self.flow_head.weight.mul_(0.1)
            self.flow_head.bias.zero_()
        self.mask_head = (
            nn.Sequential(conv(hd, cfg.mask_dim, 1), nn.Conv2d(cfg.mask_dim, 64 * 9, 1)) if with_mask else None
        )
        if self.mask_head is not None:  # untrained convex upsampling = bilinear ×8 (flow_raft's start)
            last = self.mask_head[-1]
            nn.init.zeros_(last.weight)
            with torch.no_grad():
                last.bias.copy_(bilinear_mask_logits() / MASK_SCALE)

    def context(self, ctx: Tensor) -> Tensor:
        return self.context_conv(ctx)

    def forward(self, h: Tensor, c_ctx: Tensor, corr: Tensor, flow: Tensor) -> tuple[Tensor, Tensor]:
        x = self.act(self.in_conv(torch.cat([h, corr], dim=1)) + self.flow_conv(flow) + c_ctx)
        h = self.state_head(self.blocks(x))
        return h, self.flow_head(h)

    def mask(self, h: Tensor) -> Tensor | None:
        return MASK_SCALE * self.mask_head(h) if self.mask_head is not None else None


class FastFlowCNN(FlowNetBase):
    """CPU-shaped FlowCNN; see the module docstring for the interface and the architecture."""

    size_divisor = 16

    def __init__(self, config: FastFlowConfig | None = None) -> None:
        super().__init__()
        cfg = config or FastFlowConfig.small()
        if cfg.pad not in PADS:
            raise ValueError(f"unknown pad {cfg.pad!r}; expected one of {', '.join(PADS)}")
        self.config = cfg
        self.iters = int(cfg.iters)
        self.encoder = FastEncoder(cfg)
        self.context_head = conv(self.encoder.trunk_dim, cfg.hidden_dim + cfg.context_dim, 1)
        edge = cfg.pad == "edge"
        self.outside = "mean" if edge else "zeros"
        self.matcher = Matcher(cfg.match, cfg.match_radius, cfg.match_prior, outside=self.outside)
        if cfg.upsample == "bilinear":
            self.upsampler: nn.Module = BilinearUpsampler()
        elif cfg.upsample == "convex":
            self.upsampler = ConvexUpsampler()
        else:
            raise ValueError(f"unknown upsample {cfg.upsample!r}; expected 'bilinear' or 'convex'")
        self.corr_radius = int(cfg.corr_radius)
        self.update = Refiner(cfg, (2 * self.corr_radius + 1) ** 2, with_mask=self.upsampler.needs_mask)
        self.hidden_dim = cfg.hidden_dim
        if edge:  # the weights are the same either way: a zeros-padded net fine-tunes into this one
            for m in self.modules():
                if isinstance(m, SepBlock):
                    m.pad_edges()
            for m in self.modules():
                if isinstance(m, nn.Conv2d) and any(p > 0 for p in m.padding):
                    m.padding_mode = "replicate"

    def _prepare(self, image1: Tensor, image2: Tensor):
        check_pair("FastFlowCNN", image1, image2)
        check_divisible("FastFlowCNN", image1, self.size_divisor)
        # RGB [0, 1] straight into the first conv: its batch norm absorbs any scale and offset,
        # and a full-resolution Mul + Sub would cost 1 ms in onnxruntime
        x = torch.cat([image1, image2], dim=0)
        t8, f8, f16 = self.encoder(x)
        b = image1.shape[0]
        f1, f2 = f8[:b], f8[b:]
        flow16 = self.matcher(f16[:b], f16[b:])
        c = self.context_head(t8[:b])
        h = c[:, : self.hidden_dim]
        c_ctx = self.update.context(c[:, self.hidden_dim :])
        return f1, f2, flow16, h, c_ctx

    def _step(self, f1: Tensor, f2: Tensor, c_ctx: Tensor, flow: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        gx, gy = coords_x(f1), coords_y(f1)
        warped = bilinear_sample(f2, gx + flow[:, :1], gy + flow[:, 1:])
        corr = local_correlation_band(f1, warped, self.corr_radius, outside=self.outside)
        h, delta = self.update(h, c_ctx, corr, flow)
        return flow + delta, h

    def forward_train(self, image1: Tensor, image2: Tensor, iters: int | None = None) -> list[Tensor]:
        """The match's flow, then all ``iters`` refinements ``(B, 2, H, W)`` (full resolution, pixels)."""
        n = self.iters if iters is None else int(iters)
        f1, f2, flow16, h, c_ctx = self._prepare(image1, image2)
        preds = [upsample_bilinear(flow16, 16)]
        flow = upsample_bilinear(flow16, 2)
        for i in range(n):
            # detached between refinements (RAFT); the match enters the first one with its
            # gradient, so a loss on the final flow alone (stage 3) still trains the matcher
            flow, h = self._step(f1, f2, c_ctx, flow if i == 0 else flow.detach(), h)
            preds.append(self.upsampler(flow, self.update.mask(h)))
        return preds

    def forward(self, image1: Tensor, image2: Tensor) -> Tensor:
        """Final flow ``(B, 2, H, W)`` after ``self.iters`` refinements (the export path)."""
        f1, f2, flow16, h, c_ctx = self._prepare(image1, image2)
        flow = upsample_bilinear(flow16, 2)
        for _ in range(self.iters):
            flow, h = self._step(f1, f2, c_ctx, flow, h)
        return self.upsampler(flow, self.update.mask(h))


def widen_state_dict(small: dict[str, Tensor], net: FastFlowCNN) -> dict[str, Tensor]:
    """A state dict for ``net`` that computes what the narrower FastFlowCNN ``small`` computes (Net2Net-style).

    ``small``: the state dict of a FastFlowCNN whose every tensor is at most as
    large as ``net``'s in each dimension (e.g. the small preset, for the wide one).
    Each of ``net``'s tensors gets ``small``'s values in its leading block; a
    convolution's weights from the *new* input channels into the *old* output
    channels are zeroed, so the old channels see exactly what they saw before,
    and the new channels (``net``'s own random initialisation) feed nothing old
    until training moves those zeros. A :class:`SepBlock` that ``small`` lacks
    gets a zero batch-norm scale on its pointwise conv: the block adds 0 to its
    input, which is post-ReLU, so it passes it unchanged. The matching features
    (``match_dim``) and the refinement's widths must not change: the correlation
    is normalised by its channel count. Raises ``ValueError`` naming the tensor
    that does not fit.
    """
    out: dict[str, Tensor] = {}
    own = net.state_dict()
    unknown = sorted(set(small) - set(own))
    if unknown:
        raise ValueError(f"widen: tensors of the narrower net that the wider one lacks: {', '.join(unknown[:4])}")
    for key, init in own.items():
        t = init.clone()
        src = small.get(key)
        if src is None:  # a SepBlock the narrower net lacks: make it the identity
            if key.endswith(".pw.1.weight"):
                t.zero_()
            out[key] = t
            continue
        if src.dim() != t.dim() or any(a > b for a, b in zip(src.shape, t.shape)):
            raise ValueError(f"widen: {key} is {tuple(src.shape)} in the narrower net, {tuple(t.shape)} here")
        if (key.startswith("update.") and src.shape != t.shape) or (
            key.startswith("encoder.proj") and src.shape[0] != t.shape[0]
        ):
            raise ValueError(
                f"widen: {key} changes width ({tuple(src.shape)} -> {tuple(t.shape)}); only the encoder's trunk may"
            )
        if src.dim() == 0:
            out[key] = src.clone()
            continue
        t[tuple(slice(0, n) for n in src.shape)] = src
        if t.dim() >= 2 and t.shape[1] > src.shape[1]:
            t[: src.shape[0], src.shape[1]:] = 0.0
        out[key] = t
    return out

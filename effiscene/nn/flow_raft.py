"""FlowCNN: RAFT-style optical flow (EffiScene's F^o network), built for onnxruntime.

Interface (the trainer, the exporter and the runtime call exactly these):

- ``FlowCNN(config: RAFTConfig | None = None, *, fnet=None, cnet=None,
  corr=None, update=None, upsampler=None)``; ``RAFTConfig.small()`` /
  ``RAFTConfig.full()`` presets (see :data:`PRESETS`).
- ``size_divisor = 8``: H and W must be multiples of 8, ``forward`` raises
  ``ValueError`` naming the shape otherwise (pad with
  :func:`effiscene.nn.common.pad_to`, crop with ``unpad``).
- ``forward(image1, image2) -> flow (B, 2, H, W)``: RGB float32 in [0, 1]
  ``(B, 3, H, W)`` in, final flow from image1 to image2 out (channel 0 = u,
  1 = v, pixels of the input) after ``self.iters`` unrolled refinements.
  This is what is exported to ONNX.
- ``forward_train(image1, image2, iters=None) -> list[Tensor]``: the
  ``iters`` upsampled predictions ``(B, 2, H, W)``, first to last, for the
  sequence loss. Between iterations the flow is detached as in RAFT.

Architecture (Teed & Deng, ECCV 2020), with departures made for CPU speed —
each one is exact or a re-parametrisation, never a change of what is computed:

- Feature and context encoders at 1/8 (:class:`Encoder`); the feature
  encoder runs once on both images stacked in the batch.
- All-pairs correlation, pyramid of ``corr_levels`` levels
  (:class:`CorrBlock`). Because average pooling is linear, pooling the
  correlation volume over the target pixels equals correlating with pooled
  target features, so each level is one matmul ``f2_l^T f1``; the levels are
  concatenated into one ``(B, ΣH_l·W_l, H·W)`` tensor with the *query* pixel
  last, which is the layout the lookup output needs (no transpose per
  iteration).
- Lookup of a ``(2r+1)²`` window at every level by one ``gather`` of the
  ``(2r+2)²`` integer neighbours and hand-written separable bilinear weights
  (all samples of a window share the same fractional offsets), zeros outside
  — identical to RAFT's ``grid_sample(align_corners=True)`` lookup, without
  onnxruntime's slow ``GridSample``.
- ConvGRU whose z and r gates share one convolution, and whose context
  contributions (constant over the iterations) are computed once
  (as in RAFT-Stereo).
- Upsampling: bilinear ×8 (small preset) or RAFT's convex combination with a
  learned 9-neighbour mask (full preset).

Quantisation (static QDQ int8, done by the exporter): the lookup's
coordinate and index arithmetic (flow accumulation, floor, the index
``MatMul`` with a constant 0/1 matrix, casts) must stay float — an 8-bit
index is a wrong gather. :func:`effiscene.nn.common.quantization_exclude`
(re-exported here) lists those nodes for
``quantize_static(..., nodes_to_exclude=...)``; convolutions and the
correlation itself can be quantised.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import FlowNetBase, quantization_exclude, ResidualBlock, check_divisible, check_pair, conv, coords_x, coords_y

__all__ = [
    "RAFTConfig",
    "PRESETS",
    "Encoder",
    "CorrBlock",
    "MotionEncoder",
    "ConvGRU",
    "UpdateBlock",
    "BilinearUpsampler",
    "ConvexUpsampler",
    "FlowCNN",
    "quantization_exclude",
]


@dataclass(frozen=True)
class RAFTConfig:
    """Hyper-parameters of :class:`FlowCNN`.

    ``enc_stem``: channels of the first 7×7/5×5 stride-2 convolution (1/2);
    ``enc_stages``: ``(channels, residual blocks, stride)`` per stage (total
    stride 8); ``feat_dim``: feature channels correlated; ``hidden_dim`` /
    ``context_dim``: ConvGRU state and context channels; ``corr_levels`` /
    ``corr_radius``: pyramid depth and lookup radius (window ``2r+1``);
    ``motion_*``: widths of the motion encoder; ``head_dim``: flow head width;
    ``upsample``: ``"bilinear"`` or ``"convex"``; ``mask_dim``: hidden width of
    the convex-upsampling mask head (convex only); ``iters``: refinements run by
    ``forward`` (the unrolled count of the ONNX graph); ``fnet_norm`` /
    ``cnet_norm``: ``"batch"`` (folded into the convolutions at export: free
    in onnxruntime, int8-friendly), ``"instance"`` (RAFT's fnet) or ``"none"``.

    The small preset is sized for ~120–150 ms in onnxruntime fp32 at 256×832
    on 2 threads: 8 iterations, 96-d features, 64-d GRU state, 48-d context.
    """

    enc_stem: int = 24
    enc_stem_kernel: int = 5
    enc_stages: tuple[tuple[int, int, int], ...] = ((48, 1, 2), (64, 1, 2))
    feat_dim: int = 96
    hidden_dim: int = 64
    context_dim: int = 48
    fnet_norm: str = "batch"
    cnet_norm: str = "batch"
    corr_levels: int = 4
    corr_radius: int = 3
    motion_corr: tuple[int, ...] = (64,)
    motion_flow: tuple[int, int] = (32, 16)
    motion_out: int = 48
    gru_kernel: int = 3
    head_dim: int = 64
    upsample: str = "bilinear"
    mask_dim: int = 256
    iters: int = 8
    preset: str = field(default="small", compare=False)

    @staticmethod
    def small(**kw) -> "RAFTConfig":
        """CPU preset: ~0.5 M parameters, 8 iterations, bilinear upsampling."""
        return replace(RAFTConfig(), **kw)

    @staticmethod
    def full(**kw) -> "RAFTConfig":
        """RAFT-like preset: 64/96/128 encoder, 256-d features, 128-d GRU, convex upsampling, 12 iterations."""
        base = RAFTConfig(
            enc_stem=64,
            enc_stem_kernel=7,
            enc_stages=((64, 2, 1), (96, 2, 2), (128, 2, 2)),
            feat_dim=256,
            hidden_dim=128,
            context_dim=128,
            fnet_norm="instance",
            cnet_norm="batch",
            corr_levels=4,
            corr_radius=4,
            motion_corr=(256, 192),
            motion_flow=(128, 64),
            motion_out=128,
            gru_kernel=3,
            head_dim=256,
            upsample="convex",
            iters=12,
            preset="full",
        )
        return replace(base, **kw)

    def to_dict(self) -> dict:
        """Plain-dict form (for checkpoints and ONNX metadata)."""
        return asdict(self)


PRESETS = {"small": RAFTConfig.small, "full": RAFTConfig.full}


class Encoder(nn.Module):
    """Convolutional encoder to 1/8 resolution.

    ``(B, 3, H, W) -> (B, out_dim, H/8, W/8)``; stem conv (stride 2), then
    stages of :class:`ResidualBlock`, then a 1×1 projection.
    """

    def __init__(
        self,
        out_dim: int,
        stem: int = 24,
        stem_kernel: int = 5,
        stages: tuple[tuple[int, int, int], ...] = ((48, 1, 2), (64, 1, 2)),
        norm: str = "none",
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = [conv(3, stem, stem_kernel, 2, norm=norm)]
        c = stem
        total = 2
        for ch, n, stride in stages:
            for i in range(n):
                layers.append(ResidualBlock(c, ch, stride if i == 0 else 1, norm=norm))
                c = ch
            total *= stride
        if total != 8:
            raise ValueError(f"Encoder: stages must give total stride 8, got {total}")
        layers.append(nn.Conv2d(c, out_dim, 1))
        self.net = nn.Sequential(*layers)
        self.out_dim = out_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class CorrBlock(nn.Module):
    """All-pairs correlation pyramid and gather-based window lookup.

    ``build(f1, f2)``: features ``(B, C, h, w)`` at 1/8 → ``corr (B, S, h·w)``
    with ``S = Σ_l h_l·w_l`` (levels concatenated, level l = target features
    average-pooled 2^l times, correlation scaled by 1/√C), plus a meta tensor
    ``(4, L)`` (rows: h_l, w_l, level offset in S, 1/2^l) built from the
    tensors, so nothing is frozen by tracing.

    ``lookup(corr, meta, x, y)``: target positions ``x, y (B, 1, h, w)`` at
    1/8 (pixels) → ``(B, L·(2r+1)², h, w)``, channel order (level, dy, dx),
    dy, dx ∈ [−r, r]. Value at level l = bilinear sample of level l's volume
    at ``(x/2^l + dx, y/2^l + dy)``, 0 outside — RAFT's
    ``grid_sample(align_corners=True)`` lookup, written as one gather.
    """

    def __init__(self, num_levels: int = 4, radius: int = 3) -> None:
        super().__init__()
        self.num_levels = num_levels
        self.radius = radius
        k1 = 2 * radius + 2
        self.register_buffer(
            "offsets", torch.arange(-radius, radius + 2, dtype=torch.float32).reshape(1, 1, k1, 1), persistent=False
        )
        # 0/1 expansion matrix: [row terms (l, i); column terms (l, j)] -> flat
        # window index (l, i, j). One small matmul builds all L·K1² gather
        # indices from 2·L·K1 terms (exact: integer sums far below 2^24), with
        # no broadcast over tiny inner dimensions (slow in onnxruntime).
        L = num_levels
        expand = torch.zeros(2 * L * k1, L * k1 * k1)
        for lvl in range(L):
            for i in range(k1):
                for j in range(k1):
                    col = (lvl * k1 + i) * k1 + j
                    expand[lvl * k1 + i, col] = 1.0
                    expand[L * k1 + lvl * k1 + j, col] = 1.0
        self.register_buffer("expand", expand, persistent=False)
        self.register_buffer(
            "level_scale", (0.5 ** torch.arange(num_levels, dtype=torch.float32)).reshape(1, num_levels, 1, 1),
            persistent=False,
        )

    @property
    def out_channels(self) -> int:
        return self.num_levels * (2 * self.radius + 1) ** 2

    def build(self, f1: Tensor, f2: Tensor) -> tuple[Tensor, Tensor]:
        b, c = f1.shape[0], f1.shape[1]
        # queries as (B, N, C) by an explicit permute: onnxruntime's MatMul with a
        # fused transposed operand (FusedMatMul transA) measured 1.4x slower
        q = f1.permute(0, 2, 3, 1).reshape(b, -1, c) * (1.0 / float(c) ** 0.5)  # (B, N, C)
        targets = []
        hs, ws = [], []
        t = f2
        for lvl in range(self.num_levels):
            if lvl > 0:
                t = F.avg_pool2d(t, 2, stride=2)
            hs.append(coords_y(t).amax(dim=-2).reshape(1) + 1.0)
            ws.append(coords_x(t).amax(dim=-1).reshape(1) + 1.0)
            targets.append(t.reshape(b, c, -1))
        # one matmul for all levels: (B, N, C) @ (B, C, S). Query-major layout:
        # every query's window lies in its own contiguous row, which makes the
        # lookup gather cache-friendly (7x faster than target-major in ORT)
        corr = torch.matmul(q, torch.cat(targets, dim=2))
        h_l = torch.cat(hs)
        w_l = torch.cat(ws)
        sizes = h_l * w_l
        off = torch.cumsum(sizes, 0) - sizes
        meta = torch.stack([h_l, w_l, off, self.level_scale.reshape(-1)], 0)  # (4, L)
        return corr, meta

    def lookup(self, corr: Tensor, meta: Tensor, x: Tensor, y: Tensor) -> Tensor:
        b = x.shape[0]
        h, w = x.shape[-2], x.shape[-1]
        L = self.num_levels
        k = 2 * self.radius + 1
        hl = meta[0].reshape(1, L, 1, 1)
        wl = meta[1].reshape(1, L, 1, 1)
        off = meta[2].reshape(1, L, 1, 1)
        # bilinear weights and validity masks in the query-last layout (B, L, K1, N)
        xl = x.reshape(b, 1, 1, -1) * self.level_scale  # (B, L, 1, N)
        yl = y.reshape(b, 1, 1, -1) * self.level_scale
        x0 = torch.floor(xl)
        y0 = torch.floor(yl)
        fx = xl - x0
        fy = yl - y0
        cx = x0 + self.offsets  # (B, L, K1, N) integer columns of the window
        cy = y0 + self.offsets
        mx = ((cx >= 0) & (cx <= wl - 1.0)).to(corr.dtype)
        my = ((cy >= 0) & (cy <= hl - 1.0)).to(corr.dtype)
        # flat indices into the query-major ``corr (B, N, S)``: row term
        # off_l + clamp(y)·w_l and column term clamp(x), expanded by one matmul
        cxc = torch.minimum(torch.clamp(cx, min=0.0), wl - 1.0)
        cyc = torch.minimum(torch.clamp(cy, min=0.0), hl - 1.0)
        # (+0.5 so that the float → int cast, which truncates, rounds)
        terms = torch.cat([cyc * wl + off, cxc + 0.5], dim=1).reshape(b, 2 * L * (k + 1), -1)  # (B, 2·L·K1, N)
        # (the reshape keeps onnxruntime from fusing the transpose into a slower FusedMatMul)
        terms_t = terms.transpose(1, 2).reshape(b, -1, 2 * L * (k + 1))  # (B, N, 2·L·K1)
        idx = torch.matmul(terms_t, self.expand).to(torch.int64)  # (B, N, L·K1²)
        n = idx.shape[1]
        g = torch.gather(corr, 2, idx)  # (B, N, L·K1²)
        g = g.transpose(1, 2).reshape(b, L, k + 1, k + 1, n)
        # separable bilinear weights; the validity masks are folded in
        wx0 = ((1.0 - fx) * mx[:, :, :-1]).unsqueeze(2)  # (B, L, 1, K, N)
        wx1 = (fx * mx[:, :, 1:]).unsqueeze(2)
        gx = g[:, :, :, :-1] * wx0 + g[:, :, :, 1:] * wx1  # (B, L, K1, K, N)
        wy0 = ((1.0 - fy) * my[:, :, :-1]).unsqueeze(3)  # (B, L, K, 1, N)
        wy1 = (fy * my[:, :, 1:]).unsqueeze(3)
        out = gx[:, :, :-1] * wy0 + gx[:, :, 1:] * wy1  # (B, L, K, K, N)
        return out.reshape(b, L * k * k, h, w)


class MotionEncoder(nn.Module):
    """Encodes correlation features and the current flow.

    ``(corr (B, Cc, h, w), flow (B, 2, h, w)) -> (B, out_dim, h, w)``; the last
    two output channels are the flow itself (as in RAFT).
    """

    def __init__(self, corr_channels: int, corr_dims=(64,), flow_dims=(32, 16), out_dim: int = 48) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = corr_channels
        for i, d in enumerate(corr_dims):
            layers.append(conv(c, d, 1 if i == 0 else 3))
            c = d
        self.convc = nn.Sequential(*layers)
        self.convf = nn.Sequential(conv(2, flow_dims[0], 7), conv(flow_dims[0], flow_dims[1], 3))
        self.conv = conv(c + flow_dims[1], out_dim - 2, 3)
        self.out_dim = out_dim

    def forward(self, corr: Tensor, flow: Tensor) -> Tensor:
        m = self.conv(torch.cat([self.convc(corr), self.convf(flow)], dim=1))
        return torch.cat([m, flow], dim=1)


class ConvGRU(nn.Module):
    """Convolutional GRU with the z/r gates in one convolution.

    ``forward(h (B, Ch, h, w), x (B, Cx, h, w), czr (B, 2Ch, h, w), cq (B, Ch, h, w))``:
    ``z, r = σ(conv_zr([h, x]) + czr)``, ``q = tanh(conv_q([r·h, x]) + cq)``,
    ``h' = (1 − z)·h + z·q``. ``czr, cq`` are the (iteration-constant) context
    contributions, computed once by :class:`UpdateBlock`.
    """

    def __init__(self, hidden_dim: int, input_dim: int, kernel: int = 3) -> None:
        super().__init__()
        p = kernel // 2
        self.hidden_dim = hidden_dim
        self.conv_zr = nn.Conv2d(hidden_dim + input_dim, 2 * hidden_dim, kernel, padding=p)
        self.conv_q = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel, padding=p)

    def forward(self, h: Tensor, x: Tensor, czr: Tensor, cq: Tensor) -> Tensor:
        zr = torch.sigmoid(self.conv_zr(torch.cat([h, x], dim=1)) + czr)
        z, r = zr[:, : self.hidden_dim], zr[:, self.hidden_dim :]
        q = torch.tanh(self.conv_q(torch.cat([r * h, x], dim=1)) + cq)
        return h + z * (q - h)


class UpdateBlock(nn.Module):
    """RAFT update operator: motion encoder → ConvGRU → flow head (→ mask head).

    ``context(ctx (B, Cc, h, w)) -> (czr, cq)`` once per image pair;
    ``forward(h, czr, cq, corr, flow) -> (h', delta_flow (B, 2, h, w), mask | None)``
    with ``mask (B, 9·64, h, w)`` when ``with_mask`` (convex upsampling).
    """

    def __init__(self, cfg: RAFTConfig, corr_channels: int, with_mask: bool) -> None:
        super().__init__()
        hd = cfg.hidden_dim
        self.encoder = MotionEncoder(corr_channels, cfg.motion_corr, cfg.motion_flow, cfg.motion_out)
        self.gru = ConvGRU(hd, cfg.motion_out, cfg.gru_kernel)
        self.context_conv = nn.Conv2d(cfg.context_dim, 3 * hd, 3, padding=1)
        self.flow_head = nn.Sequential(conv(hd, cfg.head_dim, 3), nn.Conv2d(cfg.head_dim, 2, 3, padding=1))
        self.mask_head = (
            nn.Sequential(conv(hd, cfg.mask_dim, 3), nn.Conv2d(cfg.mask_dim, 64 * 9, 1)) if with_mask else None
        )
        if self.mask_head is not None:
            # zero weights + bilinear logits: the untrained convex upsampler is bilinear ×8
            # (half-pixel centres), so adding it to a trained bilinear FlowCNN changes nothing yet
            last = self.mask_head[-1]
            nn.init.zeros_(last.weight)
            with torch.no_grad():
                last.bias.copy_(bilinear_mask_logits() / MASK_SCALE)
        self.hidden_dim = hd

    def context(self, ctx: Tensor) -> tuple[Tensor, Tensor]:
        c = self.context_conv(ctx)
        return c[:, : 2 * self.hidden_dim], c[:, 2 * self.hidden_dim :]

    def forward(self, h: Tensor, czr: Tensor, cq: Tensor, corr: Tensor, flow: Tensor):
        m = self.encoder(corr, flow)
        h = self.gru(h, m, czr, cq)
        delta = self.flow_head(h)
        mask = MASK_SCALE * self.mask_head(h) if self.mask_head is not None else None
        return h, delta, mask


#: RAFT scales the mask head's output by 0.25 (gentler gradients into the GRU state).
MASK_SCALE = 0.25


def bilinear_mask_logits(factor: int = 8) -> Tensor:
    """``(9·factor²,)`` convex-upsampling logits that reproduce bilinear interpolation.

    Laid out as :class:`ConvexUpsampler` reads them: neighbour ``(dy, dx)`` of the
    3×3 coarse window, then the fine row / column ``(i, j)`` inside the cell. Fine
    pixel ``i`` sits at coarse offset ``(i + 0.5) / factor − 0.5`` (half-pixel
    centres); its tent weights over the neighbours at −1, 0, +1 are the bilinear
    ones, and ``log`` of them (zero weights at ``log 1e-4``, so that every neighbour
    still gets a gradient) through the softmax gives them back to 1e-3.
    """
    pos = (torch.arange(factor, dtype=torch.float64) + 0.5) / factor - 0.5
    tent = (1.0 - (pos[None, :] - torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)[:, None]).abs()).clamp(min=0.0)
    w = tent[:, None, :, None] * tent[None, :, None, :]  # (dy, dx, i, j)
    return w.clamp(min=1e-4).log().reshape(-1).float()


class BilinearUpsampler(nn.Module):
    """``(flow (B, 2, h, w), mask ignored) -> (B, 2, 8h, 8w)``: bilinear ×8, values ×8 (RAFT's upflow8)."""

    needs_mask = False

    def forward(self, flow: Tensor, mask: Tensor | None = None) -> Tensor:
        return 8.0 * F.interpolate(flow, scale_factor=8.0, mode="bilinear", align_corners=True)


class ConvexUpsampler(nn.Module):
    """RAFT's convex upsampling: each fine pixel is a softmax-weighted mix of its 3×3 coarse neighbours.

    ``(flow (B, 2, h, w), mask (B, 9·64, h, w)) -> (B, 2, 8h, 8w)``, values ×8.
    The 3×3 neighbourhood is built by nine shifted slices (no ``unfold``) of the
    edge-replicated coarse flow (RAFT pads with zeros, which pulls border pixels
    towards zero flow unless the mask learns to avoid them).
    """

    needs_mask = True

    def forward(self, flow: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is None:
            raise ValueError("ConvexUpsampler needs the mask from the update block")
        b, _, h, w = flow.shape
        m = torch.softmax(mask.reshape(b, 1, 9, 8, 8, h, w), dim=2)
        fp = F.pad(8.0 * flow, (1, 1, 1, 1), mode="replicate")  # border pixels mix real neighbours only
        nb = []
        for dy in range(3):
            for dx in range(3):
                nb.append(_crop(fp, dy, dx))
        nbh = torch.stack(nb, dim=2).reshape(b, 2, 9, 1, 1, h, w)
        up = (m * nbh).sum(dim=2)  # (B, 2, 8, 8, h, w)
        return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, 8 * h, 8 * w)


def _crop(fp: Tensor, dy: int, dx: int) -> Tensor:
    """Slice of a 1-padded map shifted by (dy−1, dx−1), with static negative ends (no traced sizes)."""
    ye = dy - 2
    xe = dx - 2
    return fp[:, :, dy : (ye if ye != 0 else None), dx : (xe if xe != 0 else None)]


class FlowCNN(FlowNetBase):
    """RAFT-style FlowCNN; see the module docstring for the interface.

    Parts can be passed in (``fnet``, ``cnet``: :class:`Encoder`-like modules
    to 1/8; ``corr``: :class:`CorrBlock`-like with ``build`` / ``lookup`` /
    ``out_channels``; ``update``: :class:`UpdateBlock`-like; ``upsampler``:
    :class:`BilinearUpsampler` / :class:`ConvexUpsampler`-like); the missing
    ones are built from ``config``.
    """

    size_divisor = 8

    def __init__(
        self,
        config: RAFTConfig | None = None,
        *,
        fnet: nn.Module | None = None,
        cnet: nn.Module | None = None,
        corr: nn.Module | None = None,
        update: nn.Module | None = None,
        upsampler: nn.Module | None = None,
    ) -> None:
        super().__init__()
        cfg = config or RAFTConfig.small()
        self.config = cfg
        self.iters = int(cfg.iters)
        self.fnet = fnet or Encoder(cfg.feat_dim, cfg.enc_stem, cfg.enc_stem_kernel, cfg.enc_stages, cfg.fnet_norm)
        self.cnet = cnet or Encoder(
            cfg.hidden_dim + cfg.context_dim, cfg.enc_stem, cfg.enc_stem_kernel, cfg.enc_stages, cfg.cnet_norm
        )
        self.corr = corr or CorrBlock(cfg.corr_levels, cfg.corr_radius)
        if upsampler is None:
            if cfg.upsample == "bilinear":
                upsampler = BilinearUpsampler()
            elif cfg.upsample == "convex":
                upsampler = ConvexUpsampler()
            else:
                raise ValueError(f"unknown upsample {cfg.upsample!r}; expected 'bilinear' or 'convex'")
        self.upsampler = upsampler
        self.update = update or UpdateBlock(cfg, self.corr.out_channels, with_mask=upsampler.needs_mask)
        for name in ("build", "lookup"):
            if not hasattr(self.corr, name):
                raise TypeError(f"FlowCNN: corr block must have a {name}() method")
        self.hidden_dim = cfg.hidden_dim

    # ------------------------------------------------------------------ steps

    def _prepare(self, image1: Tensor, image2: Tensor):
        check_pair("FlowCNN", image1, image2)
        check_divisible("FlowCNN", image1, self.size_divisor)
        x = torch.cat([image1, image2], dim=0) * 2.0 - 1.0  # [0,1] -> [-1,1], inside the graph
        f1, f2 = torch.chunk(self.fnet(x), 2, dim=0)
        corr, meta = self.corr.build(f1, f2)
        c = self.cnet(image1 * 2.0 - 1.0)
        h = torch.tanh(c[:, : self.hidden_dim])
        ctx = torch.relu(c[:, self.hidden_dim :])
        czr, cq = self.update.context(ctx)
        gx = coords_x(f1)  # (1, 1, 1, w)
        gy = coords_y(f1)  # (1, 1, h, 1)
        flow = torch.zeros_like(f1[:, :2])
        return corr, meta, h, czr, cq, gx, gy, flow

    def _step(self, state, flow: Tensor, h: Tensor):
        corr, meta, czr, cq, gx, gy = state
        feats = self.corr.lookup(corr, meta, gx + flow[:, :1], gy + flow[:, 1:])
        h, delta, mask = self.update(h, czr, cq, feats, flow)
        return flow + delta, h, mask

    def forward_train(self, image1: Tensor, image2: Tensor, iters: int | None = None) -> list[Tensor]:
        """All ``iters`` predictions ``(B, 2, H, W)`` (full resolution, pixels), first to last."""
        n = self.iters if iters is None else int(iters)
        corr, meta, h, czr, cq, gx, gy, flow = self._prepare(image1, image2)
        state = (corr, meta, czr, cq, gx, gy)
        preds = []
        for _ in range(n):
            flow = flow.detach()
            flow, h, mask = self._step(state, flow, h)
            preds.append(self.upsampler(flow, mask))
        return preds

    def forward(self, image1: Tensor, image2: Tensor) -> Tensor:
        """Final flow ``(B, 2, H, W)`` after ``self.iters`` refinements (the export path)."""
        corr, meta, h, czr, cq, gx, gy, flow = self._prepare(image1, image2)
        state = (corr, meta, czr, cq, gx, gy)
        mask = None
        for _ in range(self.iters):
            flow, h, mask = self._step(state, flow, h)
        return self.upsampler(flow, mask)


"""Building blocks shared by effiscene's networks.

Everything here is written for a fast onnxruntime export on a CPU as well as
for training:

- convolutions are plain ``Conv2d`` + ``ReLU``/``LeakyReLU`` (fused by
  onnxruntime, friendly to static int8 quantisation);
- pixel-coordinate grids are built from the tensors themselves
  (``cumsum`` of ones), so no size is frozen into a traced graph;
- sampling is done by ``gather`` with hand-computed bilinear weights instead of
  ``grid_sample`` (onnxruntime's ``GridSample`` is several times slower);
- nothing does elementwise work on big tensors whose last dimension is 1.

Conventions: tensors ``(B, C, H, W)``; pixel centres at integer coordinates;
flow channel 0 = u (x, right), 1 = v (y, down), in pixels. Sampling outside
the image returns 0 (``grid_sample(..., padding_mode="zeros",
align_corners=True)`` semantics).

Public names: :func:`conv`, :class:`ResidualBlock`, :func:`make_norm`,
:func:`pad_to`, :func:`unpad`, :func:`check_divisible`, :func:`check_pair`,
:func:`coords_x`, :func:`coords_y`, :func:`coords_grid`,
:func:`bilinear_sample`, :func:`linear_sample_x`, :func:`shift_stack`,
:func:`local_correlation`, :func:`local_correlation_band`, :func:`correlation_1d`,
:func:`upsample_bilinear`, :func:`count_parameters`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "conv",
    "make_norm",
    "ResidualBlock",
    "pad_to",
    "unpad",
    "check_divisible",
    "check_pair",
    "coords_x",
    "coords_y",
    "coords_grid",
    "bilinear_sample",
    "linear_sample_x",
    "shift_stack",
    "local_correlation",
    "correlation_1d",
    "upsample_bilinear",
    "count_parameters",
    "FlowNetBase",
    "quantization_exclude",
    "correlation_1d_band",
    "local_correlation_band",
    "OUTSIDE",
    "stereo_both",
]


# --------------------------------------------------------------------------- blocks


def make_norm(kind: str, channels: int) -> nn.Module:
    """Normalisation layer by name: ``"none"`` (Identity), ``"batch"``, ``"instance"``.

    ``"batch"`` folds into the preceding convolution at export (no run-time
    cost in onnxruntime); ``"instance"`` stays a separate op.
    """
    if kind == "none":
        return nn.Identity()
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=False)
    raise ValueError(f"unknown norm {kind!r}; expected 'none', 'batch' or 'instance'")


def conv(
    c_in: int,
    c_out: int,
    k: int = 3,
    stride: int = 1,
    dilation: int = 1,
    act: str | None = "relu",
    norm: str = "none",
) -> nn.Sequential:
    """``Conv2d(k, stride, 'same' padding, dilation)`` [+ norm] [+ activation].

    ``act``: ``"relu"``, ``"leaky"`` (slope 0.1, PWC-Net's) or ``None``.
    Output size: ``ceil(H / stride) × ceil(W / stride)``.
    """
    pad = dilation * (k - 1) // 2
    layers: list[nn.Module] = [
        nn.Conv2d(c_in, c_out, k, stride=stride, padding=pad, dilation=dilation, bias=norm != "batch")
    ]
    if norm != "none":
        layers.append(make_norm(norm, c_out))
    if act == "relu":
        layers.append(nn.ReLU(inplace=True))
    elif act == "leaky":
        layers.append(nn.LeakyReLU(0.1, inplace=True))
    elif act is not None:
        raise ValueError(f"unknown activation {act!r}")
    return nn.Sequential(*layers)


class ResidualBlock(nn.Module):
    """Two 3×3 convolutions with a skip: ``relu(x' + conv(relu(conv(x))))``.

    ``x'`` is ``x`` or a 1×1 projection when the stride or width changes.
    ``(B, c_in, H, W) -> (B, c_out, ceil(H/stride), ceil(W/stride))``.
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1, norm: str = "none") -> None:
        super().__init__()
        self.conv1 = conv(c_in, c_out, 3, stride, norm=norm)
        self.conv2 = conv(c_out, c_out, 3, 1, act=None, norm=norm)
        self.skip: nn.Module
        if stride != 1 or c_in != c_out:
            self.skip = conv(c_in, c_out, 1, stride, act=None, norm=norm)
        else:
            self.skip = nn.Identity()
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.skip(x) + self.conv2(self.conv1(x)))


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (all, or only ``requires_grad`` ones)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


# --------------------------------------------------------------------------- shapes


def check_pair(name: str, a: Tensor, b: Tensor) -> None:
    """Raise ``ValueError`` unless ``a`` and ``b`` are equal-shaped ``(B, 3, H, W)`` images."""
    if a.dim() != 4 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected images (B, 3, H, W), got {tuple(a.shape)}")
    if a.shape != b.shape:
        raise ValueError(f"{name}: the two images differ in shape: {tuple(a.shape)} vs {tuple(b.shape)}")


def check_divisible(name: str, x: Tensor, divisor: int) -> None:
    """Raise ``ValueError`` naming the shape unless H and W of ``x`` divide by ``divisor``.

    Under ONNX tracing the check is skipped (shapes are symbolic there).
    """
    if torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
        return
    h, w = int(x.shape[-2]), int(x.shape[-1])
    if h % divisor or w % divisor:
        raise ValueError(
            f"{name}: input of shape {tuple(x.shape)} has H={h}, W={w}, which must be divisible "
            f"by {divisor}; pad with effiscene.nn.common.pad_to(x, {divisor}) and crop back with unpad()"
        )


def pad_to(x: Tensor, divisor: int, mode: str = "replicate") -> tuple[Tensor, tuple[int, int, int, int]]:
    """Pad ``x (B, C, H, W)`` so H and W are multiples of ``divisor``.

    The padding is split between the two sides (extra pixel at the right /
    bottom). Returns ``(x_padded, pad)`` with ``pad = (left, right, top,
    bottom)`` in pixels, the order ``F.pad`` uses; :func:`unpad` crops back.
    Flow and disparity are displacements, so padding on the left/top does not
    change their values, only where they sit.
    """
    if x.dim() != 4:
        raise ValueError(f"pad_to: expected (B, C, H, W), got {tuple(x.shape)}")
    if divisor < 1:
        raise ValueError(f"pad_to: divisor must be >= 1, got {divisor}")
    h, w = int(x.shape[-2]), int(x.shape[-1])
    ph = (-h) % divisor
    pw = (-w) % divisor
    pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)
    if ph == 0 and pw == 0:
        return x, pad
    return F.pad(x, pad, mode=mode), pad


def unpad(x: Tensor, pad: tuple[int, int, int, int]) -> Tensor:
    """Crop ``x (B, C, H + top + bottom, W + left + right)`` back by ``pad`` from :func:`pad_to`."""
    if x.dim() != 4:
        raise ValueError(f"unpad: expected (B, C, H, W), got {tuple(x.shape)}")
    left, right, top, bottom = pad
    h, w = int(x.shape[-2]), int(x.shape[-1])
    return x[:, :, top : h - bottom, left : w - right]


# --------------------------------------------------------------------------- coordinates


def coords_x(x: Tensor) -> Tensor:
    """Column index of every pixel, ``(1, 1, 1, W)`` float, from ``x (B, C, H, W)``.

    Built as ``cumsum(ones) - 1`` so the width stays symbolic in ONNX.
    """
    return torch.ones_like(x[:1, :1, :1, :]).cumsum(-1) - 1.0


def coords_y(x: Tensor) -> Tensor:
    """Row index of every pixel, ``(1, 1, H, 1)`` float, from ``x (B, C, H, W)``."""
    return torch.ones_like(x[:1, :1, :, :1]).cumsum(-2) - 1.0


def coords_grid(x: Tensor) -> Tensor:
    """Pixel coordinates ``(B, 2, H, W)`` (channel 0 = x, 1 = y) for ``x (B, C, H, W)``."""
    ones = torch.ones_like(x[:, :1])
    gx = ones.cumsum(-1) - 1.0
    gy = ones.cumsum(-2) - 1.0
    return torch.cat([gx, gy], dim=1)


# --------------------------------------------------------------------------- sampling


def bilinear_sample(img: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Sample ``img (B, C, H, W)`` at pixel positions ``x, y (B, 1, H', W')``.

    Bilinear, zeros outside (``grid_sample(..., align_corners=True,
    padding_mode="zeros")`` with ``2·x/(W−1) − 1``), implemented as one
    ``gather`` of the four corners on the flattened image — exact to float
    rounding and much faster than onnxruntime's ``GridSample``.
    Returns ``(B, C, H', W')``.
    """
    if img.dim() != 4 or x.dim() != 4 or x.shape[1] != 1 or x.shape != y.shape or x.shape[0] != img.shape[0]:
        raise ValueError(
            f"bilinear_sample: expected img (B, C, H, W) and x, y (B, 1, H', W'), got "
            f"{tuple(img.shape)}, {tuple(x.shape)}, {tuple(y.shape)}"
        )
    b, c = img.shape[0], img.shape[1]
    hf = coords_y(img).amax(dim=-2, keepdim=True) + 1.0  # (1,1,1,1) = H
    wf = coords_x(img).amax(dim=-1, keepdim=True) + 1.0  # (1,1,1,1) = W
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = x - x0
    fy = y - y0
    # corners in order (y0,x0), (y0,x1), (y1,x0), (y1,x1), stacked on dim 1
    xs = torch.cat([x0, x0 + 1.0, x0, x0 + 1.0], dim=1)
    ys = torch.cat([y0, y0, y0 + 1.0, y0 + 1.0], dim=1)
    wx = torch.cat([1.0 - fx, fx, 1.0 - fx, fx], dim=1)
    wy = torch.cat([1.0 - fy, 1.0 - fy, fy, fy], dim=1)
    inside = (xs >= 0) & (xs <= wf - 1.0) & (ys >= 0) & (ys <= hf - 1.0)
    w = wx * wy * inside.to(img.dtype)  # (B, 4, H', W')
    xc = torch.minimum(torch.clamp(xs, min=0.0), wf - 1.0)
    yc = torch.minimum(torch.clamp(ys, min=0.0), hf - 1.0)
    idx = (yc * wf + xc).to(torch.int64)  # (B, 4, H', W')
    flat = img.reshape(b, c, -1)
    gathered = torch.gather(flat, 2, idx.reshape(b, 1, -1).expand(b, c, -1))  # (B, C, 4·H'W')
    gathered = gathered.reshape(b, c, 4, -1)
    out = (gathered * w.reshape(b, 1, 4, -1)).sum(dim=2)
    return out.reshape(b, c, x.shape[-2], x.shape[-1])


def linear_sample_x(img: Tensor, x: Tensor) -> Tensor:
    """Sample ``img (B, C, H, W)`` at column positions ``x (B, 1, H, W)`` on each pixel's own row.

    1-D linear interpolation along x (stereo warping), zeros outside the
    image, one ``gather`` along the last axis. Returns ``(B, C, H, W)``.
    """
    if img.dim() != 4 or x.dim() != 4 or x.shape[1] != 1 or x.shape[-2:] != img.shape[-2:] or x.shape[0] != img.shape[0]:
        raise ValueError(
            f"linear_sample_x: expected img (B, C, H, W) and x (B, 1, H, W), got "
            f"{tuple(img.shape)}, {tuple(x.shape)}"
        )
    b, c = img.shape[0], img.shape[1]
    wf = coords_x(img).amax(dim=-1, keepdim=True) + 1.0
    x0 = torch.floor(x)
    fx = x - x0
    xs = torch.cat([x0, x0 + 1.0], dim=1)  # (B, 2, H, W)
    w = torch.cat([1.0 - fx, fx], dim=1) * ((xs >= 0) & (xs <= wf - 1.0)).to(img.dtype)
    xc = torch.minimum(torch.clamp(xs, min=0.0), wf - 1.0).to(torch.int64)
    # (B, 2, H, W) -> (B, 1, H, 2W): both corners side by side along the last axis
    idx = torch.cat([xc[:, :1], xc[:, 1:]], dim=3)
    g = torch.gather(img, 3, idx.expand(b, c, -1, -1))  # (B, C, H, 2W)
    w2 = torch.cat([w[:, :1], w[:, 1:]], dim=3)
    gw = g * w2
    return gw[..., : x.shape[-1]] + gw[..., x.shape[-1] :]


def shift_stack(x: Tensor, offsets_x: list[int], offset_y: int = 0, pad: int | None = None) -> Tensor:
    """Stack shifted copies of ``x (B, C, H, W)``: out[:, :, k, i, j] = x[:, :, i + dy, j + dx_k].

    Zeros outside. ``offsets_x`` are fixed Python ints (the graph is unrolled
    over them: slices only, no arithmetic). Returns ``(B, C, K, H, W)``.
    """
    m = pad if pad is not None else max(max(abs(o) for o in offsets_x), abs(offset_y))
    xp = F.pad(x, (m, m, m, m))
    y_lo = m + offset_y
    y_hi = -m + offset_y
    rows = xp[:, :, y_lo : (y_hi if y_hi != 0 else None), :]
    views = []
    for o in offsets_x:
        lo = m + o
        hi = -m + o
        views.append(rows[..., lo : (hi if hi != 0 else None)])
    return torch.stack(views, dim=2)


def local_correlation(f1: Tensor, f2: Tensor, radius: int) -> Tensor:
    """PWC-Net's local cost volume: ``mean_c f1[c, y, x] · f2[c, y + dy, x + dx]``.

    ``f1, f2 (B, C, H, W)`` → ``(B, (2r+1)², H, W)``, channel order (dy, dx),
    dy, dx ∈ [−r, r], zeros outside. ``f2`` is padded once; each row offset is
    one stacked view of ``2r+1`` column shifts and one multiply-reduce (no
    loop over the ``(2r+1)²`` displacements doing arithmetic).
    """
    if f1.dim() != 4 or f1.shape != f2.shape:
        raise ValueError(f"local_correlation: expected two equal (B, C, H, W), got {tuple(f1.shape)}, {tuple(f2.shape)}")
    r = int(radius)
    fp = F.pad(f2, (r, r, r, r))
    a = f1.unsqueeze(2) * (1.0 / f1.shape[1])
    out = []
    for dy in range(2 * r + 1):
        ye = dy - 2 * r
        rows = fp[:, :, dy : (ye if ye != 0 else None)]
        views = []
        for dx in range(2 * r + 1):
            xe = dx - 2 * r
            views.append(rows[..., dx : (xe if xe != 0 else None)])
        out.append((a * torch.stack(views, dim=2)).sum(dim=1))  # (B, 2r+1, H, W)
    return torch.cat(out, dim=1)


#: What :func:`local_correlation_band` scores a candidate outside the image with.
OUTSIDE = ("zeros", "mean")


def local_correlation_band(
    f1: Tensor, f2: Tensor, radius: int, channels_last: bool = False, outside: str = "zeros"
) -> Tensor:
    """:func:`local_correlation` (same numbers up to float rounding) by one MatMul per row offset.

    ``f1, f2 (B, C, H, W)`` → ``(B, (2r+1)², H, W)`` (``channels_last``:
    ``(B, H, W, (2r+1)²)``, the layout it is computed in), channel order (dy, dx),
    ``mean_c f1[c, y, x] · f2[c, y + dy, x + dx]``, zeros outside. ``f2`` is
    zero-padded by r on every side once; for each dy the products of image row
    y of ``f1`` with the padded row y + dy of ``f2``, ``A[x, c] = f1(y, x)·f2(y + dy,
    c − r)`` ``(B, H, W', L)`` with ``L = W + 2r``, are cut to the band ``c = x + dx + r``
    by a skew: ``f1``'s rows get ``2r + 1`` zero rows more (``W' = L + 1``), so
    that the flat ``A`` of ``L (L + 1)`` values viewed as ``(L, L + 1)`` holds
    ``A[x, x + j]`` at ``[x, j]``, and the first W rows and ``2r + 1`` columns
    are the band (``dx = j − r``). A MatMul, a Reshape and a small Slice per dy:
    no gather and no copy of a ``W × W`` product. It multiplies about W/(2r+1)
    times more pairs than stacked shifted views, yet runs faster in onnxruntime,
    where the stacked views' broadcast Mul and ReduceSum over a non-innermost
    axis are slow (figures in docs/HISTORY.md).

    ``outside="mean"`` scores each candidate outside the image with the mean score
    of the pixel's candidates inside it, instead of 0: "no evidence" rather than a
    score, so that a uniform pair gives the same scores at the border as anywhere
    (with zeros, the inside candidates outscore the outside ones there, and an
    expectation over the window leans inwards). Edge-padding ``f2`` would do that
    too, but scores a pixel that leaves the image as matching the border.
    """
    if f1.dim() != 4 or f1.shape != f2.shape:
        raise ValueError(f"local_correlation_band: expected two equal (B, C, H, W), got {tuple(f1.shape)}, {tuple(f2.shape)}")
    B, C, H, W = f1.shape
    r = int(radius)
    k = 2 * r + 1
    L = W + 2 * r
    if outside not in OUTSIDE:
        raise ValueError(f"local_correlation_band: outside must be one of {', '.join(OUTSIDE)}, got {outside!r}")
    a = F.pad(f1.permute(0, 2, 3, 1) * (1.0 / C), (0, 0, 0, k))  # (B, H, L + 1, C), zero rows after W
    fp = F.pad(f2, (r, r, r, r)).permute(0, 2, 1, 3)  # (B, H + 2r, C, L)
    out = []
    for dy in range(k):
        A = torch.matmul(a, fp[:, dy : dy + H])  # (B, H, L + 1, L)
        out.append(A.reshape(B, H, L, L + 1)[:, :, :W, :k])  # (B, H, W, 2r+1), dx = −r..r
    out = torch.cat(out, dim=3)
    if outside == "mean":
        inside = _window_inside(f1, r)  # (1, H, W, k²)
        mean = out.sum(dim=3, keepdim=True) / inside.sum(dim=3, keepdim=True)
        out = out + (1.0 - inside) * mean
    return out if channels_last else out.permute(0, 3, 1, 2)


def _window_inside(x: Tensor, r: int) -> Tensor:
    """1 where candidate (dy, dx) ∈ [−r, r]² of pixel (y, x) lies inside ``x``'s image, else 0:
    ``(1, H, W, (2r+1)²)``, channel order (dy, dx), built from the coordinates (symbolic in ONNX)."""
    k = 2 * r + 1
    d = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    ys = coords_y(x)[0, 0]  # (H, 1)
    xs = coords_x(x)[0, 0, 0].unsqueeze(-1)  # (W, 1)
    hi_y, hi_x = ys.amax(), xs.amax()
    iny = ((ys + d >= 0) & (ys + d <= hi_y)).to(x.dtype)  # (H, k)
    inx = ((xs + d >= 0) & (xs + d <= hi_x)).to(x.dtype)  # (W, k)
    inside = iny[:, None, :, None] * inx[None, :, None, :]  # (H, W, k, k)
    return inside.reshape(1, inside.shape[0], inside.shape[1], k * k)


def correlation_1d(fl: Tensor, fr: Tensor, disparities: list[int]) -> Tensor:
    """Horizontal (stereo) cost volume: ``mean_c fl[c, y, x] · fr[c, y, x − d]`` for each ``d``.

    ``fl, fr (B, C, H, W)`` → ``(B, len(disparities), H, W)``; zeros where
    ``x − d`` leaves the image. The shifted right maps are stacked views of one
    padded copy, then one multiply and one reduction over channels.
    """
    if fl.dim() != 4 or fl.shape != fr.shape:
        raise ValueError(f"correlation_1d: expected two equal (B, C, H, W), got {tuple(fl.shape)}, {tuple(fr.shape)}")
    m = max(abs(d) for d in disparities)
    fp = F.pad(fr, (m, m))
    views = []
    for d in disparities:
        lo = m - d
        hi = -m - d
        views.append(fp[..., lo : (hi if hi != 0 else None)])
    st = torch.stack(views, dim=2)  # (B, C, D, H, W)
    return (fl.unsqueeze(2) * st).sum(dim=1) * (1.0 / fl.shape[1])


def correlation_1d_band(fl: Tensor, fr: Tensor, max_disp: int, mean: bool = True) -> Tensor:
    """:func:`correlation_1d` over disparities ``0..max_disp−1``, by one batched matmul per image row.

    Same numbers (up to float rounding): ``out[:, d, y, x] = mean_c fl[c, y, x] · fr[c, y, x − d]``
    (``mean=False``: the sum over channels, e.g. the cosine of L2-normalised features),
    0 where ``x − d < 0``. All-pairs products of a row, ``A[x, x'] = fl(x)·fr(x')``
    (``(B, H, W, W)``), then the band ``A[x, x − d]`` is cut out by the skew trick (pad
    each row of A with ``max_disp`` zeros on the left and the flat row by W at the end:
    viewed as ``(W, W + max_disp + 1)``, column ``max_disp − d`` holds ``A[x, x − d]``) —
    pads, reshapes and a slice, no gather. The stacked-views version materialises a
    ``(B, C, D, H, W)`` tensor: 64 ms in onnxruntime for 32 disparities of 32 channels at
    64×208 against 11 ms for this one (2 threads, with a training run beside both; torch
    75 vs 16 ms), though it multiplies W/D times more pairs.
    """
    if fl.dim() != 4 or fl.shape != fr.shape:
        raise ValueError(f"correlation_1d_band: expected two equal (B, C, H, W), got {tuple(fl.shape)}, {tuple(fr.shape)}")
    B, C, H, W = fl.shape
    D = int(max_disp)
    A = torch.matmul(fl.permute(0, 2, 3, 1), fr.permute(0, 2, 1, 3))  # (B, H, W, W)
    P = F.pad(A, (D, 0))  # (B, H, W, W + D)
    P = F.pad(P.reshape(B, H, W * (W + D)), (0, W))  # (B, H, W·(W + D + 1))
    P = P.reshape(B, H, W, W + D + 1)[..., 1 : D + 1]  # column j holds d = D − j
    out = torch.flip(P, dims=[3]).permute(0, 3, 1, 2)
    return out * (1.0 / C) if mean else out


def stereo_both(net: nn.Module, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
    """``(disp_left, disp_right)`` of a stereo network ``net(left, right) -> (B, 1, H, W)``,
    in one batched pass: the right disparity by the horizontal-flip trick
    ``disp_r = flip(net(flip(right), flip(left)))`` (right pixel x matches left x + d)."""
    check_pair(type(net).__name__, left, right)
    b = left.shape[0]
    a = torch.cat([left, torch.flip(right, dims=[3])], dim=0)
    c = torch.cat([right, torch.flip(left, dims=[3])], dim=0)
    d = net(a, c)
    return d[:b], torch.flip(d[b:], dims=[3])


def upsample_bilinear(x: Tensor, factor: int, scale_values: bool = True) -> Tensor:
    """Bilinear upsampling by an integer ``factor`` (``align_corners=True``).

    With ``scale_values`` the values are multiplied by ``factor`` (flow and
    disparity are in pixels of the grid they live on).
    ``(B, C, H, W) -> (B, C, factor·H, factor·W)``.
    """
    up = F.interpolate(x, scale_factor=float(factor), mode="bilinear", align_corners=True)
    return up * float(factor) if scale_values else up


class FlowNetBase(nn.Module):
    """Interface every FlowCNN implements (RAFT-style and PWC-style).

    - ``size_divisor``: H and W of the inputs must be multiples of it.
    - ``forward(image1, image2) -> flow (B, 2, H, W)``: final flow from image1
      to image2 at full resolution, pixels; the ONNX export path.
    - ``forward_train(image1, image2, iters=None) -> list[Tensor]``: every
      prediction, each ``(B, 2, H, W)`` at full resolution, coarse / early
      first, for a sequence (or multi-scale) loss.

    Inputs are RGB float32 in [0, 1], ``(B, 3, H, W)``; normalisation is done
    inside the network.
    """

    size_divisor: int = 8

    def forward_train(self, image1: Tensor, image2: Tensor, iters: int | None = None) -> list[Tensor]:
        raise NotImplementedError

    def forward(self, image1: Tensor, image2: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


def quantization_exclude(model) -> list[str]:
    """Names of the nodes of an exported graph that must stay float32 under int8 quantisation.

    ``model``: an ``onnx.ModelProto`` of any effiscene network. Returns every
    node upstream of a gather's *index* input (``GatherElements`` / ``Gather``
    with a computed index) — the sampling coordinates: flow / disparity
    accumulation, pixel grids, scaling, ``Floor``, clamps, the lookup's index
    ``MatMul`` with its constant 0/1 matrix, ``Cast`` — stopping at (and not
    including) ``Conv`` nodes, whose outputs may be quantised. Quantising any
    of these turns an exact integer index into an 8-bit approximation, i.e. a
    wrong gather. Pass the list as ``quantize_static(..., nodes_to_exclude=...)``.
    """
    producer = {}
    for node in model.graph.node:
        for o in node.output:
            producer[o] = node
    init = {t.name for t in model.graph.initializer}
    seen: set[str] = set()
    out: list[str] = []
    stack = []
    for node in model.graph.node:
        if node.op_type in ("GatherElements", "Gather", "GatherND") and len(node.input) > 1:
            stack.append(node.input[1])
    while stack:
        name = stack.pop()
        if name in init or name in seen:
            continue
        seen.add(name)
        node = producer.get(name)
        if node is None or node.op_type == "Conv":
            continue
        if node.name not in out:
            out.append(node.name)
        stack.extend(node.input)
    return out

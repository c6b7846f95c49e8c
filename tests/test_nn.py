"""Networks of effiscene.nn: shapes, divisibility errors, gradients, exact building blocks."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from effiscene.nn import (
    BoundaryNet,
    DepthCNN,
    FlowCNN,
    PoseNet,
    PWCFlowCNN,
    RAFTConfig,
    RfMLayer,
    build_depth_net,
    build_flow_net,
    count_parameters,
    pad_to,
    pose_vec_to_mat,
    unpad,
)
from effiscene.nn.common import (
    bilinear_sample,
    coords_grid,
    correlation_1d,
    linear_sample_x,
    local_correlation,
)
from effiscene.nn.flow_fast import FastFlowCNN, FastFlowConfig, SepBlock
from effiscene.nn.flow_raft import CorrBlock

torch.manual_seed(0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# two sizes, H != W, divisible by 64 (the largest divisor used)
SIZES = [(64, 128), (128, 64)]


def tiny_raft(**kw) -> FlowCNN:
    cfg = RAFTConfig.small(
        enc_stem=8, enc_stages=((12, 1, 2), (16, 1, 2)), feat_dim=16, hidden_dim=16, context_dim=8,
        motion_corr=(16,), motion_flow=(8, 8), motion_out=16, head_dim=16, iters=3, **kw
    )
    return FlowCNN(cfg)


def imgs(b, h, w):
    return torch.rand(b, 3, h, w), torch.rand(b, 3, h, w)


# ------------------------------------------------------------------ building blocks


def test_pad_to_unpad_round_trip_and_sizes():
    x = torch.arange(2 * 3 * 37 * 50, dtype=torch.float32).reshape(2, 3, 37, 50)
    y, pad = pad_to(x, 8)
    assert y.shape == (2, 3, 40, 56)
    assert pad == (3, 3, 1, 2)
    assert torch.equal(unpad(y, pad), x)
    z, pad0 = pad_to(torch.zeros(1, 1, 16, 24), 8)
    assert pad0 == (0, 0, 0, 0) and z.shape == (1, 1, 16, 24)
    with pytest.raises(ValueError, match=r"\(3, 37, 50\)"):
        pad_to(x[0], 8)


def test_coords_grid_convention():
    g = coords_grid(torch.zeros(2, 5, 3, 4))
    assert g.shape == (2, 2, 3, 4)
    assert g[0, 0, 2, 3] == 3 and g[0, 1, 2, 3] == 2  # channel 0 = x (column), 1 = y (row)


def test_bilinear_sample_matches_grid_sample_align_corners():
    img = torch.randn(2, 3, 7, 11)
    x = torch.rand(2, 1, 5, 6) * 14 - 2  # some samples outside
    y = torch.rand(2, 1, 5, 6) * 10 - 2
    grid = torch.stack([2 * x[:, 0] / 10 - 1, 2 * y[:, 0] / 6 - 1], -1)
    ref = F.grid_sample(img, grid, align_corners=True, padding_mode="zeros")
    torch.testing.assert_close(bilinear_sample(img, x, y), ref, atol=1e-5, rtol=0)
    # exact at an integer position, on an asymmetric image: pins the x/y order
    out = bilinear_sample(img[:1], torch.full((1, 1, 1, 1), 9.0), torch.full((1, 1, 1, 1), 2.0))
    torch.testing.assert_close(out[0, :, 0, 0], img[0, :, 2, 9])


def test_linear_sample_x_is_1d_interpolation():
    img = torch.randn(1, 2, 4, 9)
    x = torch.full((1, 1, 4, 9), 2.25)
    out = linear_sample_x(img, x)
    torch.testing.assert_close(out, (0.75 * img[..., 2] + 0.25 * img[..., 3]).unsqueeze(-1).expand(-1, -1, -1, 9))
    assert torch.all(linear_sample_x(img, torch.full((1, 1, 4, 9), -1.5)) == 0)


def test_local_and_1d_correlation_by_hand():
    f1 = torch.randn(2, 5, 6, 9)
    f2 = torch.randn(2, 5, 6, 9)
    c = local_correlation(f1, f2, 2)
    assert c.shape == (2, 25, 6, 9)
    # channel (dy=+1, dx=-2) -> index (1+2)*5 + (-2+2) = 15; at pixel (y=3, x=4): f2[y+1, x-2]
    assert math.isclose(c[1, 15, 3, 4].item(), (f1[1, :, 3, 4] * f2[1, :, 4, 2]).mean().item(), rel_tol=1e-5)
    assert c[0, 0, 0, 0] == 0  # (dy, dx) = (-2, -2) at the corner is outside
    d = correlation_1d(f1, f2, [0, 3])
    assert math.isclose(d[0, 1, 2, 5].item(), (f1[0, :, 2, 5] * f2[0, :, 2, 2]).mean().item(), rel_tol=1e-5)
    assert d[0, 1, 2, 1] == 0


def test_corr_lookup_equals_raft_grid_sample_lookup():
    """The gather lookup reproduces RAFT's pooled-volume + grid_sample lookup exactly."""
    r, levels = 3, 3
    cb = CorrBlock(levels, r)
    f1, f2 = torch.randn(2, 8, 12, 20), torch.randn(2, 8, 12, 20)
    corr, meta = cb.build(f1, f2)
    B, C, H, W = f1.shape
    flow = torch.randn(B, 2, H, W) * 5
    x = torch.arange(W, dtype=torch.float32).view(1, 1, 1, W) + flow[:, :1]
    y = torch.arange(H, dtype=torch.float32).view(1, 1, H, 1) + flow[:, 1:]
    out = cb.lookup(corr, meta, x, y)
    vol = torch.einsum("bchw,bcuv->bhwuv", f1, f2).reshape(B * H * W, 1, H, W) / C**0.5
    d = torch.arange(-r, r + 1, dtype=torch.float32)
    ref = []
    for lvl in range(levels):
        vol = vol if lvl == 0 else F.avg_pool2d(vol, 2, 2)
        hl, wl = vol.shape[-2:]
        cx = (x.reshape(-1, 1, 1) / 2**lvl + d.view(1, 1, -1)).expand(-1, 2 * r + 1, -1)
        cy = (y.reshape(-1, 1, 1) / 2**lvl + d.view(1, -1, 1)).expand(-1, -1, 2 * r + 1)
        grid = torch.stack([2 * cx / (wl - 1) - 1, 2 * cy / (hl - 1) - 1], -1)
        s = F.grid_sample(vol, grid, align_corners=True)
        ref.append(s.reshape(B, H, W, -1).permute(0, 3, 1, 2))
    torch.testing.assert_close(out, torch.cat(ref, 1), atol=1e-4, rtol=0)


# ------------------------------------------------------------------ shapes and errors


@pytest.mark.parametrize("make", [tiny_raft, lambda: build_flow_net("pwc", "small")], ids=["raft", "pwc"])
def test_flow_shapes_two_sizes(make):
    net = make().eval()
    for h, w in SIZES:
        a, b = imgs(2, h, w)
        with torch.no_grad():
            assert net(a, b).shape == (2, 2, h, w)
            seq = net.forward_train(a, b)
        assert len(seq) >= 2 and all(s.shape == (2, 2, h, w) for s in seq)


def test_raft_iteration_count_and_forward_is_last_train_prediction():
    net = tiny_raft().eval()
    a, b = imgs(1, 64, 96)
    with torch.no_grad():
        seq = net.forward_train(a, b)
        assert len(seq) == net.iters == 3
        assert len(net.forward_train(a, b, iters=5)) == 5
        torch.testing.assert_close(net(a, b), seq[-1])


def test_raft_full_preset_convex_upsampling_shapes():
    net = FlowCNN(RAFTConfig.full(iters=2, feat_dim=32, hidden_dim=32, context_dim=16)).eval()
    with torch.no_grad():
        assert net(*imgs(1, 64, 96)).shape == (1, 2, 64, 96)


def test_depth_shapes_positive_and_flip_trick():
    net = DepthCNN().eval()
    for h, w in SIZES:
        left, right = imgs(2, h, w)
        with torch.no_grad():
            d = net(left, right)
            dl, dr = net.forward_both(left, right)
            seq = net.forward_train(left, right)
        assert d.shape == (2, 1, h, w) and torch.all(d > 0)
        torch.testing.assert_close(dl, d, atol=1e-5, rtol=1e-5)
        ref_r = torch.flip(net(torch.flip(right, [3]), torch.flip(left, [3])), [3])
        torch.testing.assert_close(dr, ref_r, atol=1e-5, rtol=1e-5)
        assert all(s.shape == (2, 1, h, w) for s in seq)


def test_posenet_shapes_and_near_identity():
    net = PoseNet().eval()
    for h, w in [(64, 160), (96, 128)]:
        a, b = imgs(2, h, w)
        with torch.no_grad():
            p = net(a, b)
            T = net.forward_matrix(a, b)
        assert p.shape == (2, 6) and T.shape == (2, 4, 4)
    z = torch.full((1, 3, 64, 160), 0.45)
    with torch.no_grad():
        T = net.forward_matrix(z, z)[0]
    assert torch.allclose(T, torch.eye(4), atol=1e-3)


def test_posenet_output_prior_sets_the_untrained_pose_and_is_saved():
    centre = torch.tensor([0.001, -0.002, 0.0003, -0.01, 0.02, -1.0])
    spread = torch.tensor([0.015, 0.02, 0.01, 0.09, 0.025, 0.28])
    net = PoseNet()
    assert not net.has_prior()
    net.set_output_prior(centre, spread)
    assert net.has_prior()
    net.eval()
    a, b = imgs(3, 64, 160)
    with torch.no_grad():
        p = net(a, b)
    assert torch.all((p - centre).abs() < 0.1 * spread)  # untrained: the centre, to a tenth of the spread
    twin = PoseNet()
    twin.load_state_dict(net.state_dict())
    assert twin.has_prior()
    with torch.no_grad():
        torch.testing.assert_close(twin.eval()(a, b), p)
    with pytest.raises(ValueError, match="positive spread"):
        net.set_output_prior(centre, torch.zeros(6))


def test_posenet_archs_are_the_configs_choices():
    from effiscene.nn.posenet import ARCHS
    from effiscene.train.config import model_choices

    assert model_choices("pose_arch") == ARCHS
    with pytest.raises(ValueError, match="arch must be one of"):
        PoseNet("mlp")


@pytest.mark.parametrize(
    "net, div",
    [(tiny_raft(), 8), (build_flow_net("pwc", "small"), 64), (DepthCNN(), 32)],
    ids=["raft", "pwc", "depth"],
)
def test_forward_rejects_non_divisible(net, div):
    assert net.size_divisor == div
    h, w = 2 * div, 2 * div + 4
    a, b = imgs(1, h, w)
    with pytest.raises(ValueError, match=rf"\(1, 3, {h}, {w}\)"):
        net(a, b)
    with pytest.raises(ValueError, match="differ in shape"):
        net(a, b[..., :-4])


# ------------------------------------------------------------------ gradients


def _assert_all_grads(net):
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, f"no gradient for {missing}"
    zero = [n for n, p in net.named_parameters() if p.grad.abs().sum() == 0]
    assert not zero, f"all-zero gradient for {zero}"


def test_gradients_reach_every_parameter_raft_and_pwc():
    for net in (tiny_raft(), build_flow_net("pwc", "small", pyramid=(8, 8, 8, 8, 8, 8), estimator=(8,), context=(8,), context_dilations=(2,))):
        a, b = imgs(1, 64, 128)
        loss = sum(((p - 1.0) ** 2).mean() for p in net.forward_train(a, b))
        loss.backward()
        _assert_all_grads(net)


def test_gradients_reach_every_parameter_depth_pose_rfm():
    dnet = build_depth_net("small", pyramid=(8, 8, 8, 8, 8), estimator=(8,), context=(8,), context_dilations=(2,))
    left, right = imgs(1, 64, 128)
    dl, dr = dnet.forward_both(left, right)
    (dl.mean() + (dr - 3.0).abs().mean() + sum(d.mean() for d in dnet.forward_train(left, right))).backward()
    _assert_all_grads(dnet)

    pnet = PoseNet()
    T = pnet.forward_matrix(*imgs(2, 64, 96))
    ((T[:, :3, :] - torch.eye(4)[:3] - 0.1) ** 2).sum().backward()
    _assert_all_grads(pnet)

    rfm = RfMLayer(alpha=10.0)
    fo = torch.randn(2, 2, 24, 40) * 3
    fr = torch.randn(2, 2, 24, 40)
    M, g, C = rfm(fo, fr, torch.ones(2, 1, 24, 40))
    assert M.shape == C.shape == (2, 1, 24, 40) and g.shape == (2, 1)
    assert torch.all((M >= 0) & (M <= 1))
    M.mean().backward()
    _assert_all_grads(rfm)


# ------------------------------------------------------------------ RfM, pose maths


def test_boundary_net_has_3265_parameters():
    assert count_parameters(BoundaryNet()) == 3265
    assert count_parameters(RfMLayer()) == 3265
    assert isinstance(RfMLayer().boundary, torch.nn.Sequential)
    with pytest.raises(ValueError, match=r"\(2, 99\)"):
        BoundaryNet()(torch.zeros(2, 99))


def test_rfm_layer_matches_formula_and_alpha():
    rfm = RfMLayer(alpha=7.0)
    fo = torch.zeros(1, 2, 8, 12)
    fr = torch.zeros(1, 2, 8, 12)
    fo[:, 0, 2:5, 3:7] = 10.0  # a moving block
    with torch.no_grad():
        M, g, C = rfm(fo, fr)
        expect = 1.0 - torch.sigmoid(7.0 * (C - g.view(1, 1, 1, 1)))
    torch.testing.assert_close(M, expect)
    # C = r / (r + s): median residual 0 (12 of 96 pixels move), so s = floor 0.5 px.
    assert C[0, 0, 3, 4].item() == pytest.approx(10.0 / 10.5) and C[0, 0, 0, 0] == 0.0


def test_pose_vec_to_mat_is_rotation_and_rodrigues():
    torch.manual_seed(1)
    p = torch.randn(5, 6, dtype=torch.float64)
    p[0, :3] = 0.0  # exact zero rotation
    T = pose_vec_to_mat(p)
    R = T[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(5, dtype=torch.float64))
    torch.testing.assert_close(T[:, :3, 3], p[:, 3:])
    torch.testing.assert_close(T[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(5, 4))
    torch.testing.assert_close(R[0], eye[0])
    # rotation by +90° about z maps x to y (right-handed, x right, y down)
    Tz = pose_vec_to_mat(torch.tensor([[0, 0, math.pi / 2, 0, 0, 0]], dtype=torch.float64))
    torch.testing.assert_close(Tz[0, :3, :3] @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                               torch.tensor([0, 1.0, 0], dtype=torch.float64), atol=1e-12, rtol=0)
    # matrix exponential of the skew matrix
    w = p[1, :3]
    K = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=torch.float64)
    torch.testing.assert_close(R[1], torch.linalg.matrix_exp(K))
    # smooth gradient at zero rotation
    z = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: pose_vec_to_mat(v + 0.0), (z,))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        pose_vec_to_mat(torch.zeros(2, 3))


def test_presets_parameter_counts():
    """Parameter counts of the presets (recorded in the report / model metadata)."""
    small = count_parameters(build_flow_net("raft", "small"))
    full = count_parameters(build_flow_net("raft", "full"))
    assert 3e5 < small < 1e6 < 4e6 < full < 7e6
    assert build_flow_net("raft", "small").iters == 8 and build_flow_net("raft", "full").iters == 12
    assert isinstance(build_flow_net("pwc", "small"), PWCFlowCNN)
    with pytest.raises(ValueError, match="kind"):
        build_flow_net("lstm")


def test_convex_upsampler_starts_as_bilinear_and_learns_away_from_it():
    """bilinear_mask_logits make ConvexUpsampler equal bilinear ×8 (half-pixel centres, edges replicated)."""
    import torch.nn.functional as F

    from effiscene.nn.flow_raft import ConvexUpsampler, bilinear_mask_logits

    torch.manual_seed(0)
    flow = torch.randn(2, 2, 5, 7)
    logits = bilinear_mask_logits().reshape(1, -1, 1, 1).expand(2, -1, 5, 7)
    up = ConvexUpsampler()(flow, logits)
    ref = 8.0 * F.interpolate(flow, scale_factor=8.0, mode="bilinear", align_corners=False)
    assert up.shape == (2, 2, 40, 56)
    torch.testing.assert_close(up, ref, atol=2e-2, rtol=0)  # zero weights floored at 1e-4
    # a fresh small-preset FlowCNN with the convex head gives what bilinear-×8-half-pixel would
    net = FlowCNN(RAFTConfig.small(iters=2, upsample="convex", mask_dim=16)).eval()
    assert net.update.mask_head[0][0].out_channels == 16
    a, b = imgs(1, 64, 96)
    with torch.no_grad():
        corr, meta, h, czr, cq, gx, gy, f0 = net._prepare(a, b)
        f, h, m = net._step((corr, meta, czr, cq, gx, gy), f0, h)
        f, h, m = net._step((corr, meta, czr, cq, gx, gy), f, h)
        ref_net = 8.0 * F.interpolate(f, scale_factor=8.0, mode="bilinear", align_corners=False)
        torch.testing.assert_close(net(a, b), ref_net, atol=1e-3, rtol=0)
    # another mask gives another upsampling (the weights are the mask's, not fixed)
    other = ConvexUpsampler()(flow, logits + 3.0 * torch.randn(2, 576, 5, 7))
    assert (other - ref).abs().max() > 0.5


# ------------------------------------------------------------------ FastFlowCNN (issue 13)


def tiny_fast(**kw):
    from effiscene.nn.flow_fast import FastFlowCNN, FastFlowConfig

    cfg = FastFlowConfig.small(**{
        "enc_channels": (8, 8, 16, 16), "feat_dim": 8, "match_dim": 16, "hidden_dim": 8, "context_dim": 8,
        "refine_dim": 16, "mask_dim": 8, "iters": 2, **kw,
    })
    return FastFlowCNN(cfg)


def test_local_correlation_band_equals_stacked_views():
    """The MatMul-per-row-offset correlation gives local_correlation's numbers, both layouts."""
    from effiscene.nn.common import local_correlation_band

    torch.manual_seed(1)
    # the last two: a window wider than the image (every dx but one falls outside), and one column
    for r, (h, w) in ((1, (5, 7)), (2, (6, 9)), (4, (4, 13)), (3, (2, 3)), (2, (3, 1))):
        f1, f2 = torch.randn(2, 6, h, w), torch.randn(2, 6, h, w)
        ref = local_correlation(f1, f2, r)
        torch.testing.assert_close(local_correlation_band(f1, f2, r), ref, atol=1e-5, rtol=0)
        torch.testing.assert_close(
            local_correlation_band(f1, f2, r, channels_last=True), ref.permute(0, 2, 3, 1), atol=1e-5, rtol=0
        )


def test_local_correlation_band_outside_mean_scores_no_evidence():
    """outside="mean": a candidate outside the image scores the mean of the pixel's inside ones
    (by hand, pixel by pixel), the inside scores are unchanged, and a uniform pair scores the
    same everywhere, corners included (with zeros it does not)."""
    from effiscene.nn.common import local_correlation_band

    torch.manual_seed(2)
    for r, (h, w) in ((1, (5, 7)), (2, (6, 9)), (3, (4, 5))):
        k = 2 * r + 1
        f1, f2 = torch.randn(1, 4, h, w), torch.randn(1, 4, h, w)
        zeros = local_correlation_band(f1, f2, r, channels_last=True)
        out = local_correlation_band(f1, f2, r, channels_last=True, outside="mean")
        ref = zeros.clone()
        for y in range(h):
            for x in range(w):
                inside = [(dy + r) * k + dx + r for dy in range(-r, r + 1) for dx in range(-r, r + 1)
                          if 0 <= y + dy < h and 0 <= x + dx < w]
                outside = [j for j in range(k * k) if j not in inside]
                ref[0, y, x, outside] = zeros[0, y, x, inside].mean()
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
        torch.testing.assert_close(local_correlation_band(f1, f2, r, outside="mean"), ref.permute(0, 3, 1, 2))
        flat = torch.full((1, 4, h, w), 0.7)
        assert float(local_correlation_band(flat, flat, r, outside="mean").std()) < 1e-6
        assert float(local_correlation_band(flat, flat, r).std()) > 0.1
    with pytest.raises(ValueError, match="outside"):
        local_correlation_band(f1, f2, 1, outside="edge")


@pytest.mark.parametrize("hw", [(64, 96), (48, 160)])
def test_fast_flow_edge_pad_gives_one_vector_on_a_uniform_pair(hw):
    """pad="edge": a flat pair yields the same flow at every pixel (what L_z can then make zero);
    the same weights with zero padding do not (the border shows through), nor does a textured pair."""
    from dataclasses import replace

    torch.manual_seed(5)
    cfg = FastFlowConfig.small(match_prior=0.3, iters=3, pad="edge")
    net = FastFlowCNN(cfg).eval()  # untrained: a uniform flow of about 0.2 px on the flat pair
    # (the warp reads zeros outside, so a uniform flow of pixels would show at the border: by design)
    zeros = FastFlowCNN(replace(cfg, pad="zeros")).eval()
    zeros.load_state_dict(net.state_dict())  # the same weights: the padding is not a parameter
    flat = torch.full((1, 3, *hw), 0.4)
    with torch.no_grad():
        rep = net(flat, flat.clone())
        zer = zeros(flat, flat.clone())
        tex = net(*_pair_textured(hw))
    spread = lambda f: float((f - f.mean(dim=(2, 3), keepdim=True)).abs().max())
    assert spread(rep) < 1e-4 and spread(zer) > 1e-2 and spread(tex) > 1e-3
    padded = [m.padding_mode for m in net.modules() if isinstance(m, torch.nn.Conv2d) and max(m.padding) > 0]
    assert padded and set(padded) == {"replicate"}  # the stem's and the strided convolutions
    blocks = [(m, z) for m, z in zip(net.modules(), zeros.modules(), strict=True) if isinstance(m, SepBlock)]
    assert blocks and all(m.edge_pad == 3 and z.edge_pad == 0 for m, z in blocks)
    with pytest.raises(ValueError, match="pad"):
        FastFlowCNN(FastFlowConfig.small(pad="reflect"))


def test_sep_block_edge_pad_equals_edge_padding_each_depthwise_conv():
    """pad_edges(): one Pad of both axes before the 1×k and k×1 convolutions gives what
    edge-padding each of them does (the rows the first adds are copies of its border rows)."""
    import copy

    torch.manual_seed(6)
    block = SepBlock(8, 5, norm="batch").eval()
    with torch.no_grad():
        block.pw[1].running_mean.normal_()
    each = copy.deepcopy(block)
    for m in each.dw:
        m.padding_mode = "replicate"
    once = copy.deepcopy(block)
    once.pad_edges()
    x = torch.randn(2, 8, 7, 12)
    with torch.no_grad():
        ref, out, zero = each(x), once(x), block(x)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
    assert out.shape == x.shape and not torch.allclose(zero, ref, atol=1e-3)


def _pair_textured(hw):
    g = torch.Generator().manual_seed(8)
    a = torch.rand(1, 3, *hw, generator=g)
    return a, torch.roll(a, shifts=(1, 2), dims=(2, 3))


@pytest.mark.parametrize("mode", ["local", "global"])
def test_fast_matcher_recovers_an_integer_shift_and_local_starts_at_zero(mode):
    """Distinctive features shifted by (dx, dy) = (2, -1): the expected displacement is the shift."""
    from effiscene.nn.flow_fast import Matcher

    torch.manual_seed(2)
    m = Matcher(mode, radius=3)
    f2 = torch.randn(1, 32, 12, 20)
    f2 = 24.0 * f2 / f2.norm(dim=1, keepdim=True)  # equal norms: the true match scores highest
    f1 = torch.roll(f2, shifts=(1, -2), dims=(2, 3))  # f1(x, y) = f2(x + 2, y - 1)
    flow = m(f1, f2)
    assert flow.shape == (1, 2, 12, 20)
    inner = flow[:, :, 2:-2, 3:-3]  # away from the wrap-around of roll
    torch.testing.assert_close(inner[:, 0], torch.full_like(inner[:, 0], 2.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(inner[:, 1], torch.full_like(inner[:, 1], -1.0), atol=1e-3, rtol=0)
    if mode == "local":  # uniform candidates (an untrained net): zero flow, RAFT's start
        flat = Matcher("local", radius=3)(torch.zeros(1, 8, 12, 20), torch.zeros(1, 8, 12, 20))
        assert flat[:, :, 3:-3, 3:-3].abs().max() < 1e-6


@pytest.mark.parametrize("kw", [{}, {"match": "global", "upsample": "convex"}], ids=["local_bilinear", "global_convex"])
def test_fast_flow_shapes_iterations_and_divisor(kw):
    net = tiny_fast(**kw).eval()
    assert net.size_divisor == 16 and net.iters == 2
    for h, w in SIZES:
        a, b = imgs(2, h, w)
        with torch.no_grad():
            preds = net.forward_train(a, b)
            assert len(preds) == net.iters + 1 and all(p.shape == (2, 2, h, w) for p in preds)
            torch.testing.assert_close(net(a, b), preds[-1])  # forward = the last train prediction
            assert len(net.forward_train(a, b, iters=4)) == 5
    a, b = imgs(1, 32, 40)
    with pytest.raises(ValueError, match=r"\(1, 3, 32, 40\)"):
        net(a, b)


def test_fast_flow_gradients_reach_every_parameter():
    for net in (tiny_fast(iters=1), tiny_fast(match="global", upsample="convex", iters=2)):
        if net.update.mask_head is not None:  # its zero-initialised last layer blocks the gradient at step 0
            with torch.no_grad():
                net.update.mask_head[-1].weight.normal_(0.0, 0.01)
        a, b = imgs(1, 64, 128)
        loss = sum(((p - 1.0) ** 2).mean() for p in net.forward_train(a, b))
        loss.backward()
        _assert_all_grads(net)


def test_fast_flow_presets_and_factory():
    """The small preset is ~5x smaller than RAFT-small; both presets build by name."""
    from effiscene.nn import FastFlowCNN

    small, full = build_flow_net("fast", "small"), build_flow_net("fast", "full", iters=2)
    assert isinstance(small, FastFlowCNN) and small.iters == 3 and full.iters == 2
    assert 8e4 < count_parameters(small) < 2e5 < count_parameters(full) < 1e6
    assert count_parameters(small) * 4 < count_parameters(build_flow_net("raft", "small"))
    assert full.config.upsample == "convex" and full.update.mask_head is not None
    with pytest.raises(ValueError, match="match"):
        build_flow_net("fast", "small", match="dense")
    # wide: the encoder widened, the refinement block exactly the small preset's
    wide = build_flow_net("fast", "wide")
    assert count_parameters(small) < count_parameters(wide) < count_parameters(full)
    assert wide.config.enc_channels[-1] > small.config.enc_channels[-1] and wide.config.preset == "wide"
    assert [p.shape for p in wide.update.parameters()] == [p.shape for p in small.update.parameters()]
    with pytest.raises(ValueError, match="preset"):
        build_flow_net("raft", "wide")


def test_wide_preset_is_the_fast_flowcnns_only():
    from effiscene.errors import InputError
    from effiscene.train.config import ModelConfig

    ModelConfig(flow_kind="fast", flow_preset="wide").check()
    with pytest.raises(InputError, match="flow_preset.*raft preset 'wide'"):
        ModelConfig(flow_kind="raft", flow_preset="wide").check()


def test_fast_matcher_prior_answers_zero_where_the_correlation_cannot_tell():
    """Identical uniform-content features whose norm grows down the rows (as a zero-padded encoder's
    do with the distance to the border): the dot-product match drifts towards the larger norms, the
    zero-motion prior keeps it at rest; a distinctive shift of 2 cells is still found with it."""
    from effiscene.nn.flow_fast import Matcher

    direction = torch.randn(1, 16, 1, 1)
    direction = direction / direction.norm()
    rows = torch.linspace(2.0, 6.0, 12).view(1, 1, 12, 1)
    f = (direction * rows).expand(1, 16, 12, 20).contiguous()  # the same vector, norm 2 .. 6 by row
    plain, prior = Matcher("local", radius=3), Matcher("local", radius=3, prior=1.0)
    inner = (slice(None), slice(None), slice(3, -3), slice(3, -3))
    drift = plain(f, f)[inner].abs().max()
    assert plain(f, f)[inner][:, 1].mean() > 1.0  # downwards (cells), towards the larger norms
    assert prior(f, f)[inner].abs().max() < 0.15 * drift  # the stronger the prior, the smaller
    assert Matcher("local", radius=3, prior=3.0)(f, f)[inner].abs().max() < 0.05
    torch.manual_seed(3)
    f2 = torch.randn(1, 32, 12, 20)
    f2 = 24.0 * f2 / f2.norm(dim=1, keepdim=True)
    f1 = torch.roll(f2, shifts=(0, -2), dims=(2, 3))  # f1(x, y) = f2(x + 2, y)
    torch.testing.assert_close(prior(f1, f2)[:, 0, 2:-2, 3:-3], torch.full((1, 8, 14), 2.0), atol=1e-2, rtol=0)
    assert prior.state_dict().keys() == plain.state_dict().keys()  # no new weights: old checkpoints load
    with pytest.raises(ValueError, match="prior"):
        Matcher("global", prior=0.5)
    with pytest.raises(ValueError, match="prior"):
        Matcher("local", prior=-1.0)
    net = build_flow_net("fast", "small", match_prior=0.3)
    assert net.matcher.prior == 0.3 and net.config.match_prior == 0.3

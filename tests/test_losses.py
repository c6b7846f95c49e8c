"""Unsupervised losses: zero on consistent pairs, growth under perturbation, hand values."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from effiscene.geometry.torch_ops import warp
from effiscene.losses import (
    Energy,
    LossWeights,
    boundary_loss,
    census_error,
    depth_losses,
    edge_aware_smoothness,
    flow_losses,
    flow_photometric_loss,
    masked_mean,
    photometric_distance,
    rigid_photometric_loss,
    ssim,
    uncover_loss,
    uncover_region,
)

H, W = 24, 40  # H != W so a transposed index fails


def texture(b: int = 1, h: int = H, w: int = W, seed: int = 0) -> torch.Tensor:
    """Smooth random RGB texture in [0, 1], (b, 3, h, w)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(b, 3, h // 4 + 1, w // 4 + 1, generator=g)
    img = F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=True)
    return img.clamp(0, 1)


def const_flow(u: float, v: float, b: int = 1, h: int = H, w: int = W) -> torch.Tensor:
    f = torch.zeros(b, 2, h, w)
    f[:, 0] = u
    f[:, 1] = v
    return f


# ---------------------------------------------------------------- photometric


def test_rho_hand_values():
    a = torch.zeros(1, 3, 5, 6)
    b = torch.full((1, 3, 5, 6), 0.5)
    # pure L1: |0 - 0.5| = 0.5 everywhere
    assert torch.allclose(photometric_distance(a, b, lambda_rho=1.0), torch.full((1, 1, 5, 6), 0.5))
    # constant images: sigma terms vanish, SSIM = C1 / (0.25 + C1)
    c1 = 0.01**2
    s = c1 / (0.25 + c1)
    assert torch.allclose(ssim(a, b), torch.full_like(a, s), atol=1e-6)
    rho = photometric_distance(a, b, lambda_rho=0.003)
    assert torch.allclose(rho, torch.full((1, 1, 5, 6), 0.003 * 0.5 + 0.997 * (1 - s) / 2), atol=1e-6)


def test_rho_zero_on_equal_and_grows_with_noise():
    img = texture()
    assert photometric_distance(img, img).abs().max() < 1e-6
    assert torch.allclose(ssim(img, img), torch.ones_like(img), atol=1e-5)
    g = torch.Generator().manual_seed(1)
    e1 = photometric_distance(img, (img + 0.02 * torch.randn(img.shape, generator=g)).clamp(0, 1)).mean()
    e2 = photometric_distance(img, (img + 0.10 * torch.randn(img.shape, generator=g)).clamp(0, 1)).mean()
    assert 0 < e1 < e2
    assert census_error(img, img).max() < 1e-6
    assert census_error(img, img.roll(2, dims=3)).mean() > 0.01


def test_rho_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(1, 3, 4, 5\)"):
        photometric_distance(torch.zeros(1, 3, 4, 5), torch.zeros(1, 3, 5, 4))
    with pytest.raises(ValueError, match="lambda_rho"):
        photometric_distance(torch.zeros(1, 3, 4, 5), torch.zeros(1, 3, 4, 5), lambda_rho=1.5)


def test_masked_mean_hand():
    x = torch.arange(6.0).view(1, 1, 2, 3)
    m = torch.tensor([[[[1.0, 0, 1], [0, 0, 1]]]])
    assert math.isclose(float(masked_mean(x, m)), (0 + 2 + 5) / 3, rel_tol=1e-5)
    assert float(masked_mean(x, torch.zeros_like(m))) == 0.0


# ----------------------------------------------------------------- smoothness


def test_smoothness_zero_on_affine_flow_second_order():
    img = texture()
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    affine = torch.stack([0.1 * xs - 0.05 * ys + 1.0, 0.02 * xs + 0.3 * ys], 0)[None]
    assert float(edge_aware_smoothness(affine, img, order=2)) < 1e-5
    assert float(edge_aware_smoothness(affine, img, order=1)) > 0.01  # first order sees the slope
    noisy = affine + 0.5 * torch.randn(affine.shape, generator=torch.Generator().manual_seed(0))
    assert float(edge_aware_smoothness(noisy, img, order=2)) > 0.1


def test_smoothness_edge_weight_hand():
    # flow with one jump at column 3, image with an edge at the same place
    flow = torch.zeros(1, 1, 2, 6)
    flow[..., 3:] = 1.0
    flat = torch.zeros(1, 3, 2, 6)
    edge = flat.clone()
    edge[..., 3:] = 1.0
    # first order, flat image: one step of 1 per row along x over 5 x-gradients → mean 1/5
    assert math.isclose(float(edge_aware_smoothness(flow, flat, order=1, beta=10.0)), 1 / 5, rel_tol=1e-5)
    # an image edge at the jump down-weights it by exp(-10)
    assert math.isclose(float(edge_aware_smoothness(flow, edge, order=1, beta=10.0)), math.exp(-10) / 5, rel_tol=1e-4)


# ------------------------------------------------------------------- flow (L_f)


def consistent_flow_pair(u: float = 3.0, v: float = -2.0):
    """I_t made from I_t+1 by warping with an integer flow: exact correspondence."""
    img2 = texture(b=2, seed=3)
    fw = const_flow(u, v, b=2)
    img1, _ = warp(img2, fw)
    return img1, img2, fw, -fw


def test_flow_loss_zero_on_consistent_pair_and_grows():
    img1, img2, fw, bw = consistent_flow_pair()
    out = flow_losses(img1, img2, [fw], [bw])
    assert float(out["L_f"]) < 1e-5
    assert float(out["L_s"]) < 1e-6
    # the occluded border (targets leaving the frame) is masked out, the rest kept
    noc = out["noc"]
    assert noc.shape == (2, 1, H, W)
    assert float(noc[:, :, :, W - 3 :].sum()) == 0 and float(noc[:, :, 0:2, :].sum()) == 0
    assert float(noc[:, :, 2:, : W - 3].mean()) == 1.0
    # perturb both directions consistently, so the forward-backward check still passes
    worse = [
        flow_losses(img1, img2, [fw + const_flow(d, 0.0, b=2)], [bw - const_flow(d, 0.0, b=2)])["L_f"] for d in (0.5, 1.5)
    ]
    assert 1e-4 < float(worse[0]) < float(worse[1])


def test_flow_loss_sequence_weights_favour_last():
    img1, img2, fw, bw = consistent_flow_pair()
    d = const_flow(1.0, 0.5, b=2)
    early_bad = flow_losses(img1, img2, [fw + d, fw], [bw - d, bw])["L_f"]
    late_bad = flow_losses(img1, img2, [fw, fw + d], [bw, bw - d])["L_f"]
    assert float(late_bad) > float(early_bad) > 0


def test_multiscale_flow_loss_zero_when_consistent_and_widens_the_basin():
    img1, img2, fw, bw = consistent_flow_pair()
    # pooling a sub-pixel-shifted image is only approximately a shift, so the
    # coarse levels are not exactly 0 on a tiny image; the true flow still wins
    true = float(flow_losses(img1, img2, [fw], [bw], scales=(1, 2))["L_f"])
    d = const_flow(1.5, 0.0, b=2)
    off = float(flow_losses(img1, img2, [fw + d], [bw - d], scales=(1, 2))["L_f"])
    assert true < 0.5 * off
    # a fine, high-frequency texture: full resolution sees no gradient towards a
    # 4 px shift, the x4 level does
    g = torch.Generator().manual_seed(3)
    a = torch.rand(1, 3, 32, 64, generator=g)
    a = F.avg_pool2d(F.interpolate(a, scale_factor=2, mode="nearest"), 3, 1, 1)  # (64, 128)
    shift = const_flow(4.0, 0.0, b=1, h=64, w=128)
    b_img, _ = warp(a, -shift)  # b(x + 4) = a(x): the true flow a -> b is +4 px
    def grad_u(scales):
        est = torch.zeros(1, 2, 64, 128, requires_grad=True)
        zero = torch.zeros(1, 2, 64, 128)
        flow_losses(a, b_img, [est], [zero - 0], occlusion=False, scales=scales)["L_f"].backward()
        return float(est.grad[:, 0, 8:-8, 8:-8].sum())
    assert grad_u((1, 2, 4)) < 0  # descending increases u, towards the true +4 px
    with pytest.raises(ValueError, match="scales"):
        flow_losses(img1, img2, [fw], [bw], scales=(0,))


def test_flow_photometric_gradient_points_to_true_flow():
    img1, img2, fw, _ = consistent_flow_pair()
    est = (fw + const_flow(0.4, -0.3, b=2)).requires_grad_(True)
    loss = flow_photometric_loss(img1, img2, est)
    loss.backward()
    gu, gv = est.grad[:, 0].sum(), est.grad[:, 1].sum()
    assert gu > 0 and gv < 0  # descending moves u down, v up: towards the true flow


# ------------------------------------------------------------------ depth (L_d)


def stereo_pair(d: float = 3.0):
    right = texture(b=2, seed=5)
    disp = torch.full((2, 1, H, W), d)
    left, _ = warp(right, torch.cat([-disp, torch.zeros_like(disp)], 1))  # left(x) = right(x - d)
    return left, right, disp


def test_depth_loss_zero_on_consistent_stereo_and_grows():
    left, right, disp = stereo_pair(3.0)
    out = depth_losses(left, right, disp, disp.clone())
    for k in ("L_d", "L_d_photo", "L_d_smooth", "L_d_lr"):
        assert float(out[k]) < 1e-5, k
    wrong = depth_losses(left, right, disp + 1.0, disp.clone())
    assert float(wrong["L_d_photo"]) > 1e-3
    assert float(wrong["L_d_lr"]) > 0.5 / W  # |4 - 3| / W on the overlap
    assert float(wrong["L_d"]) > float(out["L_d"])


def test_depth_loss_sign_convention():
    # evaluating with the wrong sign of the disparity must not be consistent
    left, right, disp = stereo_pair(3.0)
    swapped = depth_losses(right, left, disp, disp.clone())
    assert float(swapped["L_d_photo"]) > 1e-3


def test_depth_loss_rejects_bad_disp_shape():
    left, right, disp = stereo_pair()
    with pytest.raises(ValueError, match=r"\(2, 1, 40, 24\)"):
        depth_losses(left, right, disp.transpose(2, 3))


# ------------------------------------------------------------- rigid, bnd, unc


def test_rigid_loss_zero_consistent_weighted_and_grows():
    img1, img2, fw, _ = consistent_flow_pair()
    valid = torch.ones(2, 1, H, W)
    ones = torch.ones(2, 1, H, W)
    assert float(rigid_photometric_loss(img1, img2, fw, ones, valid)) < 1e-5
    bad = fw + const_flow(1.0, 1.0, b=2)
    l1 = rigid_photometric_loss(img1, img2, bad, ones, valid)
    assert float(l1) > 1e-3
    # halving M_R halves L_r (normalised by valid pixels, not by ΣM_R); M_R = 0 gives 0
    assert math.isclose(float(rigid_photometric_loss(img1, img2, bad, 0.5 * ones, valid)), 0.5 * float(l1), rel_tol=1e-4)
    assert float(rigid_photometric_loss(img1, img2, bad, 0 * ones, valid)) == 0.0
    # invalid rigid pixels do not count
    assert float(rigid_photometric_loss(img1, img2, bad, ones, torch.zeros_like(valid))) == 0.0


def test_boundary_loss_hand_values():
    m = torch.ones(2, 1, 3, 5)
    assert float(boundary_loss(m)) == 0.0
    # M_R = 0.5 everywhere: Σ(1-M)/ (ΣM + 1) = 7.5 / 8.5
    assert math.isclose(float(boundary_loss(0.5 * m)), 7.5 / 8.5, rel_tol=1e-6)
    # all zero: 15 / 1
    assert math.isclose(float(boundary_loss(0 * m)), 15.0, rel_tol=1e-6)
    # a valid mask restricts the count: first image 2 valid pixels at M=0.25
    valid = torch.zeros_like(m)
    valid[:, :, 0, :2] = 1
    assert math.isclose(float(boundary_loss(0.25 * m, valid)), 1.5 / 1.5, rel_tol=1e-6)


def test_uncover_region_and_loss():
    B = 1
    flow_o = const_flow(2.0, 0.0, b=B)
    flow_r = flow_o.clone()
    noc = torch.ones(B, 1, H, W)
    noc[:, :, 5:10, 7:12] = 0  # an occluded block
    valid_r = torch.ones(B, 1, H, W)
    valid_r[:, :, 5:7, 7:12] = 0  # rigid flow invalid on part of it
    region = uncover_region(noc, flow_o, valid_r, flow_r)
    expect = torch.zeros(B, 1, H, W)
    expect[:, :, 7:10, 7:12] = 1  # occluded and rigid valid
    # the last 2 columns leave the frame with u = 2 for both flows: rigid target outside too
    assert torch.equal(region, expect)
    m_r = torch.full((B, 1, H, W), 0.8)
    assert float(uncover_loss(flow_o, flow_r, m_r, region)) == 0.0
    fo = (flow_o + const_flow(1.0, -0.5, b=B)).requires_grad_(True)
    fr = flow_r.clone().requires_grad_(True)
    loss = uncover_loss(fo, fr, m_r, region)
    assert math.isclose(float(loss.detach()), 0.8 * 1.5, rel_tol=1e-5)
    loss.backward()
    assert fo.grad.abs().sum() > 0 and fr.grad is None  # rigid flow is the teacher
    assert float(fo.grad[region.expand_as(fo) == 0].abs().sum()) == 0.0


def test_uncover_region_counts_pixels_leaving_the_frame():
    flow_o = const_flow(5.0, 0.0, b=1)  # optical target leaves the frame in the last 5 columns
    flow_r = const_flow(0.0, 0.0, b=1)  # rigid flow stays inside
    region = uncover_region(torch.ones(1, 1, H, W), flow_o, torch.ones(1, 1, H, W), flow_r)
    assert float(region[..., W - 5 :].mean()) == 1.0 and float(region[..., : W - 5].sum()) == 0.0


# ---------------------------------------------------------------------- energy


def test_energy_weights_and_stage_defaults():
    terms = {k: torch.tensor(v) for k, v in {"L_f": 0.2, "L_s": 0.4, "L_d": 0.3}.items()}
    out = Energy.for_stage(1)(terms)
    assert math.isclose(float(out["loss"]), 0.2 + 0.5 * 0.4 + 0.3, rel_tol=1e-6)
    e3 = Energy.for_stage(3)
    assert e3.weights == LossWeights(lambda_r=1, lambda_d=1, lambda_bnd=0.023, lambda_unc=1)
    t3 = {"L_r": torch.tensor(0.1), "L_d": torch.tensor(0.2), "L_bnd": torch.tensor(2.0), "L_unc": torch.tensor(0.5)}
    assert math.isclose(float(e3(t3)["loss"]), 0.1 + 0.2 + 0.046 + 0.5, rel_tol=1e-6)
    with pytest.raises(ValueError, match="L_bnd"):
        Energy.for_stage(2)({"L_r": torch.tensor(0.1)})
    assert Energy.for_stage(2, lambda_bnd=0.0).active_terms() == ("L_r",)


# ------------------------------------------- L_bnd keeps M_R from collapsing


NOISE = 0.01  # sensor noise of I_t


def _rfm_problem():
    """A static scene with a moving box: F^o is the true flow; F^r is wrong on the box.

    I_t = warp(I_t+1, F^o) + sensor noise, so the rigid photometric error is
    small but non-zero on static pixels and large on the box.
    """
    h, w = 32, 48
    img2 = texture(b=1, h=h, w=w, seed=7)
    flow_o = const_flow(2.0, 1.0, b=1, h=h, w=w)
    flow_o[:, :, 10:20, 15:30] += torch.tensor([5.0, -3.0]).view(1, 2, 1, 1)  # the moving box
    img1, _ = warp(img2, flow_o)
    img1 = (img1 + NOISE * torch.randn(img1.shape, generator=torch.Generator().manual_seed(1))).clamp(0, 1)
    noise = 0.3 * torch.randn(flow_o.shape, generator=torch.Generator().manual_seed(2))
    flow_r = const_flow(2.0, 1.0, b=1, h=h, w=w) + noise  # rigid flow: the background motion everywhere
    valid = torch.ones(1, 1, h, w)
    box = torch.zeros(1, 1, h, w, dtype=torch.bool)
    box[:, :, 10:20, 15:30] = True
    return img1, img2, flow_o, flow_r, valid, box


def _optimise_rfm(lambda_bnd: float, steps: int = 60):
    from effiscene.nn.rfm import RfMLayer

    torch.manual_seed(0)
    rfm = RfMLayer(alpha=20.0)
    img1, img2, flow_o, flow_r, valid, box = _rfm_problem()
    opt = torch.optim.Adam(rfm.parameters(), lr=0.05)
    for _ in range(steps):
        m_r, _g, _c = rfm(flow_o, flow_r, valid)
        loss = rigid_photometric_loss(img1, img2, flow_r, m_r, valid)
        if lambda_bnd:
            loss = loss + lambda_bnd * boundary_loss(m_r, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        m_r, _g, _c = rfm(flow_o, flow_r, valid)
    return float(m_r[~box].mean()), float(m_r[box].mean())


def test_boundary_loss_prevents_all_zero_rigid_map():
    torch.set_num_threads(1)
    static_lr, box_lr = _optimise_rfm(0.0)
    static_b, box_b = _optimise_rfm(0.023)
    # L_r alone: lowering M_R everywhere lowers L_r, so the static scene is
    # declared moving too (M_R collapses towards 0)
    assert static_lr < 0.3, static_lr
    # with L_bnd the static pixels stay rigid, the box stays moving
    assert static_b > 0.65, static_b
    assert box_b < 0.2 and box_lr < 0.2
    assert static_b > static_lr + 0.4


# ----------------------------------------------------------------------------- L_t (distillation)


def test_distillation_loss_counts_only_where_the_teacher_is_consistent():
    from effiscene.losses import distillation_loss, teacher_masks
    from effiscene.losses.distill import DISTILL_EPS, DISTILL_Q

    torch.manual_seed(0)
    B, H, W = 2, 24, 40
    t_fw = torch.zeros(B, 2, H, W)
    t_fw[:, 0] = 3.0  # a consistent translation by +3 px in x ...
    t_bw = -t_fw.clone()
    t_bw[:, :, 10:14, 20:30] = 7.0  # ... except a patch where the backward flow disagrees
    m_fw, m_bw = teacher_masks(t_fw, t_bw)
    assert 0 < m_bw.mean() < 1 and 0 < m_fw.mean() < 1
    floor = DISTILL_EPS**DISTILL_Q
    # the student equal to the teacher pays the floor (ε^q), whatever the sequence
    same = distillation_loss([t_fw.clone(), t_fw.clone()], [t_bw.clone(), t_bw.clone()], t_fw, t_bw)
    assert float(same) == pytest.approx(floor, rel=1e-5)
    # changing the student where the teacher failed its own check changes nothing
    s_bw = t_bw.clone()
    s_bw[m_bw.expand_as(s_bw) < 0.5] += 50.0
    assert float(distillation_loss([t_fw], [s_bw], t_fw, t_bw)) == pytest.approx(floor, rel=1e-5)
    # a 1 px error on every consistent pixel: (1 + ε)^q in that direction, averaged with the other
    off = distillation_loss([t_fw + torch.tensor([1.0, 0.0]).view(1, 2, 1, 1)], [t_bw], t_fw, t_bw)
    assert float(off) == pytest.approx(0.5 * ((1 + DISTILL_EPS) ** DISTILL_Q + floor), rel=1e-4)
    # later estimates weigh more (γ^(n−1−i)): an error in the last one costs more than in the first
    err = t_fw + 2.0
    first = distillation_loss([err, t_fw], [t_bw, t_bw], t_fw, t_bw)
    last = distillation_loss([t_fw, err], [t_bw, t_bw], t_fw, t_bw)
    assert float(last) > float(first) > floor
    with pytest.raises(ValueError, match="teacher flows"):
        distillation_loss([t_fw[:, :, :8]], [t_bw[:, :, :8]], t_fw, t_bw)


def test_distillation_loss_weighs_the_teachers_inconsistent_pixels_by_occluded_weight():
    from effiscene.losses import distillation_loss, teacher_masks
    from effiscene.losses.distill import DISTILL_EPS, DISTILL_Q

    B, H, W = 1, 24, 40
    t_fw = torch.zeros(B, 2, H, W)
    t_fw[:, 0] = 3.0
    t_bw = -t_fw.clone()
    t_bw[:, :, 10:14, 20:30] = 7.0  # the backward flow fails its check on this patch
    _, m_bw = teacher_masks(t_fw, t_bw)
    bad = m_bw.expand(B, 2, H, W) < 0.5
    n_bad = float((m_bw < 0.5).sum())
    n = float(H * W)
    floor = DISTILL_EPS**DISTILL_Q
    err = (5.0 + DISTILL_EPS) ** DISTILL_Q  # a 5 px error in x
    s_bw = t_bw.clone()
    s_bw[:, :1][bad[:, :1]] += 5.0  # the student is 5 px off on the inconsistent patch only
    # weight 0 (the default, SMURF's mask): the patch teaches nothing
    assert float(distillation_loss([t_fw], [s_bw], t_fw, t_bw)) == pytest.approx(floor, rel=1e-5)
    for w in (0.5, 1.0):
        got = float(distillation_loss([t_fw], [s_bw], t_fw, t_bw, occluded_weight=w))
        mean_bw = ((n - n_bad) * floor + w * n_bad * err) / ((n - n_bad) + w * n_bad)
        assert got == pytest.approx(0.5 * (floor + mean_bw), rel=1e-4), w
    with pytest.raises(ValueError, match="occluded_weight"):
        distillation_loss([t_fw], [t_bw], t_fw, t_bw, occluded_weight=1.5)


# ----------------------------------------------------------------------------- L_z (still pairs)


def test_still_loss_is_the_weighted_squared_flow_of_the_still_samples_only():
    from effiscene.losses import sequence_weights, still_loss

    B, H, W = 3, 6, 10
    fw = torch.zeros(B, 2, H, W)
    fw[0, 0] = 2.0  # sample 0 still, a uniform (2, 0) px
    fw[1, 1, :3] = 5.0  # sample 1 moves and is not still: it must not count
    fw[2, 0, 0, 0] = 4.0  # sample 2 still, one pixel 4 px off
    bw = torch.zeros(B, 2, H, W)
    still = torch.tensor([1.0, 0.0, 1.0])
    n = H * W
    want0, want2 = 0.5 * 4.0, 0.5 * 16.0 / n
    assert float(still_loss([fw], [bw], still)) == pytest.approx(0.5 * (want0 + want2), rel=1e-6)
    # the largest errors cost most: one pixel 4 px off counts as much as 16 pixels 1 px off
    one = torch.zeros(1, 2, H, W)
    one[0, 0, 0, 0] = 4.0
    many = torch.zeros(1, 2, H, W)
    many[0, 0, :2, :8] = 1.0
    s1 = torch.ones(1)
    assert float(still_loss([one], [one], s1)) == pytest.approx(float(still_loss([many], [many], s1)), rel=1e-6)
    # the sequence weights: an error in the last estimate costs more than in the first
    w = sequence_weights(2, 0.8)
    first = float(still_loss([fw, torch.zeros_like(fw)], [bw, bw], still))
    last = float(still_loss([torch.zeros_like(fw), fw], [bw, bw], still))
    assert first == pytest.approx(w[0] * 0.5 * (want0 + want2), rel=1e-6) and last > first
    # no still sample: 0, and still differentiable
    x = fw.clone().requires_grad_(True)
    z = still_loss([x], [bw], torch.zeros(B))
    z.backward()
    assert float(z.detach()) == 0.0 and float(x.grad.abs().sum()) == 0.0
    with pytest.raises(ValueError, match="still must be"):
        still_loss([fw], [bw], torch.ones(2))


def _box_stereo(d_far: int = 3, d_near: int = 14):
    """Left/right disparities (B, 1, H, W) of a near box over a far plane, exact for every pixel
    of each view (the near layer in front), and the left pixels the right view does not see."""
    import numpy as np

    H, W, box = 40, 96, (slice(10, 30), slice(40, 70))
    inside = np.zeros((H, W), bool)
    inside[box] = True
    d_l = np.where(inside, d_near, d_far).astype(np.float32)
    in_r = np.zeros((H, W), bool)  # right pixel x' shows the box where x' + d_near is inside it
    ys, xs = np.nonzero(inside)
    in_r[ys, xs - d_near] = True
    d_r = np.where(in_r, d_near, d_far).astype(np.float32)
    hidden = np.zeros((H, W), bool)  # far left pixel x lands on x − d_far, covered by the box there
    fy, fx = np.nonzero(~inside)
    ok = fx - d_far >= 0
    hidden[fy[ok], fx[ok]] = in_r[fy[ok], fx[ok] - d_far]
    t = lambda a: torch.from_numpy(a)[None, None]  # noqa: E731
    return t(d_l), t(d_r), torch.from_numpy(hidden), W


def test_visibility_marks_exactly_the_band_the_other_view_does_not_see():
    from effiscene.losses.depth import visibility

    d_l, d_r, hidden, W = _box_stereo()
    vis = visibility(d_r, 1.0)[0, 0]
    assert vis.shape == hidden.shape and float(vis.min()) >= 0.0 and float(vis.max()) <= 1.0
    inner = torch.zeros_like(hidden)
    inner[:, 3 + 1:W - 1] = True  # the right view reaches left pixels x >= d_far only
    assert torch.all(vis[hidden] == 0.0)
    assert torch.all(vis[inner & ~hidden] == 1.0)
    assert int(hidden.sum()) == 20 * (14 - 3)  # a band as wide as the disparity step, per row of the box
    # the right view's own: what the left camera does not see lies right of the box there
    vis_r = visibility(d_l, -1.0)[0, 0]
    assert int((vis_r[:, 4:W - 4] == 0).sum()) == 20 * (14 - 3)
    with pytest.raises(ValueError, match="disp"):
        visibility(d_r[0], 1.0)


def test_depth_loss_with_occlusion_ignores_the_hidden_band():
    """Pixels the right view does not see cannot be matched: with ``occlusion`` their photometric
    error is left out, so scrambling the right image only there (where nothing of it is seen from
    the left) leaves the left term as it was; without it the loss moves."""
    from effiscene.losses import depth_losses

    d_l, d_r, hidden, W = _box_stereo()
    g = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, 40, W, generator=g)
    right = torch.rand(1, 3, 40, W, generator=g)
    base = depth_losses(left, right, d_l, d_r, occlusion=True)["L_d_photo"]
    other = left.clone()
    other[..., hidden] = torch.rand(1, 3, int(hidden.sum()), generator=g)  # the hidden band changed
    a = depth_losses(other, right, d_l, d_r, occlusion=True)
    b = depth_losses(other, right, d_l, d_r, occlusion=False)
    b0 = depth_losses(left, right, d_l, d_r, occlusion=False)["L_d_photo"]
    assert float(b["L_d_photo"]) != pytest.approx(float(b0), abs=1e-6)
    # the left term ignores the band; the right term reads left pixels at x' + d_r, never in it
    assert float(a["L_d_photo"]) == pytest.approx(float(base), abs=2e-3)

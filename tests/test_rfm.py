"""Rigidity-from-Motion math: hand values, numpy == torch, MLP parity, moving-object separation."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.geometry import exp_so3, from_rt, rigid_flow
from effiscene.rfm.constants import NOWHERE_PX
from effiscene.rfm import BoundaryMLP, fuse, otsu_boundary, residual_map, rfm_fuse, rigid_map, soft_histogram

torch = pytest.importorskip("torch")
from effiscene.rfm import torch_ops as RT  # noqa: E402

H, W = 24, 40


def to_t(a, chw=True):
    a = np.asarray(a, np.float64)
    if a.ndim == 3 and chw:
        a = a.transpose(2, 0, 1)
    elif a.ndim == 2:
        a = a[None]
    return torch.from_numpy(np.ascontiguousarray(a))[None]


# ---------------------------------------------------------------- residual map


def test_residual_map_hand_values():
    # C = r / (r + s), s = max(quantile_q(r over valid), floor_px); residuals (2×3):
    #   [[5, 2, 0], [0, 0, 0.5]]
    fo = np.zeros((2, 3, 2), np.float32)
    fr = np.zeros_like(fo)
    fo[0, 0] = [3.0, 4.0]  # residual 5
    fo[0, 1] = [0.0, 2.0]  # residual 2
    fo[1, 2] = [0.3, 0.4]  # residual 0.5
    c = residual_map(fo, fr, q=1.0)  # s = max = 5
    np.testing.assert_allclose(c, [[5 / 10, 2 / 7, 0.0], [0.0, 0.0, 0.5 / 5.5]], rtol=1e-6)
    valid = np.ones((2, 3), bool)
    valid[0, 0] = False  # s = max among valid = 2; C = 0 at the invalid pixel
    c = residual_map(fo, fr, valid, q=1.0)
    np.testing.assert_allclose(c, [[0.0, 2 / 4, 0.0], [0.0, 0.0, 0.5 / 2.5]], rtol=1e-6)
    # Defaults q = 0.5, floor 0.5: sorted residuals [0, 0, 0, 0.5, 2, 5], median = 0.25
    # (halfway between 0 and 0.5) < floor, so s = 0.5.
    c = residual_map(fo, fr)
    np.testing.assert_allclose(c, [[5 / 5.5, 2 / 2.5, 0.0], [0.0, 0.0, 0.5 / 1.0]], rtol=1e-6)
    # Residuals × 4: [0, 0, 0, 2, 8, 20], median 1 > floor, so s = 1.
    c = residual_map(fo * 4, fr)
    np.testing.assert_allclose(c, [[20 / 21, 8 / 9, 0.0], [0.0, 0.0, 2 / 3]], rtol=1e-6)
    # All residuals small: s = floor_px, not the tiny max (0.5 / (0.5 + 1) = 1/3).
    c = residual_map(fo * 0.1, fr, q=1.0, floor_px=1.0)
    np.testing.assert_allclose(c[0, 0], 1 / 3, rtol=1e-6)


def test_residual_map_robust_to_one_huge_residual():
    rng = np.random.default_rng(0)
    fr = np.zeros((H, W, 2), np.float32)
    fo = np.zeros_like(fr)
    fo[..., 0] = rng.uniform(0, 4, (H, W))
    c_clean = residual_map(fo, fr)
    fo[0, 0, 0] = 1e4
    c = residual_map(fo, fr)
    assert 0.999 < c[0, 0] < 1.0  # saturates below 1, no clip
    assert np.median(c) == pytest.approx(0.5, abs=1e-2)  # g = 0.5 at the median residual
    rest = np.ones((H, W), bool)
    rest[0, 0] = False
    np.testing.assert_allclose(c[rest], c_clean[rest], atol=5e-3)  # the outlier barely moves s
    assert np.all((c >= 0) & (c < 1))


def test_residual_map_torch_matches_numpy_and_has_finite_grad():
    rng = np.random.default_rng(1)
    fo = rng.normal(0, 3, (H, W, 2))
    fr = fo.copy()
    fr[5:15, 10:30] += rng.normal(0, 5, (10, 20, 2))  # residual exactly 0 elsewhere
    valid = rng.random((H, W)) > 0.2
    cn = residual_map(fo, fr, valid, q=0.9)
    fo_t = to_t(fo).requires_grad_()
    ct = RT.residual_map(fo_t, to_t(fr), to_t(valid.astype(float)), q=0.9)
    assert ct.shape == (1, 1, H, W)
    np.testing.assert_allclose(ct[0, 0].detach().numpy(), cn, atol=1e-6)
    ct.sum().backward()
    assert torch.isfinite(fo_t.grad).all() and fo_t.grad.abs().sum() > 0


# ---------------------------------------------------------------- histogram


def test_soft_histogram_linear_kernel():
    C = np.array([[0.0, 1.0, 3 / 99, 10.5 / 99]])
    h = soft_histogram(C)
    assert h.shape == (100,)
    expect = np.zeros(100)
    expect[[0, 99, 3]] = 0.25
    expect[10] += 0.125
    expect[11] += 0.125
    np.testing.assert_allclose(h, expect, atol=1e-6)
    assert h.sum() == pytest.approx(1.0)


def test_soft_histogram_valid_and_empty():
    C = np.array([[0.5, 0.9, 0.2]])
    h = soft_histogram(C, np.array([[False, True, False]]))
    assert h.sum() == pytest.approx(1.0)
    # only 0.9 counted: 0.9·99 = 89.1 → 0.9 to bin 89, 0.1 to bin 90
    assert h[89] == pytest.approx(0.9, abs=1e-6) and h[90] == pytest.approx(0.1, abs=1e-6)
    assert h[:89].sum() == 0 and h[91:].sum() == 0
    h0 = soft_histogram(C, np.zeros((1, 3), bool))
    assert h0[0] == 1.0 and h0.sum() == 1.0
    with pytest.raises(ValueError, match=r"\(3, 1\)"):
        soft_histogram(C, np.zeros((3, 1), bool))


def test_soft_histogram_torch_matches_numpy_batched_and_is_differentiable():
    rng = np.random.default_rng(2)
    C = rng.random((3, 1, H, W))
    valid = rng.random((3, 1, H, W)) > 0.3
    valid[2] = False
    ht = RT.soft_histogram(torch.from_numpy(C), torch.from_numpy(valid))
    assert ht.shape == (3, 100)
    for b in range(3):
        np.testing.assert_allclose(ht[b].numpy(), soft_histogram(C[b, 0], valid[b, 0]), atol=1e-6)
    assert torch.allclose(ht.sum(1), torch.ones(3, dtype=torch.float64))
    # gradcheck on a tiny input away from the bin centres (kinks of the kernel)
    x = torch.tensor([[[[0.123, 0.456], [0.777, 0.301]]]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: RT.soft_histogram(c, bins=10), (x,))


# ---------------------------------------------------------------- rigid map / fusion


def test_rigid_map_values_and_broadcast():
    C = np.array([[0.0, 0.3, 0.5, 1.0]])
    m = rigid_map(C, 0.3, alpha=10.0)
    np.testing.assert_allclose(m, 1 - 1 / (1 + np.exp(-10 * (C - 0.3))), atol=1e-7)
    assert m[0, 1] == pytest.approx(0.5)
    assert np.all(np.diff(m[0]) < 0)
    assert rigid_map(np.array([[-1e5, 1e5]]), 0.5).tolist() == [[1.0, 0.0]]  # no overflow
    Ct = torch.tensor(C).view(1, 1, 1, 4).repeat(2, 1, 1, 1)
    for g in (torch.tensor([0.3, 0.8]), torch.tensor([[0.3], [0.8]])):
        mt = RT.rigid_map(Ct, g, alpha=10.0)
        np.testing.assert_allclose(mt[0, 0, 0].numpy(), m[0], atol=1e-7)
        np.testing.assert_allclose(mt[1, 0, 0].numpy(), rigid_map(C, 0.8, 10.0)[0], atol=1e-7)
    np.testing.assert_allclose(RT.rigid_map(Ct, 0.3, 10.0)[1, 0, 0].numpy(), m[0], atol=1e-7)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        RT.rigid_map(Ct, torch.ones(3))


def test_fuse():
    fr = np.zeros((2, 3, 2), np.float32)
    fr[...] = [1.0, -1.0]
    fo = np.zeros_like(fr)
    fo[...] = [5.0, 3.0]
    M = np.array([[1.0, 0.0, 0.25], [0.5, 1.0, 0.0]], np.float32)
    F = fuse(M, fr, fo)
    np.testing.assert_allclose(F[0, 2], [0.25 * 1 + 0.75 * 5, 0.25 * -1 + 0.75 * 3])
    np.testing.assert_allclose(F[0, 0], [1, -1])
    np.testing.assert_allclose(F[0, 1], [5, 3])
    Ft = RT.fuse(to_t(M), to_t(fr), to_t(fo))
    np.testing.assert_allclose(Ft[0].permute(1, 2, 0).numpy(), F, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        fuse(np.ones((3, 2)), fr, fo)


# ---------------------------------------------------------------- boundary MLP


def test_boundary_mlp_matches_torch_sequential():
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(100, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1), torch.nn.Sigmoid()
    ).double()
    assert sum(p.numel() for p in net.parameters()) == 3265
    sd = net.state_dict()
    mlp = BoundaryMLP(sd["0.weight"], sd["0.bias"], sd["2.weight"], sd["2.bias"])
    mlp2 = BoundaryMLP({"rfm.mlp." + k: v for k, v in sd.items()})
    assert mlp.n_params == 3265
    rng = np.random.default_rng(3)
    hs = rng.dirichlet(np.ones(100), size=5) * 3
    ref = net(torch.from_numpy(hs)).detach().numpy()[:, 0]
    np.testing.assert_allclose(mlp(hs), ref, atol=1e-12)
    np.testing.assert_allclose(mlp2(hs), ref, atol=1e-12)
    g = mlp(hs[0])
    assert isinstance(g, float) and g == pytest.approx(ref[0], abs=1e-12)
    with pytest.raises(ValueError, match=r"\(99,\)"):
        mlp(np.zeros(99))
    with pytest.raises(ValueError, match="w1"):
        BoundaryMLP(np.zeros((32, 100)), np.zeros(31), np.zeros((1, 32)), np.zeros(1))


def test_boundary_mlp_npz_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    m = BoundaryMLP(rng.normal(size=(32, 100)), rng.normal(size=32), rng.normal(size=(1, 32)), rng.normal(size=1))
    m.save_npz(tmp_path / "g.npz")
    m2 = BoundaryMLP.from_npz(tmp_path / "g.npz")
    h = rng.random(100)
    assert m2(h) == m(h)


# ---------------------------------------------------------------- end to end


def test_rigid_map_separates_moving_rectangle():
    # A static street seen from a moving camera: F^o = F^r (+ 0.2 px noise)
    # except inside one independently moving rectangle.
    Hs, Ws = 60, 100
    K = np.array([[90.0, 0, 48.7], [0, 80.0, 27.4], [0, 0, 1]])
    ys, xs = np.mgrid[0:Hs, 0:Ws].astype(np.float64)
    yn = (ys - K[1, 2]) / K[1, 1]
    depth = np.where(yn > 0, np.minimum(1.6 / np.maximum(yn, 1e-9), 30.0), 30.0).astype(np.float32)
    T = from_rt(exp_so3(np.deg2rad([0.0, 1.0, 0.0])), [0.0, 0.0, 1.0])
    fr, valid = rigid_flow(depth, T, K)
    rng = np.random.default_rng(5)
    fo = fr + rng.normal(0, 0.2, fr.shape).astype(np.float32)
    moving = np.zeros((Hs, Ws), bool)
    moving[20:45, 55:85] = True
    fo[moving] += np.array([4.0, -1.5], np.float32)
    C = residual_map(fo, fr, valid)
    # s = max(median, 0.5 px) = the 0.5 px floor here, so a fixed g = 0.5 calls r > 0.5 px
    # moving: the Rayleigh tail of 0.2 px noise, exp(−0.5²/(2·0.2²)) ≈ 4 % of the static
    # pixels (IoU ≈ 0.76). Otsu's boundary of h_F (g ≈ 0.6, r > 0.75 px) is clean.
    iou_fixed = ((C > 0.5) & moving).sum() / ((C > 0.5) | moving).sum()
    assert 0.6 < iou_fixed < 0.9, iou_fixed
    g = otsu_boundary(soft_histogram(C, valid))
    assert 0.5 < g < 0.9, g
    M = rigid_map(C, g)
    pred = M < 0.5
    iou = (pred & moving).sum() / (pred | moving).sum()
    assert iou > 0.95, iou
    fused = fuse(M, fr, fo)
    np.testing.assert_allclose(fused[moving], fo[moving], atol=0.02)  # moving: optical flow kept
    assert np.abs(fused[~moving] - fr[~moving]).mean() < 0.01  # static: rigid flow
    # torch gives the same mask
    Mt = RT.rigid_map(RT.residual_map(to_t(fo), to_t(fr), to_t(valid.astype(float))), g)
    np.testing.assert_allclose(Mt[0, 0].numpy(), M, atol=1e-5)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(24, 40, 3\)"):
        residual_map(np.zeros((H, W, 3)), np.zeros((H, W, 2)))
    with pytest.raises(ValueError, match=r"\(1, 3, 24, 40\)"):
        RT.residual_map(torch.zeros(1, 3, H, W), torch.zeros(1, 2, H, W))
    with pytest.raises(ValueError, match=r"\(2, 2, 24, 40\)"):
        RT.soft_histogram(torch.zeros(2, 2, H, W))


def test_rigid_map_on_synthetic_ground_truth_flows():
    # F^o = ground-truth flow, F^r = rigid flow from ground-truth depth + pose:
    # moving objects (obj_map > 0) are exactly where they differ. C_F = r / (r + s)
    # with s = max(median r, 0.5 px) = 0.5 px here (most pixels are static, r ≈ 0), so
    # the fixed boundary g = 0.5 calls r > 0.5 px moving: per-scene IoU 0.95–1.0,
    # pooled ~0.99 (the earlier q99 normaliser gave ~0.63 at g = 0.5: one fast mover
    # pushed the slow ones below it).
    render = pytest.importorskip("effiscene.synth.render")
    inter = union = 0
    for idx in range(4):
        p = render.render_pair(idx, 0, size=(96, 320))
        fr, valid = rigid_flow(p.depth_t, p.T_t1_t, p.K)
        val = valid & p.valid_occ
        C = residual_map(p.flow, fr, val)
        pred = (rigid_map(C, 0.5) < 0.5) & val
        gt = (p.obj_map > 0) & val
        assert (pred & gt).sum() / (pred | gt).sum() > 0.9, idx
        inter += (pred & gt).sum()
        union += (pred | gt).sum()
    assert union > 0 and inter / union > 0.97, inter / union


# ---------------------------------------------------------------- the implementation == a straightforward reference


def _ref_residual_map(flow_o, flow_r, valid, q=0.5, floor_px=0.5):
    d = np.asarray(flow_o, np.float64) - np.asarray(flow_r, np.float64)
    r = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    valid = valid & np.isfinite(r)
    scale = floor_px
    if valid.any():
        scale = max(float(np.quantile(r[valid], q)), scale)
    r = np.where(valid, r, 0.0)
    return r / (r + scale)


def _ref_soft_histogram(C, valid, bins=100):
    C = np.asarray(C, np.float64)
    x = C[valid & np.isfinite(C)]
    if x.size == 0:
        return np.eye(bins)[0]
    x = np.clip(x, 0.0, 1.0) * (bins - 1)
    centres = np.arange(bins)
    w = np.maximum(0.0, 1.0 - np.abs(x[:, None] - centres[None, :]))  # the kernel, densely
    return w.sum(0) / x.size


def _ref_rigid_map(C, g, alpha):
    return 1.0 - 1.0 / (1.0 + np.exp(-alpha * (np.asarray(C, np.float64) - g)))


def _ref_fuse(M, fr, fo):
    M = np.asarray(M, np.float64)[..., None]
    return M * fr + (1.0 - M) * fo


def _random_flows(rng, shape, dtype, p_invalid=0.3):
    H, W = shape
    fr = rng.normal(0, 5, (H, W, 2))
    fo = fr + rng.normal(0, 0.5, (H, W, 2)) * rng.gamma(0.5, 1.0, (H, W, 1))
    fo[H // 4 : H // 2, W // 3 : W // 2] += [8.0, -3.0]  # a moving block
    valid = rng.random((H, W)) > p_invalid
    fr[~valid] = 0.0
    return fo.astype(dtype), fr.astype(dtype), valid


@pytest.mark.parametrize("dtype", [np.float32, np.float64])  # float64 flows are worked in float32
@pytest.mark.parametrize("shape", [(24, 40), (256, 320)])
def test_ops_equal_a_float64_reference_with_invalid_pixels(dtype, shape):
    rng = np.random.default_rng(11)
    fo, fr, valid = _random_flows(rng, shape, dtype)
    fo[3, 5] = np.nan  # a non-finite residual at a valid pixel: left out of everything
    fr[7, 9] = np.inf
    valid_eff = valid & np.isfinite(fo).all(-1) & np.isfinite(fr).all(-1)
    for q in (0.0, 0.37, 0.9, 0.99, 1.0):
        C = residual_map(fo, fr, valid, q=q)
        assert C.dtype == np.float32 and C.shape == shape
        tol = 3e-7 if dtype == np.float32 else 3e-6  # the float32 cast of float64 flows
        np.testing.assert_allclose(C, _ref_residual_map(fo, fr, valid, q=q), rtol=0, atol=tol)
        assert np.all(C[~valid_eff] == 0)
    C = residual_map(fo, fr, valid)
    for Cin in (C, C.astype(np.float64)):
        h = soft_histogram(Cin, valid_eff)
        assert h.dtype == np.float32 and h.sum() == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(h, _ref_soft_histogram(Cin, valid_eff), rtol=0, atol=2e-7)
    for g, alpha in ((0.3, 20.0), (0.05, 100.0)):
        np.testing.assert_allclose(rigid_map(C, g, alpha), _ref_rigid_map(C, g, alpha), rtol=0, atol=3e-7)
    M = rigid_map(C, 0.3)
    f = np.where(np.isfinite(fo), fo, 0), np.where(np.isfinite(fr), fr, 0)
    np.testing.assert_allclose(fuse(M, f[1], f[0]), _ref_fuse(M, f[1], f[0]), rtol=0, atol=1e-5)


def _exact_C(fo, fr, valid, q, floor_px=0.5):
    """C as residual_map must give it: float32 residuals, np.quantile's float64 'linear' scale."""
    d = fo.astype(np.float32) - fr.astype(np.float32)
    r = np.hypot(d[..., 0], d[..., 1])
    s = max(float(np.quantile(r[valid].astype(np.float64), q)), floor_px)
    return np.where(valid, r / (r + np.float32(s)), np.float32(0))


@pytest.mark.parametrize("layout", ["random", "ties", "all equal", "a block of invalid pixels"])
def test_residual_map_quantile_is_exact(layout):
    """The scale is np.quantile's 'linear' quantile of the valid residuals, bit for bit."""
    rng = np.random.default_rng(12)
    H, W = 128, 160
    fr = np.zeros((H, W, 2), np.float32)
    fo = np.zeros_like(fr)
    fo[..., 0] = {
        "random": rng.gamma(1.0, 1.0, (H, W)),
        "ties": rng.integers(0, 4, (H, W)),
        "all equal": np.full((H, W), 2.5),
        "a block of invalid pixels": np.abs(rng.normal(0, 2, (H, W))),
    }[layout]
    valid = rng.random((H, W)) > 0.3
    if layout == "a block of invalid pixels":
        valid[: int(0.69 * H)] = False
    for q in (0.0, 0.001, 0.37, 0.5, 0.9, 0.99, 1.0):
        assert np.array_equal(residual_map(fo, fr, valid, q=q, floor_px=0.01), _exact_C(fo, fr, valid, q, 0.01)), q


def test_rfm_fuse_equals_the_runtime_sequence():
    from effiscene.rfm.numpy_ops import rfm_fuse

    rng = np.random.default_rng(13)
    mlp = BoundaryMLP(rng.normal(0, 0.1, (32, 100)), np.zeros(32), rng.normal(0, 0.1, (1, 32)), np.zeros(1))
    for shape, dtype in (((256, 320), np.float32), ((24, 40), np.float64), ((256, 320), np.float32)):
        fo, fr, valid = _random_flows(rng, shape, dtype)
        C = residual_map(fo, fr, valid, q=0.95, floor_px=0.5)
        h = soft_histogram(C, valid)
        g = float(mlp(h))
        M = rigid_map(C, g, alpha=30.0)
        F = fuse(M * valid, fr, fo)
        M[~valid] = 1.0
        res = rfm_fuse(fo, fr, valid, mlp, alpha=30.0, q=0.95, floor_px=0.5)
        assert np.array_equal(res.C, C) and np.array_equal(res.hist, h) and res.g == g
        assert np.array_equal(res.M_R, M)
        assert res.fused.dtype == np.float32 and res.fused.shape == fo.shape
        np.testing.assert_allclose(res.fused, F, rtol=0, atol=4e-6)
        assert np.array_equal(res.fused[~valid], fo[~valid].astype(np.float32))  # exactly F^o
        np.testing.assert_allclose(res.fused, _ref_fuse(M * valid, fr, fo), rtol=0, atol=4e-6)
        # a given g instead of the boundary; no valid mask at all
        res2 = rfm_fuse(fo, fr, valid, g=0.25, alpha=30.0, q=0.95, floor_px=0.5)
        np.testing.assert_array_equal(res2.M_R[valid], rigid_map(C, 0.25, 30.0)[valid])
        res3 = rfm_fuse(fo, fr, None, mlp)
        C3 = residual_map(fo, fr)
        assert np.array_equal(res3.C, C3) and np.array_equal(res3.M_R, rigid_map(C3, res3.g))
    # outputs are fresh arrays, not reused scratch
    first = rfm_fuse(fo, fr, valid, mlp)
    keep = [a.copy() for a in (first.C, first.hist, first.M_R, first.fused)]
    rfm_fuse(fo * 2, fr, valid, mlp)
    residual_map(fo * 3, fr, valid)
    for a, b in zip((first.C, first.hist, first.M_R, first.fused), keep):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="exactly one"):
        rfm_fuse(fo, fr, valid)
    with pytest.raises(ValueError, match="exactly one"):
        rfm_fuse(fo, fr, valid, mlp, g=0.5)


def test_soft_histogram_huge_and_non_finite_values():
    C = np.array([[1e38, -1e38, np.inf, np.nan, 0.5, 3e37]], np.float32)
    h = soft_histogram(C)  # inf / NaN left out; huge finite values clip to 1 and 0
    expect = np.zeros(100)
    expect[99] = 2 / 4
    expect[0] = 1 / 4
    expect[[49, 50]] = 0.5 / 4  # 0.5·99 = 49.5
    np.testing.assert_allclose(h, expect, atol=1e-7)
    np.testing.assert_allclose(h, _ref_soft_histogram(C, np.ones(C.shape, bool)), atol=1e-7)


def test_rfm_ops_accept_non_contiguous_inputs():
    rng = np.random.default_rng(14)
    fo, fr, valid = _random_flows(rng, (30, 50), np.float32)
    fo_t = np.ascontiguousarray(fo.transpose(1, 0, 2)).transpose(1, 0, 2)  # same values, other strides
    fr_f = np.asfortranarray(fr)
    assert not fo_t.flags.c_contiguous
    C = residual_map(fo, fr, valid)
    assert np.array_equal(residual_map(fo_t, fr_f, valid), C)
    M = rigid_map(C, 0.3)
    assert np.array_equal(fuse(np.asfortranarray(M), fr_f, fo_t), fuse(M, fr, fo))
    assert np.array_equal(soft_histogram(np.asfortranarray(C), np.asfortranarray(valid)), soft_histogram(C, valid))


# ------------------------------------------------------------------ motion evidence


@pytest.mark.parametrize("shape,nonfinite", [((48, 72), False), ((256, 320), False), ((48, 72), True)])
def test_rfm_fuse_with_evidence_equals_the_reference(shape, nonfinite):
    """Without evidence a valid pixel is out of the statistics, static, and fused to F^r."""
    from effiscene.rfm.numpy_ops import rfm_fuse

    rng = np.random.default_rng(21)
    mlp = BoundaryMLP(rng.normal(0, 0.1, (32, 100)), np.zeros(32), rng.normal(0, 0.1, (1, 32)), np.zeros(1))
    fo, fr, valid = _random_flows(rng, shape, np.float32)
    ev = rng.random(shape) > 0.4
    if nonfinite:
        fr[~valid] = np.inf  # F^r undefined where invalid: the masked path
    stats = valid & ev
    C = residual_map(fo, fr, stats)
    h = soft_histogram(C, stats)
    g = float(mlp(h))
    M = rigid_map(C, g)
    M[~stats] = 1.0
    res = rfm_fuse(fo, fr, valid, mlp, evidence=ev)
    assert np.array_equal(res.C, C) and np.array_equal(res.hist, h) and res.g == g
    assert np.array_equal(res.M_R, M)
    ro = valid & ~ev
    np.testing.assert_allclose(res.fused[ro], fr[ro], rtol=0, atol=1e-5)  # the rigid flow
    assert np.array_equal(res.fused[~valid], fo[~valid])  # exactly F^o where F^r is undefined
    np.testing.assert_allclose(res.fused[stats], _ref_fuse(M, fr, fo)[stats], rtol=0, atol=4e-6)
    # evidence everywhere = no evidence argument; and evidence without a valid mask
    full = rfm_fuse(fo, np.where(valid[..., None], fr, 0), valid, mlp, evidence=np.ones(shape, bool))
    base = rfm_fuse(fo, np.where(valid[..., None], fr, 0), valid, mlp)
    assert np.array_equal(full.M_R, base.M_R) and np.array_equal(full.fused, base.fused)
    res2 = rfm_fuse(fo, np.where(valid[..., None], fr, 0), None, g=0.5, evidence=ev)
    assert np.array_equal(res2.M_R[~ev], np.ones(int((~ev).sum()), np.float32))
    with pytest.raises(ValueError, match="evidence"):
        rfm_fuse(fo, fr, valid, mlp, evidence=ev[:-1])


def test_rfm_fuse_sparse_evidence_and_a_non_finite_statistics_pixel():
    """The shipped pipeline's case (~8 % evidence, clustered): the stage equals the public
    sequence on the statistics pixels; a non-finite residual there gets C = 0 (left out
    of the quantile, counted in bin 0 of the histogram), as residual_map / soft_histogram say."""
    rng = np.random.default_rng(5)
    mlp = BoundaryMLP(rng.normal(0, 0.1, (32, 100)), np.zeros(32), rng.normal(0, 0.1, (1, 32)), np.zeros(1))
    shape = (300, 360)
    fo, fr, valid = _random_flows(rng, shape, np.float32)
    ev = rng.random(shape) > 0.92
    ev[: shape[0] // 4, : shape[1] // 3] = True  # a moving block
    stats = valid & ev
    i, j = np.argwhere(stats)[0]
    fr[i, j] = np.inf
    with np.errstate(invalid="ignore"):  # F there is not finite either (inf·0 in the blend)
        res = rfm_fuse(fo, fr, valid, mlp, evidence=ev)
    C = residual_map(fo, fr, stats)
    assert C[i, j] == 0 and np.array_equal(res.C, C)
    assert np.array_equal(res.hist, soft_histogram(C, stats)) and res.g == float(mlp(res.hist))
    assert np.array_equal(res.M_R[stats], rigid_map(C, res.g)[stats]) and (res.M_R[~stats] == 1).all()
    ro = valid & ~ev
    assert np.array_equal(res.fused[ro], fr[ro]) and np.array_equal(res.fused[~valid], fo[~valid])
    ok = stats.copy()
    ok[i, j] = False
    np.testing.assert_allclose(res.fused[ok], _ref_fuse(res.M_R, fr, fo)[ok], rtol=0, atol=4e-6)


def _shifted_pair(rng, H=40, W=64, shift=3):
    """I_t1(x) = I_t(x − shift·e_u): the true flow is (shift, 0) everywhere it stays inside."""
    big = rng.random((H, W + shift, 3)).astype(np.float32)
    img_t = big[:, shift:].copy()
    img_t1 = big[:, :W].copy()
    return img_t, img_t1


def test_luma_warp_error_zero_for_the_true_flow_and_inside_mask():
    from effiscene.rfm.evidence import luma_warp_error

    rng = np.random.default_rng(5)
    img_t, img_t1 = _shifted_pair(rng)
    H, W = img_t.shape[:2]
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 3.0
    e, inside = luma_warp_error(img_t, img_t1, flow)
    assert e.shape == (H, W) and e.dtype == np.float32
    assert inside[:, : W - 3].all() and not inside[:, W - 3 :].any()
    assert e[inside].max() < 1e-5
    e0, _ = luma_warp_error(img_t, img_t1, np.zeros_like(flow))
    assert e0.mean() > 0.2  # uniform noise: mean |a − b| = 1/3
    with pytest.raises(ValueError, match="flow"):
        luma_warp_error(img_t, img_t1, flow[:, :-1])


def test_motion_evidence_only_where_the_optical_flow_beats_the_rigid_one():
    from effiscene.rfm.evidence import motion_evidence

    rng = np.random.default_rng(6)
    img_t, img_t1 = _shifted_pair(rng)
    H, W = img_t.shape[:2]
    fo = np.zeros((H, W, 2), np.float32)
    fo[..., 0] = 3.0  # the true flow
    fr = fo.copy()
    fr[:, W // 2 :, 0] = 0.0  # rigid flow wrong on the right half: F^o explains, F^r does not
    fr[:H // 4, W // 2 :, 0] = -100.0  # and leaves the image at the top right
    ev = motion_evidence(img_t, img_t1, fo, fr)
    inside = np.zeros((H, W), bool)
    inside[:, : W - 3] = True
    assert not ev[:, : W // 2].any()  # F^r explains as well as F^o: no evidence
    assert ev[: H // 4, W // 2 : W - 3].all()  # F^r leaves the frame, F^o explains
    # F^o explains, F^r does not, unless the luma it points at happens to match (random RGB)
    assert ev[H // 4 :, W // 2 : W - 3].mean() > 0.9
    assert not ev[:, W - 3 :].any()  # F^o leaves the frame
    bad = fo + rng.normal(0, 8, fo.shape).astype(np.float32)  # wrong optical flow: never evidence
    assert motion_evidence(img_t, img_t1, bad, fr).mean() < 0.05
    with pytest.raises(ValueError, match="tau"):
        motion_evidence(img_t, img_t1, fo, fr, tau=0.0)


def test_motion_evidence_torch_twin_and_rfm_layer_match_numpy():
    """The training twin agrees with the runtime's evidence, and RfMLayer(evidence) with rfm_fuse."""
    from effiscene.nn.rfm import RfMLayer
    from effiscene.rfm.evidence import motion_evidence
    from effiscene.rfm.numpy_ops import rfm_fuse

    rng = np.random.default_rng(8)
    img_t, img_t1 = _shifted_pair(rng, H=36, W=52, shift=2)
    H, W = img_t.shape[:2]
    fo = np.zeros((H, W, 2), np.float32)
    fo[..., 0] = 2.0
    fo[10:20, 10:30] += rng.normal(0, 3, (10, 20, 2)).astype(np.float32)  # a wrong patch
    fr = fo.copy()
    fr[:, W // 2 :, 0] = 0.3  # F^r explains the right half worse (a "mover")
    ev_np = motion_evidence(img_t, img_t1, fo, fr)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]
    ev_t = RT.motion_evidence(t(img_t), t(img_t1), t(fo), t(fr))[0, 0].numpy() > 0.5
    assert ev_np.any() and (~ev_np).any()
    assert (ev_np == ev_t).mean() > 0.99  # cv2.remap's 1/32-px weights vs grid_sample
    valid = np.ones((H, W), bool)
    valid[:3] = False
    layer = RfMLayer(alpha=20.0).double()
    ev = torch.from_numpy(ev_np.astype(np.float64))[None, None]
    vt = torch.from_numpy(valid.astype(np.float64))[None, None]
    with torch.no_grad():
        M, g, C = layer(t(fo).double(), t(fr).double(), vt, ev)
    mlp = BoundaryMLP(layer.boundary.state_dict())
    res = rfm_fuse(fo, fr, valid, mlp, evidence=ev_np)
    assert abs(float(g) - res.g) < 1e-5
    np.testing.assert_allclose(C[0, 0].numpy(), res.C, atol=1e-5)
    ro = valid & ~ev_np
    assert (M[0, 0].numpy()[ro] == 1.0).all()
    np.testing.assert_allclose(M[0, 0].numpy()[valid], res.M_R[valid], atol=1e-4)


def test_motion_evidence_equals_the_exact_inside_test_off_the_border():
    """The fast evidence (outside sampled as a huge luma) equals inside_o & e_o < tau & (e_r > e_o + δ
    or outside_r) from luma_warp_error, except for targets within 1/64 px outside the image."""
    from effiscene.rfm.evidence import motion_evidence, luma_warp_error

    rng = np.random.default_rng(12)
    H, W = 40, 64
    base = rng.random((H, W, 3)).astype(np.float32)
    img_t, img_t1 = base, np.clip(base + rng.normal(0, 0.01, base.shape), 0, 1).astype(np.float32)
    fo = rng.normal(0, 0.3, (H, W, 2)).astype(np.float32)
    fo[:, :8, 0] -= rng.uniform(0, 12, (H, 8)).astype(np.float32)  # many targets leave on the left
    fr = fo + rng.normal(0, 1.0, (H, W, 2)).astype(np.float32)
    fr[5:9] = np.nan  # undefined rigid flow: outside
    for tau, delta in ((0.03, 0.01), (0.2, 0.0)):
        fast = motion_evidence(img_t, img_t1, fo, fr, tau, delta)
        e_o, in_o = luma_warp_error(img_t, img_t1, fo)
        e_r, in_r = luma_warp_error(img_t, img_t1, np.nan_to_num(fr, nan=NOWHERE_PX))
        ref = in_o & (e_o < tau) & ((e_r > e_o + delta) | ~in_r)
        assert ref.any() and (~ref).any()
        x = np.arange(W)[None, :]
        y = np.arange(H)[:, None]
        near = np.zeros((H, W), bool)
        for f in (fo, np.nan_to_num(fr, nan=NOWHERE_PX)):
            gx, gy = x + f[..., 0], y + f[..., 1]
            near |= ((gx < 0) & (gx > -1 / 64)) | ((gx > W - 1) & (gx < W - 1 + 1 / 64))
            near |= ((gy < 0) & (gy > -1 / 64)) | ((gy > H - 1) & (gy < H - 1 + 1 / 64))
        assert not (fast != ref)[~near].any()


def test_luma_warp_error_twins_agree_and_clean_non_finite_flow():
    """numpy and torch: the same error and inside mask; a non-finite flow has no target
    (inside False, e = Y_t: the zero padding), and the other pixels are unaffected."""
    from effiscene.rfm.evidence import luma_warp_error

    rng = np.random.default_rng(9)
    img_t, img_t1 = _shifted_pair(rng, H=30, W=44, shift=2)
    H, W = img_t.shape[:2]
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 2.0
    flow += rng.normal(0, 0.3, flow.shape).astype(np.float32)
    clean_e, clean_in = luma_warp_error(img_t, img_t1, flow)
    bad = np.zeros((H, W), bool)
    bad[3, 4] = bad[10, 20] = bad[11, 21] = True
    flow[3, 4, 0], flow[10, 20, 1], flow[11, 21] = np.nan, np.inf, -np.inf
    e, inside = luma_warp_error(img_t, img_t1, flow)
    y_t = img_t @ np.float32([0.299, 0.587, 0.114])
    assert not inside[bad].any() and np.allclose(e[bad], y_t[bad], atol=1e-6)
    assert np.array_equal(e[~bad], clean_e[~bad]) and np.array_equal(inside[~bad], clean_in[~bad])
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]
    et, it = RT.luma_warp_error(t(img_t), t(img_t1), t(flow))
    assert torch.isfinite(et).all()
    assert np.array_equal(it[0, 0].numpy() > 0.5, inside)
    np.testing.assert_allclose(et[0, 0].numpy(), e, atol=0.02)  # cv2's 1/32-px weights vs grid_sample
    np.testing.assert_allclose(et[0, 0].numpy()[bad], y_t[bad], atol=1e-6)


def test_motion_evidence_twins_treat_non_finite_flows_alike():
    from effiscene.rfm.evidence import motion_evidence

    rng = np.random.default_rng(10)
    img_t, img_t1 = _shifted_pair(rng, H=30, W=44, shift=2)
    H, W = img_t.shape[:2]
    fo = np.zeros((H, W, 2), np.float32)
    fo[..., 0] = 2.0
    fr = np.zeros_like(fo)  # wrong: F^o is evidence wherever it stays inside
    fo[5, :10] = np.nan  # no optical flow: never evidence
    fr[20, :10] = np.inf  # no rigid flow: outside, so F^o's explanation counts
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]
    ev = motion_evidence(img_t, img_t1, fo, fr)
    ev_t = RT.motion_evidence(t(img_t), t(img_t1), t(fo), t(fr))[0, 0].numpy() > 0.5
    assert not ev[5, :10].any() and not ev_t[5, :10].any()
    assert ev[20, :10].all() and ev_t[20, :10].all()
    assert (ev == ev_t).mean() > 0.99


def _t(a):
    a = np.asarray(a)
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1) if a.ndim == 3 else a[None]))[None]


@pytest.mark.parametrize("with_evidence", [False, True])
def test_rfm_fuse_twins_agree(with_evidence):
    """numpy_ops.rfm_fuse (runtime) and torch_ops.rfm_fuse (training) give the same stage,
    with F^r undefined (NaN) where invalid; RfMLayer gives the same g and M_R on valid pixels."""
    from effiscene.nn.rfm import RfMLayer

    rng = np.random.default_rng(22)
    fo, fr, valid = _random_flows(rng, (40, 56), np.float32)
    fr[~valid] = np.nan
    ev = (rng.random(valid.shape) > 0.5) if with_evidence else None
    layer = RfMLayer().double()
    mlp = BoundaryMLP(layer.boundary.state_dict())
    res = rfm_fuse(fo, fr, valid, mlp, evidence=ev)
    ev_t = None if ev is None else _t(ev.astype(np.float64))
    with torch.no_grad():
        rt = RT.rfm_fuse(_t(fo).double(), _t(fr).double(), _t(valid.astype(np.float64)), layer.boundary, evidence=ev_t)
        M, g, C = layer(_t(fo).double(), _t(fr).double(), _t(valid.astype(np.float64)), ev_t)
    assert abs(float(rt.g) - res.g) < 1e-6 and abs(float(g) - res.g) < 1e-6
    np.testing.assert_allclose(rt.hist[0].numpy(), res.hist, atol=1e-6)
    np.testing.assert_allclose(rt.C[0, 0].numpy(), res.C, atol=1e-5)
    np.testing.assert_allclose(rt.M_R[0, 0].numpy(), res.M_R, atol=1e-4)
    np.testing.assert_allclose(M[0, 0].numpy()[valid], res.M_R[valid], atol=1e-4)
    fused_t = rt.fused[0].permute(1, 2, 0).numpy()
    assert np.isfinite(fused_t).all() and np.isfinite(res.fused).all()
    np.testing.assert_allclose(fused_t, res.fused, atol=1e-3)
    assert np.array_equal(res.fused[~valid], fo[~valid]) and (res.M_R[~valid] == 1).all()


def test_torch_residual_map_and_histogram_leave_non_finite_values_out_like_numpy():
    rng = np.random.default_rng(23)
    fo, fr, valid = _random_flows(rng, (20, 30), np.float64)
    fo[2, 3] = np.nan
    fr[4, 5, 1] = np.inf
    cn = residual_map(fo, fr, valid)
    ct = RT.residual_map(_t(fo), _t(fr), _t(valid.astype(np.float64)))
    assert torch.isfinite(ct).all() and ct[0, 0, 2, 3] == 0 and ct[0, 0, 4, 5] == 0
    np.testing.assert_allclose(ct[0, 0].numpy(), cn, atol=3e-6)
    C = rng.random((20, 30))
    C[0, :5] = [np.nan, np.inf, -np.inf, 2.0, -1.0]
    np.testing.assert_allclose(RT.soft_histogram(_t(C))[0].numpy(), soft_histogram(C), atol=1e-6)

"""torch geometry twins agree with numpy, are differentiable, and check shapes."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from effiscene import geometry as G  # noqa: E402
from effiscene.geometry import torch_ops as T  # noqa: E402

H, W = 9, 14  # H != W
Ks = np.array(
    [
        [[120.0, 0.0, 6.3], [0.0, 97.0, 4.1], [0.0, 0.0, 1.0]],
        [[88.0, 0.0, 7.9], [0.0, 131.0, 3.2], [0.0, 0.0, 1.0]],
    ]
)


def poses(rng, n=2):
    return np.stack([G.from_rt(G.exp_so3(rng.uniform(-0.05, 0.05, 3)), rng.uniform(-0.3, 0.3, 3)) for _ in range(n)])


def t64(a):
    return torch.from_numpy(np.ascontiguousarray(a)).to(torch.float64)


def test_pixel_grid_matches_numpy():
    g = T.pixel_grid(2, H, W)
    assert g.shape == (2, 2, H, W)
    np.testing.assert_array_equal(g[1].permute(1, 2, 0).numpy(), G.pixel_grid(H, W))


def test_backproject_and_rigid_flow_match_numpy():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 20.0, (2, H, W))
    depth[0, 2, 3] = 0.0
    Ts = poses(rng)
    pts = T.backproject(t64(depth[:, None]), t64(Ks))
    flow, valid = T.rigid_flow(t64(depth[:, None]), t64(Ts), t64(Ks))
    assert flow.shape == (2, 2, H, W) and valid.shape == (2, 1, H, W)
    for b in range(2):
        np.testing.assert_allclose(pts[b].permute(1, 2, 0).numpy(), G.backproject(depth[b], Ks[b]), atol=1e-10)
        fn, vn = G.rigid_flow(depth[b], Ts[b], Ks[b])
        np.testing.assert_allclose(flow[b].permute(1, 2, 0).numpy(), fn, atol=1e-4)
        np.testing.assert_array_equal(valid[b, 0].numpy() > 0.5, vn)
    assert valid[0, 0, 2, 3] == 0 and torch.all(flow[0, :, 2, 3] == 0)


def test_rigid_flow_pure_translation_hand_value():
    depth = torch.full((2, 1, H, W), 5.0, dtype=torch.float64)
    Tt = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    Tt[:, 0, 3] = 0.25
    flow, _ = T.rigid_flow(depth, Tt, t64(Ks))
    assert torch.allclose(flow[0, 0], torch.tensor(120 * 0.25 / 5, dtype=torch.float64))
    assert torch.allclose(flow[1, 0], torch.tensor(88 * 0.25 / 5, dtype=torch.float64))
    assert torch.allclose(flow[:, 1], torch.zeros(1, dtype=torch.float64))


def test_warp_matches_numpy():
    rng = np.random.default_rng(1)
    img = rng.random((2, 3, H, W))
    flow = rng.uniform(-4, 4, (2, 2, H, W))
    warped, inside = T.warp(t64(img), t64(flow))
    for b in range(2):
        wn, inn = G.warp_backward(img[b].transpose(1, 2, 0), flow[b].transpose(1, 2, 0))
        np.testing.assert_allclose(warped[b].permute(1, 2, 0).numpy(), wn, atol=1e-10)
        np.testing.assert_array_equal(inside[b, 0].numpy() > 0.5, inn)
    # float32 path too
    w32, _ = T.warp(t64(img).float(), t64(flow).float())
    assert w32.dtype == torch.float32
    np.testing.assert_allclose(w32.numpy(), warped.numpy(), atol=1e-5)


def test_fb_consistency_matches_numpy():
    rng = np.random.default_rng(2)
    fw = np.zeros((1, 2, H, W))
    fw[:, 0], fw[:, 1] = 2.0, -1.0
    bw = -fw + rng.normal(0, 0.5, fw.shape)
    m = T.fb_consistency(t64(fw), t64(bw))
    mn = G.fb_consistency(fw[0].transpose(1, 2, 0), bw[0].transpose(1, 2, 0))
    assert m.shape == (1, 1, H, W)
    assert 0 < mn.sum() < H * W  # a mixed mask, so the comparison means something
    np.testing.assert_array_equal(m[0, 0].numpy() > 0.5, mn)


def test_disp_to_depth_batched():
    disp = torch.tensor([[[[10.0, 0.0]]], [[[20.0, -1.0]]]])
    depth = T.disp_to_depth(disp, torch.tensor([700.0, 350.0]), torch.tensor([0.5, 0.2]))
    assert torch.allclose(depth.flatten(), torch.tensor([35.0, 0.0, 3.5, 0.0]))
    assert torch.allclose(T.depth_to_disp(depth, torch.tensor([700.0, 350.0]), 0.5 * torch.tensor([1.0, 0.4])).flatten(),
                          torch.tensor([10.0, 0.0, 20.0, 0.0]))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        T.disp_to_depth(disp, torch.ones(3), 1.0)


def test_gradcheck_rigid_flow():
    rng = np.random.default_rng(3)
    depth = t64(rng.uniform(2.0, 6.0, (1, 1, 3, 4))).requires_grad_()
    Tt = t64(poses(rng, 1)).requires_grad_()
    K = t64(Ks[:1]).requires_grad_()
    assert torch.autograd.gradcheck(lambda d, p, k: T.rigid_flow(d, p, k)[0], (depth, Tt, K))


def test_gradcheck_warp():
    rng = np.random.default_rng(4)
    img = t64(rng.random((1, 2, 4, 5))).requires_grad_()
    # Keep targets away from integer coordinates (bilinear kinks) and the border.
    flow = t64(rng.uniform(0.1, 0.4, (1, 2, 4, 5)) * np.array([1, -1]).reshape(1, 2, 1, 1))
    flow = flow.requires_grad_()
    assert torch.autograd.gradcheck(lambda i, f: T.warp(i, f)[0], (img, flow))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(2, 3, 9, 14\)"):
        T.rigid_flow(torch.ones(2, 3, H, W), torch.eye(4).repeat(2, 1, 1), torch.eye(3).repeat(2, 1, 1))
    with pytest.raises(ValueError, match=r"\(1, 3, 3\)"):
        T.rigid_flow(torch.ones(2, 1, H, W), torch.eye(4).repeat(2, 1, 1), torch.eye(3).repeat(1, 1, 1))
    with pytest.raises(ValueError, match=r"\(1, 3, 9, 14\)"):
        T.warp(torch.ones(1, 3, H, W), torch.ones(1, 3, H, W))


def test_package_init_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, effiscene.geometry, effiscene.rfm; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)

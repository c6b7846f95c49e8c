"""VolumeDepthCNN: the cost-volume stereo network (effiscene/nn/depth_volume.py).

What it must do that the PWC-style DepthCNN did not: respond to the right
image. Checked on the untrained net (the stereo path is open from the start)
and, where the shipped depth model is a volume net, on the shipped weights.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from effiscene.nn import DepthCNN, VolumeDepthCNN, VolumeDepthConfig, build_depth_net

MODELS = Path(__file__).resolve().parents[1] / "models"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """Random RGB texture, lightly blurred (1, 3, h, w) in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(1, 3, h, w, generator=g)
    return torch.nn.functional.avg_pool2d(t, 3, 1, 1, count_include_pad=False)


def shifted_pair(h: int, w: int, d: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A rectified pair with constant disparity ``d``: left pixel x matches right pixel x − d."""
    tex = texture(h, w + 64, seed)
    left = tex[..., 32 : 32 + w]
    right = tex[..., 32 + d : 32 + d + w]  # right[x − d] = tex[32 + x] = left[x]
    return left.contiguous(), right.contiguous()


def small_net(seed: int = 0) -> VolumeDepthCNN:
    torch.manual_seed(seed)
    return VolumeDepthCNN().eval()


def test_shapes_positive_flip_trick_and_divisor():
    net = small_net()
    assert net.size_divisor == 4
    for h, w in [(64, 96), (40, 124)]:  # H != W, sides only multiples of 4
        left, right = texture(h, w, 1), texture(h, w, 2)
        with torch.no_grad():
            d = net(left, right)
            dl, dr = net.forward_both(left, right)
            seq = net.forward_train(left, right)
        assert d.shape == (1, 1, h, w) and torch.all(d >= 0)
        torch.testing.assert_close(dl, d, atol=1e-5, rtol=1e-5)
        ref_r = torch.flip(net(torch.flip(right, [3]), torch.flip(left, [3])), [3])
        torch.testing.assert_close(dr, ref_r, atol=1e-5, rtol=1e-5)
        assert len(seq) == 2 and all(s.shape == (1, 1, h, w) for s in seq)
        torch.testing.assert_close(seq[-1], d)
    with pytest.raises(ValueError, match=r"\(1, 3, 64, 98\)"):
        net(texture(64, 98), texture(64, 98))
    with pytest.raises(ValueError, match="differ in shape"):
        net(texture(64, 96), texture(64, 92))
    with pytest.raises(ValueError, match="max_disp"):
        VolumeDepthCNN(VolumeDepthConfig(max_disp=1))


@pytest.mark.parametrize("d", [0, 8, 20])
def test_untrained_net_is_already_a_matcher(d):
    """At initialisation the logits are β·cosine cost (aggregation and refinement start at zero):
    a constant-disparity pair gives back its disparity, right = left gives ≈ 0."""
    net = small_net()
    left, right = shifted_pair(64, 160, d)
    with torch.no_grad():
        out = net(left, right)[0, 0, 8:-8, 40:-8]  # away from the borders (x − d must stay inside)
    assert abs(float(out.median()) - d) < 1.5, float(out.median())


def test_stereo_path_is_open_at_initialisation():
    """|∂disp/∂right| is of the order of |∂disp/∂left| (the PWC DepthCNN: 330× smaller)."""
    ratios = {}
    for name, net in (("volume", small_net()), ("pwc", DepthCNN().eval())):
        left, right = shifted_pair(64, 160, 8)
        left.requires_grad_(True)
        right.requires_grad_(True)
        net(left, right).mean().backward()
        ratios[name] = float(right.grad.abs().mean() / left.grad.abs().mean())
    assert ratios["volume"] > 0.3, ratios
    assert ratios["volume"] > 10 * ratios["pwc"], ratios


def test_gradients_reach_every_parameter():
    net = VolumeDepthCNN(VolumeDepthConfig(features=(8, 16), max_disp=8, aggregation=(8,), aggregation_dilations=(2,),
                                            refine=(8,), refine_dilations=(1,)))
    left, right = shifted_pair(32, 64, 4)
    # one step first: the zero-initialised last layers pass no gradient to what lies before them
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        dl, dr = net.forward_both(left, right)
        loss = (dl - 3.0).abs().mean() + (dr - 5.0).abs().mean() + sum(((s - 2.0) ** 2).mean() for s in net.forward_train(left, right))
        loss.backward()
        opt.step()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not missing, missing


def test_factory_and_training_config(tmp_path):
    from effiscene.train.checkpoint import load_nets, save_checkpoint
    from effiscene.train.config import default_config
    from effiscene.train.stages import build_nets

    assert isinstance(build_depth_net("small", "volume", max_disp=16), VolumeDepthCNN)
    with pytest.raises(ValueError, match="depth network kind"):
        build_depth_net("small", "cubic")
    cfg = default_config(1)
    cfg.model.depth_kind = "volume"
    cfg.model.depth_max_disp = 24
    nets = build_nets(cfg.model)
    assert isinstance(nets["depth"], VolumeDepthCNN) and nets["depth"].config.max_disp == 24
    with torch.no_grad():
        nets["depth"].refine[-1].bias.fill_(0.3)  # a non-initial weight must come back
    path = save_checkpoint(tmp_path / "v.ckpt", nets=nets, config=cfg, step=3)
    back = load_nets(path)["depth"]
    assert isinstance(back, VolumeDepthCNN) and back.config.max_disp == 24
    assert float(back.refine[-1].bias.detach()) == pytest.approx(0.3)
    cfg.model.depth_pyramid = [8, 8, 8]  # a PWC-only key: refused, not ignored
    with pytest.raises(ValueError, match="depth_pyramid"):
        build_nets(cfg.model)
    cfg.model.depth_kind = "cubic"
    from effiscene.errors import InputError

    with pytest.raises(InputError, match="depth_kind"):
        cfg.validate()


def _onnx_matches_torch_at_a_second_size(net: VolumeDepthCNN, tmp_path: Path) -> np.ndarray:
    """``net`` traced at 64×160 and run by onnxruntime at 96×124 (H != W): the same disparity as
    torch's there, within float32 rounding; returns torch's."""
    ort = pytest.importorskip("onnxruntime")
    path = tmp_path / "depth.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net, shifted_pair(64, 160, 8), str(path), dynamo=False, opset_version=17,
            input_names=["left", "right"], output_names=["disp"],
            dynamic_axes={k: {0: "B", 2: "H", 3: "W"} for k in ("left", "right", "disp")},
        )
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    left, right = shifted_pair(96, 124, 12, seed=5)
    with torch.no_grad():
        ref = net(left, right).numpy()
    got = sess.run(None, {"left": left.numpy(), "right": right.numpy()})[0]
    assert got.shape == ref.shape == (1, 1, 96, 124)
    assert float(np.abs(got - ref).max()) <= 1e-3 + 1e-4 * float(np.abs(ref).max())
    return ref


def test_onnx_parity_at_second_size(tmp_path):
    net = small_net(3)
    with torch.no_grad():  # non-zero aggregation and refinement, so the whole graph is checked
        for m in (net.aggregate[-1], net.refine[-1]):
            m.weight.normal_(0.0, 0.05)
    ref = _onnx_matches_torch_at_a_second_size(net, tmp_path)
    assert float(np.median(ref[0, 0, 8:-8, 40:-8])) > 4.0  # a real disparity went through, not zeros


def _shipped_volume_session():
    ort = pytest.importorskip("onnxruntime")
    path = MODELS / "depth.onnx"
    if not path.exists():
        pytest.skip("no shipped depth model")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = sess.get_modelmeta().custom_metadata_map.get("effiscene.name", "")
    if "VolumeDepthCNN" not in name:
        pytest.skip(f"the shipped depth model is {name!r}, not a volume net")
    return sess


@pytest.mark.parametrize("d", [0, 6, 16])
def test_shipped_depth_model_uses_the_right_image(d):
    """The shipped DepthCNN recovers a constant disparity from a textured pair (and 0 for right = left)."""
    sess = _shipped_volume_session()
    left, right = shifted_pair(128, 416, d, seed=11)
    out = sess.run(None, {"left": left.numpy(), "right": right.numpy()})[0][0, 0, 8:-8, 48:-8]
    assert abs(float(np.median(out)) - d) < 1.0, float(np.median(out))


@pytest.mark.parametrize("shape,D", [((2, 8, 5, 19), 7), ((1, 4, 3, 6), 9), ((1, 32, 16, 52), 32)])
def test_band_correlation_equals_the_stacked_views(shape, D):
    """correlation_1d_band (matmul + skew) == correlation_1d (stacked shifts), zeros left of x − d < 0
    included, also when D exceeds the width."""
    from effiscene.nn.common import correlation_1d, correlation_1d_band

    g = torch.Generator().manual_seed(sum(shape) + D)
    fl, fr = torch.randn(*shape, generator=g), torch.randn(*shape, generator=g)
    band = correlation_1d_band(fl, fr, D)
    assert band.shape == (shape[0], D, shape[2], shape[3])
    torch.testing.assert_close(band, correlation_1d(fl, fr, list(range(D))), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(correlation_1d_band(fl, fr, D, mean=False), band * shape[1], atol=1e-4, rtol=1e-5)
    # one value by hand: pixel (y=1, x=4) at d=3 pairs left x=4 with right x=1
    assert float(band[0, 3, 1, 4]) == pytest.approx(float((fl[0, :, 1, 4] * fr[0, :, 1, 1]).mean()), abs=1e-5)
    assert float(band[0, 5, 1, 4].abs()) == 0.0  # x − d = −1: outside


def _guided_pair(seed: int = 0) -> tuple[VolumeDepthCNN, VolumeDepthCNN]:
    """An unguided net and the same net with a guide (its last layer at zero, as made)."""
    plain = small_net(seed)
    torch.manual_seed(seed + 1)
    guided = VolumeDepthCNN(VolumeDepthConfig(guide=(8, 8), guide_dilations=(1, 2, 4))).eval()
    guided.load_state_dict({**guided.state_dict(), **plain.state_dict()})
    return plain, guided


def test_a_guide_starts_as_the_unguided_net_and_is_trained_by_the_loss():
    """Made, the guide adds nothing (the same output to the bit, so a shipped net fine-tuned with
    it starts where it was); its residual reaches the output, and its parameters get gradients."""
    plain, guided = _guided_pair()
    left, right = shifted_pair(64, 128, 6)
    with torch.no_grad():
        assert torch.equal(plain(left, right), guided(left, right))
        outs = guided.forward_train(left, right)
        assert len(outs) == 3 and torch.equal(outs[2], guided(left, right))
        assert torch.equal(outs[1], plain.forward_train(left, right)[1])
    with pytest.raises(ValueError, match="guide widths"):
        VolumeDepthCNN(VolumeDepthConfig(guide=(8, 8, 8, 8)))
    opt = torch.optim.SGD(guided.guide.parameters(), lr=0.1)
    for _ in range(2):  # the first step moves the zero layer, the second reaches the rest
        opt.zero_grad()
        (guided(left, right) - 3.0).abs().mean().backward()
        opt.step()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in guided.guide.parameters())
    with torch.no_grad():
        assert not torch.equal(plain(left, right), guided(left, right))
        assert float(guided(left, right).min()) >= 0.0


def test_a_guided_net_round_trips_a_checkpoint_and_exports_at_a_second_size(tmp_path):
    from effiscene.train.checkpoint import load_nets, save_checkpoint
    from effiscene.train.config import default_config
    from effiscene.train.stages import build_nets

    cfg = default_config(1)
    cfg.model.depth_kind = "volume"
    cfg.model.depth_guide = [8, 8]
    nets = build_nets(cfg.model)
    net = nets["depth"]
    assert net.guide is not None and len(net.config.guide) == 2
    with torch.no_grad():  # non-zero everywhere, so the whole graph is checked
        for m in (net.aggregate[-1], net.refine[-1], net.guide[-1]):
            m.weight.normal_(0.0, 0.05)
    back = load_nets(save_checkpoint(tmp_path / "g.ckpt", nets=nets, config=cfg, step=1))["depth"]
    left, right = shifted_pair(64, 160, 8)
    with torch.no_grad():
        assert torch.equal(back(left, right), net.eval()(left, right))
    _onnx_matches_torch_at_a_second_size(net, tmp_path)

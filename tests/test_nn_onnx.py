"""ONNX export of every network: exported at one size, checked in onnxruntime at another.

Legacy exporter (``dynamo=False``), opset 17, dynamic batch / height / width.
Tolerance: max |ORT − torch| ≤ 1e-3 + 1e-4·max|torch| (pixels for flow and
disparity; unitless for g and the pose), i.e. 1e-3 px at the flow magnitudes
random weights give, after the full unrolled iteration count.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

ort = pytest.importorskip("onnxruntime")

from effiscene.nn import BoundaryNet, DepthCNN, FastFlowCNN, FlowCNN, PoseNet, build_flow_net  # noqa: E402
from effiscene.nn.flow_raft import quantization_exclude  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


EXPORT_HW = (64, 160)
CHECK_HW = (96, 128)  # different from the export size, H != W


class _Matrix(torch.nn.Module):
    """PoseNet with the Rodrigues conversion in the graph."""

    def __init__(self, net: PoseNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, a, b):
        return self.net.forward_matrix(a, b)


def _export(model, args, names, out, path):
    axes = {n: ({0: "B", 2: "H", 3: "W"} if a.dim() == 4 else {0: "B"}) for n, a in zip(names, args)}
    axes[out] = {0: "B", 2: "H", 3: "W"} if out in ("flow", "disp") else {0: "B"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model, args, str(path), dynamo=False, opset_version=17,
            input_names=list(names), output_names=[out], dynamic_axes=axes,
        )
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _check(sess, model, inputs, names):
    with torch.no_grad():
        ref = model(*inputs).numpy()
    got = sess.run(None, {n: t.numpy() for n, t in zip(names, inputs)})[0]
    assert got.shape == ref.shape
    tol = 1e-3 + 1e-4 * float(np.abs(ref).max())
    diff = float(np.abs(got - ref).max())
    assert diff <= tol, f"ORT differs from torch by {diff:.3g} (tolerance {tol:.3g})"
    return ref


def _fast_global_convex():
    """A narrow FastFlowCNN with global matching and a convex head far from its bilinear start."""
    net = build_flow_net(
        "fast", "small", match="global", upsample="convex", mask_dim=8, enc_channels=(8, 8, 16, 16),
        feat_dim=8, match_dim=16, hidden_dim=8, context_dim=8, refine_dim=16, iters=2,
    )
    with torch.no_grad():
        for p in net.update.mask_head.parameters():
            p.add_(0.5 * torch.randn_like(p))
    return net


def _pair(b, hw, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, *hw, generator=g), torch.rand(b, 3, *hw, generator=g)


@pytest.mark.parametrize(
    "make",
    [
        lambda: build_flow_net("raft", "small", iters=12),
        lambda: build_flow_net("pwc", "small", pyramid=(8, 16, 16, 24, 24, 32), estimator=(32, 16), context=(16, 16), context_dilations=(1, 4)),
        lambda: build_flow_net("fast", "small"),
        lambda: build_flow_net("fast", "small", match_prior=0.3),
        lambda: build_flow_net("fast", "small", match_prior=0.3, pad="edge"),
        _fast_global_convex,
    ],
    ids=["raft_small_12iters", "pwc_small", "fast_small", "fast_small_match_prior", "fast_small_edge",
         "fast_global_convex"],
)
def test_flow_onnx_parity_at_second_size(make, tmp_path):
    torch.manual_seed(0)
    net = make().eval()
    names = ["image1", "image2"]
    eh, ew = (64, 192) if net.size_divisor == 64 else EXPORT_HW
    ch, cw = (128, 64) if net.size_divisor == 64 else CHECK_HW
    sess = _export(net, _pair(1, (eh, ew), 0), names, "flow", tmp_path / "flow.onnx")
    # smooth inputs with a real shift give non-trivial flows; random ones too
    a, b = _pair(1, (ch, cw), 1)
    ref = _check(sess, net, (a, b), names)
    assert ref.shape == (1, 2, ch, cw) and np.abs(ref).max() > 1e-3
    _check(sess, net, _pair(2, (ch, cw), 2), names)  # dynamic batch
    if isinstance(net, FlowCNN):
        import onnx

        model = onnx.load(str(tmp_path / "flow.onnx"))
        keep = set(quantization_exclude(model))
        ops = {n.name: n.op_type for n in model.graph.node}
        # the index path stays float: one index MatMul per unrolled iteration,
        # every Floor; the correlation MatMul and all convolutions may be quantised
        assert sum(ops[k] == "MatMul" for k in keep) == net.iters
        assert all(k in keep for k, op in ops.items() if op == "Floor")
        assert not any(ops[k] == "Conv" for k in keep)
        assert sum(op == "MatMul" for op in ops.values()) == net.iters + 1
    if isinstance(net, FastFlowCNN):
        import onnx

        model = onnx.load(str(tmp_path / "flow.onnx"))
        keep = set(quantization_exclude(model))
        ops = {n.name: n.op_type for n in model.graph.node}
        # CPU-friendly ops only; the warp's index path (and the matcher feeding it) stays
        # float, every convolution may be quantised, refinement convolutions included
        assert not {"GridSample", "GRU", "Sigmoid", "Tanh", "Unfold"} & set(ops.values())
        assert sum(op == "GatherElements" for op in ops.values()) == net.iters  # one warp per refinement
        assert all(k in keep for k, op in ops.items() if op == "Floor")
        convs = [k for k, op in ops.items() if op == "Conv"]
        assert not any(k in keep for k in convs) and any("/update/" in k for k in convs)


def test_depth_onnx_parity_at_second_size(tmp_path):
    torch.manual_seed(0)
    net = DepthCNN().eval()
    names = ["left", "right"]
    sess = _export(net, _pair(1, (64, 160), 0), names, "disp", tmp_path / "depth.onnx")
    ref = _check(sess, net, _pair(1, (96, 128), 1), names)
    assert ref.shape == (1, 1, 96, 128) and (ref > 0).all()


@pytest.mark.parametrize("arch", ["corr", "stack"])
def test_posenet_onnx_parity_at_second_size(tmp_path, arch):
    torch.manual_seed(0)
    net = PoseNet(arch).eval()
    net.set_output_prior([0.001, -0.002, 0.0, 0.01, -0.02, -1.0], [0.015, 0.02, 0.01, 0.09, 0.025, 0.28])
    with torch.no_grad():  # larger outputs than the 1e-3-scaled head gives, to make the check bite
        net.pred.weight.mul_(100.0)
    model = _Matrix(net).eval()
    names = ["img_t", "img_t1"]
    sess = _export(model, _pair(1, (64, 160), 0), names, "T_t1_t", tmp_path / "pose.onnx")
    ref = _check(sess, model, _pair(2, (96, 128), 1), names)
    assert ref.shape == (2, 4, 4)
    R = ref[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-5)


def test_boundary_net_onnx_parity(tmp_path):
    torch.manual_seed(0)
    net = BoundaryNet().eval()
    h = torch.softmax(torch.randn(1, 100), dim=1)
    sess = _export(net, (h,), ["hist"], "g", tmp_path / "g.onnx")
    ref = _check(sess, net, (torch.softmax(torch.randn(3, 100) * 3, dim=1),), ["hist"])
    assert ref.shape == (3, 1) and ((ref > 0) & (ref < 1)).all()

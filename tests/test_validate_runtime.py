"""Validation scores the model that trains and ships: its M_R equals the runtime's.

Validation (what ``val.jsonl`` is computed from, ``StageModel.infer``) once called the RfM layer
without the motion-evidence mask that training and the runtime apply, so an
evidence-trained model was validated as the paper's plain layer. Here the
shipped weights run through the validation chain, and the runtime's RfM stage
(numpy ``motion_evidence`` + ``rfm_fuse`` with the same boundary weights and the
rule the checkpoint was trained with) is run on the very same F^o, F^r and
images: the rigid maps must agree.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shipped_chain(one_torch_thread):
    from effiscene.geometry.torch_ops import rigid_flow
    from effiscene.io import read_calib, read_image
    from effiscene.train.checkpoint import load_checkpoint, load_nets
    from effiscene.train.config import config_from_dict
    from effiscene.train.dataset import prepare_sample, sample_tensors
    from effiscene.train.stages import StageModel
    from effiscene.data import FrameSample

    ckpt = load_checkpoint(ROOT / "models" / "weights.pt")
    cfg = config_from_dict(ckpt["config"])
    assert cfg.model.rfm_evidence_tau > 0, "the shipped RfM is trained with the evidence rule"
    model = StageModel(cfg, nets=load_nets(ckpt)).eval()
    calib = read_calib(ROOT / "examples" / "calib.txt")
    imgs = [read_image(ROOT / "examples" / f"{n}.png") for n in ("left_t", "left_t1", "right_t")]
    s = FrameSample(name="example", left_t=imgs[0], left_t1=imgs[1], right_t=imgs[2], K=calib.K, baseline=calib.baseline)
    work, K = prepare_sample(s, (128, 416), None)
    batch = {k: v.unsqueeze(0) for k, v in sample_tensors(work, K, s.baseline, 0).items()}
    pred = model.infer(batch)
    _, valid_r = rigid_flow(pred["depth"], pred["T"], batch["K"])
    return model, batch, pred, valid_r


def _hwc(t):
    return t[0].permute(1, 2, 0).contiguous().numpy().astype(np.float32)

def _runtime_stage(rfm, img1, img2, flow_o, flow_r, valid):
    """The runtime's RfM stage (numpy motion evidence + rfm_fuse) with the layer's boundary and rule."""
    from effiscene.rfm import numpy_ops
    from effiscene.rfm.evidence import motion_evidence

    ev = motion_evidence(img1, img2, flow_o, flow_r, rfm.evidence_tau, rfm.evidence_delta)
    return ev, numpy_ops.rfm_fuse(flow_o, flow_r, valid, numpy_ops.BoundaryMLP(rfm.boundary.state_dict()),
                                  alpha=rfm.alpha, q=rfm.q, floor_px=rfm.floor_px, evidence=ev)



def test_validation_rigidity_equals_runtime(shipped_chain):
    model, batch, pred, valid_r = shipped_chain
    rfm = model.rfm
    img1, img2 = _hwc(batch["img1"]), _hwc(batch["img2"])
    flow_o, flow_r = _hwc(pred["flow_optical"]), _hwc(pred["flow_rigid"])
    valid = valid_r[0, 0].numpy() > 0.5
    evidence, res = _runtime_stage(rfm, img1, img2, flow_o, flow_r, valid)
    m_val = pred["rigidity"][0, 0].numpy()
    # the evidence rule leaves most valid pixels static: without it (the old bug) most would not be
    assert 0.0 < evidence.mean() < 0.5
    moving_val, moving_rt = m_val < 0.5, res.M_R < 0.5
    disagree = float(np.mean(moving_val != moving_rt))
    # measured on these inputs: the masks are identical and M_R agrees to ~2e-11 on average
    # (grid_sample vs cv2.remap could flip a pixel at the tau boundary on other inputs)
    assert disagree == 0.0, f"validation and runtime disagree on {disagree:.2%} of the motion mask"
    assert float(np.mean(np.abs(m_val - res.M_R))) < 1e-6
    fused = _hwc(pred["flow"])
    assert float(np.mean(np.abs(fused - res.fused))) < 0.01


def test_validation_without_evidence_would_differ(shipped_chain):
    """The check above can fail: the paper's plain layer gives another mask on these inputs."""
    model, batch, pred, valid_r = shipped_chain
    m_plain, _g, _c = model.rfm(pred["flow_optical"], pred["flow_rigid"], valid_r)
    differ = float(torch.mean(((m_plain < 0.5) != (pred["rigidity"] < 0.5)).float()))
    assert differ > 0.5  # measured: 97.5 % of the pixels


def test_undefined_rigid_flow_keeps_optical_flow(shipped_chain, monkeypatch):
    """Where F^r is undefined (no depth, or behind camera t+1) validation, like the
    runtime, keeps F = F^o and reports the pixel static (M_R = 1)."""
    import effiscene.train.stages as stages

    model, batch, _pred, _valid = shipped_chain
    real = stages.rigid_flow

    def holed(depth, T, K):
        flow, valid = real(depth, T, K)
        valid = valid.clone()
        valid[..., :, :40] = 0  # a band of undefined rigid flow on the left
        return flow, valid

    monkeypatch.setattr(stages, "rigid_flow", holed)
    pred = model.infer(batch)
    _, valid_t = holed(pred["depth"], pred["T"], batch["K"])
    valid = valid_t[0, 0].numpy() > 0.5
    fused, flow_o = _hwc(pred["flow"]), _hwc(pred["flow_optical"])
    assert np.array_equal(fused[~valid], flow_o[~valid])
    assert np.all(pred["rigidity"][0, 0].numpy()[~valid] == 1.0)
    rfm = model.rfm
    img1, img2, flow_r = _hwc(batch["img1"]), _hwc(batch["img2"]), _hwc(pred["flow_rigid"])
    evidence, res = _runtime_stage(rfm, img1, img2, flow_o, flow_r, valid)
    assert np.array_equal(res.fused[~valid], fused[~valid])
    assert float(np.mean(np.abs(fused - res.fused))) < 0.01

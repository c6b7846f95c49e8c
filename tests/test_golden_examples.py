"""The runtime reproduces its recorded outputs on the bundled example frames.

``tests/data/golden_examples.npz`` was written by ``tests/data/record_golden.py``
before the issue-11 refactor (one home per formula), and recorded again when the
FastFlowCNN became the default FlowCNN (2026-12-22; the ``raft`` cases, the paper's
network, were recorded then and matched the earlier file's default), and again when the PnP
points' disparity refinement (``pnp_refine="stereo"``) became the default (2026-12-24: F^o and
the disparity unchanged, the classical case identical, the pose and what follows from it moved;
the example pair's pose error 0.0073° / 0.67 % → 0.0024° / 0.14 %), and again the same day when
``flow.onnx`` became the 4-refinement export and the networks' F^o the variational refinement of it
(the disparity unchanged, the classical case identical), and again on 2026-12-24 (evening) when
the networks' disparity became DepthCNN's sharpened by candidate selection on locally normalised
grey images (``depth_refine="select"``;
F^o and the pose unchanged) and ``rigid_flow`` went to float32 (the classical case's fused flow moved
by 2.7e-4 px, the default's, with the selection off, by 1.9e-4 px), and again on 2026-12-25 when
the block matcher's disparity joined the selection's candidates (``depth_refine="match+select"``:
the disparity and what follows from it moved; F^o, the pose and the classical case unchanged), and
again later that day when the selection's cost became shiftable windows (``SELECT_SHIFTABLE``: the
disparity and what follows from it moved, by 0.25 px on average; F^o, the pose and the classical
case unchanged). Any change to the runtime's
numbers shows here: flows and disparities must stay within 1e-4 px, the motion
masks must be identical, and the pose within 1e-6.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parent / "data"


def _recorder():
    spec = importlib.util.spec_from_file_location("record_golden", DATA / "record_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


REC = _recorder()
GOLDEN = np.load(DATA / "golden_examples.npz")


@pytest.fixture(scope="module")
def inputs():
    return REC.example_inputs()


@pytest.mark.parametrize("tag", sorted(REC.CASES))
def test_outputs_match_recording(tag, inputs):
    imgs, K, baseline = inputs
    r = REC.build(tag)(*imgs, K, baseline)
    st = int(GOLDEN[f"{tag}_stride"])
    for key in ("flow", "flow_optical", "disp"):
        got = getattr(r, key)[::st, ::st]
        want = GOLDEN[f"{tag}_{key}"]
        assert got.shape == want.shape, key
        err = float(np.abs(got - want).max())
        assert err <= 1e-4, f"{tag} {key}: max |diff| {err:.3g} px"
    motion = np.unpackbits(GOLDEN[f"{tag}_motion"])[: r.moving.size].reshape(r.moving.shape).astype(bool)
    assert np.array_equal(r.moving, motion), f"{tag}: {int((r.moving != motion).sum())} mask pixels differ"
    np.testing.assert_allclose(r.T_t1_t, GOLDEN[f"{tag}_T"], atol=1e-6)

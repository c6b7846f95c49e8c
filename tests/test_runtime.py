"""Tests of the torch-free runtime: sessions, model registry, backends, pipeline, writer, batch.

Tiny ONNX models are built directly with ``onnx.helper`` (no torch), with the
tensor names and metadata the exporter writes (``effiscene.runtime.models``).
The tiny models and scenes come from ``tests/conftest.py`` (fixtures ``models_dir``, ``scene``, ``tiny``).
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from effiscene.errors import InputError, ModelError
from effiscene.geometry.pose import exp_so3, from_rt, pose_error
from effiscene.runtime import (
    RESULT_FILES,
    ClassicalPipeline,
    GroundTruthBackend,
    Pipeline,
    SceneResult,
    chain_poses,
    load_model,
    make_session,
    predict_kitti,
    write_result,
)
from effiscene.runtime.backends import lcm, pad_to_multiple, resize_disp, resize_flow, to_nchw
from effiscene.runtime.models import FORMAT_VERSION, parse_metadata
from effiscene.runtime.result import TIMING_KEYS
from effiscene.runtime.session import resolve_threads

# ----------------------------------------------------------------------------- tiny models



# ----------------------------------------------------------------------------- torch-free


def test_runtime_imports_no_torch(models_dir, tmp_path):
    """The runtime, vis and the runtime CLI commands work with torch made unimportable."""
    code = f"""
import sys
sys.modules['torch'] = None  # any 'import torch' now raises ImportError
import numpy as np
import effiscene.runtime, effiscene.vis, effiscene.cli.infer, effiscene.cli.odometry
from effiscene.runtime import Pipeline, ClassicalPipeline, write_result
rng = np.random.default_rng(0)
img = rng.random((40, 72, 3)).astype(np.float32)
K = np.array([[60.0, 0, 35.0], [0, 58.0, 20.0], [0, 0, 1]])
r = Pipeline.from_dir({str(models_dir)!r}, working_size=(32, 64))(img, img, img, K, 0.5)
write_result({str(tmp_path / 'out')!r}, r, img)
ClassicalPipeline(working_size=(32, 64))(img, img, img, K, 0.5)
assert sys.modules.get('torch') is None
print('ok')
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().endswith("ok")


# ----------------------------------------------------------------------------- session / models


def test_resolve_threads_env(monkeypatch):
    monkeypatch.delenv("EFFISCENE_THREADS", raising=False)
    assert resolve_threads(None) == 2
    monkeypatch.setenv("EFFISCENE_THREADS", "3")
    assert resolve_threads(None) == 3
    assert resolve_threads(1) == 1  # the argument wins
    monkeypatch.setenv("EFFISCENE_THREADS", "many")
    with pytest.raises(ValueError, match="EFFISCENE_THREADS"):
        resolve_threads(None)
    with pytest.raises(ValueError, match="0"):
        resolve_threads(0)


def test_spinning_is_off_unless_asked(monkeypatch, models_dir):
    """onnxruntime's workers sleep between kernels by default; EFFISCENE_SPIN=1 or spin=True makes
    them busy-wait, the argument wins over the environment, and a bad value is refused."""
    from effiscene.runtime.session import resolve_spinning

    def spinning(**kw) -> str:
        opts = make_session(models_dir / "rfm_boundary.onnx", threads=1, **kw).get_session_options()
        return opts.get_session_config_entry("session.intra_op.allow_spinning")

    monkeypatch.delenv("EFFISCENE_SPIN", raising=False)
    assert spinning() == "0" and spinning(spin=True) == "1"
    monkeypatch.setenv("EFFISCENE_SPIN", "1")
    assert spinning() == "1" and spinning(spin=False) == "0"
    monkeypatch.setenv("EFFISCENE_SPIN", "yes")
    with pytest.raises(ValueError, match="EFFISCENE_SPIN"):
        resolve_spinning()


def test_make_session_records_providers(models_dir):
    s = make_session(models_dir / "flow.onnx", threads=1)
    assert s.get_providers() == ["CPUExecutionProvider"]
    assert s.effiscene_providers == ["CPUExecutionProvider"]


def test_load_model_reads_metadata(models_dir):
    m = load_model(models_dir / "rfm_boundary.onnx", "rfm_boundary", threads=1)
    assert m.info.kind == "rfm_boundary"
    assert m.info.name == "tiny-rfm_boundary"
    assert (m.info.alpha, m.info.residual_q, m.info.floor_px) == (12.5, 0.95, 0.75)
    f = load_model(models_dir / "flow.onnx", "flow", threads=1)
    assert f.info.size_divisor == 8 and f.info.meta["train_size"] == "64x208"


@pytest.mark.parametrize(
    "case, pattern",
    [
        ("missing", "no such model file"),
        ("garbage", "not a loadable ONNX model"),
        ("wrong_kind", "is a 'depth' model, expected a 'flow' model"),
        ("bad_version", "unsupported format_version '2'"),
        ("no_version", "missing effiscene.format_version"),
        ("no_kind", "not an effiscene model"),
        ("wrong_names", "graph lacks flow tensors"),
    ],
)
def test_load_model_errors(tiny, tmp_path, case, pattern):
    p = tmp_path / "flow.onnx"
    if case == "garbage":
        p.write_bytes(b"this is not a protobuf\x00\x01")
    elif case == "wrong_kind":
        tiny.save_tiny(p, "depth")
    elif case == "bad_version":
        tiny.save_tiny(p, "flow", tiny.tiny_meta("flow", format_version="2"))
    elif case == "no_version":
        m = tiny.tiny_meta("flow")
        del m["format_version"]
        tiny.save_tiny(p, "flow", m)
    elif case == "no_kind":
        m = tiny.tiny_meta("flow")
        del m["kind"]
        tiny.save_tiny(p, "flow", m)
    elif case == "wrong_names":
        tiny.save_tiny(p, "flow", input_names=("img_a", "img_b"))
    with pytest.raises(ModelError, match=pattern) as ei:
        load_model(p, "flow", threads=1)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(str(p))


def test_metadata_defaults_are_the_rfm_constants(tmp_path):
    """A boundary model that declares nothing gets the constants of effiscene.rfm.constants."""
    from effiscene.rfm import constants as C

    base = {"effiscene.kind": "rfm_boundary", "effiscene.format_version": str(FORMAT_VERSION)}
    info = parse_metadata(tmp_path / "b.onnx", base)
    assert (info.alpha, info.residual_q, info.floor_px) == (C.ALPHA, C.RESIDUAL_Q, C.FLOOR_PX)
    on = parse_metadata(tmp_path / "b.onnx", {**base, "effiscene.evidence_tau": "0.05"})
    assert on.evidence == (0.05, C.EVIDENCE_DELTA)


@pytest.mark.parametrize("text, hw", [("64x208", (64, 208)), ("64X208", (64, 208)), ("", None), ("64x", None),
                                      ("0x208", None), ("a x b", None)])
def test_train_size_metadata(tmp_path, text, hw):
    props = {"effiscene.kind": "flow", "effiscene.format_version": str(FORMAT_VERSION), "effiscene.train_size": text}
    assert parse_metadata(tmp_path / "f.onnx", props).train_size == hw


def test_parse_metadata_ignores_foreign_keys(tmp_path):
    info = parse_metadata(tmp_path / "x.onnx", {"effiscene.kind": "pose", "effiscene.format_version": "1", "other": "x"})
    assert info.kind == "pose" and "other" not in info.meta and info.size_divisor == 1


def test_from_dir_missing_folder_and_model(tiny, tmp_path, models_dir):
    with pytest.raises(ModelError, match="no such models folder"):
        Pipeline.from_dir(tmp_path / "nope")
    d = tmp_path / "partial"
    tiny.save_tiny(d / "flow.onnx", "flow")
    tiny.save_tiny(d / "depth.onnx", "depth")
    with pytest.raises(ModelError, match="rfm_boundary"):
        Pipeline.from_dir(d)
    # the pnp variant does not need pose.onnx, the dnn variant does
    tiny.save_tiny(d / "rfm_boundary.onnx", "rfm_boundary")
    Pipeline.from_dir(d, threads=1)
    with pytest.raises(ModelError, match="pose"):
        Pipeline.from_dir(d, threads=1, variant="dnn")


# ----------------------------------------------------------------------------- helpers


def test_lcm():
    assert lcm([8, 16, 32]) == 32 and lcm([8, 12]) == 24 and lcm([]) == 1
    with pytest.raises(ValueError):
        lcm([0])


def test_pad_to_multiple_and_nchw():
    rng = np.random.default_rng(0)
    img = rng.random((5, 7, 3)).astype(np.float32)
    padded, hw = pad_to_multiple(img, 4)
    assert hw == (5, 7) and padded.shape == (8, 8, 3)
    np.testing.assert_array_equal(padded[:5, :7], img)
    np.testing.assert_array_equal(padded[5:, :7], np.repeat(img[4:5], 3, axis=0))  # edge replicated
    np.testing.assert_array_equal(padded[:5, 7], img[:, 6])
    same, hw = pad_to_multiple(img, 1)
    assert same is img and hw == (5, 7)
    assert pad_to_multiple(img[:4, :4], 4)[0].shape == (4, 4, 3)
    x = to_nchw(img)
    assert x.shape == (1, 3, 5, 7) and x.dtype == np.float32 and x.flags.c_contiguous
    np.testing.assert_array_equal(x[0, 2], img[..., 2])
    with pytest.raises(ValueError):
        to_nchw(img[..., :2])


def test_resize_flow_scales_values_per_axis():
    f = np.zeros((10, 20, 2), np.float32)
    f[..., 0], f[..., 1] = 2.0, 3.0
    g = resize_flow(f, (20, 60))  # sy = 2, sx = 3
    assert g.shape == (20, 60, 2)
    np.testing.assert_allclose(g[..., 0], 6.0, atol=1e-5)
    np.testing.assert_allclose(g[..., 1], 6.0, atol=1e-5)
    with pytest.raises(ValueError, match=r"\(10, 20\)"):
        resize_flow(np.zeros((10, 20)), (5, 5))


def test_scale_flow_gives_numpy_s_bytes():
    """``scale_flow`` (cv2.multiply) is numpy's ``flow * float32([sx, sy])`` bit for bit, with
    non-finite values, signed zeros and factors that float32 rounds; it refuses other shapes."""
    from effiscene.runtime.backends import scale_flow

    rng = np.random.default_rng(11)
    for (h, w), (sx, sy) in (((192, 624), (832 / 624, 256 / 192)), ((375, 1242), (1242 / 416, 375 / 128)),
                             ((7, 5), (0.1, -3.7))):
        f = (rng.normal(size=(h, w, 2)) * 40).astype(np.float32)
        f[0, 0, 0], f[0, 1, 1], f[1, 0, 0], f[1, 1, 1] = np.nan, np.inf, -0.0, -np.inf
        ref = f * np.array([sx, sy], dtype=np.float32)
        got = scale_flow(f, sx, sy)
        assert got.dtype == np.float32 and got.shape == f.shape
        assert np.array_equal(got.view(np.uint32), ref.view(np.uint32))
        assert np.array_equal(scale_flow(f[:, ::-1], sx, sy), ref[:, ::-1], equal_nan=True)  # a strided view
    with pytest.raises(ValueError, match="H, W, 2"):
        scale_flow(np.zeros((4, 4, 3), np.float32), 1.0, 1.0)


def test_fast_resizing_gives_the_bytes_of_the_plain_numpy_formulas():
    """resize_disp / zero_invalid_flow are faster forms of numpy expressions (same bits); resize_flow
    equals scale-after-resize up to float32 rounding."""
    from effiscene.runtime.backends import resize_image, zero_invalid_flow

    rng = np.random.default_rng(5)
    for (h, w), (H, W) in (((128, 416), (375, 1242)), ((64, 208), (120, 400)), ((256, 832), (128, 416))):
        fl = (rng.normal(size=(h, w, 2)) * 30).astype(np.float32)
        ref = (resize_image(fl, (H, W)) * np.array([W / w, H / h], dtype=np.float32)).astype(np.float32)
        # upsampling scales the values before the (linear) interpolation: equal up to the rounding
        # of cv2's float32 interpolation (a few 1e-6 relative), far below the 1e-4 px output contract
        np.testing.assert_allclose(resize_flow(fl, (H, W)), ref, rtol=1e-5, atol=1e-4)
        d = (np.abs(rng.normal(size=(h, w))) * 20).astype(np.float32)
        d[rng.random((h, w)) < 0.2] = 0
        d[0, 0] = np.nan
        v = (np.isfinite(d) & (d > 0)).astype(np.float32)
        num, den = resize_image(np.where(v > 0, d, 0).astype(np.float32), (H, W)), resize_image(v, (H, W))
        ok = den > 0.5
        ref = np.zeros((H, W), np.float32)
        ref[ok] = num[ok] / den[ok] * np.float32(W / w)
        assert np.array_equal(resize_disp(d, (H, W)).view(np.uint32), ref.view(np.uint32))
        f = rng.normal(size=(H, W, 2)).astype(np.float32)
        valid = rng.random((H, W)) > 0.3
        ref = f.copy()
        ref[~valid] = 0.0
        assert np.array_equal(zero_invalid_flow(f.copy(), valid).view(np.uint32), ref.view(np.uint32))


def test_resize_disp_all_valid_shortcut_equals_the_normalised_convolution():
    """A disparity valid everywhere skips resize(v): the same map up to resize(v) = 1 ± 1 ulp."""
    from effiscene.runtime.backends import resize_image

    rng = np.random.default_rng(7)
    for (h, w), (H, W) in (((128, 416), (375, 1242)), ((256, 832), (128, 416))):
        d = (np.abs(rng.normal(size=(h, w))) * 20 + 0.5).astype(np.float32)
        v = np.ones((h, w), np.float32)
        ref = resize_image(d, (H, W)) / resize_image(v, (H, W)) * np.float32(W / w)
        out = resize_disp(d, (H, W))
        assert out.dtype == np.float32 and out.shape == (H, W) and np.all(out > 0)
        np.testing.assert_allclose(out, ref, rtol=3e-7, atol=0)
        d[3, 5] = 0.0  # one invalid pixel takes the normalised path again
        y, x = int(3.5 * H / h), int(5.5 * W / w)  # the output pixel over it
        out = resize_disp(d, (H, W))
        if H > h:  # upsampling: it stays invalid
            assert out[y, x] == 0
        else:  # 2x area: 1 of 4 invalid, so valid, and its 0 is not averaged in
            plain = resize_image(d, (H, W)) * np.float32(W / w)
            assert out[y, x] > plain[y, x] + 1.0


def test_resize_runner_returns_results_in_order_on_threads():
    import threading

    from effiscene.runtime.pipeline import _resize_runner

    names = []

    def job(i):
        def f():
            names.append(threading.current_thread().name)
            return i * i
        return f

    assert _resize_runner(2)(*(job(i) for i in range(7))) == [i * i for i in range(7)]
    assert all(n.startswith("effiscene-resize") for n in names)
    names.clear()
    assert _resize_runner(1)(*(job(i) for i in range(3))) == [0, 1, 4]
    assert names == [threading.current_thread().name] * 3  # one thread: in turn, in the caller
    with pytest.raises(ZeroDivisionError):  # an error in a job reaches the caller
        _resize_runner(2)(lambda: 1 / 0)


def test_resize_disp_keeps_invalid_out_of_valid():
    d = np.full((20, 40), 8.0, np.float32)
    d[:, :10] = 0.0  # invalid band
    r = resize_disp(d, (10, 20))  # sx = 0.5
    assert np.all(r[:, :4] == 0)  # invalid stays invalid
    np.testing.assert_allclose(r[:, 6:], 4.0, atol=1e-5)  # no bleeding of zeros into valid pixels
    assert set(np.unique(r)) <= {0.0, 4.0}


def test_chain_poses_hand_computed():
    # camera moves 1 m forward each step: points move towards it, T_t1_t has t = (0, 0, -1)
    fwd = from_rt(np.eye(3), np.array([0.0, 0.0, -1.0]))
    P = chain_poses([fwd, fwd])
    np.testing.assert_allclose(P[0], np.eye(4))
    np.testing.assert_allclose(P[:, :3, 3], [[0, 0, 0], [0, 0, 1], [0, 0, 2]], atol=1e-12)
    # a yaw of 90° then 1 m forward in the new heading goes along world +x... check by composition
    R = exp_so3(np.array([0.0, np.pi / 2, 0.0]))
    turn = from_rt(R.T, np.zeros(3))  # camera rotates by R: points rotate by R^T
    P = chain_poses([turn, fwd])
    np.testing.assert_allclose(P[2][:3, 3], R @ np.array([0.0, 0.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(P[2][:3, 3], [1.0, 0.0, 0.0], atol=1e-12)


# ----------------------------------------------------------------------------- pipeline on ONNX


def test_depthcnn_runs_at_its_own_working_size(models_dir):
    """depth_working_size="model" (from_dir's default) runs DepthCNN at the size its model declares
    (tiny models: 64x208) while the flow runs at --size; the disparity is that net's, through the
    pipeline's depth stage (its default selection) at that size, resized."""
    from effiscene.runtime.backends import resize_image

    rng = np.random.default_rng(4)
    H, W = 90, 250
    a, b, c = (rng.random((H, W, 3)).astype(np.float32) for _ in range(3))
    K = np.array([[200.0, 0, 120.0], [0, 190.0, 44.0], [0, 0, 1]])
    own = Pipeline.from_dir(models_dir, threads=1, working_size=(128, 416))
    same = Pipeline.from_dir(models_dir, threads=1, working_size=(128, 416), depth_working_size="same")
    r, r_same = own(a, b, c, K, 0.54), same(a, b, c, K, 0.54)
    ws, ds = r.working_size, r.depth_working_size
    assert ws == r_same.working_size == r_same.depth_working_size and ds == own.depth_size_for(H, W)
    assert ds[0] < ws[0] and ds[1] < ws[1] and ds[0] % 16 == 0 and ds[1] % 16 == 0
    d = own.disparity(resize_image(a, ds), resize_image(c, ds))
    assert own.depth_refine == "match+select"
    # brought to the working size and selected again there, the step scaled with the sizes
    from effiscene.geometry.select import SELECT_STEP, SELECT_WORKING_PASSES, select_disparity

    again = select_disparity(resize_image(a, ws), resize_image(c, ws), resize_disp(d, ws),
                             step=round(SELECT_STEP * ws[1] / ds[1]), passes=SELECT_WORKING_PASSES)
    np.testing.assert_allclose(r.disp, resize_disp(again, (H, W)), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(own.stereo_disparity(a, c), r.disp)
    assert not np.allclose(r.disp, r_same.disp)
    np.testing.assert_array_equal(r.flow_optical, r_same.flow_optical)  # the flow is untouched
    assert r.report()["depth_working_size"] == list(ds)
    with pytest.raises(ValueError, match="depth_working_size"):
        Pipeline.from_dir(models_dir, threads=1, depth_working_size="largest")


@pytest.mark.parametrize("flow_refine", ["variational", "dis", "dis-fine"])
def test_depth_runs_beside_the_flow_with_two_threads(models_dir, flow_refine):
    """With two threads the depth stage runs in the depth worker while the flow stage runs, its
    session on one thread fewer (and with ``dis`` the variational refinement beside the search);
    the result is the one-thread pipeline's to the byte, the time the depth stage ran beside the
    flow is reported as ``overlap``; one thread, or a backend that says no, runs the stages in
    turn in the caller."""
    import threading

    rng = np.random.default_rng(11)
    a, b, c = (rng.random((90, 250, 3)).astype(np.float32) for _ in range(3))
    K = np.array([[200.0, 0, 120.0], [0, 190.0, 44.0], [0, 0, 1]])
    runs = {}
    for threads in (1, 2):
        pl = Pipeline.from_dir(models_dir, threads=threads, working_size=(128, 416), flow_refine=flow_refine)
        assert pl.backend.depth_model.session.get_session_options().intra_op_num_threads == 1
        assert pl.backend.flow_model.session.get_session_options().intra_op_num_threads == threads
        seen = []
        disparity = pl.backend.disparity

        def spy(left, right, disparity=disparity, seen=seen):
            seen.append(threading.current_thread().name)
            return disparity(left, right)

        pl.backend.disparity = spy
        runs[threads] = (pl(a, b, c, K, 0.54), seen)
        if threads == 2:
            pl.backend.depth_beside_flow = False
            off = pl(a, b, c, K, 0.54)
            assert seen[-1] == threading.current_thread().name and off.timings_ms["overlap"] == 0.0
    (one, seen1), (two, seen2) = runs[1], runs[2]
    assert seen1 == [threading.current_thread().name] and seen2[0].startswith("effiscene-depth")
    for name in ("flow", "flow_optical", "disp", "depth", "rigidity", "T_t1_t"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    # how much of it the call did not wait for depends on the scheduler: bounded, never negative
    assert one.timings_ms["overlap"] == 0.0
    assert 0.0 <= two.timings_ms["overlap"] <= two.timings_ms["depth"] + two.timings_ms["resize"] + 1e-6


def test_an_error_in_the_depth_worker_reaches_the_caller(models_dir):
    rng = np.random.default_rng(12)
    a = rng.random((64, 208, 3)).astype(np.float32)
    K = np.array([[200.0, 0, 100.0], [0, 190.0, 30.0], [0, 0, 1]])
    pl = Pipeline.from_dir(models_dir, threads=2, working_size=(64, 208))

    def broken(left, right):
        raise ModelError(pl.backend.depth_model.info.path, "disp output has shape (1, 2, 4, 4)")

    pl.backend.disparity = broken
    with pytest.raises(ModelError, match="disp output"):
        pl(a, a, a, K, 0.54)


def test_pipeline_onnx_end_to_end(tiny, models_dir):
    pl = Pipeline.from_dir(models_dir, threads=1, working_size=(64, 208))
    rng = np.random.default_rng(1)
    H, W = 90, 250  # H != W, not multiples of the divisor
    a, b, c = (rng.random((H, W, 3)).astype(np.float32) for _ in range(3))
    K = np.array([[200.0, 0, 120.0], [0, 190.0, 44.0], [0, 0, 1]])
    r = pl(a, b, c, K, 0.54)
    assert isinstance(r, SceneResult)
    for name in ("flow", "flow_optical", "flow_rigid"):
        assert getattr(r, name).shape == (H, W, 2) and getattr(r, name).dtype == np.float32
    for name in ("disp", "depth", "rigidity", "motion"):
        assert getattr(r, name).shape == (H, W)
    assert r.T_t1_t.shape == (4, 4)
    assert set(r.timings_ms) == set(TIMING_KEYS)
    assert all(v >= 0 for v in r.timings_ms.values())
    assert r.providers == ["CPUExecutionProvider"]
    assert set(r.models) == {"flow", "depth", "rfm_boundary"}
    # working size keeps the aspect ratio, sides multiples of lcm(8, 16) = 16
    wh, ww = r.working_size
    assert wh % 16 == 0 and ww % 16 == 0 and abs(ww / wh - W / H) < 0.35
    # the tiny flow net's bias: flow ≈ tiny.FLOW_BIAS at the working size, scaled back per axis
    sx, sy = ww / W, wh / H
    med = np.median(r.flow_optical.reshape(-1, 2), axis=0)
    np.testing.assert_allclose(med, [tiny.FLOW_BIAS[0] / sx, tiny.FLOW_BIAS[1] / sy], atol=0.05)
    # depth at input resolution = fx_in * B / disp_in
    ok = r.disp > 0
    np.testing.assert_allclose(r.depth[ok], 200.0 * 0.54 / r.disp[ok], rtol=1e-5)
    np.testing.assert_allclose(r.motion, 1.0 - r.rigidity, atol=1e-6)


def test_boundary_model_matches_numpy_mlp(tiny, models_dir):
    from effiscene.rfm.numpy_ops import BoundaryMLP

    pl = Pipeline.from_dir(models_dir, threads=1)
    h = np.random.default_rng(2).random(100).astype(np.float32)
    h /= h.sum()
    g_onnx = pl.backend.boundary(h)
    g_np = BoundaryMLP(tiny.rfm_weights())(h)
    assert abs(g_onnx - g_np) < 1e-5
    assert (pl.backend.rfm_alpha, pl.backend.rfm_q, pl.backend.rfm_floor_px) == (12.5, 0.95, 0.75)


def test_dnn_variant_uses_pose_network(models_dir):
    pl = Pipeline.from_dir(models_dir, threads=1, variant="dnn", working_size=(64, 208))
    a = np.full((64, 208, 3), 0.25, np.float32)
    b = np.full((64, 208, 3), 0.75, np.float32)
    K = np.array([[100.0, 0, 100.0], [0, 100.0, 30.0], [0, 0, 1]])
    r = pl(a, b, a, K, 0.5)
    expect = np.eye(4)
    expect[2, 3] = 0.5  # the tiny pose net: tz = mean(image_t1 - image_t)
    np.testing.assert_allclose(r.T_t1_t, expect, atol=1e-6)
    assert r.pose_valid and r.pnp_inliers == 0 and r.variant == "dnn"


def test_dnn_pose_runs_at_its_own_working_size(models_dir):
    """PoseNet reads motion in pixels: by default it gets the pair at its model's training size,
    not at the working size."""
    pl = Pipeline.from_dir(models_dir, threads=1, variant="dnn", working_size=(128, 416))
    assert pl.pose_working_size == pl.backend.pose_model.info.train_size == (64, 208)
    seen = []
    rng = np.random.default_rng(0)
    a = rng.random((128, 416, 3), dtype=np.float32)
    b = np.clip(a + 0.5, 0.0, 1.0)
    K = np.array([[200.0, 0, 210.0], [0, 190.0, 60.0], [0, 0, 1]])
    results = []
    for own in (pl.pose_working_size, None):  # its training size, then the working size
        p = Pipeline.from_dir(models_dir, threads=1, variant="dnn", working_size=(128, 416), pose_working_size=own)
        pose = p.backend.pose
        p.backend.pose = lambda x, y, pose=pose: (seen.append(x.shape[:2]), pose(x, y))[1]
        results.append(p(a, b, a, K, 0.5))
    assert seen == [pl.pose_size_for(128, 416), (128, 416)]
    # the tiny pose net's tz is mean(image_t1 - image_t): the same at either size, to the resize's rounding
    r, r_work = results
    assert r.pose_valid and abs(r.T_t1_t[2, 3] - r_work.T_t1_t[2, 3]) < 1e-2 and r_work.T_t1_t[2, 3] > 0.1


def test_pipeline_rejects_bad_inputs(models_dir):
    pl = Pipeline.from_dir(models_dir, threads=1, working_size=(32, 64))
    a = np.zeros((40, 60, 3), np.float32)
    K = np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    with pytest.raises(InputError, match="right_t is 61x40"):
        pl(a, a, np.zeros((40, 61, 3), np.float32), K, 0.5)
    with pytest.raises(ValueError, match=r"\(40, 60\)"):
        pl(a[..., 0], a, a, K, 0.5)
    with pytest.raises(InputError, match=r"\(2, 3\)"):
        pl(a, a, a, K[:2], 0.5)
    with pytest.raises(InputError, match="baseline"):
        pl(a, a, a, K, -1.0)
    with pytest.raises(ValueError, match="variant"):
        Pipeline(pl.backend, variant="cnn")


# ----------------------------------------------------------------------------- ground truth in, ground truth out


def test_ground_truth_backend_exact_without_resizing(scene):
    p = scene
    H, W = p.left_t.shape[:2]
    # exact flow: no Lucas-Kanade pass before PnP, which could only add the rendering's own noise
    pl = Pipeline(GroundTruthBackend(p.flow, p.disp), working_size=(H, W), pnp_refine="none")
    r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    assert r.working_size == (H, W)
    rot, trans, _ = pose_error(r.T_t1_t, p.T_t1_t)
    assert r.pose_valid and rot < 1e-3 and trans < 1e-4
    np.testing.assert_array_equal(r.disp, p.disp)
    np.testing.assert_allclose(r.depth, p.depth_t, rtol=1e-5)
    static = (p.obj_map == 0) & p.valid_noc
    np.testing.assert_allclose(r.flow_rigid[static], p.flow[static], atol=1e-2)
    np.testing.assert_allclose(r.flow[static], p.flow[static], atol=1e-2)
    np.testing.assert_array_equal(r.flow_optical, p.flow)
    # moving objects: where C_F = r / (r + s) (r = |F - F^r|, s = max(median r, 0.5 px))
    # is well above g, RfM marks them moving; static pixels stay static
    from effiscene.geometry.flow import rigid_flow

    fr, vr = rigid_flow(p.depth_t, p.T_t1_t, p.K)
    res = np.linalg.norm(p.flow - fr, axis=2)
    scale = max(np.median(res[vr]), 0.5)
    c = res / (res + scale)
    strong = (p.obj_map > 0) & vr & (c > r.g + 0.15)
    weak = (p.obj_map > 0) & vr & (c < r.g - 0.15)
    assert strong.sum() > 50
    assert r.motion[strong].mean() > 0.9 and r.motion[static].mean() < 0.05
    if weak.sum() > 20:
        assert r.motion[weak].mean() < r.motion[strong].mean() - 0.5


@pytest.mark.parametrize("work", [(64, 208), (240, 800)])
def test_ground_truth_backend_through_resizing(tiny, scene, work):
    """GT flow/disparity resized to the working size and back: static flow, disparity and pose survive."""
    p = scene
    pl = Pipeline(GroundTruthBackend(p.flow, p.disp), working_size=work, pnp_refine="none")
    r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    assert r.working_size != p.left_t.shape[:2]
    rot, trans, _ = pose_error(r.T_t1_t, p.T_t1_t)
    assert rot < 0.01 and trans < 1e-3, (rot, trans)
    sm = tiny.smooth_mask(p)
    st = sm & (p.obj_map == 0) & p.valid_noc
    assert st.sum() > 500
    e = np.linalg.norm(r.flow - p.flow, axis=2)[st]
    assert np.median(e) < 5e-3 and np.percentile(e, 99) < 0.1
    d = np.abs(r.disp - p.disp)[sm]
    assert np.median(d) < 1e-3 and np.percentile(d, 99) < 0.1
    ok = sm & (r.depth > 0) & (p.depth_t < 30)  # far away a 0.01 px disparity error is metres
    np.testing.assert_allclose(r.depth[ok], p.depth_t[ok], rtol=0.02)


def test_ground_truth_fb_mask_path(scene):
    p = scene
    with pytest.raises(ValueError, match="flow_bw"):
        Pipeline(GroundTruthBackend(p.flow, p.disp), pnp_mask="fb")(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)


def test_classical_pipeline_on_synthetic_scene(scene):
    p = scene
    r = ClassicalPipeline(threads=1, working_size=(120, 400))(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    rot, trans, _ = pose_error(r.T_t1_t, p.T_t1_t)
    assert r.pose_valid and rot < 0.5 and trans < 0.05, (rot, trans)
    moving = p.obj_map > 0
    static = (p.obj_map == 0) & p.valid_noc & (r.depth > 0)
    assert r.motion[moving].mean() > r.motion[static].mean() + 0.3
    assert r.providers == [] and r.backend == "opencv-classical"


# ----------------------------------------------------------------------------- writer and batch


def test_write_result_files_readable(scene, tmp_path):
    from effiscene.io import read_disp_png, read_flow_png, read_image, read_pose_3x4

    p = scene
    r = Pipeline(GroundTruthBackend(p.flow, p.disp), working_size=p.left_t.shape[:2])(
        p.left_t, p.left_t1, p.right_t, p.K, p.baseline
    )
    written = write_result(tmp_path, r, {"left_t_image": p.left_t, "left_t": "a.png"})
    assert sorted(written) == sorted(RESULT_FILES)
    assert all((tmp_path / f).is_file() for f in RESULT_FILES)
    H, W = p.left_t.shape[:2]
    f, v = read_flow_png(tmp_path / "flow.png")
    assert f.shape == (H, W, 2) and v.all()
    np.testing.assert_allclose(f, r.flow, atol=1 / 64)
    fr, vr = read_flow_png(tmp_path / "flow_rigid.png")
    np.testing.assert_array_equal(vr, r.rigid_valid)
    d, dv = read_disp_png(tmp_path / "disp.png")
    np.testing.assert_allclose(d[dv], r.disp[dv], atol=1 / 256)
    depth = np.load(tmp_path / "depth.npy")
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    np.testing.assert_allclose(read_pose_3x4(tmp_path / "pose.txt"), r.T_t1_t, atol=1e-12)
    m = cv2.imread(str(tmp_path / "motion.png"), cv2.IMREAD_UNCHANGED)
    assert m.dtype == np.uint8 and m.shape == (H, W) and set(np.unique(m)) <= {0, 255}
    np.testing.assert_array_equal(m == 255, r.moving)
    rig = cv2.imread(str(tmp_path / "rigidity.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(rig, np.round(r.rigidity * 255).astype(np.uint8))
    for name in ("flow_vis.png", "depth_vis.png", "motion_vis.png"):
        assert read_image(tmp_path / name).shape == (H, W, 3)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["pose_valid"] is True and rep["pnp_inliers"] == r.pnp_inliers > 0
    assert set(rep["timings_ms"]) == set(TIMING_KEYS)
    assert rep["input_size"] == [H, W] and rep["inputs"] == {"left_t": "a.png"}
    assert "effiscene_version" in rep and np.allclose(rep["pose"]["T_t1_t"], r.T_t1_t)


def test_predict_kitti_submission_layout(tiny, scene, tmp_path):
    from effiscene.io import read_disp_png, read_flow_png, read_pose_3x4

    tiny.write_kitti_layout(tmp_path / "kitti", [scene, scene])
    calls = []
    recs = predict_kitti(
        tmp_path / "kitti", tmp_path / "out", ClassicalPipeline(threads=1, working_size=(64, 208)),
        progress=lambda d, n, name: calls.append((d, n, name)),
    )
    assert [r["name"] for r in recs] == ["000000", "000001"]
    assert calls[0] == (0, 2, "") and calls[-1] == (2, 2, "000001")
    H, W = scene.left_t.shape[:2]
    for d in ("flow", "flow_optical", "flow_rigid"):
        assert read_flow_png(tmp_path / "out" / d / "000001_10.png")[0].shape == (H, W, 2)
    assert read_disp_png(tmp_path / "out" / "disp_0" / "000000_10.png")[0].shape == (H, W)
    assert cv2.imread(str(tmp_path / "out" / "motion" / "000000_10.png"), cv2.IMREAD_UNCHANGED).shape == (H, W)
    T = read_pose_3x4(tmp_path / "out" / "pose" / "000000.txt")
    assert pose_error(T, scene.T_t1_t)[1] < 0.1


# ----------------------------------------------------------------------------- the real exporter's files


def test_pipeline_on_exported_networks(tmp_path):
    """Models written by effiscene.export (random weights) load and run: names and metadata agree."""
    torch = pytest.importorskip("torch")
    factory = pytest.importorskip("effiscene.nn.factory")
    onnx_export = pytest.importorskip("effiscene.export.onnx_export")
    torch.manual_seed(0)
    nets = {
        "flow": factory.build_flow_net(),
        "depth": factory.build_depth_net(),
        "rfm": factory.build_rfm(),
        "pose": factory.build_pose_net(),
    }
    onnx_export.export_all(nets, tmp_path / "m", size=(64, 192))
    img = np.random.default_rng(0).random((70, 230, 3)).astype(np.float32)
    K = np.array([[150.0, 0, 110.0], [0, 140.0, 36.0], [0, 0, 1]])
    for variant in ("pnp", "dnn"):
        pl = Pipeline.from_dir(tmp_path / "m", threads=1, variant=variant, working_size=(64, 192))
        r = pl(img, img, img, K, 0.54)
        assert r.flow.shape == (70, 230, 2) and r.depth.shape == (70, 230)
        assert r.providers == ["CPUExecutionProvider"] and r.threads == 1
        assert r.models["flow"]["kind"] == "flow" and r.models["flow"]["format_version"] == FORMAT_VERSION
        wh, ww = r.working_size
        assert wh % pl.backend.size_divisor == 0 and ww % pl.backend.size_divisor == 0
    assert set(r.models) == {"flow", "depth", "rfm_boundary", "pose"}


def test_photometric_mask_on_the_pnp_grid_equals_the_full_mask_there():
    from effiscene.runtime.pipeline import _photometric_mask, pnp_grid_step

    rng = np.random.default_rng(4)
    H, W = 48, 136  # H != W
    a = rng.random((H, W, 3), dtype=np.float32)
    b = np.roll(a, 2, axis=1)  # b(x + 2) = a(x)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 2.0
    flow[:10, :20, 0] = -5.0  # wrong flow in one corner
    full = _photometric_mask(a, b, flow, 0.1, step=1)
    step = pnp_grid_step((H, W), step=4, max_points=100)
    assert step == 9  # ceil(sqrt(48·136 / 100)) = ceil(8.08)
    assert pnp_grid_step((H, W), step=4, max_points=10_000) == 4  # never below the asked step
    grid = _photometric_mask(a, b, flow, 0.1, step=step)
    o = step // 2
    np.testing.assert_array_equal(grid[o::step, o::step], full[o::step, o::step])
    off = np.ones((H, W), bool)
    off[o::step, o::step] = False
    assert not grid[off].any()
    assert full[20:, 30:-5].all() and full[:10, :20].mean() < 0.1  # right flow passes, wrong flow fails


def test_pipeline_working_size_defaults_to_the_flow_models_train_size(models_dir):
    from effiscene.runtime import Pipeline

    pipe = Pipeline.from_dir(models_dir)
    assert pipe.working_size == (64, 208)  # the tiny flow model declares train_size 64x208
    # an input of another aspect ratio keeps its own aspect at about that area
    h, w = pipe.working_size_for(375, 500)
    assert h % 8 == 0 and w % 8 == 0 and abs(h * w - 64 * 208) / (64 * 208) < 0.25 and w < 208
    assert Pipeline.from_dir(models_dir, working_size=(32, 96)).working_size == (32, 96)


def test_boundary_metadata_declares_the_motion_evidence_rule(tmp_path):
    base = {"effiscene.kind": "rfm_boundary", "effiscene.format_version": str(FORMAT_VERSION)}
    assert parse_metadata(tmp_path / "b.onnx", base).evidence is None  # first-round models: off
    off = parse_metadata(tmp_path / "b.onnx", {**base, "effiscene.evidence_tau": "0.0"})
    assert off.evidence is None
    on = parse_metadata(tmp_path / "b.onnx", {**base, "effiscene.evidence_tau": "0.05", "effiscene.evidence_delta": "0.03"})
    assert on.evidence == (0.05, 0.03)


def test_time_rows_round_robin_counts_and_order():
    from effiscene.runtime.bench import time_rows

    calls: list[str] = []
    out = time_rows({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, runs=3, warmup=1)
    assert calls == ["a", "b"] * 4  # warm-up round, then three timed rounds, interleaved
    assert set(out) == {"a", "b"}
    for v in out.values():
        assert 0.0 <= v["min_ms"] <= v["median_ms"] <= v["max_ms"]

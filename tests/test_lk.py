"""Lucas–Kanade refinement of a dense flow at the PnP grid (effiscene.geometry.lk), and the
pipeline's use of it before PnP."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import blurred_noise
from effiscene.geometry import pose_error
from effiscene.geometry.lk import (
    LK_MAX_SHIFT_PX, LK_STEREO_MAX_DY_PX, refine_disp_lk, refine_flow_lk, refine_pnp_inputs,
)

H, W = 96, 160  # H != W
SHIFT = (1.3, -0.7)  # (u, v) px, sub-pixel and different in x and y


def texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((H, W, 3)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


def shifted(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """``img`` moved by (u, v): out(x + u, y + v) = img(x, y)."""
    M = np.array([[1.0, 0.0, u], [0.0, 1.0, v]])
    return cv2.warpAffine(img, M, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def grid_mask(step: int, margin: int = 0) -> np.ndarray:
    """The pixels ``refine_flow_lk(step=step)`` tracks, at least ``margin`` px inside the image."""
    o = step // 2
    m = np.zeros((H, W), bool)
    m[o::step, o::step] = True
    m[:margin] = m[H - margin:] = False
    m[:, :margin] = m[:, W - margin:] = False
    return m


def test_refines_a_biased_flow_to_the_true_shift_on_the_grid_only():
    a = texture()
    b = shifted(a, *SHIFT)
    true = np.broadcast_to(np.array(SHIFT, np.float32), (H, W, 2))
    init = (true + np.array([0.6, -0.5], np.float32)).copy()  # 0.78 px off
    refined, ok = refine_flow_lk(a, b, init, 5)
    grid, inner = grid_mask(5), grid_mask(5, margin=12)
    np.testing.assert_array_equal(refined[~grid], init[~grid])  # off the grid: untouched
    assert not ok[~grid].any()
    assert ok[inner].mean() > 0.95
    sel = inner & ok
    err = np.linalg.norm(refined[sel] - np.array(SHIFT), axis=1)
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 0.15, (np.median(err), np.percentile(err, 90))
    before = np.linalg.norm(init[sel] - np.array(SHIFT), axis=1)
    assert np.median(before) > 0.7  # the start does not pass the check above


def test_tracks_that_move_too_far_are_dropped_and_left_as_they_were():
    a = texture(1)
    b = shifted(a, *SHIFT)
    far = np.broadcast_to(np.array([SHIFT[0] + 2.8, SHIFT[1]], np.float32), (H, W, 2)).copy()
    refined, ok = refine_flow_lk(a, b, far, 4)
    # where LK finds the true shift it moves 2.8 px > LK_MAX_SHIFT_PX: rejected, flow as given
    assert LK_MAX_SHIFT_PX < 2.8
    inner = grid_mask(4, margin=12)
    assert ok[inner].mean() < 0.2
    np.testing.assert_array_equal(refined[~ok], far[~ok])
    # a tighter bar drops the 0.78 px corrections that the default keeps
    init = (np.broadcast_to(np.array(SHIFT, np.float32), (H, W, 2)) + np.array([0.6, -0.5], np.float32)).copy()
    _, ok_tight = refine_flow_lk(a, b, init, 4, max_shift=0.3)
    _, ok_loose = refine_flow_lk(a, b, init, 4)
    assert ok_tight[inner].mean() < 0.1 and ok_loose[inner].mean() > 0.9


def test_textureless_frames_give_no_track():
    flat = np.full((H, W, 3), 0.4, np.float32)
    init = np.full((H, W, 2), 0.5, np.float32)
    refined, ok = refine_flow_lk(flat, flat.copy(), init, 4)
    assert not ok.any()
    np.testing.assert_array_equal(refined, init)


def test_uint8_and_grey_inputs_agree_with_float_rgb():
    a = texture(2)
    b = shifted(a, *SHIFT)
    init = np.broadcast_to(np.array(SHIFT, np.float32), (H, W, 2)).copy()
    r1, ok1 = refine_flow_lk(a, b, init, 6)
    u8 = lambda im: np.round(np.clip(im, 0, 1) * 255).astype(np.uint8)  # noqa: E731
    r2, ok2 = refine_flow_lk(u8(a), u8(b), init, 6)
    g = lambda im: cv2.cvtColor(u8(im), cv2.COLOR_RGB2GRAY)  # noqa: E731
    r3, ok3 = refine_flow_lk(g(a), g(b), init, 6)
    np.testing.assert_array_equal(ok1, ok2)
    np.testing.assert_array_equal(ok1, ok3)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(r1, r3)


def test_bad_arguments():
    a = texture()
    init = np.zeros((H, W, 2), np.float32)
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        refine_flow_lk(a, a, init[..., 0], 4)
    with pytest.raises(ValueError, match="img_t1 must be 96x160"):
        refine_flow_lk(a, a[:, :-1], init, 4)
    with pytest.raises(ValueError, match="step"):
        refine_flow_lk(a, a, init, 0)


DISP = 5.4  # px: the right view is the left moved by -DISP


def test_stereo_refines_a_biased_disparity_on_the_grid_only():
    left = texture(3)
    right = shifted(left, -DISP, 0.0)
    init = np.full((H, W), DISP + 0.8, np.float32)
    init[::7, ::5] = np.nan  # non-finite starts stay as given, never kept
    refined, ok = refine_disp_lk(left, right, init, 5)
    grid, inner = grid_mask(5), grid_mask(5, margin=12)
    np.testing.assert_array_equal(refined[~grid], init[~grid])
    assert not ok[~grid].any() and not ok[np.isnan(init)].any()
    sel = inner & ok
    assert sel.sum() > 0.9 * (inner & np.isfinite(init)).sum()
    err = np.abs(refined[sel] - DISP)
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 0.15, (np.median(err), np.percentile(err, 90))


def test_stereo_drops_tracks_off_the_common_row_too_far_or_behind():
    left = texture(4)
    init = np.full((H, W), DISP, np.float32)
    inner = grid_mask(4, margin=12)
    # a rig whose rectification is 1.5 px off: the whole right view lower by it. The offset is
    # common to every track, so the tracks are kept and the disparity is still measured
    refined, ok = refine_disp_lk(left, shifted(left, -DISP, 1.5), init + np.float32(0.6), 4)
    assert LK_STEREO_MAX_DY_PX < 1.5 and ok[inner].mean() > 0.9
    assert np.median(np.abs(refined[inner & ok] - DISP)) < 0.1
    # the left half 1.5 px lower than the right half: the tracks of the half off the median row go
    half = shifted(left, -DISP, 0.0)
    half[:, : W // 2] = shifted(left, -DISP, 1.5)[:, : W // 2]
    _, ok = refine_disp_lk(left, half, init, 4)
    left_side, right_side = inner.copy(), inner.copy()
    left_side[:, W // 2 - 12:] = False
    right_side[:, : W // 2 + 12] = False
    assert min(ok[left_side].mean(), ok[right_side].mean()) < 0.05 < max(ok[left_side].mean(), ok[right_side].mean())
    # the true disparity 2.8 px from the start: farther than LK_MAX_SHIFT_PX
    _, ok = refine_disp_lk(left, shifted(left, -(DISP + 2.8), 0.0), init, 4)
    assert LK_MAX_SHIFT_PX < 2.8 and ok[inner].mean() < 0.05
    # a negative disparity (the point would lie behind the rig) is never kept
    neg = shifted(left, 0.6, 0.0)
    refined, ok = refine_disp_lk(left, neg, np.full((H, W), 0.2, np.float32), 4)
    assert not ok.any()
    with pytest.raises(ValueError, match="img_r"):
        refine_disp_lk(left, left[:, :-1], init, 4)
    with pytest.raises(ValueError, match="disp"):
        refine_disp_lk(left, left, init[..., None], 4)


def test_stereo_keeps_the_tracks_of_a_rolled_rectification(monkeypatch):
    """The right view rotated by 0.8° about its centre (a rolled rectification): rows at the ends
    of the image are 1.1 px off, so the median offset alone drops more than half of the tracks;
    the fitted row (a + b·x + c·y) keeps them, and the disparity is still measured."""
    import effiscene.geometry.lk as LK

    left = texture(7)
    right = shifted(left, -DISP, 0.0)
    M = cv2.getRotationMatrix2D(((W - 1) / 2.0, (H - 1) / 2.0), 0.8, 1.0)
    rolled = cv2.warpAffine(right, M, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    init = np.full((H, W), DISP, np.float32)
    inner = grid_mask(4, margin=12)
    refined, ok = refine_disp_lk(left, rolled, init, 4)
    assert ok[inner].mean() > 0.9, ok[inner].mean()
    # the roll moves x too (up to 0.67 px at the top and bottom rows): the disparity measured is
    # the rolled one, x − (M · (x − DISP, y)).x
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    expected = xx - (M[0, 0] * (xx - DISP) + M[0, 1] * yy + M[0, 2])
    assert np.median(np.abs(refined[inner & ok] - expected[inner & ok])) < 0.1
    monkeypatch.setattr(LK, "LK_ROW_FIT_DROP", 1.0)  # the median offset alone
    _, ok_median = refine_disp_lk(left, rolled, init, 4)
    assert ok_median[inner].mean() < 0.6, ok_median[inner].mean()


def test_right_camera_gain_is_fitted_through_the_disparity_and_undone_beyond_tolerance():
    from effiscene.geometry.lk import LK_STEREO_GAIN_TOL, LK_STEREO_OFFSET_TOL, match_right_to_left
    from effiscene.io.images import gray_u8

    left = gray_u8(texture(5))
    right = gray_u8(shifted(texture(5), -DISP, 0.0))
    disp = np.full((H, W), DISP, np.float32)
    same, gain, offset = match_right_to_left(left, right, disp)
    assert same is right and abs(gain - 1) <= LK_STEREO_GAIN_TOL and abs(offset) <= LK_STEREO_OFFSET_TOL
    dim = np.clip(np.rint(0.7 * right.astype(np.float32) + 12.0), 0, 255).astype(np.uint8)
    fixed, gain, offset = match_right_to_left(left, dim, disp)
    assert gain == pytest.approx(0.7, abs=0.03) and offset == pytest.approx(12.0, abs=4.0)
    inner = np.s_[8:-8, 8:-8]
    assert np.abs(fixed[inner].astype(int) - right[inner].astype(int)).mean() < 2.0
    # nothing to fit through: the image is returned as it is
    none, gain, _ = match_right_to_left(left, dim, np.zeros((H, W), np.float32))
    assert none is dim and gain == 1.0


def test_stereo_pass_holds_when_the_right_camera_is_dimmer(scene):
    """``refine_pnp_inputs("stereo")`` with the right image at 0.7× the gain refines the
    disparity as it does with matched cameras (the gain is undone first)."""
    p = scene
    h, w = p.left_t.shape[:2]
    fx = float(p.K[0, 0])
    dim = (0.7 * p.right_t).astype(np.float32)
    _, d_same, m_same = refine_pnp_inputs("stereo", p.left_t, p.left_t1, p.right_t, p.flow, p.depth_t, fx,
                                          p.baseline, 4)
    _, d_dim, m_dim = refine_pnp_inputs("stereo", p.left_t, p.left_t1, dim, p.flow, p.depth_t, fx, p.baseline, 4)
    both = m_same & m_dim
    assert both.sum() > 0.9 * m_same.sum()
    disp = lambda d: fx * p.baseline / d[both]  # noqa: E731
    assert np.median(np.abs(disp(d_dim) - disp(d_same))) < 0.05


def test_pipeline_pose_from_a_biased_disparity_is_recovered_by_stereo(scene):
    """A smooth 8 % bias on the true disparity scales the PnP points and costs the pose's
    translation; ``pnp_refine="stereo"`` takes most of it back, ``"lk"`` does not touch it.
    (On the exact disparity of this small scene the refinement's own error, about 0.1 px
    of disparities of a few pixels, costs more than it gains: translation 0.39 % → 1.31 %.)"""
    from effiscene.runtime import GroundTruthBackend, Pipeline

    p = scene
    h, w = p.left_t.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    biased = (p.disp * (1.0 + 0.08 * np.cos(xx / w * 3.0 + yy / h))).astype(np.float32)
    errs = {}
    for refine in ("lk", "stereo"):
        pl = Pipeline(GroundTruthBackend(p.flow, biased), working_size=(h, w), pnp_refine=refine)
        r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
        assert r.pose_valid
        np.testing.assert_array_equal(r.disp, biased)  # the dense disparity is left as it is
        errs[refine] = pose_error(r.T_t1_t, p.T_t1_t)
    assert errs["stereo"][1] < 0.4 * errs["lk"][1] and errs["stereo"][0] < 0.5 * errs["lk"][0], errs
    with pytest.raises(ValueError, match="right view"):
        refine_pnp_inputs("stereo", p.left_t, p.left_t1, None, p.flow, p.depth_t, 1.0, 1.0, 4)
    with pytest.raises(ValueError, match="pnp refine"):
        refine_pnp_inputs("sift", p.left_t, p.left_t1, p.right_t, p.flow, p.depth_t, 1.0, 1.0, 4)


def test_pipeline_pose_from_a_biased_flow_is_recovered_by_the_refinement(scene):
    """A smooth 0.7 px bias on the true flow (a learned flow's kind of error) costs PnP; the
    Lucas–Kanade refinement before PnP takes most of it back, and ``"none"`` reads F^o as given."""
    from effiscene.runtime import GroundTruthBackend, Pipeline

    p = scene
    h, w = p.left_t.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bias = np.stack([0.7 * np.cos(xx / w * 3.0), 0.5 * np.sin(yy / h * 2.0 + 1.0)], axis=-1)
    biased = (p.flow + bias).astype(np.float32)
    errs = {}
    for refine in ("none", "lk"):
        pl = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w), pnp_refine=refine)
        r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
        assert r.pose_valid
        np.testing.assert_array_equal(r.flow_optical, biased)  # F^o itself is never changed
        errs[refine] = pose_error(r.T_t1_t, p.T_t1_t)
    assert errs["lk"][0] < 0.5 * errs["none"][0], errs
    assert errs["lk"][1] < 0.5 * errs["none"][1], errs
    with pytest.raises(ValueError, match="pnp_refine"):
        Pipeline(GroundTruthBackend(biased, p.disp), pnp_refine="sift")


def test_training_pnp_poses_refine_as_the_runtime_does(scene):
    """``train.stages.pnp_poses`` (stage 2/3 and validation) with ``model.pnp_refine = "lk"`` refines
    the biased flow as the pipeline does and gets its pose; ``"none"`` reads it as given; "lk"
    without the images is refused."""
    import torch

    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.train.config import ModelConfig
    from effiscene.train.stages import pnp_poses

    p = scene
    h, w = p.left_t.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bias = np.stack([0.7 * np.cos(xx / w * 3.0), 0.5 * np.sin(yy / h * 2.0 + 1.0)], axis=-1)
    biased = (p.flow + bias).astype(np.float32)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))[None]  # noqa: E731
    args = (t(biased.transpose(2, 0, 1)), t(p.depth_t[None].astype(np.float32)), t(p.K.astype(np.float32)), None)
    imgs = (t(p.left_t.transpose(2, 0, 1)), t(p.left_t1.transpose(2, 0, 1)))
    errs = {}
    for refine in ("none", "lk"):
        cfg = ModelConfig(pnp_refine=refine)
        T, ok = pnp_poses(*args, cfg, *imgs)
        assert bool(ok[0])
        errs[refine] = pose_error(T[0].double().numpy(), p.T_t1_t)
    assert errs["lk"][0] < 0.5 * errs["none"][0] and errs["lk"][1] < 0.5 * errs["none"][1], errs
    with pytest.raises(ValueError, match="images"):
        pnp_poses(*args, ModelConfig(pnp_refine="lk"))
    # the same refinement as the runtime's: a pipeline on the same inputs lands on the same pose
    pl = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w), pnp_mask="none", pnp_refine="lk")
    r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    rot, trans, _ = pose_error(r.T_t1_t, p.T_t1_t)
    assert abs(rot - errs["lk"][0]) < 0.02 and abs(trans - errs["lk"][1]) < 0.01, ((rot, trans), errs["lk"])


def test_training_pnp_poses_stereo_is_the_runtime_s(scene):
    """``pnp_poses`` with ``model.pnp_refine = "stereo"`` refines a biased disparity as the
    pipeline's default does (the same pose), and is refused without the right view."""
    import torch

    from effiscene.geometry.camera import disp_to_depth
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.train.config import ModelConfig
    from effiscene.train.stages import pnp_poses

    p = scene
    h, w = p.left_t.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    biased = (p.disp * (1.0 + 0.08 * np.cos(xx / w * 3.0 + yy / h))).astype(np.float32)
    depth = disp_to_depth(biased, p.K[0, 0], p.baseline).astype(np.float32)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x))[None]  # noqa: E731
    args = (t(p.flow.transpose(2, 0, 1)), t(depth[None]), t(p.K.astype(np.float32)), None)
    imgs = [t(x.transpose(2, 0, 1)) for x in (p.left_t, p.left_t1, p.right_t)]
    bl = torch.tensor([p.baseline], dtype=torch.float32)
    errs = {}
    for refine in ("lk", "stereo"):
        T, ok = pnp_poses(*args, ModelConfig(pnp_refine=refine), *imgs, bl)
        assert bool(ok[0])
        errs[refine] = pose_error(T[0].double().numpy(), p.T_t1_t)
    assert errs["stereo"][1] < 0.4 * errs["lk"][1], errs
    with pytest.raises(ValueError, match="right view"):
        pnp_poses(*args, ModelConfig(pnp_refine="stereo"), *imgs[:2])
    pl = Pipeline(GroundTruthBackend(p.flow, biased), working_size=(h, w), pnp_mask="none")
    r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    rot, trans, _ = pose_error(r.T_t1_t, p.T_t1_t)
    assert abs(rot - errs["stereo"][0]) < 0.02 and abs(trans - errs["stereo"][1]) < 0.002, ((rot, trans), errs)


# ----------------------------------------------------------------------------- variational refinement of F^o


def test_variational_refinement_sharpens_a_biased_flow_and_flattens_a_textureless_one():
    """On a textured pair moved by a known sub-pixel shift, a flow with a local error of about 0.6 px
    (noise blurred over a few pixels, a learned flow's kind of error) comes out at a third of it;
    on a flat pair a bumpy flow comes out smaller (no data term: smoothness only). (A constant
    offset of the whole field shrinks slowly: 0.78 → 0.74 px in the default iterations.)"""
    from effiscene.geometry.variational import refine_flow_variational

    a = texture(5)
    b = shifted(a, *SHIFT)
    init = np.array(SHIFT, np.float32) + 0.5 * blurred_noise((H, W, 2), 2.0, 0)
    out = refine_flow_variational(a, b, init)
    assert out.shape == init.shape and out.dtype == np.float32
    inner = np.s_[12:-12, 12:-12]
    before = np.linalg.norm(init[inner] - np.array(SHIFT), axis=-1)
    after = np.linalg.norm(out[inner] - np.array(SHIFT), axis=-1)
    assert np.median(after) < 0.5 * np.median(before), (np.median(before), np.median(after))
    flat = np.full((H, W, 3), 0.5, np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    bump = np.stack([np.exp(-((xx - 20) ** 2 + (yy - 20) ** 2) / 50.0)] * 2, axis=-1).astype(np.float32) * 2.0
    bump[0, 0, 0] = np.nan  # a non-finite start becomes 0, never NaN out
    out = refine_flow_variational(flat, flat.copy(), bump)
    assert np.isfinite(out).all()
    assert np.abs(out).max() < 0.8 * np.nanmax(np.abs(bump))
    with pytest.raises(ValueError, match="img_t1"):
        refine_flow_variational(a, b[:, :-1], init)
    with pytest.raises(ValueError, match="flow"):
        refine_flow_variational(a, b, init[..., 0])
    with pytest.raises(ValueError, match=">= 1"):
        refine_flow_variational(a, b, init, fixed_point=0)


def test_pipeline_flow_refine_is_its_f_o_and_the_real_checks_score_it(scene):
    """``flow_refine="variational"``: F^o is the backend's flow refined at the working size (the
    other stages read it); ``"none"`` leaves it as the backend gives it; the real checks'
    ``runtime_flow`` is the pipeline's F^o either way; the run fingerprint names it only when on."""
    from effiscene.geometry.variational import refine_flow_variational
    from effiscene.metrics.realcheck import runtime_flow
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.runtime.runner import pipeline_fingerprint

    p = scene
    h, w = p.left_t.shape[:2]
    biased = (p.flow + 0.5 * blurred_noise((h, w, 2), 2.0, 1)).astype(np.float32)
    plain = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w))  # a given flow: "none" by default
    ref = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w), flow_refine="variational")
    r0 = plain(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    r1 = ref(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    np.testing.assert_array_equal(r0.flow_optical, biased)
    np.testing.assert_array_equal(r1.flow_optical, refine_flow_variational(p.left_t, p.left_t1, biased))
    assert np.array_equal(runtime_flow(ref, p.left_t, p.left_t1), r1.flow_optical)
    err = lambda f: float(np.median(np.linalg.norm(f - p.flow, axis=-1)))  # noqa: E731
    assert err(r1.flow_optical) < err(r0.flow_optical)
    assert "flow_refine" not in pipeline_fingerprint(plain)
    assert pipeline_fingerprint(ref)["flow_refine"] == "variational"
    with pytest.raises(ValueError, match="flow_refine"):
        Pipeline(GroundTruthBackend(biased, p.disp), flow_refine="bogus")


def test_disparity_refinement_sharpens_a_noisy_disparity_keeps_holes_and_pnp_reads_the_network_s():
    """``refine_disp_variational`` brings a locally noisy disparity of a rectified pair closer to
    the truth and keeps its holes; ``Pipeline(depth_refine="variational")`` reports the refined
    disparity (and depth from it) while PnP reads the backend's own: the pose is the one of
    ``"none"``, which stays the default."""
    from effiscene.geometry.variational import refine_disp_variational
    from effiscene.metrics.realcheck import runtime_disparity
    from effiscene.runtime import GroundTruthBackend, Pipeline

    left = texture(6)
    right = shifted(left, -DISP, 0.0)
    d = (DISP + 0.5 * blurred_noise((H, W), 2.0, 2)).astype(np.float32)
    d[:8, :8] = 0.0  # a hole
    out = refine_disp_variational(left, right, d)
    assert out.shape == d.shape and out.dtype == np.float32
    assert (out[:8, :8] == 0).all()
    inner = np.s_[12:-12, 12:-12]
    assert np.median(np.abs(out[inner] - DISP)) < 0.5 * np.median(np.abs(d[inner] - DISP))
    with pytest.raises(ValueError, match="disp"):
        refine_disp_variational(left, right, d[..., None])

    from conftest import synth_scene

    p = synth_scene(1)
    h, w = p.left_t.shape[:2]
    noisy = (p.disp * (1.0 + 0.03 * cv2.GaussianBlur(
        np.random.default_rng(3).normal(size=(h, w)).astype(np.float32), (0, 0), 2.0))).astype(np.float32)
    base = Pipeline(GroundTruthBackend(p.flow, noisy), working_size=(h, w))
    assert base.depth_refine == "none"
    ref = Pipeline(GroundTruthBackend(p.flow, noisy), working_size=(h, w), depth_refine="variational")
    r0 = base(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    r1 = ref(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    np.testing.assert_array_equal(r0.disp, noisy)
    np.testing.assert_array_equal(r1.disp, refine_disp_variational(p.left_t, p.right_t, noisy))
    assert np.array_equal(runtime_disparity(ref, p.left_t, p.right_t), r1.disp)
    np.testing.assert_array_equal(r1.T_t1_t, r0.T_t1_t)  # PnP read the network's disparity either way
    with pytest.raises(ValueError, match="depth_refine"):
        Pipeline(GroundTruthBackend(p.flow, noisy), depth_refine="sgbm")


def test_brightness_guard_shifts_only_pairs_outside_the_range_and_only_for_the_network(scene, models_dir):
    """A black or white pair reaches the flow network shifted to the range's edge by one offset of
    both frames; a pair inside the range reaches it untouched; off for a given flow, on for the
    networks; the report names it."""
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.runtime.pipeline import FLOW_BRIGHTNESS_RANGE

    seen = []

    class Recording(GroundTruthBackend):
        def flow(self, a, b):
            seen.append((a, b))
            return super().flow(a, b)

    p = scene
    h, w = p.left_t.shape[:2]
    be = Recording(p.flow, p.disp)
    assert not Pipeline(be, working_size=(h, w)).brightness_guard
    pl = Pipeline(be, working_size=(h, w), flow_refine="none", brightness_guard=True)
    lo, hi = FLOW_BRIGHTNESS_RANGE
    for v, want in ((0.0, lo), (1.0, hi)):
        g = np.full((h, w, 3), v, np.float32)
        seen.clear()
        pl.optical_flow(g, g * 0.99 if v else g)
        a, b = seen[0]
        assert abs(0.5 * (a.mean() + b.mean()) - want) < 1e-6
        assert np.allclose(a - g, a.flat[0] - g.flat[0])  # one offset for every pixel
    seen.clear()
    pl.optical_flow(p.left_t, p.left_t1)  # a street pair: inside the range, untouched
    assert lo < 0.5 * (p.left_t.mean() + p.left_t1.mean()) < hi
    assert seen[0][0] is p.left_t and seen[0][1] is p.left_t1
    r = pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    assert r.options["brightness_guard"] is True
    from effiscene.runtime.runner import pipeline_fingerprint

    assert pipeline_fingerprint(pl)["brightness_guard"] is True  # a resumed run with it off is not mixed in
    assert "brightness_guard" not in pipeline_fingerprint(Pipeline(be, working_size=(h, w)))
    assert Pipeline.from_dir(models_dir, threads=1).brightness_guard  # the networks' default


def test_exposure_gain_is_read_through_the_flow():
    from effiscene.geometry.lk import exposure_gain

    a = texture(7)
    b = shifted(a, *SHIFT)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0], flow[..., 1] = SHIFT
    assert exposure_gain(a, b, flow) == pytest.approx(1.0, abs=0.01)
    assert exposure_gain(a, 0.7 * b, flow) == pytest.approx(0.7, abs=0.01)
    # a flow that sends every pixel out of the image: nothing to read, no change
    assert exposure_gain(a, 0.7 * b, flow + np.float32(10 * W)) == 1.0
    with pytest.raises(ValueError, match="agree"):
        exposure_gain(a, b[:, :-1], flow)


def test_pipeline_undoes_an_exposure_change_before_the_photometric_stages(scene):
    """Frame t+1 at 0.7× the exposure: with ``exposure_match`` the pipeline measures the ratio
    through the flow, divides frame t+1 by it, and its pose (read through Lucas–Kanade on the
    frames) comes back to the matched-exposure one; without it the pose is worse. A ratio inside
    the tolerance is left alone; the report carries the ratio applied."""
    from effiscene.geometry.lk import EXPOSURE_TOL
    from effiscene.runtime import GroundTruthBackend, Pipeline

    p = scene
    h, w = p.left_t.shape[:2]
    dim = (0.7 * p.left_t1).astype(np.float32)
    kw = dict(working_size=(h, w), pnp_refine="lk")
    assert not Pipeline(GroundTruthBackend(p.flow, p.disp), **kw).exposure_match  # a given flow: off
    on = Pipeline(GroundTruthBackend(p.flow, p.disp), exposure_match=True, **kw)
    off = Pipeline(GroundTruthBackend(p.flow, p.disp), exposure_match=False, **kw)
    ref = on(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    assert ref.exposure_gain == 1.0
    r_on = on(p.left_t, dim, p.right_t, p.K, p.baseline)
    r_off = off(p.left_t, dim, p.right_t, p.K, p.baseline)
    assert r_on.exposure_gain == pytest.approx(0.7, abs=0.02) and r_off.exposure_gain == 1.0
    assert r_on.report()["exposure_gain"] == pytest.approx(0.7, abs=0.02)
    assert r_on.report()["options"]["exposure_match"] is True
    e_ref, e_on, e_off = (pose_error(r.T_t1_t, p.T_t1_t)[2] for r in (ref, r_on, r_off))
    assert e_on < 3 * e_ref and e_off > 3 * e_on, (e_ref, e_on, e_off)  # the ratio is read to about 1 %
    slight = np.float32(1.0 - 0.5 * EXPOSURE_TOL)
    assert on(p.left_t, slight * p.left_t1, p.right_t, p.K, p.baseline).exposure_gain == 1.0

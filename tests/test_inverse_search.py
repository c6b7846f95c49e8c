"""F^o refined by DIS's patch inverse search started from the network's flow (effiscene.geometry.inverse_search)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from effiscene.geometry.inverse_search import (
    DIS_EXTEND_MAX,
    DIS_EXTEND_WINDOW,
    DIS_SEARCHES,
    DIS_TEXTURE_MIN,
    DIS_TEXTURE_REACH,
    DIS_TEXTURE_WINDOW,
    extend_correction,
    inside_weight,
    refine_flow_dis,
    texture_energy,
    texture_weight,
)
from effiscene.geometry.variational import refine_flow_variational
from conftest import blurred_noise

H, W = 96, 240  # H != W
MOTION = (17.3, -6.6)  # px: beyond what DIS reaches from zero at 1/4 and 1/2 of this size


def texture(seed: int, h: int = H, w: int = W) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.5)


def moved(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """``img`` moved by (u, v): out(x + u, y + v) = img(x, y)."""
    M = np.array([[1.0, 0.0, u], [0.0, 1.0, v]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def flat_noisy(seed: int, sigma: float = 2 / 255) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(0.5 + sigma * rng.normal(size=(H, W, 3)), 0, 1).astype(np.float32)


def gray(img: np.ndarray) -> np.ndarray:
    return np.rint(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) * 255).astype(np.uint8)


def test_a_large_motion_started_a_pixel_off_comes_out_to_a_fraction_of_a_pixel():
    """Started from the true motion plus a smooth error of about 1.5 px (a learned flow's kind), the
    search ends within a fifth of a pixel of it in the interior, far better than the variational
    refinement alone from the same start."""
    a = texture(3)
    b = moved(a, *MOTION)
    start = np.array(MOTION, np.float32) + 1.5 * blurred_noise((H, W, 2), 4.0, 0)
    out = refine_flow_dis(a, b, start)
    assert out.shape == start.shape and out.dtype == np.float32
    inner = np.s_[16:-16, 24:-24]
    err = lambda f: float(np.median(np.linalg.norm(f[inner] - np.array(MOTION), axis=-1)))  # noqa: E731
    assert err(start) > 1.0
    assert err(out) < 0.2, err(out)
    assert err(out) < 0.5 * err(refine_flow_variational(a, b, start))
    assert np.array_equal(start, np.array(MOTION, np.float32) + 1.5 * blurred_noise((H, W, 2), 4.0, 0))  # kept


def test_flat_noisy_frames_get_the_variational_refinement_and_no_invented_motion():
    """Two flat frames with independent noise (2/255, and 6/255): their gradient energy passes the
    fixed threshold, but it is what the noise gives, so no pixel is textured; the output is the
    variational refinement of the start exactly, and a zero start stays under a pixel."""
    for sigma in (2 / 255, 6 / 255):
        g = gray(flat_noisy(3, sigma))
        assert texture_energy(g).max() > DIS_TEXTURE_MIN
        assert not texture_weight(g).any()
    a, b = flat_noisy(1), flat_noisy(2)
    start = np.zeros((H, W, 2), np.float32)
    out = refine_flow_dis(a, b, start)
    np.testing.assert_array_equal(out, refine_flow_variational(a, b, start))
    assert np.abs(out).max() < 1.0


def test_the_search_is_trusted_near_texture_and_gives_way_beyond_twice_its_reach():
    """Texture in the left 40 columns of a flat noisy frame (textured as far as the energy's window
    reaches, 4 px more): the weight is 1 within the reach of it, 0 beyond twice the reach; the
    refined flow is the search's there, and the variational one beyond the extended correction's
    window past that."""
    a = flat_noisy(4)
    a[:, :40] = texture(5)[:, :40]
    b = moved(a, 2.4, 0.8)
    wgt = texture_weight(gray(a))
    R, edge = int(DIS_TEXTURE_REACH), 40 + DIS_TEXTURE_WINDOW // 2
    assert (wgt[:, : 40 + R] == 1).all()
    assert (wgt[:, edge + 2 * R + 2:] == 0).all()
    start = np.zeros((H, W, 2), np.float32)
    start[..., 0], start[..., 1] = 2.0, 0.5
    out = refine_flow_dis(a, b, start)
    smooth = refine_flow_variational(a, b, start)
    far = np.s_[:, edge + 2 * R + 2 + DIS_EXTEND_WINDOW:]
    np.testing.assert_allclose(out[far], smooth[far], atol=1e-5)
    near = np.s_[16:-16, 8:32]
    assert np.median(np.linalg.norm(out[near] - np.array([2.4, 0.8]), axis=-1)) < 0.2


def test_bad_shapes_are_refused_and_non_finite_starts_become_zero():
    a = texture(6)
    with pytest.raises(ValueError, match="flow"):
        refine_flow_dis(a, a, np.zeros((H, W), np.float32))
    with pytest.raises(ValueError, match="img_t1"):
        refine_flow_dis(a, a[:, :-1], np.zeros((H, W, 2), np.float32))
    start = np.zeros((H, W, 2), np.float32)
    start[5, 5] = np.nan
    assert np.isfinite(refine_flow_dis(a, a.copy(), start)).all()


def photo_warp(h: int = 192, w: int = 624) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A real photograph (scikit-image's coffee) at ``h × w`` and its image under a sub-pixel-rich
    homography (zoom, rotation, perspective), with the exact flow: ``(img_t, img_t1, flow)``."""
    from skimage import data

    img = cv2.resize(data.coffee(), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    Hm = np.array([[1.021, 0.013, -3.7], [-0.009, 1.017, 2.3], [2.0e-5, -1.5e-5, 1.0]])
    out = cv2.warpPerspective(img, Hm, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([xs, ys, np.ones_like(xs)], -1) @ Hm.T
    flow = (p[..., :2] / p[..., 2:] - np.stack([xs, ys], -1)).astype(np.float32)
    return img, np.clip(out, 0, 1).astype(np.float32), flow


def test_the_fine_search_is_more_precise_on_a_photograph_and_the_default_is_the_medium_preset():
    """``search="dis-fine"`` goes down to the working size: on a photograph under a homography,
    started a pixel off, its interior error is well below the default search's. ``"dis"`` is
    OpenCV's medium preset from 1/2 (the default F^o's bytes before the searches were named)."""
    a, b, flow = photo_warp()
    h, w = flow.shape[:2]
    start = flow + 1.2 * blurred_noise((h, w, 2), 6.0, 2)
    inner = np.s_[24:-24, 40:-40]
    err = lambda f: float(np.mean(np.linalg.norm(f[inner] - flow[inner], axis=-1)))  # noqa: E731
    coarse, fine = (refine_flow_dis(a, b, start, search=s) for s in ("dis", "dis-fine"))
    assert err(start) > 1.0
    assert err(fine) < 0.75 * err(coarse), (err(fine), err(coarse))
    preset = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    d = DIS_SEARCHES["dis"]
    assert (d.patch_stride, d.descent_iterations, d.variational_iterations) == (
        preset.getPatchStride(), preset.getGradientDescentIterations(), preset.getVariationalRefinementIterations())
    assert d.scales == (1, 2) and DIS_SEARCHES["dis-fine"].scales[0] == 0
    with pytest.raises(ValueError, match="search must be one of"):
        refine_flow_dis(a, b, start, search="fine")


def test_the_correction_is_carried_a_window_past_the_trusted_pixels_and_shortened():
    """``extend_correction``: the trusted pixels' mean correction reaches about a window past their
    edge, nothing beyond, and a correction longer than ``DIS_EXTEND_MAX`` comes out that long."""
    h, w = 64, 200
    trust = np.zeros((h, w), np.float32)
    trust[:, :100] = 1.0
    corr = np.zeros((h, w, 2), np.float32)
    corr[:, :100] = (0.8, -0.6)  # 1 px long
    ext = extend_correction(corr, trust)
    assert ext.shape == corr.shape and ext.dtype == np.float32
    np.testing.assert_allclose(ext[:, 40:100], np.broadcast_to((0.8, -0.6), (h, 60, 2)), atol=1e-4)
    np.testing.assert_allclose(ext[:, 100 + DIS_EXTEND_WINDOW // 4], np.broadcast_to((0.8, -0.6), (h, 2)), atol=1e-4)
    assert np.abs(ext[:, 100 + DIS_EXTEND_WINDOW + 2:]).max() == 0.0  # beyond the window: nothing
    long = extend_correction(corr * 5.0, trust)  # 5 px long
    np.testing.assert_allclose(np.linalg.norm(long[:, 40:100], axis=-1), DIS_EXTEND_MAX, rtol=1e-4)


def test_pixels_that_leave_the_frame_get_the_correction_of_those_inside():
    """A pair moved by ``MOTION``, started about 1.5 px off everywhere: inside the frame the search
    removes the offset, and the pixels whose flow leaves the frame a few pixels past the trusted ones,
    where the search gives way, get most of that correction from their neighbours instead of
    keeping the variational flow's error."""
    a = texture(7)
    b = moved(a, *MOTION)
    start = np.broadcast_to(np.array(MOTION, np.float32) + (1.2, 0.9), (H, W, 2)).copy()
    g0, g1 = gray(a), gray(b)
    smooth = refine_flow_variational(g0, g1, start)
    out = refine_flow_dis(g0, g1, start, smooth=smooth)
    trusted = inside_weight(start) == 1.0
    dist = cv2.distanceTransform((~trusted).astype(np.uint8), cv2.DIST_L2, 3)
    # out of the frame, within 12 px of trusted pixels (the inside weight ramps over 8 of them)
    near = (inside_weight(start) == 0.0) & (dist <= 12)
    assert near.sum() > 100
    err = lambda f, m: float(np.median(np.linalg.norm(f[m] - np.array(MOTION), axis=-1)))  # noqa: E731
    assert err(out, trusted) < 0.3
    assert err(out, near) < 0.5 * err(smooth, near), (err(out, near), err(smooth, near))


def test_pipeline_flow_refine_dis_is_its_f_o(scene):
    """``Pipeline(flow_refine="dis")``: F^o is the backend's flow refined by :func:`refine_flow_dis`
    at the working size, and the run fingerprint names it."""
    from effiscene.metrics.realcheck import runtime_flow
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.runtime.runner import pipeline_fingerprint

    p = scene
    h, w = p.left_t.shape[:2]
    biased = (p.flow + blurred_noise((h, w, 2), 3.0, 1)).astype(np.float32)
    plain = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w))
    ref = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w), flow_refine="dis")
    r0 = plain(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    r1 = ref(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    np.testing.assert_array_equal(r1.flow_optical, refine_flow_dis(p.left_t, p.left_t1, biased))
    assert np.array_equal(runtime_flow(ref, p.left_t, p.left_t1), r1.flow_optical)
    err = lambda f: float(np.median(np.linalg.norm(f - p.flow, axis=-1)))  # noqa: E731
    assert err(r1.flow_optical) < err(r0.flow_optical)
    assert pipeline_fingerprint(ref)["flow_refine"] == "dis"
    fine = Pipeline(GroundTruthBackend(biased, p.disp), working_size=(h, w), flow_refine="dis-fine")
    r2 = fine(p.left_t, p.left_t1, p.right_t, p.K, p.baseline)
    np.testing.assert_array_equal(r2.flow_optical, refine_flow_dis(p.left_t, p.left_t1, biased, search="dis-fine"))
    assert not np.array_equal(r2.flow_optical, r1.flow_optical)
    np.testing.assert_array_equal(r2.T_t1_t, r1.T_t1_t)  # PnP reads the variational flow in both
    assert pipeline_fingerprint(fine)["flow_refine"] == "dis-fine"


def test_smooth_may_be_given_as_a_function_called_after_the_search():
    """``smooth`` as a function (the pipeline's pending refinement in another thread) gives the
    bytes of ``smooth`` as an array, and is called once, where the gate needs it."""
    a = texture(5)
    a[:, : W // 2] = 0.5  # a flat half: there the blend needs the variational flow
    b = moved(a, *MOTION)
    start = np.array(MOTION, np.float32) + 1.5 * blurred_noise((H, W, 2), 4.0, 1)
    g0, g1 = gray(a), gray(b)
    smooth = refine_flow_variational(g0, g1, start)
    calls = []

    def later():
        calls.append(1)
        return smooth

    out = refine_flow_dis(g0, g1, start, smooth=later)
    assert calls == [1]
    np.testing.assert_array_equal(out, refine_flow_dis(g0, g1, start, smooth=smooth))
    assert not np.array_equal(out, smooth)  # the search was used on the textured half
    with pytest.raises(ValueError, match="smooth must have"):
        refine_flow_dis(g0, g1, start, smooth=lambda: smooth[:-1])

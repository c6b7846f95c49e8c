"""Candidate selection of a disparity at depth edges (effiscene.geometry.select) and the
pipeline's ``depth_refine`` steps around it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from effiscene.geometry.select import SELECT_STEP, select_disparity

H, W = 80, 176  # H != W
D_FAR, D_NEAR = 3, 14  # integer disparities: the right image is exact
BOX = np.s_[24:60, 60:120]  # the near layer


def _texture(seed: int, h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.0)


def layered_stereo(d_far: int = D_FAR, d_near: int = D_NEAR) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A rectified pair of a far textured plane and a near textured box, its true left disparity
    (``right(x − d(x)) = left(x)`` for every visible pixel, the near layer in front) and the left
    pixels the near layer hides in the right view (nothing there can be matched)."""
    far, near = _texture(0, H, W + 2 * d_near), _texture(1, H, W + 2 * d_near)
    inside = np.zeros((H, W), bool)
    inside[BOX] = True
    gt = np.where(inside, d_near, d_far).astype(np.float32)
    xs = np.arange(W)
    left = np.where(inside[..., None], near[:, xs + d_near], far[:, xs + d_near])
    # right pixel x' sees the near layer where x' + d_near lies inside the box, else the far one
    in_r = np.zeros((H, W), bool)
    ys, xb = np.nonzero(inside)
    in_r[ys, xb - d_near] = True
    right = np.where(in_r[..., None], near[:, xs + 2 * d_near], far[:, xs + d_far + d_near])
    occluded = ~inside & np.pad(in_r, ((0, 0), (d_far, 0)))[:, :W]  # far pixel x lands on x − d_far
    return left.astype(np.float32), right.astype(np.float32), gt, occluded


def near_an_edge(gt: np.ndarray, occluded: np.ndarray, px: int = 2) -> np.ndarray:
    """The pixels within ``px`` of a depth edge of ``gt`` or of an ``occluded`` pixel: there the
    5-px normalisation window holds pixels the other view does not show alike, so even the true
    disparity's cost is not zero, and a box that holds the pixel at its border, the rest of it
    elsewhere, can beat it."""
    edge = (np.abs(cv2.Laplacian(gt, cv2.CV_32F)) > 0) | occluded
    return cv2.dilate(edge.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def blurred(gt: np.ndarray, cell: int = SELECT_STEP) -> np.ndarray:
    """``gt`` as a network at 1/``cell`` with bilinear upsampling returns it: blended at edges."""
    small = cv2.resize(gt, (W // cell, H // cell), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float32)


def test_selection_restores_blended_edges_and_only_moves_values():
    left, right, gt, occluded = layered_stereo()
    d = blurred(gt)
    out = select_disparity(left, right, d)
    assert out.shape == (H, W) and out.dtype == np.float32
    err_in, err_out = np.abs(d - gt), np.abs(out - gt)
    edge = cv2.dilate((np.abs(cv2.Laplacian(gt, cv2.CV_32F)) > 0).astype(np.uint8), np.ones((9, 9))) > 0
    edge &= ~occluded  # where the right view sees the near layer instead, either value is a guess
    assert err_out[edge].mean() < 0.5 * err_in[edge].mean()
    wrong_in, wrong_out = (err_in > 0.5) & ~occluded, (err_out > 0.5) & ~occluded
    assert wrong_out.sum() < 0.25 * wrong_in.sum()  # what is left: the box's corners, a window's reach
    assert np.isin(out, d).all()  # every output value is one of the input's
    # the right layer's disparity wins on both sides of the box's left and right edges
    row = (BOX[0].start + BOX[0].stop) // 2
    assert out[row, BOX[1].start + 2] == pytest.approx(D_NEAR, abs=0.75)
    assert out[row, BOX[1].start - 12] == pytest.approx(D_FAR, abs=0.75)
    assert out[row, BOX[1].stop + 2] == pytest.approx(D_FAR, abs=0.75)
    assert out[row, BOX[1].stop - 3] == pytest.approx(D_NEAR, abs=0.75)
    assert occluded[row, BOX[1].start - D_NEAR + D_FAR:BOX[1].start].all()


def test_selection_matches_a_direct_reading_of_the_rule():
    """One pass against a loop over the five candidates written out in numpy: the cheapest of the
    centre and the pixels one step above, below, left and right (border replicated), the cost the
    least box sum of |left − right sampled at x − d| of the locally normalised grey images over
    the boxes that hold the pixel (shiftable windows), ties to the first in that order."""
    from effiscene.geometry.select import SELECT_NORM_EPS, SELECT_NORM_WINDOW

    left, right, gt, occluded = layered_stereo()
    d = blurred(gt) + np.float32(0.25)
    out = select_disparity(left, right, d, passes=1, step=3, window=3)
    def box(a, k):  # mean over a k × k window, cv2.boxFilter's default border (reflect-101)
        r = k // 2
        p = np.pad(a, r, mode="reflect")
        return sum(p[i:i + H, j:j + W] for i in range(k) for j in range(k)) / float(k * k)

    def normalised(img):
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64)
        m = box(g, SELECT_NORM_WINDOW)
        sd = np.sqrt(np.maximum(box(g * g, SELECT_NORM_WINDOW) - m * m, 0.0))
        return (g - m) / (sd + SELECT_NORM_EPS)

    L, R = normalised(left), normalised(right)
    pad = np.pad(d, 3, mode="edge")
    xs = np.arange(W, dtype=np.float64)
    best, cost_best = None, None
    for oy, ox in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)):
        c = pad[3 + 3 * oy:3 + 3 * oy + H, 3 + 3 * ox:3 + 3 * ox + W].astype(np.float64)
        xr = np.clip(xs[None, :] - c, 0, W - 1)
        x0 = np.floor(xr).astype(int)
        x1 = np.minimum(x0 + 1, W - 1)
        a = xr - x0
        rows = np.arange(H)[:, None]
        warped = (1 - a) * R[rows, x0] + a * R[rows, x1]
        summed = box(np.abs(L - warped), 3)
        held = np.pad(summed, 1, mode="edge")  # the boxes centred on the 3 × 3 pixels around a pixel
        cost = np.min([held[i:i + H, j:j + W] for i in range(3) for j in range(3)], axis=0)
        if best is None:
            best, cost_best = c, cost
        else:
            take = cost < cost_best - 1e-6
            best = np.where(take, c, best)
            cost_best = np.minimum(cost, cost_best)
    agree = np.isclose(out, best)
    assert agree.mean() > 0.995  # float32 against float64 may flip a near tie


def test_shiftable_windows_keep_the_near_layer_from_fattening(monkeypatch):
    """A disparity fattened by 3 px around the near box (a window matcher's error) with the far
    value a step away: a box centred on a far pixel next to the edge holds near pixels too, which
    match best under the near disparity where their texture is the stronger; some box that holds
    the pixel lies wholly on the far side, so the shiftable cost gives the far pixels back, and the
    near ones keep theirs."""
    import effiscene.geometry.select as S

    left, right, gt, occluded = layered_stereo()
    near = np.zeros((H, W), bool)
    near[BOX] = True
    in_r = np.zeros((H, W), bool)  # the right pixels that see the near box
    ys, xb = np.nonzero(near)
    in_r[ys, xb - D_NEAR] = True
    # the near box's texture as it was, the far plane's faded to 15 % of its contrast in both views
    faint = lambda img: (0.5 + 0.15 * (img - 0.5)).astype(np.float32)  # noqa: E731
    left = np.where(near[..., None], left, faint(left))
    right = np.where(in_r[..., None], right, faint(right))
    fat = cv2.dilate(near.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    # 2-3 px out (at 1 px the 5-px normalisation window straddles the edge: neither cost can tell)
    away = cv2.distanceTransform((~near).astype(np.uint8), cv2.DIST_C, 3)
    band = (away >= 2) & (away <= 3) & ~occluded
    d = np.where(fat, D_NEAR, D_FAR).astype(np.float32)
    wrong = {}
    for shiftable in (False, True):
        monkeypatch.setattr(S, "SELECT_SHIFTABLE", shiftable)
        out = select_disparity(left, right, d, passes=1)
        wrong[shiftable] = float(np.mean(np.abs(out - gt)[band] > 0.5))
        assert np.mean(np.abs(out - gt)[near & ~occluded] < 0.5) > 0.97  # the box keeps its own
    assert wrong[True] < 0.2 and wrong[False] > 0.6, wrong


def test_selection_holds_under_a_gain_and_offset_between_the_cameras():
    """A real rig's two cameras differ in gain, offset and gamma: the local normalisation keeps the
    choice of each candidate, so the blended edges are restored all the same."""
    left, right, gt, occluded = layered_stereo()
    d = blurred(gt)
    base = select_disparity(left, right, d)
    for other in (0.7 * right + 0.05, np.clip(1.25 * right - 0.1, 0, 1), right ** 0.8):
        out = select_disparity(left, other.astype(np.float32), d)
        assert np.mean(out[~occluded] == base[~occluded]) > 0.98
        assert np.abs(out - gt)[~occluded].mean() < 0.6 * np.abs(d - gt)[~occluded].mean()


def test_selection_keeps_a_right_disparity_and_checks_its_arguments():
    left, right, gt, occluded = layered_stereo()
    inner = ~occluded
    out = select_disparity(left, right, gt)
    # the truth matches best wherever it is seen, but for a few pixels next to an edge
    off = (out != gt) & inner
    assert off.sum() <= 0.001 * inner.sum() and not (off & ~near_an_edge(gt, occluded, 1)).any()
    grey = select_disparity(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), gt)
    np.testing.assert_array_equal(grey, out)
    u8 = select_disparity((left * 255).round().astype(np.uint8), (right * 255).round().astype(np.uint8), gt)
    assert np.mean(u8[inner] == gt[inner]) > 0.99
    nan = gt.copy()
    nan[0, 0] = np.nan
    assert np.isfinite(select_disparity(left, right, nan)).all()
    with pytest.raises(ValueError, match="disp"):
        select_disparity(left, right, gt[..., None])
    with pytest.raises(ValueError, match="img_r"):
        select_disparity(left, right[:, :-1], gt)
    with pytest.raises(ValueError, match="window"):
        select_disparity(left, right, gt, window=4)
    with pytest.raises(ValueError, match="step"):
        select_disparity(left, right, gt, step=0)


def test_pipeline_depth_refine_steps_and_their_defaults():
    """``depth_refine="select"`` reports the selected disparity (and the depth from it) while PnP
    reads the backend's own; ``"select+variational"`` runs the energy on the selection; a given
    disparity is left alone by default; the fingerprint names a step that is on."""
    from effiscene.geometry.variational import refine_disp_variational
    from effiscene.metrics.realcheck import runtime_disparity
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.runtime.runner import pipeline_fingerprint

    from conftest import synth_scene

    p = synth_scene(1)
    h, w = p.left_t.shape[:2]
    d = blurred_like(p.disp)
    base = Pipeline(GroundTruthBackend(p.flow, d), working_size=(h, w))
    assert base.depth_refine == "none" and "depth_refine" not in pipeline_fingerprint(base)
    sel = Pipeline(GroundTruthBackend(p.flow, d), working_size=(h, w), depth_refine="select")
    both = Pipeline(GroundTruthBackend(p.flow, d), working_size=(h, w), depth_refine="select+variational")
    r0, r1, r2 = (pl(p.left_t, p.left_t1, p.right_t, p.K, p.baseline) for pl in (base, sel, both))
    np.testing.assert_array_equal(r0.disp, d)
    s = select_disparity(p.left_t, p.right_t, d)
    np.testing.assert_array_equal(r1.disp, s)
    np.testing.assert_array_equal(r2.disp, refine_disp_variational(p.left_t, p.right_t, s))
    assert np.array_equal(runtime_disparity(sel, p.left_t, p.right_t), r1.disp)
    np.testing.assert_array_equal(r1.T_t1_t, r0.T_t1_t)  # PnP read the backend's disparity
    assert pipeline_fingerprint(sel)["depth_refine"] == "select"
    assert r1.report()["options"]["depth_refine"] == "select"


def blurred_like(disp: np.ndarray) -> np.ndarray:
    h, w = disp.shape
    small = cv2.resize(disp, (w // 4, h // 4), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)


def test_the_networks_declare_selection_and_the_classical_peer_does_not(models_dir):
    from effiscene.runtime import ClassicalPipeline, Pipeline

    assert Pipeline.from_dir(models_dir, threads=1).depth_refine == "match+select"
    assert Pipeline.from_dir(models_dir, threads=1, depth_refine="none").depth_refine == "none"
    assert ClassicalPipeline(threads=1).depth_refine == "none"


def test_selection_runs_again_at_the_working_size_when_depthcnn_runs_smaller():
    """DepthCNN at half the working size: its disparity, selected there and brought up, is blended
    over twice the width at each depth edge; the pipeline selects again at the working size with
    the step scaled by two, which takes most of that blend away. PnP still reads the backend's own."""
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.runtime.backends import resize_disp, resize_image

    left, right, gt, occluded = layered_stereo()
    dhw = (H // 2, W // 2)
    small = cv2.resize(gt, (dhw[1] // 4, dhw[0] // 4), interpolation=cv2.INTER_AREA) * np.float32(0.5)
    net = cv2.resize(small, dhw[::-1], interpolation=cv2.INTER_LINEAR)  # a net at 1/4 of its own size
    be = GroundTruthBackend(np.zeros((H, W, 2), np.float32), resize_disp(net, (H, W)))
    pl = Pipeline(be, working_size=(H, W), depth_working_size=dhw, depth_refine="select")
    assert pl.depth_size_for(H, W) == dhw
    out = pl.stereo_disparity(left, right)
    ld, rd = resize_image(left, dhw), resize_image(right, dhw)
    at_depth = resize_disp(select_disparity(ld, rd, be.disparity(ld, rd)), (H, W))
    np.testing.assert_array_equal(out, select_disparity(left, right, at_depth, step=2 * SELECT_STEP, passes=1))
    edge = cv2.dilate((np.abs(cv2.Laplacian(gt, cv2.CV_32F)) > 0).astype(np.uint8), np.ones((13, 13))) > 0
    edge &= ~occluded
    err_depth, err_out = np.abs(at_depth - gt)[edge].mean(), np.abs(out - gt)[edge].mean()
    assert err_out < 0.6 * err_depth, (err_out, err_depth)
    # the full pipeline reports the same disparity; a "none" refinement leaves the resize as it is
    p = pl(left, left, right, np.array([[100.0, 0, 88], [0, 100.0, 40], [0, 0, 1]]), 0.5)
    np.testing.assert_array_equal(p.disp, out)
    plain = Pipeline(be, working_size=(H, W), depth_working_size=dhw, depth_refine="none")
    np.testing.assert_array_equal(plain.stereo_disparity(left, right), resize_disp(be.disparity(ld, rd), (H, W)))


def test_fusion_keeps_per_pixel_the_map_that_matches_and_checks_its_arguments():
    from effiscene.geometry.select import fuse_disparities

    left, right, gt, occluded = layered_stereo()
    short = np.minimum(gt, np.float32(8.0))  # the near box out of reach
    wrong_far = np.where(gt == D_FAR, np.float32(D_FAR + 5), gt)  # right near, wrong far
    out = fuse_disparities(left, right, [short, wrong_far])
    inner = np.zeros_like(occluded)
    inner[4:-4, 20:-4] = True
    inner &= ~cv2.dilate((np.abs(cv2.Laplacian(gt, cv2.CV_32F)) > 0).astype(np.uint8), np.ones((7, 7))).astype(bool)
    inner &= ~occluded
    assert np.mean(out[inner] == gt[inner]) > 0.98  # each layer from the map that has it right
    assert np.all((out == short) | (out == wrong_far))  # only picks, never makes
    np.testing.assert_array_equal(fuse_disparities(left, right, [gt, gt.copy()]), gt)
    np.testing.assert_array_equal(fuse_disparities(left, right, [short]), short)
    with pytest.raises(ValueError, match="candidates"):
        fuse_disparities(left, right, [gt, gt[:, :-1]])
    with pytest.raises(ValueError, match="candidates"):
        fuse_disparities(left, right, [])
    with pytest.raises(ValueError, match="window"):
        fuse_disparities(left, right, [gt], window=4)


def test_the_wide_pass_runs_where_the_scene_is_close_and_reaches_the_near_layer():
    """A DepthCNN stand-in that reaches 20 px at any size: at full size the 30-px near box comes
    out at 20, and more than 5 % of the pixels lie above 0.096 of the width, so the pipeline runs it
    again at half the size (the box at 15 px, within reach), fuses the two and PnP's disparity
    is the fused one; a far scene, or a backend that does not ask, gets the single pass."""
    from effiscene.geometry.select import WIDE_MIN_DISP, needs_wide_pass
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.runtime.backends import resize_disp

    left, right, gt, occluded = layered_stereo(d_near=30)
    calls = []

    class Reach(GroundTruthBackend):
        wide_disparity = True

        def disparity(self, l, r):
            calls.append(np.asarray(l).shape[:2])
            return np.minimum(resize_disp(self._disp, np.asarray(l).shape[:2]), np.float32(20.0))

    be = Reach(np.zeros((H, W, 2), np.float32), gt)
    pl = Pipeline(be, working_size=(H, W), depth_refine="none")
    net, dense, wide = pl._disparities(left, right)
    assert calls == [(H, W), (H // 2, W // 2)] and net is dense and wide
    box = np.zeros_like(occluded)
    box[BOX] = True
    inner = box & ~cv2.dilate((~box).astype(np.uint8), np.ones((9, 9))).astype(bool)
    assert np.median(np.abs(dense[inner] - 30)) < 1.0  # the near box reached
    far = ~box & ~occluded & ~cv2.dilate(box.astype(np.uint8), np.ones((9, 9))).astype(bool)
    assert np.median(np.abs(dense[far] - D_FAR)) < 0.5  # the far plane kept
    assert needs_wide_pass(np.minimum(gt, 20)) and not needs_wide_pass(np.full((H, W), WIDE_MIN_DISP * W * 0.9))
    calls.clear()
    net, _, wide = Pipeline(be, working_size=(H, W), depth_refine="none", wide_depth=False)._disparities(left, right)
    assert calls == [(H, W)] and np.max(net) == 20.0 and not wide  # asked off
    calls.clear()
    Reach.wide_disparity = False
    net, _, wide = Pipeline(be, working_size=(H, W), depth_refine="none")._disparities(left, right)
    assert calls == [(H, W)] and np.max(net) == 20.0 and not wide  # a backend that does not declare it
    calls.clear()
    Reach.wide_disparity = True
    near_small = np.where(gt > D_FAR, np.float32(4), gt)  # a far scene: one pass
    _, _, wide = Pipeline(Reach(np.zeros((H, W, 2), np.float32), near_small), working_size=(H, W))._disparities(left, right)
    assert calls == [(H, W)] and not wide
    # the whole pipeline reports it, and the fingerprint of its outputs names it
    from effiscene.runtime.runner import pipeline_fingerprint

    K = np.array([[100.0, 0, 88], [0, 100.0, 40], [0, 0, 1]])
    r = pl(left, left, right, K, 0.5)
    assert r.depth_wide_pass and r.report()["depth_wide_pass"] is True and r.report()["options"]["wide_depth"] is True
    assert pipeline_fingerprint(pl).get("wide_depth") is True
    assert "wide_depth" not in pipeline_fingerprint(Pipeline(be, working_size=(H, W), wide_depth=False))


def test_a_margin_keeps_the_held_value_unless_a_candidate_matches_clearly_better():
    """``margin=m``: a candidate displaces the held disparity only where its cost is below (1 − m)
    × the held one's. In one pass the pixels it changes are a subset of those the plain selection
    changes, noise alone moves fewer of them, and 0 is the plain selection."""
    left, right, gt, occluded = layered_stereo()
    rng = np.random.default_rng(5)
    noisy = np.clip(right + rng.normal(0, 0.03, right.shape).astype(np.float32), 0, 1)
    d = blurred(gt)
    plain = select_disparity(left, noisy, d, passes=1)
    np.testing.assert_array_equal(select_disparity(left, noisy, d, passes=1, margin=0.0), plain)
    held = select_disparity(left, noisy, d, passes=1, margin=0.1)
    moved_plain, moved_held = plain != d, held != d
    assert not np.any(moved_held & ~moved_plain)
    assert 0 < moved_held.sum() < moved_plain.sum()
    # where the plain selection mends a blend by more than a pixel, the margin mostly does too
    err = lambda a: np.abs(a - gt)  # noqa: E731
    mended = (err(plain) < err(d) - 1.0) & ~occluded
    assert mended.sum() > 100 and np.mean(err(held)[mended] < err(d)[mended] - 1.0) > 0.8
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="margin"):
            select_disparity(left, right, d, margin=bad)

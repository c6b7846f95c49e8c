"""Real-photograph known-motion checks: the ground truth is exact, occlusions are right,
scoring gives known numbers, and the runtime's F^o is reproduced."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from effiscene.data import photos as P
from effiscene.errors import InputError
from effiscene.geometry.flow import warp_backward
from effiscene.metrics import realcheck as R

HW = (120, 400)


def _smooth_texture(hw, seed=0):
    """Band-limited colour texture: bilinear warping of it is accurate to well under 1 %."""
    rng = np.random.default_rng(seed)
    small = rng.random((max(2, hw[0] // 24), max(2, hw[1] // 24), 3)).astype(np.float32)
    return np.clip(cv2.resize(small, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC), 0, 1)


def _photo():
    """A real photograph that is there without the opencv-doc cache (scikit-image's)."""
    ph = {p.name: p for p in P.photos("train")}
    assert "skimage/astronaut.png" in ph, "scikit-image's photographs are needed"
    return ph["skimage/astronaut.png"].load()


def _warp_error(pair, flow):
    warped, _ = warp_backward(pair.img2, flow)
    return float(np.abs(warped - pair.img1).mean(axis=2)[pair.noc].mean())


@pytest.mark.parametrize("source", ["smooth", "photo"])
def test_homography_gt_flow_warps_frame2_back_onto_frame1(source):
    rng = np.random.default_rng(3)
    img = _smooth_texture((300, 900)) if source == "smooth" else _photo()
    pair = R.homography_pair(img, rng, HW)
    assert pair.valid.mean() > 0.8 and np.array_equal(pair.valid, pair.noc)
    mag = np.linalg.norm(pair.flow, axis=2)
    assert mag.max() > 3  # it moves
    err = _warp_error(pair, pair.flow)
    off = _warp_error(pair, pair.flow + np.float32([1.0, 0.0]))
    assert err < (0.004 if source == "smooth" else 0.02)
    assert off > 3 * err
    # and the flow is one homography: x + flow is H x for every valid pixel
    y, x = np.mgrid[0 : HW[0] : 7, 0 : HW[1] : 7].reshape(2, -1).astype(np.float32)
    tgt = np.stack([x + pair.flow[y.astype(int), x.astype(int), 0], y + pair.flow[y.astype(int), x.astype(int), 1]], 1)
    Hm, _ = cv2.findHomography(np.stack([x, y], 1), tgt, 0)
    px, py = R._apply(Hm, x.astype(np.float64), y.astype(np.float64))
    assert np.max(np.hypot(px - tgt[:, 0], py - tgt[:, 1])) < 1e-2


def test_pixels_leaving_the_frame_are_invalid():
    tex = _smooth_texture((60, 80))
    bg = R.Layer(tex, np.eye(3), R._translate(7.0, 0.0))
    pair = R.render_layers([bg], (40, 60))
    assert np.allclose(pair.flow[..., 0], 7) and np.allclose(pair.flow[..., 1], 0)
    assert pair.valid[:, :53].all() and not pair.valid[:, 53:].any()  # x + 7 > 59 leaves


def test_layered_occlusion_mask_on_a_hand_made_case():
    H, W = 40, 60
    bg = R.Layer(_smooth_texture((H, W), 1), np.eye(3), np.eye(3))  # static background
    fg = R.Layer(_smooth_texture((8, 12), 2), R._translate(10, 10), R._translate(5, 0), np.ones((8, 12), np.float32))
    pair = R.render_layers([bg, fg], (H, W))
    ids = np.zeros((H, W), int)
    ids[10:18, 10:22] = 1
    assert np.array_equal(pair.layer_ids, ids)
    fg_flow = np.zeros((H, W, 2), np.float32)
    fg_flow[10:18, 10:22, 0] = 5
    assert np.allclose(pair.flow, fg_flow)
    assert pair.valid.all()
    occluded = np.zeros((H, W), bool)
    occluded[10:18, 22:27] = True  # background that the patch covers at t+1
    assert np.array_equal(~pair.noc, occluded)
    # frame t+1 shows the patch at its new place, and the background where it was
    assert np.allclose(pair.img2[10:18, 15:27], fg.src, atol=1e-3)
    assert np.allclose(pair.img2[10:18, 10:15], bg.src[10:18, 10:15], atol=1e-3)
    assert np.allclose(pair.img1[10:18, 10:22], fg.src, atol=1e-3)


def test_a_patch_in_front_hides_a_moving_background_pixel_by_its_own_target():
    H, W = 30, 50
    bg = R.Layer(_smooth_texture((H, W), 1), np.eye(3), R._translate(-4, 0))  # background moves left
    fg = R.Layer(_smooth_texture((6, 6), 2), R._translate(20, 10), np.eye(3), np.ones((6, 6), np.float32))
    pair = R.render_layers([bg, fg], (H, W))
    occluded = np.zeros((H, W), bool)
    occluded[10:16, 26:30] = True  # background at t whose x − 4 lands on the static patch (20..25)
    assert np.array_equal(~pair.noc & pair.valid, occluded)
    assert not pair.valid[:, :4].any()


def test_layered_pair_gt_reproduces_frame1_on_visible_pixels():
    rng = np.random.default_rng(5)
    pair = R.layered_pair(_smooth_texture((300, 900), 0), [_smooth_texture((200, 200), 1),
                                                           _smooth_texture((200, 200), 2)], rng, HW)
    assert (pair.valid & ~pair.noc).any()  # something is occluded
    assert set(np.unique(pair.layer_ids)) == {0, 1, 2}
    assert _warp_error(pair, pair.flow) < 0.01
    occ = pair.valid & ~pair.noc
    warped, _ = warp_backward(pair.img2, pair.flow)
    assert float(np.abs(warped - pair.img1).mean(axis=2)[occ].mean()) > 5 * _warp_error(pair, pair.flow)


def test_scoring_zero_flow_on_a_known_translation():
    tex = _smooth_texture((60, 90))
    for (tx, ty), epe, fl in (((3.0, 4.0), 5.0, 100.0), ((2.0, 0.0), 2.0, 0.0)):
        pair = R.render_layers([R.Layer(tex, R._translate(-10, -10), R._translate(tx, ty))], (40, 60))
        r = R.score_flows([pair], [np.zeros_like(pair.flow)])
        assert r["epe_all"] == pytest.approx(epe, abs=1e-5)
        assert r["fl_all"] == pytest.approx(fl)
        assert r["max_abs_flow"] == 0.0
        r = R.score_flows([pair], [pair.flow])
        assert r["epe_all"] == pytest.approx(0.0, abs=1e-6) and r["fl_all"] == 0.0


def test_textureless_pairs_want_zero_flow():
    pairs = R.textureless_pairs(HW)
    assert [p.name for p in pairs] == ["grey", "grey_noise1", "grey_noise2"]
    assert np.array_equal(pairs[0].img1, pairs[0].img2)
    assert not np.array_equal(pairs[1].img1, pairs[1].img2)
    for p in pairs:
        assert not p.flow.any() and p.valid.all() and p.noc.all()
    f = np.zeros_like(pairs[0].flow)
    f[0, 0] = (30.0, 40.0)
    r = R.score_flows(pairs[:1], [f])
    assert r["max_abs_flow"] == pytest.approx(50.0) and r["mean_abs_flow"] == pytest.approx(50.0 / f[..., 0].size)


def test_stereo_pair_disparity():
    rng = np.random.default_rng(2)
    pair, disp = R.stereo_pair(_smooth_texture((300, 900), 0), [_smooth_texture((200, 200), 1)], rng, HW)
    assert not pair.flow[..., 1].any() and (disp > 0).all()
    assert disp[pair.layer_ids == 1].min() > disp[pair.layer_ids == 0].max()  # the patch is nearer
    assert _warp_error(pair, pair.flow) < 0.01
    r = R.score_disparities([(pair, disp)], [disp])
    assert r["epe"] == pytest.approx(0.0, abs=1e-5) and r["bad3"] == 0.0
    r = R.score_disparities([(pair, disp)], [np.zeros_like(disp)])  # no prediction at all: filled with 0
    assert r["invalid_pct"] == 100.0 and r["epe"] == pytest.approx(float(disp[pair.noc].mean()), rel=1e-5)
    # on another method's pixels: a prediction 2 px off on the left half, right on the rest, scored
    # where the other covers the left half only, then where it covers the right half
    off = disp + np.where(np.arange(HW[1]) < HW[1] // 2, np.float32(2.0), np.float32(0.0))[None, :]
    left = np.zeros(HW, bool)
    left[:, :HW[1] // 2] = True
    holey = np.where(left, off, 0).astype(np.float32)  # a prediction of its own with holes
    r = R.score_disparities([(pair, disp)], [off], among=[left])
    assert r["epe_among"] == pytest.approx(2.0, abs=1e-4) and r["bad3_among"] == 0.0
    assert r["epe"] == pytest.approx(float(np.abs(off - disp)[pair.noc].mean()), rel=1e-5)
    assert R.score_disparities([(pair, disp)], [off], among=[~left])["epe_among"] == pytest.approx(0.0, abs=1e-5)
    # its own holes are left out, not filled, on the pixels both cover
    assert R.score_disparities([(pair, disp)], [holey], among=[np.ones(HW, bool)])["epe_among"] == pytest.approx(2.0, abs=1e-4)
    none = R.score_disparities([(pair, disp)] * 2, [off, off], among=[np.zeros(HW, bool), left])
    assert none["epe_among"] == pytest.approx(2.0, abs=1e-4)  # the pair with no shared pixel left out
    assert R.score_disparities([(pair, disp)], [off], among=[np.zeros(HW, bool)])["epe_among"] is None
    with pytest.raises(ValueError, match="one mask a pair"):
        R.score_disparities([(pair, disp)], [off], among=[])


def _slanted(seed=5, unequal=False):
    rng = np.random.default_rng(seed)
    return R.slanted_stereo_pair(_smooth_texture((300, 900), 0), [_smooth_texture((200, 200), 1)], rng, HW,
                                 unequal=unequal)


def test_slanted_stereo_pair_layers_are_planes_in_front_with_exact_gt():
    pair, disp = _slanted()
    assert not pair.flow[..., 1].any() and (disp >= 1.0 - 1e-4).all()
    assert disp.max() <= R.STEREO_MAX_DISP * HW[1] + 1e-3
    ids = pair.layer_ids
    assert set(np.unique(ids)) == {0, 1, 2, 3}  # the background, a patch, two thin layers
    y, x = np.mgrid[0:HW[0], 0:HW[1]].astype(np.float64)
    planes = {}
    for j in range(4):  # each layer's disparity is a plane a + b x + c y, and a slanted one
        m = ids == j
        X = np.stack([np.ones(m.sum()), x[m], y[m]], 1)
        coef, *_ = np.linalg.lstsq(X, disp[m].astype(np.float64), rcond=None)
        assert np.abs(X @ coef - disp[m]).max() < 1e-3
        planes[j] = coef
    assert abs(planes[0][1]) + abs(planes[0][2]) > 1e-3
    bg = planes[0][0] + planes[0][1] * x + planes[0][2] * y
    for j in (1, 2, 3):  # nearer than the background wherever it is seen
        assert (disp[ids == j] > bg[ids == j]).all()
    for j in (2, 3):  # thin: no visible pixel more than a few pixels from the layer's edge
        dist = cv2.distanceTransform((ids == j).astype(np.uint8), cv2.DIST_L2, 3)
        assert 0 < dist.max() <= 3.0
    assert _warp_error(pair, pair.flow) < 0.01  # the right image sampled at x − d is the left one
    r = R.score_disparities([(pair, disp)], [disp])
    assert r["epe"] == pytest.approx(0.0, abs=1e-5)


def test_slanted_stereo_pair_unequal_cameras_change_the_pictures_not_the_truth():
    (a, da), (b, db) = _slanted(unequal=False), _slanted(unequal=True)
    assert np.array_equal(da, db) and np.array_equal(a.noc, b.noc)
    diff = np.abs(b.img2 - a.img2).mean()
    assert 0.003 < diff < 0.2 and np.abs(b.img1 - a.img1).mean() < diff
    assert _warp_error(b, b.flow) > 2 * _warp_error(a, a.flow)


def test_runtime_flow_is_the_pipelines_flow_optical():
    from effiscene.runtime.classical import ClassicalPipeline

    rng = np.random.default_rng(1)
    pair = R.homography_pair(_smooth_texture((300, 900)), rng, HW)
    pipe = ClassicalPipeline(threads=1, working_size=(64, 208))
    K = np.array([[200.0, 0, HW[1] / 2], [0, 200.0, HW[0] / 2], [0, 0, 1]])
    res = pipe(pair.img1, pair.img2, pair.img1, K, 0.5)
    assert np.array_equal(R.runtime_flow(pipe, pair.img1, pair.img2), res.flow_optical)
    assert np.array_equal(R.runtime_disparity(pipe, pair.img1, pair.img1), res.disp)


@pytest.mark.skipif(not P.is_fetched(), reason="opencv-doc not fetched (run `effiscene photos fetch`)")
def test_make_pairs_deterministic_and_from_their_split():
    hw = (96, 320)
    a = R.make_pairs("val", n=2, seed=4, hw=hw)
    b = R.make_pairs("val", n=2, seed=4, hw=hw)
    assert [p.name for p in a] == [p.name for p in b]
    assert all(np.array_equal(p.img2, q.img2) and np.array_equal(p.flow, q.flow) for p, q in zip(a, b))
    assert {p.family for p in a} == set(R.FAMILIES)
    assert {n for p in a for n in p.photos} <= P.RESERVED
    tune = R.make_pairs("tune", n=2, seed=4, hw=hw, families=("layered",))
    names = {n for p in tune for n in p.photos}
    assert names and all(P.split_of(n) == "tune" for n in names)
    st = R.make_stereo_pairs("val", n=1, hw=hw)
    assert len(st) == 1 and st[0][1].shape == hw
    sl = R.make_stereo_pairs("tune", n=2, seed=4, hw=hw, family="slanted")
    again = R.make_stereo_pairs("tune", n=2, seed=4, hw=hw, family="slanted")
    assert [p.name for p, _ in sl] == ["tune/stereo-slanted/00", "tune/stereo-slanted/01"]
    assert all(np.array_equal(p.img2, q.img2) and np.array_equal(d, e) for (p, d), (q, e) in zip(sl, again))
    assert all(P.split_of(n) == "tune" for p, _ in sl for n in p.photos)
    with pytest.raises(InputError, match="unknown stereo family 'fence'"):
        R.make_stereo_pairs("tune", n=1, hw=hw, family="fence")


def test_real_checks_script_builds_the_learned_pipeline_with_its_defaults(models_dir):
    """benchmarks/real_checks.py's pipelines: the learned one from a models folder with the
    pipeline's own defaults unless an option is given (a None option must not reach Pipeline)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("real_checks", Path(__file__).resolve().parents[1] / "benchmarks" /
                                                  "real_checks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    pipes = mod._pipelines(models_dir, 1, "default")
    assert set(pipes) == {"learned", "dis", "zero"}
    assert pipes["learned"].flow_refine == "dis-fine" and pipes["learned"].depth_refine == "match+select"
    # --depth-size same: DepthCNN at the flow's working size (no size of its own), as infer runs it
    assert pipes["learned"].depth_working_size is not None
    assert mod._pipelines(models_dir, 1, "default", depth_size="same")["learned"].depth_working_size is None
    pipes = mod._pipelines(models_dir, 1, "64x208", None, "none", "variational")
    assert pipes["learned"].flow_refine == "none" and pipes["learned"].depth_refine == "variational"
    assert pipes["learned"].working_size == (64, 208)

"""OpenCV's block matcher as a source of candidates (effiscene.geometry.block_match) and the
pipeline's ``depth_refine="match+select"`` that offers them to the selection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from effiscene.geometry.block_match import BM_BLOCK, BM_PRIOR_PAD, block_match, num_disparities, prior_num_disparities
from effiscene.geometry.select import select_disparity
from effiscene.geometry.tile_select import select_in_tiles

from test_select import BOX, D_FAR, D_NEAR, H, W, _texture, blurred, layered_stereo, near_an_edge


def _shifted(d: float, h: int = 96, w: int = 200, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A textured plane at a constant disparity ``d`` (sub-pixel allowed): right(x − d) = left(x)."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((h, w + 64)).astype(np.float32), (0, 0), 1.2)
    xs = np.arange(w, dtype=np.float32)
    ys = np.arange(h, dtype=np.float32)[:, None]
    mx = np.broadcast_to(xs + 32, (h, w)).astype(np.float32)
    my = np.broadcast_to(ys, (h, w)).astype(np.float32)
    left = cv2.remap(tex, mx, my, cv2.INTER_CUBIC)
    right = cv2.remap(tex, mx + np.float32(d), my, cv2.INTER_CUBIC)
    norm = lambda a: np.clip((a - tex.min()) / (tex.max() - tex.min()), 0, 1).astype(np.float32)  # noqa: E731
    return norm(left), norm(right)


@pytest.mark.parametrize("d", [6.0, 9.5])
def test_block_match_recovers_a_known_shift_and_leaves_the_left_band_empty(d):
    left, right = _shifted(d)
    out = block_match(left, right)
    h, w = left.shape
    assert out.shape == (h, w) and out.dtype == np.float32
    nd = num_disparities(w)
    assert nd == 32
    assert np.all(out[:, : nd - 1] == 0)  # no full range of candidates there: no answer
    inner = out[BM_BLOCK:-BM_BLOCK, nd + BM_BLOCK:-BM_BLOCK]
    assert np.mean(inner > 0) > 0.9
    assert np.median(np.abs(inner[inner > 0] - d)) < 0.25  # sub-pixel, from the matcher's own fit
    # RGB and grey, float and uint8 give the same answer (one grey conversion)
    rgb = [np.repeat(a[..., None], 3, axis=2) for a in (left, right)]
    np.testing.assert_array_equal(block_match(*rgb), out)


def test_block_match_finds_nothing_on_a_textureless_or_tiny_pair_and_checks_its_arguments():
    grey = np.full((64, 128), 0.5, np.float32)
    assert not block_match(grey, grey).any()
    left, right = _shifted(5.0)
    with pytest.raises(ValueError, match="img_r"):
        block_match(left, right[:, :-1])
    for h, w in ((BM_BLOCK, 40), (40, BM_BLOCK), (BM_BLOCK - 2, BM_BLOCK - 2)):  # no side longer than a block
        small = block_match(left[:h, :w], right[:h, :w])
        assert small.shape == (h, w) and not small.any()
    assert block_match(left[:BM_BLOCK + 1, :40], right[:BM_BLOCK + 1, :40]).shape == (BM_BLOCK + 1, 40)


def test_num_disparities_is_the_nearest_multiple_of_16_to_15_percent_within_16_to_256():
    assert [num_disparities(w) for w in (60, 200, 416, 832, 1242, 4000)] == [16, 32, 64, 128, 192, 256]
    assert [num_disparities(w) for w in (159, 160, 1600, 1601)] == [16, 32, 240, 240]  # 1.49 and 1.5 sixteens


def test_prior_num_disparities_covers_the_prior_and_its_pad_in_sixteens():
    assert BM_PRIOR_PAD == 16
    assert [prior_num_disparities(np.array([[0.0, v]])) for v in (0.0, 32.0, 40.0, 48.0, 48.5, 400.0)] == \
        [16, 48, 64, 64, 80, 256]
    assert prior_num_disparities(np.array([[np.nan, np.inf], [-np.inf, 20.0]])) == 48  # the finite values
    assert prior_num_disparities(np.full((2, 2), np.nan)) == 16


def test_block_match_searches_the_range_it_is_given_and_the_kept_matcher_forgets_it():
    left, right = _shifted(9.5)
    wide = block_match(left, right)
    narrow = block_match(left, right, 16)
    assert np.all(narrow[:, :15] == 0) and np.mean(narrow[:, 16:32] > 0) > 0.5  # a narrower empty band
    inner = np.s_[BM_BLOCK:-BM_BLOCK, 32 + BM_BLOCK:-BM_BLOCK]
    both = (narrow[inner] > 0) & (wide[inner] > 0)
    assert both.mean() > 0.8 and np.median(np.abs(narrow[inner][both] - wide[inner][both])) < 0.1
    assert narrow.max() < 16  # nothing beyond the range searched
    np.testing.assert_array_equal(block_match(left, right), wide)  # the cached object's range set anew
    with pytest.raises(ValueError, match="multiple of 16"):
        block_match(left, right, 24)


def _bar_pair(width: int, d_far: int = 4, d_bar: int = 14, h: int = 96, w: int = 320):
    """A far textured plane and a vertical bar ``width`` px wide nearer, other texture: left, right, GT."""
    far, near = _texture(0, h, w + 64), _texture(1, h, w + 64)
    bar = np.zeros((h, w), bool)
    bar[:, 150:150 + width] = True
    xs = np.arange(w)
    left = np.where(bar[..., None], near[:, xs + 32], far[:, xs + 32])
    in_r = np.zeros((h, w), bool)
    in_r[:, 150 - d_bar:150 - d_bar + width] = True
    right = np.where(in_r[..., None], near[:, xs + 32 + d_bar], far[:, xs + 32 + d_far])
    return left.astype(np.float32), right.astype(np.float32), np.where(bar, d_bar, d_far).astype(np.float32), bar


def test_pipeline_full_finds_a_bar_thinner_than_the_networks_cell():
    """A 6-px bar the working size's disparity does not have (a network's cell is wider): no
    neighbour offers its value, the block matcher at the input's size does, and ``+full`` takes it."""
    from effiscene.runtime import GroundTruthBackend, Pipeline

    left, right, gt, bar = _bar_pair(6)
    h, w = gt.shape
    be = GroundTruthBackend(np.zeros((h, w, 2), np.float32), np.full((h, w), 4.0, np.float32))
    got = {mode: Pipeline(be, working_size=(h // 2, w // 2), depth_refine=mode).stereo_disparity(left, right)
           for mode in ("match+select", "match+select+full")}
    hit = {m: float(np.mean(np.abs(d - gt)[bar] < 1.0)) for m, d in got.items()}
    assert hit["match+select"] == 0.0 and hit["match+select+full"] > 0.6
    assert np.abs(got["match+select+full"] - gt)[~bar].mean() < 0.05  # the plane stays where it was


def test_an_offered_disparity_wins_only_where_it_matches_better():
    """The near box's disparity offered where the network's candidates are all wrong (a blend of
    about 16 px, past the two 4 px cells the selection reaches) is taken there; an offer that is wrong everywhere
    changes nothing that the selection alone decides well; an offer of zeros is no offer."""
    left, right, gt, occluded = layered_stereo()
    d = blurred(gt, cell=16)
    alone = select_disparity(left, right, d)
    np.testing.assert_array_equal(select_disparity(left, right, d, offered=np.zeros_like(d)), alone)
    offer = np.zeros_like(gt)
    offer[BOX] = D_NEAR  # a matcher that only answered inside the box, rightly
    out = select_disparity(left, right, d, offered=offer)
    inner = np.zeros_like(occluded)
    inner[BOX] = True
    inner = cv2.erode(inner.astype(np.uint8), np.ones((7, 7))).astype(bool)
    assert np.mean(out[inner] == D_NEAR) > 0.98
    assert np.mean(alone[inner] == D_NEAR) < 0.5  # the selection alone could not reach it
    assert np.all(np.isin(out, d) | (out == D_NEAR))  # the offer is the only new value
    wrong = np.full_like(gt, np.float32(D_FAR + 7))
    bad = select_disparity(left, right, gt, offered=wrong)
    off = (bad != gt) & ~occluded  # the truth matches better, but for a few pixels next to an edge
    assert off.sum() <= 0.002 * (~occluded).sum() and not (off & ~near_an_edge(gt, occluded)).any()
    with pytest.raises(ValueError, match="offered"):
        select_disparity(left, right, d, offered=offer[:, :-1])


def test_pipeline_match_select_offers_the_block_matcher_at_depthcnns_size(models_dir):
    """``depth_refine="match+select"``: the selection at DepthCNN's size with the block matcher's
    disparity offered, then the working-size pass as before; PnP still reads the backend's own.
    It is the networks' default; the OpenCV peer keeps none."""
    from effiscene.runtime import ClassicalPipeline, GroundTruthBackend, Pipeline
    from effiscene.runtime.pipeline import DEPTH_REFINES
    from effiscene.runtime.runner import pipeline_fingerprint

    assert "match+select" in DEPTH_REFINES
    left, right, gt, occluded = layered_stereo()
    d = blurred(gt)
    be = GroundTruthBackend(np.zeros((H, W, 2), np.float32), d)
    ms = Pipeline(be, working_size=(H, W), depth_refine="match+select")
    out = ms.stereo_disparity(left, right)
    np.testing.assert_array_equal(out, select_disparity(left, right, d, offered=block_match(left, right)))
    K = np.array([[100.0, 0, 88], [0, 100.0, 40], [0, 0, 1]])
    r = ms(left, left, right, K, 0.5)
    np.testing.assert_array_equal(r.disp, out)
    r0 = Pipeline(be, working_size=(H, W), depth_refine="select")(left, left, right, K, 0.5)
    np.testing.assert_array_equal(r.T_t1_t, r0.T_t1_t)  # PnP read the backend's disparity in both
    assert pipeline_fingerprint(ms)["depth_refine"] == "match+select"
    assert Pipeline.from_dir(models_dir, threads=1).depth_refine == "match+select"
    assert ClassicalPipeline(threads=1).depth_refine == "none"


def test_pipeline_full_selects_once_more_at_the_input_size():
    """``depth_refine="match+select+full"``: where the input is larger than the working size, the
    working size's disparity, resized up, is selected once more at the input's size; its edges
    are then nearer the truth than the resize's.
    The depth outputs read it; F^r, the pose and the flows are the working size's, unchanged. At an
    input no larger than the working size it is ``match+select``."""
    from effiscene.geometry import select as sel
    from effiscene.runtime import GroundTruthBackend, Pipeline
    from effiscene.geometry.camera import disp_to_depth
    from effiscene.runtime.backends import resize_disp, resize_image

    left, right, gt, occluded = layered_stereo()
    be = GroundTruthBackend(np.zeros((H, W, 2), np.float32), gt)
    ws = (H // 2, W // 2)
    base = Pipeline(be, working_size=ws, depth_refine="match+select")
    full = Pipeline(be, working_size=ws, depth_refine="match+select+full")
    d_base, d_full = base.stereo_disparity(left, right), full.stereo_disparity(left, right)
    work = base._depth_stage(left, right, resize_image(left, ws), resize_image(right, ws), ws)[1]
    up = resize_disp(work, (H, W))
    whole = select_disparity(left, right, up, step=sel.SELECT_STEP * 2, passes=sel.SELECT_FULL_PASSES,
                             margin=sel.SELECT_FULL_MARGIN, offered=block_match(left, right, prior_num_disparities(up)))
    # then more passes, no matcher, in the tiles that still mismatch (tile_select scores them by that
    # pass's own costs, which here are the whole disparity's)
    expect = select_in_tiles(left, right, whole, step=sel.SELECT_STEP * 2, passes=sel.SELECT_FULL_TILE_PASSES,
                             cost=sel.SELECT_FULL_TILE_COST, share=sel.SELECT_FULL_TILE_SHARE, match=False)
    np.testing.assert_array_equal(d_full, expect)
    assert not np.array_equal(expect, whole)  # the tiles' pass did something here
    vis = ~occluded
    err_base, err_full = (np.abs(d - gt)[vis] for d in (d_base, d_full))
    assert np.mean(err_full > 0.5) < 0.7 * np.mean(err_base > 0.5)  # much of the resize's blend undone
    assert err_full.mean() < err_base.mean()
    K = np.array([[100.0, 0, 88], [0, 100.0, 40], [0, 0, 1]])
    r_base, r_full = base(left, left, right, K, 0.5), full(left, left, right, K, 0.5)
    np.testing.assert_array_equal(r_full.disp, d_full)
    np.testing.assert_array_equal(r_full.depth, disp_to_depth(d_full, 100.0, 0.5).astype(np.float32))
    for name in ("flow", "flow_optical", "flow_rigid", "T_t1_t"):
        np.testing.assert_array_equal(getattr(r_full, name), getattr(r_base, name))
    same = Pipeline(be, working_size=(H, W), depth_refine="match+select+full")
    np.testing.assert_array_equal(same.stereo_disparity(left, right),
                                  Pipeline(be, working_size=(H, W), depth_refine="match+select").stereo_disparity(left, right))


def test_pipeline_full_in_the_depth_worker_writes_what_stereo_disparity_gives():
    """With two threads the input size's pass runs in the depth worker after the depth stage,
    beside the pose; the disparity written is the one :meth:`Pipeline.stereo_disparity` gives, and
    the flow is the working size's, as without it."""
    from effiscene.runtime import Pipeline
    from effiscene.runtime.classical import ClassicalBackend

    left, right, gt, occluded = layered_stereo()
    K = np.array([[100.0, 0, 88], [0, 100.0, 40], [0, 0, 1]])
    runs = {}
    for mode in ("match+select", "match+select+full"):
        p = Pipeline(ClassicalBackend(threads=2), working_size=(H // 2, W // 2), depth_refine=mode)
        r = p(left, left, right, K, 0.5)
        np.testing.assert_array_equal(r.disp, p.stereo_disparity(left, right))
        runs[mode] = r
    assert np.any(runs["match+select+full"].disp != runs["match+select"].disp)
    np.testing.assert_array_equal(runs["match+select+full"].flow, runs["match+select"].flow)

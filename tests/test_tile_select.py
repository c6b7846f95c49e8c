"""The selection at the input's size in the tiles where the disparity mismatches
(effiscene.geometry.tile_select), the block matcher on a crop, and ``depth_refine="match+select+tiles"``."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.geometry.block_match import BM_BLOCK, block_match, block_match_crop
from effiscene.geometry.select import _gray, _normalised, select_disparity
from effiscene.geometry.tile_select import TILE, mismatched_tiles, select_in_tiles
from effiscene.io.images import gray_u8

from test_block_match import _bar_pair, _shifted
from test_select import layered_stereo


def test_block_match_on_a_crop_sees_what_it_sees_on_the_whole_image():
    left, right = _shifted(9.5, h=120, w=260)
    gl, gr = gray_u8(left), gray_u8(right)
    whole = block_match(left, right, 32)
    crop = (40, 80, 100, 180)  # rows and columns well inside: the range reaches 32 px to the left
    part = block_match_crop(gl, gr, crop, 32)
    assert part.shape == (40, 80) and part.dtype == np.float32
    inner = np.s_[BM_BLOCK:-BM_BLOCK, :]  # the speckle filter reads only the crop's rows
    both = (part[inner] > 0) & (whole[40:80, 100:180][inner] > 0)
    assert both.mean() > 0.8
    np.testing.assert_allclose(part[inner][both], whole[40:80, 100:180][inner][both], atol=0.07)
    assert np.median(part[part > 0]) == pytest.approx(9.5, abs=0.2)
    # at the image's left edge the columns the range does not fit in get no match, as on the whole image
    edge = block_match_crop(gl, gr, (40, 80, 0, 60), 32)
    assert np.all(edge[:, :31] == 0) and np.mean(edge[BM_BLOCK:-BM_BLOCK, 40:-BM_BLOCK] > 0) > 0.8


def test_block_match_crop_checks_its_arguments():
    g = np.zeros((40, 60), np.uint8)
    with pytest.raises(ValueError, match="uint8"):
        block_match_crop(g.astype(np.float32), g, (0, 40, 0, 60), 16)
    with pytest.raises(ValueError, match="multiple of 16"):
        block_match_crop(g, g, (0, 40, 0, 60), 24)
    assert not block_match_crop(g, g, (0, 8, 0, 60), 16).any()  # fewer rows than a block: no match


def test_gray_u8_rounds_float_images_as_the_written_formula():
    rng = np.random.default_rng(0)
    a = rng.random((37, 53, 3), dtype=np.float32) * 1.3 - 0.15  # out of [0, 1] too
    a[0, :50, 0] = (np.arange(50) + 0.5) / 255  # exact ties after the scaling
    ref = np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)
    import cv2

    np.testing.assert_array_equal(gray_u8(a), cv2.cvtColor(ref, cv2.COLOR_RGB2GRAY))
    np.testing.assert_array_equal(gray_u8(a[..., 1]), ref[..., 1])


def _bar_case():
    """The 6-px bar nearer than a far plane, and a prior that has only the plane (a network's cell
    is wider than the bar)."""
    left, right, gt, bar = _bar_pair(6)
    return left, right, gt, bar, np.full(gt.shape, 4.0, np.float32)


def test_the_tiles_that_mismatch_are_the_bars_and_not_the_left_band():
    left, right, gt, bar, prior = _bar_case()
    h, w = gt.shape
    L, R = _normalised(_gray(left, "l")), _normalised(_gray(right, "r"))
    on = mismatched_tiles(L, R, prior)
    assert on.shape == (-(-h // TILE), -(-w // TILE))
    cols = np.flatnonzero(on.any(axis=0))
    bar_cols = set(range(150 // TILE, (150 + 6 - 1) // TILE + 1))
    # the bar's tiles, and at most the tile on each side the right image shows it in
    assert bar_cols <= set(cols) and set(cols) <= {c + k for c in bar_cols for k in (-1, 0, 1)}
    assert on[:, sorted(bar_cols)].all()  # every row of the bar
    assert not mismatched_tiles(L, R, gt)[:, : 140 // TILE].any()  # the right disparity: none far from the bar
    assert not on[:, 0].any()  # the left band: the right image does not see it, nothing to find


def test_select_in_tiles_finds_the_bar_and_leaves_the_rest_as_it_was():
    left, right, gt, bar, prior = _bar_case()
    out = select_in_tiles(left, right, prior, step=4)
    assert out.shape == gt.shape and out.dtype == np.float32
    assert np.mean(np.abs(out - gt)[bar] < 1.0) > 0.6
    L, R = _normalised(_gray(left, "l")), _normalised(_gray(right, "r"))
    on = np.kron(mismatched_tiles(L, R, prior), np.ones((TILE, TILE), bool))[: gt.shape[0], : gt.shape[1]]
    np.testing.assert_array_equal(out[~on], prior[~on])  # outside the mismatched tiles: untouched
    assert np.abs(out - gt)[~bar].mean() < 0.05
    # without the block matcher no candidate has the bar's value: nothing to take
    assert np.mean(np.abs(select_in_tiles(left, right, prior, step=4, match=False) - gt)[bar] < 1.0) == 0.0


def test_every_tile_on_is_the_whole_image_selection():
    """With every tile mismatched and no matcher, the mosaic of crops gives the selection of the whole
    image (its passes and margin) wherever the windows do not reach the image's border."""
    left, right, gt, _ = layered_stereo()
    import cv2

    d = cv2.GaussianBlur(gt, (0, 0), 3.0)
    whole = select_disparity(left, right, d, step=4, passes=2, margin=0.1)
    tiled = select_in_tiles(left, right, d, step=4, passes=2, margin=0.1, cost=-1.0, share=0.0, match=False)
    r = 4 + 4 + 4  # the halo, a step, the halo again: what pass 2 reads through pass 1
    np.testing.assert_array_equal(tiled[r:-r, r:-r], whole[r:-r, r:-r])
    assert np.mean(tiled != d) > 0.05  # and it did change something


def test_select_in_tiles_checks_its_arguments_and_returns_early_where_nothing_mismatches():
    left, right, gt, _ = layered_stereo()
    with pytest.raises(ValueError, match="disp"):
        select_in_tiles(left, right, gt[None], step=4)
    with pytest.raises(ValueError, match="step"):
        select_in_tiles(left, right, gt, step=0)
    with pytest.raises(ValueError, match="margin"):
        select_in_tiles(left, right, gt, step=4, margin=1.0)
    with pytest.raises(ValueError, match="img_r"):
        select_in_tiles(left, right[:, :-1], gt, step=4)
    nan = gt.copy()
    nan[0, 0] = np.nan
    out = select_in_tiles(left, right, nan, step=4, cost=1e9)  # no tile: the input, non-finite read as 0
    assert out[0, 0] == 0 and np.array_equal(out[1:], gt[1:])


def test_pipeline_tiles_finds_the_bar_as_full_does():
    from effiscene.runtime import GroundTruthBackend, Pipeline

    left, right, gt, bar, _ = _bar_case()
    h, w = gt.shape
    be = GroundTruthBackend(np.zeros((h, w, 2), np.float32), np.full((h, w), 4.0, np.float32))
    got = {mode: Pipeline(be, working_size=(h // 2, w // 2), depth_refine=mode).stereo_disparity(left, right)
           for mode in ("match+select", "match+select+tiles")}
    assert np.mean(np.abs(got["match+select"] - gt)[bar] < 1.0) == 0.0
    assert np.mean(np.abs(got["match+select+tiles"] - gt)[bar] < 1.0) > 0.6
    assert np.abs(got["match+select+tiles"] - gt)[~bar].mean() < 0.05


def test_select_then_tiles_is_the_whole_pass_then_the_tiles_that_still_mismatch():
    """Scored by the whole pass's own costs, the tiles are those a fresh scoring of its output finds:
    the result is the two calls in a row."""
    from effiscene.geometry.block_match import prior_num_disparities
    from effiscene.geometry.tile_select import select_then_tiles

    left, right, gt, bar, prior = _bar_case()
    offer = block_match(left, right, prior_num_disparities(prior))
    got = select_then_tiles(left, right, prior, step=4, whole_passes=1, whole_margin=0.1, offered=offer, passes=1,
                            cost=0.4, share=0.0)
    whole = select_disparity(left, right, prior, step=4, passes=1, margin=0.1, offered=offer)
    np.testing.assert_array_equal(got, select_in_tiles(left, right, whole, step=4, passes=1, cost=0.4, share=0.0,
                                                       match=False))
    assert np.mean(np.abs(got - gt)[bar] < 1.0) > 0.6
    with pytest.raises(ValueError, match="margin"):
        select_then_tiles(left, right, prior, step=4, whole_passes=1, whole_margin=1.0)
    with pytest.raises(ValueError, match="step"):
        select_then_tiles(left, right, prior, step=4, whole_passes=0, whole_margin=0.1)

"""Tests of effiscene.vis: colour wheel, scalar colour maps, mask overlay."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.vis import depth_to_color, disp_to_color, flow_to_color, make_colorwheel, mask_overlay, scalar_to_color


def _flow(u, v, h=3, w=5):
    f = np.zeros((h, w, 2), np.float32)
    f[..., 0], f[..., 1] = u, v
    return f


def test_colorwheel_layout():
    wheel = make_colorwheel()
    assert wheel.shape == (55, 3)
    np.testing.assert_array_equal(wheel[0], [255, 0, 0])  # red
    np.testing.assert_array_equal(wheel[15], [255, 255, 0])  # yellow after RY = 15
    np.testing.assert_array_equal(wheel[21], [0, 255, 0])  # green after + YG = 6
    np.testing.assert_array_equal(wheel[25], [0, 255, 255])  # cyan after + GC = 4
    np.testing.assert_array_equal(wheel[36], [0, 0, 255])  # blue after + CB = 11
    np.testing.assert_array_equal(wheel[49], [255, 0, 255])  # magenta after + BM = 13


def test_flow_directions_and_saturation():
    # right → red, left → cyan-ish, zero → white; H != W output shape
    right = flow_to_color(_flow(2.0, 0.0), max_flow=2.0)
    assert right.shape == (3, 5, 3) and right.dtype == np.uint8
    np.testing.assert_array_equal(right[0, 0], [255, 0, 0])
    left = flow_to_color(_flow(-2.0, 0.0), max_flow=2.0)[0, 0]
    assert left[0] < 50 and left[1] > 200 and left[2] > 200
    down = flow_to_color(_flow(0.0, 2.0), max_flow=2.0)[0, 0]
    assert down[0] == 255 and 100 < down[1] < 255 and down[2] == 0  # orange-yellow
    up = flow_to_color(_flow(0.0, -2.0), max_flow=2.0)[0, 0]
    assert up[2] == 255 and up[1] == 0  # blue-violet
    np.testing.assert_array_equal(flow_to_color(_flow(0.0, 0.0))[1, 2], [255, 255, 255])
    # half the radius: halfway between white and red
    np.testing.assert_array_equal(flow_to_color(_flow(1.0, 0.0), max_flow=2.0)[0, 0], [255, 127, 127])
    # beyond max_flow: dimmed to 75 %
    np.testing.assert_array_equal(flow_to_color(_flow(4.0, 0.0), max_flow=2.0)[0, 0], [191, 0, 0])


def test_flow_default_normalisation_and_invalid():
    f = _flow(0.0, 0.0)
    f[0, 0] = (4.0, 0.0)
    f[0, 1] = (2.0, 0.0)
    f[2, 4] = (np.nan, 0.0)
    valid = np.ones((3, 5), bool)
    valid[1, 1] = False
    img = flow_to_color(f, valid=valid)
    np.testing.assert_array_equal(img[0, 0], [255, 0, 0])  # the largest radius is saturated
    np.testing.assert_array_equal(img[0, 1], [255, 127, 127])
    np.testing.assert_array_equal(img[1, 1], [0, 0, 0])  # invalid → black
    np.testing.assert_array_equal(img[2, 4], [0, 0, 0])  # non-finite → black
    with pytest.raises(ValueError, match=r"\(3, 5\)"):
        flow_to_color(np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"\(5, 3\)"):
        flow_to_color(f, valid=np.ones((5, 3), bool))


def test_scalar_colormap_robust_range_and_order():
    x = np.tile(np.linspace(0, 1, 50, dtype=np.float32), (4, 1))
    x[0, 0] = 1e6  # one outlier does not squash the range
    img = scalar_to_color(x)
    lum = img.astype(float).sum(axis=2)
    assert lum[1, 45] > lum[1, 25] > lum[1, 5]
    assert lum[1, 25] > 50  # the middle is not crushed to black by the outlier


def test_depth_and_disp_pictures():
    depth = np.array([[2.0, 5.0, 20.0, 0.0]], np.float32).repeat(3, axis=0)
    img = depth_to_color(depth)
    lum = img.astype(float).sum(axis=2)[0]
    assert lum[0] > lum[1] > lum[2]  # near is brighter
    np.testing.assert_array_equal(img[:, 3], 0)  # invalid depth black
    dimg = disp_to_color(np.array([[10.0, 1.0, -1.0]], np.float32))
    assert dimg[0, 0].sum() > dimg[0, 1].sum() and dimg[0, 2].sum() == 0
    with pytest.raises(ValueError, match=r"\(2, 2, 1\)"):
        depth_to_color(np.ones((2, 2, 1)))


def test_mask_overlay_values():
    img = np.zeros((2, 3, 3), np.float32)
    img[..., 1] = 1.0  # green
    mask = np.array([[1.0, 0.0, 0.5], [0.0, 0.0, 0.0]], np.float32)
    out = mask_overlay(img, mask, color=(255, 0, 0), alpha=0.5)
    np.testing.assert_array_equal(out[0, 0], [128, 128, 0])
    np.testing.assert_array_equal(out[0, 1], [0, 255, 0])
    np.testing.assert_array_equal(out[0, 2], [64, 191, 0])
    u8 = mask_overlay((img * 255).astype(np.uint8), mask > 0.9, color=(255, 0, 0), alpha=0.5)
    np.testing.assert_array_equal(u8[0, 0], [128, 128, 0])
    assert mask_overlay(None, mask).shape == (2, 3, 3)
    with pytest.raises(ValueError, match=r"\(3, 2, 3\)"):
        mask_overlay(np.zeros((3, 2, 3)), mask)

"""PnP from flow + depth on a synthetic street of planes with exact flow."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.geometry import exp_so3, from_rt, pose_error, rigid_flow
from effiscene.geometry.pnp import PnPResult, pnp_from_flow, select_points

H, W = 120, 200  # H != W
K = np.array([[180.0, 0.0, 97.3], [0.0, 165.0, 58.6], [0.0, 0.0, 1.0]])  # fx != fy, cx != cy
T_GT = from_rt(exp_so3(np.deg2rad([0.3, 1.5, -0.2])), [0.1, -0.02, 1.2])


def street_depth() -> np.ndarray:
    """Depth of a street: ground at Y = 1.6 m, walls at X = -4 / +6 m, far wall at Z = 40 m."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    xn, yn = (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]
    cands = [np.full((H, W), 40.0)]
    with np.errstate(divide="ignore", invalid="ignore"):
        cands.append(np.where(yn > 0, 1.6 / yn, np.inf))
        cands.append(np.where(xn < 0, -4.0 / xn, np.inf))
        cands.append(np.where(xn > 0, 6.0 / xn, np.inf))
    return np.min(cands, axis=0).astype(np.float32)


def errors(res: PnPResult):
    rot, tr, rel = pose_error(res.T_t1_t, T_GT)
    return rot, tr, rel


def test_exact_flow_recovers_pose():
    depth = street_depth()
    flow, valid = rigid_flow(depth, T_GT, K)
    assert valid.all()
    res = pnp_from_flow(flow, depth, K, step=3)
    assert res.valid
    rot, tr, _ = errors(res)
    assert rot < 0.01 and tr < 1e-3, (rot, tr)
    assert res.n_points > 1000 and res.inliers >= 0.99 * res.n_points


def test_outliers_30_percent():
    rng = np.random.default_rng(0)
    depth = street_depth()
    flow, _ = rigid_flow(depth, T_GT, K)
    bad = rng.random((H, W)) < 0.3
    flow[bad] = rng.uniform(-30, 30, (int(bad.sum()), 2)).astype(np.float32)
    res = pnp_from_flow(flow, depth, K, step=2, reproj_px=1.0, iterations=100)
    assert res.valid
    rot, _, rel = errors(res)
    assert rot < 0.1 and rel < 0.02, (rot, rel)
    frac = res.inliers / res.n_points
    assert 0.6 < frac < 0.8, frac  # the 70 % good vectors (plus a few lucky outliers)


def test_mask_excludes_moving_object():
    depth = street_depth()
    flow, _ = rigid_flow(depth, T_GT, K)
    # A "car" covering 40 % of the image moves independently: +7 px to the right.
    flow[30:100, 40:160, 0] += 7.0
    static = np.ones((H, W), bool)
    static[30:100, 40:160] = False
    res = pnp_from_flow(flow, depth, K, mask=static, step=2)
    assert res.valid
    rot, tr, _ = errors(res)
    assert rot < 0.01 and tr < 1e-3, (rot, tr)


def test_too_few_points_is_identity_invalid():
    depth = np.zeros((H, W), np.float32)
    depth[10:13, 10:13] = 5.0  # at most 9 points < min_inliers
    flow = np.zeros((H, W, 2), np.float32)
    res = pnp_from_flow(flow, depth, K, step=1)
    assert not res.valid
    np.testing.assert_array_equal(res.T_t1_t, np.eye(4))
    assert res.n_points == 9
    # Everything masked out, or all depth beyond max_depth: same.
    d = street_depth()
    res = pnp_from_flow(flow, d, K, mask=np.zeros((H, W), bool))
    assert not res.valid and res.n_points == 0
    res = pnp_from_flow(flow, d, K, max_depth=1.0)
    assert not res.valid and np.array_equal(res.T_t1_t, np.eye(4))


def test_garbage_never_raises():
    rng = np.random.default_rng(1)
    depth = street_depth()
    flow = rng.uniform(-50, 50, (H, W, 2)).astype(np.float32)
    flow[0, :5] = np.nan
    res = pnp_from_flow(flow, depth, K, reproj_px=0.5, min_inliers=200)
    assert isinstance(res, PnPResult) and not res.valid
    np.testing.assert_array_equal(res.T_t1_t, np.eye(4))
    # Degenerate: every point at the same 3-D location.
    res = pnp_from_flow(np.zeros((H, W, 2), np.float32), np.ones((H, W), np.float32), K, step=50)
    assert isinstance(res, PnPResult)


def test_deterministic_for_seed():
    rng = np.random.default_rng(2)
    depth = street_depth()
    flow, _ = rigid_flow(depth, T_GT, K)
    bad = rng.random((H, W)) < 0.3
    flow[bad] += rng.normal(0, 10, (int(bad.sum()), 2)).astype(np.float32)
    a = pnp_from_flow(flow, depth, K, seed=5)
    b = pnp_from_flow(flow, depth, K, seed=5)
    np.testing.assert_array_equal(a.T_t1_t, b.T_t1_t)
    assert a.inliers == b.inliers


def test_select_points_values_and_cap():
    depth = street_depth()
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 1.5
    flow[..., 1] = -0.25
    obj, img = select_points(flow, depth, K, step=4, max_points=500)
    assert 0 < len(obj) <= 500 and obj.shape[1] == 3 and img.shape == (len(obj), 2)
    # Each 3-D point projects back (with K, camera t) to its pixel = img − flow.
    proj = obj @ K.T
    pix = proj[:, :2] / proj[:, 2:3]
    np.testing.assert_allclose(pix, img - [1.5, -0.25], atol=1e-9)
    np.testing.assert_allclose(pix, np.round(pix), atol=1e-9)  # integer pixel centres
    obj2, _ = select_points(flow, depth, K, step=4, max_points=10**6)
    assert len(obj2) == len(range(2, H, 4)) * len(range(2, W, 4))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(120, 200, 3\)"):
        pnp_from_flow(np.zeros((H, W, 3)), np.ones((H, W)), K)
    with pytest.raises(ValueError, match=r"\(200, 120\)"):
        pnp_from_flow(np.zeros((H, W, 2)), np.ones((W, H)), K)
    with pytest.raises(ValueError, match=r"\(10, 10\)"):
        pnp_from_flow(np.zeros((H, W, 2)), np.ones((H, W)), K, mask=np.ones((10, 10), bool))


def test_pnp_on_synthetic_ground_truth():
    render = pytest.importorskip("effiscene.synth.render")
    for idx in range(3):
        p = render.render_pair(idx, 0, size=(96, 320))
        static = (p.obj_map == 0) & p.valid_occ
        res = pnp_from_flow(p.flow, p.depth_t, p.K, mask=static, step=2)
        assert res.valid
        rot, tr, _ = pose_error(res.T_t1_t, p.T_t1_t)
        assert rot < 0.01 and tr < 1e-3, (idx, rot, tr)


def test_a_moving_layer_holding_most_points_loses_to_the_pose_that_explains_most_of_the_image():
    """A near layer (8 m) moving on its own covers the right 40 % of the frame; the static scene is a
    near strip (10 m, 25 % of the frame) and a far wall at 150 m (beyond PnP's ``max_depth``, so
    none of PnP's points). RANSAC alone takes the layer's motion (it holds most points); the rival
    pose on its outliers is the camera's, and its rigid flow explains the far wall too, so it is kept."""
    from effiscene.geometry.pnp import explained_share

    depth = np.full((H, W), 150.0, np.float32)
    depth[:, : int(0.25 * W)] = 10.0
    layer = np.zeros((H, W), bool)
    layer[:, int(0.6 * W):] = True
    depth[layer] = 8.0
    T_obj = from_rt(exp_so3(np.deg2rad([0.0, -2.0, 0.5])), [-0.6, 0.05, 0.4])
    f_cam, _ = rigid_flow(depth, T_GT, K)
    f_obj, _ = rigid_flow(depth, T_obj, K)
    flow = np.where(layer[..., None], f_obj, f_cam).astype(np.float32)
    plain = pnp_from_flow(flow, depth, K, step=3, rival=False)
    assert plain.valid and pose_error(plain.T_t1_t, T_obj)[0] < 0.05  # the layer's motion
    res = pnp_from_flow(flow, depth, K, step=3)
    assert res.valid
    rot, tr, _ = errors(res)
    assert rot < 0.01 and tr < 1e-3, (rot, tr)
    assert explained_share(flow, depth, K, T_GT) > 0.55 > 0.45 > explained_share(flow, depth, K, T_obj)
    # a scene the first pose explains (exact static flow) never swaps
    f_static, _ = rigid_flow(street_depth(), T_GT, K)
    assert np.allclose(pnp_from_flow(f_static, street_depth(), K, step=3).T_t1_t,
                       pnp_from_flow(f_static, street_depth(), K, step=3, rival=False).T_t1_t)


def test_explained_share_counts_pixels_with_depth_only():
    from effiscene.geometry.pnp import explained_share

    depth = street_depth()
    flow, _ = rigid_flow(depth, T_GT, K)
    assert explained_share(flow, depth, K, T_GT) == pytest.approx(1.0)
    assert explained_share(flow, depth, K, np.eye(4)) < 0.2
    d = depth.copy()
    d[:, : W // 2] = 0.0  # no depth on the left half: not counted either way
    assert explained_share(flow, d, K, T_GT) == pytest.approx(1.0)
    assert explained_share(flow, np.zeros_like(depth), K, T_GT) == 0.0

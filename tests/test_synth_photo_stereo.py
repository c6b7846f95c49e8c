"""The ``slanted`` scene family (effiscene.synth.photo_stereo): still stereo pairs of the training
photographs, their disparity exact, written in the KITTI layout like the other families."""

from __future__ import annotations

import numpy as np
import pytest

from effiscene.data import photos as P
from effiscene.geometry.flow import warp_backward

fetched = pytest.mark.skipif(not P.is_fetched(), reason="opencv-doc not fetched (run `effiscene photos fetch`)")

HW = (96, 320)


@fetched
def test_scene_is_seeded_still_and_its_disparity_explains_the_right_view():
    from effiscene.synth.photo_stereo import render_photo_stereo

    p, again, other = (render_photo_stereo(i, s, HW) for i, s in ((3, 5), (3, 5), (4, 5)))
    assert np.array_equal(p.right_t, again.right_t) and np.array_equal(p.disp, again.disp)
    assert not np.array_equal(p.right_t, other.right_t)
    assert np.array_equal(p.left_t, p.left_t1) and np.array_equal(p.right_t, p.right_t1)
    assert not p.flow.any() and np.array_equal(p.T_t1_t, np.eye(4)) and p.n_moving == 0 and not p.obj_map.any()
    for img in (p.left_t, p.right_t):  # what an 8-bit PNG holds
        np.testing.assert_allclose(img * 255, np.round(img * 255), atol=1e-4)
    assert (p.disp >= 1.0 - 1e-4).all() and (p.valid_disp_noc <= p.valid_disp_occ).all()
    np.testing.assert_allclose(p.depth_t, p.K[0, 0] * p.baseline / p.disp, rtol=1e-5)
    # the right image sampled at x − d is the left one (up to the second camera's gain and noise),
    # and sampled at x it is not
    noc = p.valid_disp_noc
    hit, _ = warp_backward(p.right_t, np.stack([-p.disp, np.zeros_like(p.disp)], -1))
    still, _ = warp_backward(p.right_t, np.zeros_like(p.flow))
    corr = lambda a: float(np.corrcoef(a.mean(-1)[noc], p.left_t.mean(-1)[noc])[0, 1])  # noqa: E731
    assert corr(hit) > 0.95 and corr(still) < corr(hit) - 0.1


@fetched
def test_write_kitti2015_writes_the_family_and_reads_back(tmp_path):
    from effiscene.io import read_disp_png, read_image
    from effiscene.synth.photo_stereo import render_photo_stereo
    from effiscene.synth.writer import write_kitti2015

    summary = write_kitti2015(tmp_path, 2, seed=7, size=HW, family="slanted")
    assert summary["family"] == "slanted" and summary["moving_objects"] == 0
    p = render_photo_stereo(1, 7, HW)
    base = tmp_path / "training"
    np.testing.assert_allclose(read_image(base / "image_3" / "000001_10.png"), p.right_t, atol=1e-6)
    d, valid = read_disp_png(base / "disp_noc_0" / "000001_10.png")
    assert np.array_equal(valid, p.valid_disp_noc)
    np.testing.assert_allclose(d[valid], p.disp[valid], atol=1 / 256 + 1e-6)  # KITTI's 1/256 px steps


def test_synth_without_the_photographs_fails_in_one_line_and_writes_nothing(tmp_path):
    """With two workers too: the photographs are looked for before any worker starts."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, EFFISCENE_DATA=str(tmp_path / "empty"))
    out = tmp_path / "scenes"
    code = "import sys; from effiscene.cli.main import app; sys.argv[0] = 'effiscene'; app()"
    r = subprocess.run([sys.executable, "-c", code, "synth", str(out), "-n", "2", "--size", "64x208", "--family",
                        "slanted", "--workers", "2"], env=env, capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "opencv-doc photographs are not installed" in lines[0]
    assert not out.exists()

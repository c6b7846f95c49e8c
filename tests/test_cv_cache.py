"""OpenCV refinement objects kept per thread (effiscene.geometry.cv_cache)."""

from __future__ import annotations

import threading

import cv2
import numpy as np

from effiscene.geometry import cv_cache
from effiscene.geometry.cv_cache import CACHE_SIZE, cached
from effiscene.geometry.inverse_search import DIS_SEARCHES, _make_dis, _search
from effiscene.geometry.variational import VR_ALPHA, VR_DELTA, VR_GAMMA, _refine_once


def test_one_object_per_key_and_thread_the_oldest_dropped_first():
    made = []

    def make(tag):
        def f():
            made.append(tag)
            return object()
        return f

    a = cached(("test", 1), make(1))
    assert cached(("test", 1), make(1)) is a and made == [1]
    other = []
    t = threading.Thread(target=lambda: other.append(cached(("test", 1), make("thread"))))
    t.start()
    t.join()
    assert other[0] is not a and made == [1, "thread"]  # another thread makes its own
    for k in range(CACHE_SIZE):  # fill up: key 1 is the oldest once 2.. are added after a use of it
        cached(("test", 2 + k), make(2 + k))
    assert len(cv_cache._local.store) == CACHE_SIZE
    assert cached(("test", 1), make("again")) is not a and made[-1] == "again"  # dropped, made anew


def test_kept_objects_give_the_bytes_of_fresh_ones_across_sizes_and_configurations():
    """The search and the variational refinement, called in turn at three sizes and both searches,
    give what an object made for the call gives: nothing of one call leaks into the next."""
    rng = np.random.default_rng(4)
    for _ in range(2):
        for hw in ((96, 240), (48, 120), (80, 200)):
            a = cv2.GaussianBlur((rng.random(hw) * 255).astype(np.uint8), (0, 0), 1.2)
            b = np.roll(a, (1, 3), axis=(0, 1))
            f = rng.normal(0.0, 2.0, hw + (2,)).astype(np.float32)
            for search in DIS_SEARCHES.values():
                fresh = _make_dis(search).calc(a, b, f.copy())
                np.testing.assert_array_equal(_search(a, b, f, search), fresh)
            vr = cv2.VariationalRefinement_create()
            vr.setFixedPointIterations(5)
            vr.setSorIterations(5)
            vr.setAlpha(VR_ALPHA)
            vr.setDelta(VR_DELTA)
            vr.setGamma(VR_GAMMA)
            np.testing.assert_array_equal(_refine_once(a, b, f, 5, 5), vr.calc(a, b, f.copy()))

"""OpenCV's block matcher as a source of disparity candidates for DepthCNN's selection.

DepthCNN matches on features at 1/4 of its working size whose receptive field spans tens of
pixels, so near a depth edge it lends a surface's disparity to the pixels around it, and it
rounds off structure smaller than a few of its cells. ``cv2.StereoBM`` matches 9×9 windows of
grey values at the full working size: where a window is textured and its best match unique, its
answer is a real match at a finer scale than the network's; elsewhere it gives none.
:func:`block_match` returns those answers (0 where there is none), and
:func:`effiscene.geometry.select.select_disparity` offers them as one more candidate in its first
pass (``Pipeline(depth_refine="match+select")``, the networks' default): a pixel takes the
block matcher's value only where the right image agrees with it better than with every
network candidate, so the network still decides where the block matcher is silent or wrong.

The disparity range, the left-right check (1 px), the uniqueness ratio (10 %) and the speckle
range are those of the OpenCV peer's SGBM (``effiscene.runtime.classical``, which takes its range
from :func:`num_disparities` too); the block size, the texture threshold and the speckle window
are this matcher's own. At the input's size (``"match+select+full"``) the range is bounded by the
network's disparity instead (:func:`prior_num_disparities`). The block size was picked on the
tuning splits (models/README.md, "Block-matcher candidates in the selection"). Costs about 3 ms at
128×416 on two threads.
"""

from __future__ import annotations

import numpy as np

from effiscene.geometry.cv_cache import cached

__all__ = ["num_disparities", "prior_num_disparities", "block_match", "block_match_crop", "BM_BLOCK", "BM_RANGE", "BM_UNIQUENESS",
           "BM_TEXTURE", "BM_SPECKLE_WINDOW", "BM_SPECKLE_RANGE", "BM_LR_MAX_DIFF", "BM_PRIOR_PAD"]

#: Side (px) of the block matcher's windows.
BM_BLOCK = 9
#: Its disparity range as a fraction of the image width (:func:`num_disparities`): KITTI's nearest
#: cars reach about 0.19 of the width, the OpenCV peer's SGBM searches 0.15.
BM_RANGE = 0.15
#: A match is kept only when it beats every other disparity's cost by this many percent.
BM_UNIQUENESS = 10
#: Windows whose sum of absolute x-derivatives (of the matcher's prefiltered image) is below this
#: give no match: too little texture to match.
BM_TEXTURE = 10
#: Speckle filter: connected regions of fewer pixels than this, whose disparities differ by at
#: most the range below from their neighbours', are removed.
BM_SPECKLE_WINDOW = 50
BM_SPECKLE_RANGE = 2
#: Left-right check: the largest disagreement (px) between the two views' matches that is kept.
BM_LR_MAX_DIFF = 1
#: Pixels searched beyond a prior disparity's largest value (:func:`prior_num_disparities`).
BM_PRIOR_PAD = 16


def num_disparities(width: int, fraction: float = BM_RANGE) -> int:
    """Disparity range of OpenCV's matchers for an image ``width`` pixels wide: the multiple of 16
    nearest to ``fraction`` of it, within 16..256."""
    n = int(round(width * fraction / 16.0)) * 16
    return int(min(256, max(16, n)))


def _matcher(nd: int):
    import cv2

    bm = cv2.StereoBM_create(nd, BM_BLOCK)
    bm.setUniquenessRatio(BM_UNIQUENESS)
    bm.setTextureThreshold(BM_TEXTURE)
    bm.setSpeckleWindowSize(BM_SPECKLE_WINDOW)
    bm.setSpeckleRange(BM_SPECKLE_RANGE)
    bm.setDisp12MaxDiff(BM_LR_MAX_DIFF)
    return bm


def prior_num_disparities(prior: np.ndarray) -> int:
    """Disparity range of the block matcher bounded by a ``prior`` disparity of the same pair: the
    multiple of 16 that covers its largest finite value plus :data:`BM_PRIOR_PAD`, within 16..256.
    A candidate beyond that could only win the selection where the prior is wrong by more than the
    pad; searching less also leaves fewer rivals for the uniqueness test, so more matches are kept."""
    p = np.asarray(prior, dtype=np.float32)
    top = float(p[np.isfinite(p)].max()) if np.isfinite(p).any() else 0.0
    return int(min(256, max(16, int(np.ceil((max(top, 0.0) + BM_PRIOR_PAD) / 16.0)) * 16)))


def block_match(img_l: np.ndarray, img_r: np.ndarray, num_disp: int | None = None) -> np.ndarray:
    """``cv2.StereoBM``'s disparity of the left image of a rectified pair (module docstring).

    Args:
        img_l, img_r: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey, one size.
        num_disp: the range searched, a multiple of 16 (None: :func:`num_disparities` of the width;
            :func:`prior_num_disparities` bounds it by a disparity already known).

    Returns:
        ``(H, W)`` float32 disparity in pixels (``x_right = x_left − d``), 0 where the matcher
        found no reliable match (among them the left band the range does not fit in, and the
        whole image where a side is not longer than a block: the matcher takes none such).

    Raises:
        ValueError: images of different sizes.
    """
    from effiscene.io.images import gray_u8

    gl, gr = gray_u8(img_l), gray_u8(img_r)
    if gl.shape != gr.shape:
        raise ValueError(f"img_l is {gl.shape[1]}x{gl.shape[0]} but img_r is {gr.shape[1]}x{gr.shape[0]} (WxH)")
    H, W = gl.shape
    nd = _checked_range(num_disparities(W) if num_disp is None else num_disp)
    if min(H, W) <= BM_BLOCK:  # cv2.StereoBM rejects a window as large as a side
        return np.zeros((H, W), np.float32)
    # the object is kept per thread (its buffers are the frame's size)
    return _disparity(("stereo_bm", H, W), gl, gr, nd)


def _checked_range(num_disp: int) -> int:
    """``num_disp`` as an int, if it is a positive multiple of 16 (the matcher takes no other)."""
    nd = int(num_disp)
    if nd < 16 or nd % 16:
        raise ValueError(f"num_disp must be a positive multiple of 16, got {num_disp}")
    return nd


def _disparity(key: tuple, gl: np.ndarray, gr: np.ndarray, nd: int) -> np.ndarray:
    """The matcher kept for ``key`` (:func:`~effiscene.geometry.cv_cache.cached`) run on uint8 grey
    ``gl``, ``gr`` with the range ``nd`` set for this call: float32 px, 0 where there is no match."""
    bm = cached(key, lambda: _matcher(nd))
    bm.setNumDisparities(nd)
    d = bm.compute(gl, gr).astype(np.float32) * np.float32(1 / 16.0)
    d[d <= 0] = 0.0  # no match is −1 (scaled), and a match at 0 is no depth
    return d


def block_match_crop(gray_l: np.ndarray, gray_r: np.ndarray, crop: tuple[int, int, int, int], num_disp: int) -> np.ndarray:
    """:func:`block_match`'s disparity inside ``crop = (y0, y1, x0, x1)`` of a pair of ``(H, W)``
    uint8 grey images (:func:`effiscene.io.images.gray_u8`): the matcher runs on those rows and on
    the columns from ``num_disp`` left of ``x0`` (those its range reaches) to ``x1``, so inside the
    crop it sees what it sees on the whole image, but for its speckle filter and uniqueness test,
    which read only the rows given. Columns its range does not fit in (within ``num_disp`` of the
    image's left edge) get no match, as there. Its cost is about that of the crop's own pixels: the
    matcher leaves its left band of ``num_disp`` columns nearly free (models/README.md, "The input
    size's selection in the tiles that mismatch").

    Returns:
        ``(y1 − y0, x1 − x0)`` float32, 0 where there is no match.

    Raises:
        ValueError: images that are not uint8 grey of one size, or a range that is not a positive
            multiple of 16.
    """
    if gray_l.dtype != np.uint8 or gray_l.ndim != 2 or gray_l.shape != gray_r.shape or gray_r.dtype != np.uint8:
        raise ValueError(f"gray_l and gray_r must be uint8 (H, W) of one size, got {gray_l.shape}, {gray_r.shape}")
    nd = _checked_range(num_disp)
    y0, y1, x0, x1 = (int(v) for v in crop)
    bx0 = max(0, x0 - nd)
    gl = np.ascontiguousarray(gray_l[y0:y1, bx0:x1])
    gr = np.ascontiguousarray(gray_r[y0:y1, bx0:x1])
    if min(gl.shape) <= BM_BLOCK or gl.shape[1] <= nd:  # no column the range fits in, or too small
        return np.zeros((y1 - y0, x1 - x0), np.float32)
    # one object for every crop of a thread (the crops differ in size: its buffers follow them)
    return _disparity(("stereo_bm_crop",), gl, gr, nd)[:, x0 - bx0:]

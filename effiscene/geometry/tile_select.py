"""The selection at the input's size, only in the tiles where the disparity matches badly.

The pipeline computes the disparity at its working size and resizes it up to the input's: every
depth edge is blended again over the ratio of the sizes, and structure thinner than a cell of
DepthCNN's output (a bar, a spoke, a cable) is not there at all. Running the selection of
:mod:`effiscene.geometry.select` once more at the input's size, with OpenCV's block matcher's
disparity there offered (:mod:`effiscene.geometry.block_match`), mends both, but over the whole
frame it costs about as much as the rest of the depth stage (``depth_refine="match+select+full"``).
Most of the frame does not need it: where the resized disparity already explains the right image,
a better match can only be noise.

:func:`select_in_tiles` first scores the resized disparity as the selection scores a candidate (the
least :data:`~effiscene.geometry.select.SELECT_WINDOW`-px box of absolute differences of the
locally normalised grey images, as a mean over the box): a pixel matches badly where that is above
:data:`TILE_COST`, unless the right image does not see it (the left band, ``x − d < 0``, mismatches
everywhere and has nothing to find). A :data:`TILE` × :data:`TILE` tile is *mismatched* where more
than :data:`TILE_SHARE` of its pixels match badly. Only those tiles are refined:

- the block matcher runs on each run of mismatched tiles in a tile row, with the rows its window
  reaches and the columns to the left its range reaches. Its range is the one the whole disparity
  needs (:func:`~effiscene.geometry.block_match.prior_num_disparities`): bounded by a crop's own
  disparity it misses the bars nearer than all of it;
- then :data:`TILE_PASSES` passes of the selection, the matcher's answers offered in the first, a
  candidate taken only where it is cheaper by :data:`TILE_MARGIN`, each pass reading its candidates
  from the whole disparity as the previous pass left it.

Outside the mismatched tiles the disparity is the resized one, unchanged. The constants were picked
on the tuning splits (models/README.md, "The input size's selection in the tiles that mismatch"). It
is an option (``Pipeline(depth_refine="match+select+tiles")``), not the default: it costs the bench
case more than the default's time allows.

:func:`select_then_tiles` is ``"match+select+full"``'s: the selection over the whole image at the
input's size, then more passes in the tiles that still mismatch, scored by that pass's own costs
(so the scoring, most of :func:`select_in_tiles`' fixed cost, comes free).
"""

from __future__ import annotations

import numpy as np

__all__ = ["TILE", "TILE_COST", "TILE_SHARE", "TILE_PASSES", "TILE_MARGIN", "mismatched_tiles", "select_in_tiles",
           "select_then_tiles"]

#: Side (px, of the input) of the tiles that are refined or left as they are.
TILE = 32
#: A pixel matches badly where its least box's mean absolute difference of the normalised images
#: (unit: the local standard deviation) is above this.
TILE_COST = 0.3
#: A tile is refined where more than this share of its pixels match badly.
TILE_SHARE = 0.01
#: Passes of the selection in the mismatched tiles, and the margin a candidate must beat the held
#: value's cost by (``select_disparity(margin=)``).
TILE_PASSES = 2
TILE_MARGIN = 0.1
# Picked together on the real slanted tuning stereo pairs, on SGBM's pixels (default 3.704 px, SGBM
# 3.258): 3.266 with 16 % of the tiles refined on the tuning street frames; a third pass 3.246 (within
# 1 %, so the cheaper), cost 0.4 3.319 on 7 %, 0.25 3.269 on 23 % (models/README.md).


def _halo() -> int:
    """Pixels around a crop that its windows read: the selection's box and its min filter, and the
    block matcher's window (each half a side)."""
    from effiscene.geometry.block_match import BM_BLOCK
    from effiscene.geometry.select import SELECT_WINDOW

    return max(2 * (SELECT_WINDOW // 2), BM_BLOCK // 2)


def mismatched_tiles(L: np.ndarray, R: np.ndarray, disp: np.ndarray, *, tile: int = TILE,
                     cost: float = TILE_COST, share: float = TILE_SHARE) -> np.ndarray:
    """``(ceil(H / tile), ceil(W / tile))`` bool: the tiles where more than ``share`` of the
    pixels match badly under ``disp`` (module docstring); ``L``, ``R`` the locally normalised grey
    images (:func:`effiscene.geometry.select._normalised`), all three of one size."""
    from effiscene.geometry.select import SELECT_WINDOW, _match_cost

    H, W = disp.shape
    box = (SELECT_WINDOW, SELECT_WINDOW)
    c = _match_cost(L, R, disp, box, np.empty((H, W), np.float32), tuple(np.empty((H, W), np.float32) for _ in range(3)))
    return _tiles_of(c, disp, tile, cost, share)


def _tiles_of(c: np.ndarray, disp: np.ndarray, tile: int, cost: float, share: float) -> np.ndarray:
    """:func:`mismatched_tiles` from each pixel's cost ``c`` under ``disp``."""
    import cv2

    from effiscene.geometry.select import _grid

    H, W = disp.shape
    bad, seen = np.empty((H, W), np.uint8), np.empty((H, W), np.uint8)
    cv2.compare(c, float(cost), cv2.CMP_GT, dst=bad)  # the box filter averages: c is a mean
    # a pixel the right image does not see (x − d left of its first column) has no match to find
    cv2.compare(cv2.subtract(_grid(H, W)[0], disp), 0.0, cv2.CMP_GE, dst=seen)
    cv2.bitwise_and(bad, seen, dst=bad)
    gh, gw = -(-H // tile), -(-W // tile)
    pad = np.zeros((gh * tile, gw * tile), np.float32)  # a partial tile's missing pixels count as good
    np.divide(bad, np.float32(255.0), out=pad[:H, :W], casting="unsafe")
    # the mean of each tile: an area resize by a whole factor averages exactly its tile's pixels
    return cv2.resize(pad, (gw, gh), interpolation=cv2.INTER_AREA) > share


def select_in_tiles(img_l: np.ndarray, img_r: np.ndarray, disp: np.ndarray, *, step: int,
                    passes: int = TILE_PASSES, margin: float = TILE_MARGIN, tile: int = TILE,
                    cost: float = TILE_COST, share: float = TILE_SHARE, match: bool = True) -> np.ndarray:
    """``disp`` refined by the selection in its mismatched tiles (module docstring).

    The mismatched tiles' crops are laid side by side in one mosaic, each with the :func:`_halo` its
    windows read, so that every candidate is scored over all of them in a few OpenCV calls (a call
    per crop cost 4.7× as much a pixel, models/README.md); the mosaic's pixels sample the right image and
    the candidates where they came from.

    Args:
        img_l, img_r: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey, rectified.
        disp: ``(H, W)`` disparity of the left image at their size (the working size's, resized).
        step: the selection's candidate distance (px of this size).
        passes, margin, tile, cost, share: as the module's constants.
        match: offer the block matcher's disparity in the first pass.

    Returns:
        a new ``(H, W)`` float32 disparity, equal to ``disp`` outside the mismatched tiles.

    Raises:
        ValueError: shapes that do not agree, or a step, pass count or tile out of range.
    """
    L, R, d = _inputs(img_l, img_r, disp, (step, passes, tile), (margin,))
    on = mismatched_tiles(L, R, d, tile=tile, cost=cost, share=share)
    return _refine(img_l, img_r, L, R, d, on, step=step, passes=passes, margin=margin, tile=tile, match=match)


def select_then_tiles(img_l: np.ndarray, img_r: np.ndarray, disp: np.ndarray, *, step: int, whole_passes: int,
                      whole_margin: float, offered: np.ndarray | None = None, passes: int = TILE_PASSES,
                      margin: float = TILE_MARGIN, tile: int = TILE, cost: float = TILE_COST,
                      share: float = TILE_SHARE) -> np.ndarray:
    """The selection over the whole image (``whole_passes`` passes at ``whole_margin``, ``offered`` a
    candidate of the first), then ``passes`` more, without a matcher, in the tiles that still
    mismatch. The tiles are scored by the whole image's last pass's own costs and images, so
    scoring them costs nothing more.

    Args and Raises as :func:`select_in_tiles` and
    :func:`effiscene.geometry.select.select_disparity`."""
    from effiscene.geometry.select import SELECT_WINDOW, _select_normalised

    L, R, d = _inputs(img_l, img_r, disp, (step, whole_passes, passes, tile), (whole_margin, margin))
    d, c = _select_normalised(L, R, d, step=step, window=SELECT_WINDOW, passes=whole_passes, offered=offered,
                              margin=whole_margin)
    on = _tiles_of(c, d, tile, cost, share)
    return _refine(img_l, img_r, L, R, d, on, step=step, passes=passes, margin=margin, tile=tile, match=False)


def _inputs(img_l: np.ndarray, img_r: np.ndarray, disp: np.ndarray, counts: tuple, margins: tuple
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arguments checked (``counts``: the step, passes and tile, each ≥ 1; ``margins`` in [0, 1)):
    the normalised grey images and the disparity, non-finite values read as 0."""
    from effiscene.geometry.select import _gray, _normalised

    d = np.asarray(disp, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disp must have shape (H, W), got {d.shape}")
    if min(int(n) for n in counts) < 1:
        raise ValueError(f"step, passes and tile must be >= 1, got {', '.join(map(str, counts))}")
    if not all(0.0 <= float(m) < 1.0 for m in margins):
        raise ValueError(f"margin must be in [0, 1), got {', '.join(map(str, margins))}")
    H, W = d.shape
    L, R = _normalised(_gray(img_l, "img_l", (H, W))), _normalised(_gray(img_r, "img_r", (H, W)))
    return L, R, np.where(np.isfinite(d), d, np.float32(0)).astype(np.float32)


def _refine(img_l: np.ndarray, img_r: np.ndarray, L: np.ndarray, R: np.ndarray, d: np.ndarray, on: np.ndarray, *,
            step: int, passes: int, margin: float, tile: int, match: bool) -> np.ndarray:
    """The passes of the selection in the tiles ``on`` of the disparity ``d`` (finite), the
    normalised images ``L``, ``R`` given: :func:`select_in_tiles` after its scoring."""
    import cv2

    from effiscene.geometry.select import SELECT_WINDOW, _OFFSETS, _cheapest

    if not on.any():
        return d
    H, W = d.shape
    halo = _halo()
    runs = _runs(on, tile, H, W)
    gx, gy, spans = _mosaic(runs, tile, halo, H, W)
    Lm = cv2.remap(L, gx, gy, cv2.INTER_NEAREST)
    extra = _block_matches(img_l, img_r, d, runs, halo) if match else None
    s, box = int(step), (SELECT_WINDOW, SELECT_WINDOW)

    def near(src: np.ndarray, oy: int, ox: int) -> np.ndarray:
        """``src`` at each mosaic pixel's place moved by ``(oy, ox)`` steps (the image's border replicated)."""
        return cv2.remap(src, gx + np.float32(ox * s) if ox else gx, gy + np.float32(oy * s) if oy else gy,
                         cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)

    cur = d.copy()
    for i in range(int(passes)):
        cands = [near(cur, oy, ox) for oy, ox in _OFFSETS]
        if i == 0 and extra is not None:
            cands.append(near(extra, 0, 0))
        best = _cheapest(Lm, R, cands, box, float(margin), grid=(gx, gy))[0]
        for (y0, y1, x0, x1), m0 in zip(runs, spans):  # each run's own pixels back, its halo left
            cur[y0:y1, x0:x1] = best[halo:halo + y1 - y0, m0 + halo:m0 + halo + x1 - x0]
    return cur


def _runs(on: np.ndarray, tile: int, H: int, W: int) -> list[tuple[int, int, int, int]]:
    """``(y0, y1, x0, x1)`` of each run of mismatched tiles in a tile row (within the image)."""
    out = []
    for r, row in enumerate(on):
        j = 0
        while j < row.size:
            if not row[j]:
                j += 1
                continue
            k = j
            while k + 1 < row.size and row[k + 1]:
                k += 1
            out.append((r * tile, min(H, (r + 1) * tile), j * tile, min(W, (k + 1) * tile)))
            j = k + 1
    return out


def _mosaic(runs, tile: int, halo: int, H: int, W: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The mosaic of ``runs``, side by side, each ``halo`` px wider on every side and ``tile + 2 halo``
    rows high: float32 maps ``(gx, gy)`` of where each of its pixels lies in the image (clamped to
    it, as a replicated border), and each run's first mosaic column."""
    hm = tile + 2 * halo
    xs, spans, m = [], [], 0
    for (_, _, x0, x1) in runs:
        spans.append(m)
        xs.append(np.arange(x0 - halo, x1 + halo))
        m += x1 - x0 + 2 * halo
    gx = np.broadcast_to(np.clip(np.concatenate(xs), 0, W - 1).astype(np.float32), (hm, m))
    ys = np.concatenate([np.broadcast_to(np.arange(y0 - halo, y0 - halo + hm)[:, None], (hm, x1 - x0 + 2 * halo))
                         for (y0, _, x0, x1) in runs], axis=1)
    gy = np.clip(ys, 0, H - 1).astype(np.float32)
    return np.ascontiguousarray(gx), gy, spans


def _block_matches(img_l: np.ndarray, img_r: np.ndarray, d: np.ndarray, runs, halo: int) -> np.ndarray:
    """The block matcher's candidate over the image: its disparity where it found a match in a run's
    crop (the run and its halo), the held ``d`` elsewhere. Its range is the one the whole disparity
    needs (:func:`~effiscene.geometry.block_match.prior_num_disparities`): bounded by a crop's own,
    the bars nearer than all of the crop's disparity were lost (models/README.md)."""
    from effiscene.geometry.block_match import block_match_crop, prior_num_disparities
    from effiscene.io.images import gray_u8

    H, W = d.shape
    gl, gr = gray_u8(img_l), gray_u8(img_r)
    nd = prior_num_disparities(d)
    out = d.copy()
    for (y0, y1, x0, x1) in runs:
        cy0, cy1, cx0, cx1 = max(0, y0 - halo), min(H, y1 + halo), max(0, x0 - halo), min(W, x1 + halo)
        bm = block_match_crop(gl, gr, (cy0, cy1, cx0, cx1), nd)
        view = out[cy0:cy1, cx0:cx1]
        np.copyto(view, bm, where=bm > 0)
    return out

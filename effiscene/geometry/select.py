"""Sharper depth edges: each pixel takes the disparity of a nearby pixel that matches better.

DepthCNN predicts at 1/4 of its working size and upsamples bilinearly, so at a depth edge the
disparity is blended across about one 1/4 cell on each side: a halo of in-between values around
every near object. On the Middlebury motorcycle that blend is most of the error (5.1 px within a
few pixels of a depth edge, 1.7 px away from one; models/README.md). The pass here undoes it
without a network: for each pixel, the candidates are the disparity there and at the four
pixels one cell (:data:`SELECT_STEP` px) above, below, left and right; each is scored by the
windowed absolute difference of the left image and the right image sampled at ``x − d``
(the least sum over the :data:`SELECT_WINDOW` px boxes that hold the pixel, :data:`SELECT_SHIFTABLE`:
shiftable windows, so that a box may keep to the pixel's own side of a depth edge) and the
cheapest is kept. Both images are first normalised
locally (each grey value minus its :data:`SELECT_NORM_WINDOW`-px mean, over that window's standard
deviation), so that a gain, offset or gamma between the two cameras, which a real rig has and a
rendered pair does not, does not decide the match. A pixel on the far side of an edge finds
its own surface's disparity one cell further out, where the blend has ended. A second pass
(:data:`SELECT_PASSES`) reaches two cells. Values are only moved, never made: every output
disparity is one of the input's, so the pass cannot invent depth where nothing matches. The one
exception is a disparity ``offered`` from a matcher (``Pipeline(depth_refine="match+select")``:
OpenCV's block matcher, :mod:`effiscene.geometry.block_match`), one more candidate of the first
pass where it found a match.

``Pipeline(depth_refine="select")`` applies it to DepthCNN's disparity at its working size
(``"match+select"``, the networks' default, ``Backend.depth_refine``: with the block matcher's
disparity offered in the first pass), and where that is smaller than the flow's working
size once more after the disparity is resized up to it (:data:`SELECT_WORKING_PASSES`, the step
scaled by the sizes' ratio: the resize widens every blend by it). ``"match+select+full"`` runs it
a third time on the disparity the pipeline writes, at the input's own size where that is wider
than the working size (:data:`SELECT_FULL_PASSES`, with a ``margin``: there a candidate must match
clearly better, since on a slanted surface neighbours a scaled step away differ by a little and
noise would otherwise pick among them), the block matcher's disparity at the input's size offered
in it, and then :data:`SELECT_FULL_TILE_PASSES` more in the tiles that still match badly;
``"match+select+tiles"`` runs that pass only in the tiles where the written disparity matches
badly (:mod:`effiscene.geometry.tile_select`, which scores its mosaic of crops with this module's
cost). The step, window, passes and margin were picked on the tuning splits (models/README.md).
Costs about 5.4 ms at 128×416 on two threads (two passes, the block matcher's candidate offered;
4.8 ms with the centred box alone, on the same host).

"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["SELECT_STEP", "SELECT_WINDOW", "SELECT_SHIFTABLE", "SELECT_PASSES", "SELECT_WORKING_PASSES", "SELECT_FULL_PASSES",
           "SELECT_FULL_MARGIN", "SELECT_FULL_TILE_PASSES", "SELECT_FULL_TILE_COST", "SELECT_FULL_TILE_SHARE", "SELECT_NORM_WINDOW",
           "SELECT_NORM_EPS", "WIDE_MIN_DISP", "WIDE_MIN_SHARE", "select_disparity", "fuse_disparities",
           "needs_wide_pass"]

#: How far the candidates lie, in pixels of the disparity's own size: one cell of DepthCNN's
#: 1/4 output, where the bilinear blend of an edge ends.
SELECT_STEP = 4
#: Side of the box (px) the absolute differences are summed over for each candidate.
SELECT_WINDOW = 5
#: Shiftable windows: a candidate's cost at a pixel is the least sum over every box of the window's
#: side that holds the pixel (a min filter of that side over the box sums), not only over the box
#: centred on it. Near a depth edge the centred box straddles it, and the nearer surface's texture
#: decides the match for pixels of the farther one (a window matcher "fattens" the foreground);
#: some box that holds the pixel lies on its own side. False: the centred box alone. Picked on the
#: tuning splits (models/README.md, "Shiftable windows in the selection").
SELECT_SHIFTABLE = True
#: Passes of the five candidates; each reaches one more cell.
SELECT_PASSES = 2
#: Passes of the second selection the pipeline runs at the flow's working size, where DepthCNN runs
#: smaller (its step scaled by the sizes' ratio): one. The real tuning stereo pairs measured 0.575 px
#: (DepthCNN's size only), 0.400 (and one pass here) and 0.346 (two), but the second pass cost the
#: pipeline 2.4 ms a frame against 0.5 (models/README.md, "Selection at the working size").
SELECT_WORKING_PASSES = 1
#: The selection once more at the input's own size (``Pipeline(depth_refine="match+select+full")``),
#: where the input is wider than the working size: its passes (the step scaled by the input's width
#: over the working size's) and its margin (``select_disparity(margin=)``: without one, on slanted
#: street surfaces, neighbours a step away won by noise and the tuning streets' AbsRel rose 1.5–5 %).
#: One pass: with the block matcher's disparity at that size offered, a second gained 1.2 % on the
#: slanted tuning stereo pairs (4.659 → 4.602 px) for 6 ms more at 375×1242; with shiftable windows,
#: 1.0 % on SGBM's pixels (3.352 → 3.318) for 13.6 ms (57.9 → 71.5 ms). Picked on the tuning splits
#: (models/README.md, "Selection at the input's size" and "The block matcher at the input's size").
SELECT_FULL_PASSES = 1
SELECT_FULL_MARGIN = 0.1
#: Then, in the tiles that still mismatch by that pass's own costs (more than
#: :data:`SELECT_FULL_TILE_SHARE` of a tile's pixels above :data:`SELECT_FULL_TILE_COST`), this many
#: passes more, without the matcher (:func:`effiscene.geometry.tile_select.select_then_tiles`). On the
#: slanted tuning stereo pairs, on SGBM's pixels, 3.352 → 3.296 px for about 3 ms at 375×1242; two
#: passes at cost 0.3 and share 0.01 gave 3.270, within 1 %, for 5 ms (models/README.md, "The input
#: size's selection in the tiles that mismatch").
SELECT_FULL_TILE_PASSES = 1
SELECT_FULL_TILE_COST = 0.4
SELECT_FULL_TILE_SHARE = 0.0

#: The local normalisation of both images before they are compared: the box (px) of the mean and
#: standard deviation, and the standard deviation's floor (grey in [0, 1]), which keeps flat
#: regions from being amplified into noise.
SELECT_NORM_WINDOW = 5
SELECT_NORM_EPS = 0.02

#: The wide-range pass (:func:`fuse_disparities`, ``Pipeline``): DepthCNN's disparity tops out near
#: 60–70 px at its 128×416 (the tuning layered scenes' nearest layers, 100–200 px at 832 wide, came
#: out at 82–108), far inside the 124 its cost volume represents. At half the size those layers lie
#: within its reach. The pipeline runs that second pass only where more than
#: :data:`WIDE_MIN_SHARE` of the pixels have a disparity above :data:`WIDE_MIN_DISP` × the width
#: (40 px at 416: no tuning street scene, 42 % of the layered ones).
WIDE_MIN_DISP = 40.0 / 416.0
WIDE_MIN_SHARE = 0.05

#: (dy, dx) of the candidates in cells; the centre first, so that ties keep a pixel's own value.
_OFFSETS = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))


def _gray(img: np.ndarray, name: str, hw: tuple[int, int] | None = None) -> np.ndarray:
    import cv2

    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a if a.dtype == np.uint8 else a.astype(np.float32, copy=False), cv2.COLOR_RGB2GRAY)
    elif a.ndim != 2:
        raise ValueError(f"{name} must have shape (H, W, 3) or (H, W), got {a.shape}")
    if hw is not None and a.shape != hw:
        raise ValueError(f"{name} must be {hw[0]}x{hw[1]} like the disparity, got {a.shape[0]}x{a.shape[1]}")
    return (a.astype(np.float32) * np.float32(1 / 255.0)) if a.dtype == np.uint8 else a.astype(np.float32, copy=False)


def _normalised(g: np.ndarray) -> np.ndarray:
    """``(g − local mean) / (local standard deviation + eps)`` over :data:`SELECT_NORM_WINDOW`
    (OpenCV's elementwise calls into two buffers: the same bytes as the numpy expression, in 60–70 %
    of its time at 256×832, models/README.md)."""
    import cv2

    box = (SELECT_NORM_WINDOW, SELECT_NORM_WINDOW)
    mean = cv2.boxFilter(g, -1, box)
    sq = cv2.multiply(g, g)
    var = cv2.boxFilter(sq, -1, box)
    cv2.subtract(var, cv2.multiply(mean, mean, dst=sq), dst=var)  # E[g²] − E[g]²
    cv2.max(var, 0.0, dst=var)
    cv2.sqrt(var, dst=var)
    cv2.add(var, float(np.float32(SELECT_NORM_EPS)), dst=var)
    cv2.subtract(g, mean, dst=mean)
    return cv2.divide(mean, var, dst=mean)


def select_disparity(
    img_l: np.ndarray,
    img_r: np.ndarray,
    disp: np.ndarray,
    *,
    step: int = SELECT_STEP,
    window: int = SELECT_WINDOW,
    passes: int = SELECT_PASSES,
    offered: np.ndarray | None = None,
    margin: float = 0.0,
) -> np.ndarray:
    """The disparity after ``passes`` rounds of candidate selection (module docstring).

    Args:
        img_l, img_r: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey, rectified,
            at the disparity's size.
        disp: ``(H, W)`` disparity of the left image in pixels (``x_right = x_left − d``).
        step: candidate distance in pixels (≥ 1).
        window: odd box side in pixels (≥ 1).
        passes: rounds of selection (≥ 1).
        offered: an optional ``(H, W)`` disparity from elsewhere (the block matcher's,
            :func:`effiscene.geometry.block_match.block_match`), one more candidate of the first
            pass at each pixel where it is positive and finite; later passes can carry what it
            won to the neighbours.

    Returns:
        a new ``(H, W)`` float32 array whose every value is one of ``disp``'s or ``offered``'s
        (non-finite values of ``disp`` are read as 0).

    Raises:
        ValueError: shapes that do not agree, or a step, window or pass count out of range.
    """
    import cv2

    d = np.asarray(disp, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disp must have shape (H, W), got {d.shape}")
    if int(step) < 1 or int(passes) < 1 or int(window) < 1 or int(window) % 2 == 0:
        raise ValueError(f"step and passes must be >= 1 and window odd and >= 1, got {step}, {passes}, {window}")
    if not 0.0 <= float(margin) < 1.0:
        raise ValueError(f"margin must be in [0, 1), got {margin}")
    H, W = d.shape
    L = _normalised(_gray(img_l, "img_l", (H, W)))
    R = _normalised(_gray(img_r, "img_r", (H, W)))
    return _select_normalised(L, R, d, step=step, window=window, passes=passes, offered=offered, margin=margin)[0]


def _select_normalised(L: np.ndarray, R: np.ndarray, disp: np.ndarray, *, step: int, window: int, passes: int,
                       offered: np.ndarray | None, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`select_disparity` on images already normalised (:func:`_normalised`), its arguments
    checked: ``(the disparity, the cost of each pixel's held candidate in the last pass)``."""
    import cv2

    H, W = disp.shape
    d = np.where(np.isfinite(disp), disp, np.float32(0)).astype(np.float32)
    extra = None
    if offered is not None:
        o = np.asarray(offered, dtype=np.float32)
        if o.shape != (H, W):
            raise ValueError(f"offered must be {H}x{W} like the disparity, got {o.shape}")
        extra = np.where(np.isfinite(o) & (o > 0), o, d).astype(np.float32)  # elsewhere: the pixel's own
    s, box = int(step), (int(window), int(window))
    cost = None
    for i in range(int(passes)):
        pad = cv2.copyMakeBorder(d, s, s, s, s, cv2.BORDER_REPLICATE)
        cands = [pad[s + oy * s:s + oy * s + H, s + ox * s:s + ox * s + W] for oy, ox in _OFFSETS]
        if i == 0 and extra is not None:
            cands.append(extra)
        d, cost = _cheapest(L, R, cands, box, float(margin))
    return d, cost


@lru_cache(maxsize=8)
def _grid(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel grid ``(x, y)`` of an ``H × W`` image, float32, read-only, kept per size."""
    xs = np.ascontiguousarray(np.broadcast_to(np.arange(W, dtype=np.float32), (H, W)))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W)))
    xs.flags.writeable = ys.flags.writeable = False
    return xs, ys


@lru_cache(maxsize=4)
def _min_kernel(box: tuple[int, int]) -> np.ndarray | None:
    """The min filter's structuring element of shiftable ``box`` windows; None for a 1-px box."""
    return None if box == (1, 1) else np.ones(box[::-1], np.uint8)


def _match_cost(L: np.ndarray, R: np.ndarray, c: np.ndarray, box: tuple[int, int], out: np.ndarray,
                bufs: tuple[np.ndarray, np.ndarray, np.ndarray], grid: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The matching cost of one candidate disparity map ``c`` into ``out``: the ``box``-summed
    absolute difference of ``L`` and ``R`` sampled at ``x − c`` (the least over the boxes that hold
    the pixel where :data:`SELECT_SHIFTABLE`). ``grid``: each pixel's ``(x, y)`` in ``R``, float32
    of ``L``'s shape (None: ``L`` and ``R`` are one image size and a pixel is where it is; a mosaic of
    crops, :mod:`effiscene.geometry.tile_select`, says where its pixels came from); ``bufs`` are three
    scratch arrays of ``L``'s shape."""
    import cv2

    xs, ys = _grid(*L.shape) if grid is None else grid
    mapx, warped, diff = bufs
    cv2.subtract(xs, c, dst=mapx)
    cv2.remap(R, mapx, ys, cv2.INTER_LINEAR, dst=warped, borderMode=cv2.BORDER_REPLICATE)
    cv2.absdiff(L, warped, dst=diff)
    shift = _min_kernel(box) if SELECT_SHIFTABLE else None
    if shift is None:
        cv2.boxFilter(diff, -1, box, dst=out)
    else:  # the least box sum among the boxes that hold the pixel (warped is free again by now)
        cv2.boxFilter(diff, -1, box, dst=warped)
        cv2.erode(warped, shift, dst=out, borderType=cv2.BORDER_REPLICATE)
    return out


def _cheapest(L: np.ndarray, R: np.ndarray, candidates, box: tuple[int, int], margin: float = 0.0,
              grid: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the candidate disparity map whose match of the normalised images ``L``, ``R`` has
    the lowest cost (:func:`_match_cost`), and that cost; the first candidate wins ties, and with a
    ``margin`` every candidate not cheaper than ``(1 − margin)`` × the cost of the one held.
    ``grid`` as :func:`_match_cost` reads it.

    Every candidate is scored into the same few buffers (OpenCV's ``dst``): at 192×624 and above a
    fresh array a step is a fresh block of memory pages, and the first touch of each page is a
    page fault (models/README.md, "Buffers kept across the selection's candidates")."""
    import cv2

    H, W = L.shape
    bufs = tuple(np.empty((H, W), np.float32) for _ in range(3))
    cost = np.empty((H, W), np.float32)
    bar = np.empty((H, W), np.float32) if margin else None
    cheaper = np.empty((H, W), np.uint8)
    best = cost_best = None
    for c in candidates:
        out = cost if best is not None else np.empty((H, W), np.float32)
        _match_cost(L, R, c, box, out, bufs, grid)
        if best is None:
            best, cost_best = np.array(c, dtype=np.float32), out
            continue
        held = cost_best if bar is None else np.multiply(cost_best, np.float32(1.0 - margin), out=bar)
        cv2.compare(cost, held, cv2.CMP_LT, dst=cheaper)
        cv2.copyTo(cost, cheaper, cost_best)
        cv2.copyTo(c, cheaper, best)
    return best, cost_best


def needs_wide_pass(disp: np.ndarray) -> bool:
    """Whether a DepthCNN disparity says the scene is close enough for the wide-range pass: more than
    :data:`WIDE_MIN_SHARE` of its pixels above :data:`WIDE_MIN_DISP` × its width."""
    d = np.asarray(disp, dtype=np.float32)
    return bool(np.count_nonzero(d > np.float32(WIDE_MIN_DISP * d.shape[1])) > WIDE_MIN_SHARE * d.size)


def fuse_disparities(img_l: np.ndarray, img_r: np.ndarray, candidates, *, window: int = SELECT_WINDOW) -> np.ndarray:
    """Per pixel, the one of several disparity maps of the same pair whose right-image match costs
    least (the cost of :func:`select_disparity`: the ``window``-px box of absolute differences of the
    locally normalised grey images); the first map wins ties. The pipeline fuses DepthCNN's disparity
    with its pass at half the size this way, where :func:`needs_wide_pass` says so.

    Args:
        img_l, img_r: ``(H, W, 3)`` RGB or ``(H, W)`` grey, rectified, at the maps' size.
        candidates: ``(H, W)`` disparity maps of the left image (non-finite values read as 0).

    Returns:
        a new ``(H, W)`` float32 array whose every value is one of the candidates' at that pixel.

    Raises:
        ValueError: no candidate, shapes that do not agree, or a window that is not odd and ≥ 1.
    """
    maps = [np.nan_to_num(np.asarray(c, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0) for c in candidates]
    if not maps or any(m.ndim != 2 or m.shape != maps[0].shape for m in maps):
        raise ValueError(f"candidates must be (H, W) maps of one shape, got {[m.shape for m in maps]}")
    if int(window) < 1 or int(window) % 2 == 0:
        raise ValueError(f"window must be odd and >= 1, got {window}")
    H, W = maps[0].shape
    L = _normalised(_gray(img_l, "img_l", (H, W)))
    R = _normalised(_gray(img_r, "img_r", (H, W)))
    return _cheapest(L, R, maps, (int(window), int(window)))[0]

"""Real-photograph checks with exact ground truth: known motions applied to real photographs.

The networks are trained on rendered scenes; these checks score them on real
image content, where the motion (and so the flow) is known exactly because we
apply it ourselves. Every pair is a stack of *layers* (:class:`Layer`): a
photograph (or a patch of one) with an optional shape mask, placed in the frame
by a homography ``P`` at time t and moved by a homography ``A`` (in frame
coordinates) to time t+1, so a pixel ``x`` of layer ``j`` at t is at
``A_j x`` at t+1. Frames are drawn with ``cv2.warpPerspective`` (bilinear);
masks are hard (the bilinearly warped mask > 0.5), and the same rule gives the
ground truth, so picture and ground truth agree.

Families (:data:`FAMILIES`):

- ``homography``: one photograph under a seeded plausible homography (rotation
  ≤ 1.5°, scale ≤ 3 %, corners jittered ≤ 6 px, translation ≤ 45 px at
  375×1242; corner motions at most :data:`MAX_CORNER_PX`). The photograph is
  drawn on a canvas larger than the frame, so frame t+1 shows real content
  where the camera "moved in".
- ``layered``: a background photograph under one such homography and one or two
  foreground patches of other photographs (random star-shaped masks) under
  their own rigid-plus-scale motions, drawn in front of it.
- ``textureless``: two identical uniform grey frames, and two grey frames with
  independent faint noise (σ = 1/255 … 2/255). Nothing can be matched: the
  right answer is zero flow, and ``max_abs_flow`` says how much motion a
  method invents.

Ground truth of a pair (:class:`FlowPair`), on frame t's pixel grid: ``flow`` is
the motion of the layer visible at t; ``valid`` (KITTI's ``flow_occ``) is
where its target ``x + flow`` lies inside frame t+1 (pixels that leave the
frame are invalid); ``noc`` (``flow_noc``) is ``valid`` minus the pixels
hidden at t+1 by a layer drawn in front (occluded).

Splits (:func:`make_pairs`): ``"tune"`` pairs are drawn from
``photos("tune")``, ``"val"`` pairs from the reserved ``photos("eval")`` and
are for reporting only. Same seed, same pairs.

Scoring (:func:`score_flows`) uses :class:`~effiscene.metrics.flow.FlowAccumulator`
(EPE per image averaged; Fl-all pooled, KITTI's outlier: > 3 px and > 5 %).
:func:`runtime_flow` gives a pipeline's F^o exactly as the runtime computes it
(resize to the working size, the backend's flow, resize back). A layered
*stereo* pair (:func:`stereo_pair`, layers shifted horizontally by known
disparities, nearer layers in front) is scored by :func:`score_disparities`. Its harder sibling
(:func:`slanted_stereo_pair`, :data:`STEREO_FAMILIES` ``"slanted"``) is built like a close-range
indoor scene: every layer a slanted plane (its disparity affine in the image, so its right-image
motion is an affine map and the ground truth stays exact), thin bars and wires in front (a few
pixels wide, as spokes, railings or cables are), and the right camera's gain, offset, gamma and
sensor noise unlike the left's.

numpy + OpenCV, no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from effiscene.metrics.flow import FlowAccumulator, flow_outliers, interpolate_background

__all__ = [
    "FAMILIES",
    "PAIR_SIZE",
    "MAX_SHIFT_PX",
    "MAX_CORNER_PX",
    "Layer",
    "FlowPair",
    "render_layers",
    "random_homography",
    "homography_pair",
    "layered_pair",
    "textureless_pairs",
    "stereo_pair",
    "slanted_stereo_pair",
    "STEREO_FAMILIES",
    "STEREO_MAX_DISP",
    "make_pairs",
    "make_stereo_pairs",
    "runtime_flow",
    "runtime_disparity",
    "score_flows",
    "score_disparities",
]

FAMILIES = ("homography", "layered", "textureless")
#: Frame size (H, W) of the pairs: KITTI's.
PAIR_SIZE = (375, 1242)
#: Largest translation of a homography / a foreground patch, in pixels at 375×1242.
MAX_SHIFT_PX = 45.0
#: Largest motion of a frame corner under a homography, in pixels at 375×1242.
MAX_CORNER_PX = 60.0

#: The stereo checks' families: fronto-parallel layers (:func:`stereo_pair`) and slanted layers with
#: thin structure in front and unequal cameras (:func:`slanted_stereo_pair`).
STEREO_FAMILIES = ("layered", "slanted")
#: The slanted pairs' nearest disparity, as a fraction of the width: the OpenCV peer's SGBM searches
#: as far (``effiscene.geometry.block_match.BM_RANGE``).
STEREO_MAX_DISP = 0.15

_SPLIT_PHOTOS = {"tune": "tune", "val": "eval"}


@dataclass
class Layer:
    """One layer: ``src`` ``(h, w, 3)`` float32 drawn into the frame by ``P`` (src pixel →
    frame pixel) at t and by ``A @ P`` at t+1. ``mask`` ``(h, w)`` in [0, 1] (None: the
    layer covers everything; the bottom layer must have none). Later layers are in front."""

    src: np.ndarray
    P: np.ndarray
    A: np.ndarray
    mask: np.ndarray | None = None


@dataclass
class FlowPair:
    """Two frames with exact ground-truth flow t → t+1 (module docstring for ``valid`` / ``noc``)."""

    name: str
    family: str
    img1: np.ndarray
    img2: np.ndarray
    flow: np.ndarray
    valid: np.ndarray
    noc: np.ndarray
    layer_ids: np.ndarray | None = None
    photos: tuple[str, ...] = field(default_factory=tuple)


# ----------------------------------------------------------------------------- geometry helpers


def _apply(Hm: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = Hm[2, 0] * x + Hm[2, 1] * y + Hm[2, 2]
    return (Hm[0, 0] * x + Hm[0, 1] * y + Hm[0, 2]) / d, (Hm[1, 0] * x + Hm[1, 1] * y + Hm[1, 2]) / d


def _similarity(cx: float, cy: float, theta: float, s: float, tx: float, ty: float) -> np.ndarray:
    """Rotation by ``theta`` and scale ``s`` about (cx, cy), then a translation (tx, ty)."""
    c, si = math.cos(theta) * s, math.sin(theta) * s
    return np.array([[c, -si, cx - c * cx + si * cy + tx], [si, c, cy - si * cx - c * cy + ty], [0, 0, 1.0]])


def _translate(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0, tx], [0, 1.0, ty], [0, 0, 1.0]])


def random_homography(rng: np.random.Generator, hw: tuple[int, int] = PAIR_SIZE, scale: float = 1.0) -> np.ndarray:
    """A plausible camera-motion homography for an ``hw`` frame (module docstring), as 3×3.

    ``scale`` multiplies every motion (1: the 375×1242 ranges; pairs of another
    size scale by their width / 1242 automatically). Redrawn until no corner
    moves more than :data:`MAX_CORNER_PX` (scaled).
    """
    import cv2

    H, W = hw
    k = scale * W / PAIR_SIZE[1]
    src = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], np.float64)
    for _ in range(100):
        S = _similarity((W - 1) / 2, (H - 1) / 2, math.radians(rng.uniform(-1.5, 1.5) * scale),
                        1.0 + rng.uniform(-0.03, 0.03) * scale,
                        rng.uniform(-MAX_SHIFT_PX, MAX_SHIFT_PX) * k, rng.uniform(-0.4, 0.4) * MAX_SHIFT_PX * k)
        x, y = _apply(S, src[:, 0], src[:, 1])
        dst = np.stack([x, y], 1) + rng.uniform(-6, 6, (4, 2)) * k
        if np.max(np.linalg.norm(dst - src, axis=1)) <= MAX_CORNER_PX * k:
            break
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(np.float64)


def _cover(img: np.ndarray, hw: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Resize ``img`` to cover ``hw`` (aspect kept) and crop ``hw`` at a random offset."""
    import cv2

    h, w = hw
    s = max(h / img.shape[0], w / img.shape[1])
    nh, nw = max(h, int(math.ceil(img.shape[0] * s))), max(w, int(math.ceil(img.shape[1] * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    big = np.clip(cv2.resize(img, (nw, nh), interpolation=interp), 0, 1)
    y0, x0 = int(rng.integers(0, nh - h + 1)), int(rng.integers(0, nw - w + 1))
    return np.ascontiguousarray(big[y0:y0 + h, x0:x0 + w], dtype=np.float32)


def _star_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random star-shaped blob filling most of an ``h × w`` patch, float32 {0, 1}."""
    import cv2

    n = 14
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(0.55, 1.0, n)
    r = 0.5 * (r + np.roll(r, 1)) * 0.48  # smoothed, in units of the patch side
    pts = np.stack([(0.5 + r * np.cos(ang)) * (w - 1), (0.5 + r * np.sin(ang)) * (h - 1)], 1)
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    return m.astype(np.float32)


# ----------------------------------------------------------------------------- rendering


def _draw(layer: Layer, M: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    H, W = hw
    col = cv2.warpPerspective(layer.src, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if layer.mask is None:
        return col, np.ones((H, W), bool)
    a = cv2.warpPerspective(layer.mask, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0)
    return col, a > 0.5


def _covers(layer: Layer, M: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Does ``layer`` drawn by ``M`` cover the frame points (x, y)? The drawing's own rule."""
    import cv2

    if layer.mask is None:
        return np.ones(x.shape, bool)
    u, v = _apply(np.linalg.inv(M), x, y)
    a = cv2.remap(layer.mask, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return a > 0.5


def render_layers(layers: Sequence[Layer], hw: tuple[int, int], name: str = "", family: str = "layered",
                  photos: tuple[str, ...] = ()) -> FlowPair:
    """Draw frames t and t+1 of ``layers`` (bottom first) and their exact ground truth."""
    if not layers or layers[0].mask is not None:
        raise ValueError("the bottom layer must cover the whole frame (mask=None)")
    H, W = hw
    img1 = np.zeros((H, W, 3), np.float32)
    img2 = np.zeros((H, W, 3), np.float32)
    ids = np.zeros((H, W), np.int32)
    for j, L in enumerate(layers):
        col, a = _draw(L, L.P, hw)
        img1[a], ids[a] = col[a], j
        col, a = _draw(L, L.A @ L.P, hw)
        img2[a] = col[a]
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    flow = np.zeros((H, W, 2), np.float64)
    noc = np.zeros((H, W), bool)
    for j, L in enumerate(layers):
        sel = ids == j
        if not sel.any():
            continue
        tx, ty = _apply(L.A, x, y)  # on the whole grid: cv2.remap wants 2-D maps
        flow[sel, 0], flow[sel, 1] = (tx - x)[sel], (ty - y)[sel]
        hidden = np.zeros((H, W), bool)
        for K in layers[j + 1:]:
            hidden |= _covers(K, K.A @ K.P, tx, ty)
        noc[sel] = ~hidden[sel]
    tx, ty = x + flow[..., 0], y + flow[..., 1]
    valid = (tx >= 0) & (tx <= W - 1) & (ty >= 0) & (ty <= H - 1)
    return FlowPair(name, family, np.clip(img1, 0, 1), np.clip(img2, 0, 1), flow.astype(np.float32),
                    valid, valid & noc, ids, tuple(photos))


def _background(photo: np.ndarray, rng: np.random.Generator, hw: tuple[int, int], A: np.ndarray) -> Layer:
    """The photograph on a canvas ``margin`` larger than the frame on every side."""
    m = int(math.ceil(MAX_CORNER_PX * hw[1] / PAIR_SIZE[1])) + 2
    canvas = _cover(photo, (hw[0] + 2 * m, hw[1] + 2 * m), rng)
    return Layer(canvas, _translate(-m, -m), A)


def homography_pair(photo: np.ndarray, rng: np.random.Generator, hw: tuple[int, int] = PAIR_SIZE,
                    name: str = "homography", photos: tuple[str, ...] = ()) -> FlowPair:
    """``photo`` (``(h, w, 3)`` float32 RGB) under a :func:`random_homography`."""
    bg = _background(photo, rng, hw, random_homography(rng, hw))
    return render_layers([bg], hw, name, "homography", photos)


def _foreground(photo: np.ndarray, rng: np.random.Generator, hw: tuple[int, int]) -> Layer:
    H, W = hw
    k = W / PAIR_SIZE[1]
    ph = int(rng.uniform(0.3, 0.6) * H)
    pw = int(min(W * 0.4, ph * rng.uniform(0.8, 1.8)))
    src = _cover(photo, (ph, pw), rng)
    cx, cy = rng.uniform(0.12, 0.88) * W, rng.uniform(0.2, 0.8) * H
    P = _similarity(0, 0, rng.uniform(-0.3, 0.3), 1.0, cx - pw / 2, cy - ph / 2)
    A = _similarity(cx, cy, math.radians(rng.uniform(-4, 4)), 1.0 + rng.uniform(-0.05, 0.05),
                    rng.uniform(-MAX_SHIFT_PX, MAX_SHIFT_PX) * k, rng.uniform(-0.5, 0.5) * MAX_SHIFT_PX * k)
    return Layer(src, P, A, _star_mask(rng, ph, pw))


def layered_pair(background: np.ndarray, foregrounds: Sequence[np.ndarray], rng: np.random.Generator,
                 hw: tuple[int, int] = PAIR_SIZE, name: str = "layered", photos: tuple[str, ...] = ()) -> FlowPair:
    """``background`` under a (milder) homography, each of ``foregrounds`` as a masked patch
    under its own motion, drawn in front in order."""
    layers = [_background(background, rng, hw, random_homography(rng, hw, scale=0.6))]
    layers += [_foreground(f, rng, hw) for f in foregrounds]
    return render_layers(layers, hw, name, "layered", photos)


def textureless_pairs(hw: tuple[int, int] = PAIR_SIZE, seed: int = 0) -> list[FlowPair]:
    """Identical uniform grey frames, and grey frames with independent faint noise: GT flow 0."""
    H, W = hw
    rng = np.random.default_rng([seed, 7])
    zero, ones = np.zeros((H, W, 2), np.float32), np.ones((H, W), bool)
    grey = np.full((H, W, 3), 0.5, np.float32)
    out = [FlowPair("grey", "textureless", grey, grey.copy(), zero, ones, ones.copy())]
    for sigma in (1.0, 2.0):
        a, b = (np.clip(grey + rng.normal(0, sigma / 255, grey.shape), 0, 1).astype(np.float32) for _ in "ab")
        out.append(FlowPair(f"grey_noise{sigma:g}", "textureless", a, b, zero.copy(), ones.copy(), ones.copy()))
    return out


def stereo_pair(background: np.ndarray, foregrounds: Sequence[np.ndarray], rng: np.random.Generator,
                hw: tuple[int, int] = PAIR_SIZE, name: str = "stereo",
                photos: tuple[str, ...] = ()) -> tuple[FlowPair, np.ndarray]:
    """A rectified stereo pair of fronto-parallel layers: left = frame t, right = frame t+1.

    The background has a constant disparity of 2–20 px, each foreground patch
    5–60 px more (nearer, so in front); a layer is shifted by ``−d`` in the
    right image. Returns the pair (``flow = (−d, 0)``) and the ``(H, W)`` GT
    disparity of the left image; score on ``pair.noc`` (visible in both).
    """
    k = hw[1] / PAIR_SIZE[1]
    d0 = rng.uniform(2, 20) * k
    layers = [_background(background, rng, hw, _translate(-d0, 0))]
    for f in foregrounds:
        L = _foreground(f, rng, hw)
        L.A = _translate(-(d0 + rng.uniform(5, 60) * k), 0)
        layers.append(L)
    pair = render_layers(layers, hw, name, "stereo", photos)
    return pair, (-pair.flow[..., 0]).astype(np.float32)


def _slanted(rng: np.random.Generator, dc: float, cx: float, cy: float, half_w: float, half_h: float,
             swing: float) -> tuple[np.ndarray, Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    """A slanted plane's right-image map and its disparity: ``d(x, y) = dc + gx (x − cx) + gy (y − cy)``,
    the gradients drawn so that ``d`` changes by at most ``swing × dc`` from the centre to a side of the
    ``2 half_w × 2 half_h`` extent (and stays ≥ 1 there). A rectified camera sees a plane's disparity
    affine in the image, and the right image's ``x − d(x, y)`` is the affine map returned."""
    gx = rng.uniform(-swing, swing) * dc / half_w
    gy = rng.uniform(-swing, swing) * dc / half_h
    low = dc - abs(gx) * half_w - abs(gy) * half_h
    if low < 1.0:  # keep the nearest point of the extent at a disparity of 1 px or more
        f = (dc - 1.0) / max(dc - low, 1e-9)
        gx, gy = gx * f, gy * f
    A = np.array([[1.0 - gx, -gy, -(dc - gx * cx - gy * cy)], [0, 1.0, 0], [0, 0, 1.0]])
    return A, lambda x, y: dc + gx * (x - cx) + gy * (y - cy)


def _thin_mask(rng: np.random.Generator, h: int, w: int, k: float) -> np.ndarray:
    """Thin structure on an ``h × w`` patch, float32 {0, 1}: 3–8 straight bars of 2–6 px (at 1242 wide,
    ``k`` the width's ratio to it) across it, at any angle but mostly near vertical (where a stereo
    matcher has to place them), or a fence of such bars with a rail or two."""
    import cv2

    m = np.zeros((h, w), np.uint8)
    thick = lambda: max(2, int(round(rng.uniform(2, 6) * k)))  # noqa: E731
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(3, 9))):
            a = rng.normal(math.pi / 2, 0.5)
            cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.3, 0.7) * max(h, w)
            p0 = (int(cx - r * math.cos(a)), int(cy - r * math.sin(a)))
            p1 = (int(cx + r * math.cos(a)), int(cy + r * math.sin(a)))
            cv2.line(m, p0, p1, 1, thick(), cv2.LINE_8)
    else:
        n = int(rng.integers(3, 9))
        xs = np.sort(rng.uniform(0.05, 0.95, n)) * w
        for x in xs:
            cv2.line(m, (int(x), 0), (int(x + rng.uniform(-0.1, 0.1) * h), h - 1), 1, thick(), cv2.LINE_8)
        for _ in range(int(rng.integers(1, 3))):
            y = int(rng.uniform(0.1, 0.9) * h)
            cv2.line(m, (0, y), (w - 1, y + int(rng.uniform(-0.05, 0.05) * h)), 1, thick(), cv2.LINE_8)
    return m.astype(np.float32)


def _unequal_cameras(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``img`` as a second camera of the rig sees it: its own gain (±12 %), offset (±0.03), gamma
    (0.9–1.1) and sensor noise (σ 1–3 grey levels of 255)."""
    g = np.clip(img, 0, 1) ** rng.uniform(0.9, 1.1) * rng.uniform(0.88, 1.12) + rng.uniform(-0.03, 0.03)
    return np.clip(g + rng.normal(0, rng.uniform(1, 3) / 255.0, img.shape), 0, 1).astype(np.float32)


def _thin_layer(photo: np.ndarray, rng: np.random.Generator, hw: tuple[int, int]) -> Layer:
    """A :func:`_thin_mask` patch of 0.5–0.9 of the frame's height and 0.3–0.7 of its width, textured
    from ``photo``, at a random place (its motion ``A`` is left to the caller)."""
    H, W = hw
    ph, pw = int(rng.uniform(0.5, 0.9) * H), int(rng.uniform(0.3, 0.7) * W)
    P = _translate(rng.uniform(-0.1, 1.1) * W - pw / 2, rng.uniform(0.1, 0.9) * H - ph / 2)
    return Layer(_cover(photo, (ph, pw), rng), P, np.eye(3), _thin_mask(rng, ph, pw, W / PAIR_SIZE[1]))


def slanted_stereo_pair(background: np.ndarray, foregrounds: Sequence[np.ndarray], rng: np.random.Generator,
                        hw: tuple[int, int] = PAIR_SIZE, name: str = "stereo-slanted",
                        photos: tuple[str, ...] = (), unequal: bool = True) -> tuple[FlowPair, np.ndarray]:
    """A rectified stereo pair like a close-range scene: left = frame t, right = frame t+1.

    The background is a slanted plane (disparity 4–30 px at the centre at 1242 wide, changing by up to
    60 % of that to the frame's sides). Each of ``foregrounds`` gives a star-shaped patch and then
    two thin-structure layers (:func:`_thin_layer`), all textured from it. Each layer lies in front of
    the layers drawn before it where their extents overlap: its centre's disparity is 5–60 px (a patch)
    or 3–20 px (thin structure) above their largest disparity over the overlap, it is slanted by up
    to 30 % (20 %) of that from its centre to its sides, and its centre's disparity is capped where
    its nearest point would pass :data:`STEREO_MAX_DISP` of the width. With ``unequal`` the right image is then
    redrawn as a second camera would see it (:func:`_unequal_cameras`) and the left gets its own
    sensor noise. Returns the pair (``flow = (−d, 0)``) and the ``(H, W)`` GT disparity of the left
    image; score on ``pair.noc`` (visible in both).
    """
    H, W = hw
    k = W / PAIR_SIZE[1]
    A, d_bg = _slanted(rng, rng.uniform(4, 30) * k, (W - 1) / 2, (H - 1) / 2, W / 2, H / 2, 0.6)
    layers = [_background(background, rng, hw, A)]
    placed = [((0.0, 0.0, W - 1.0, H - 1.0), d_bg)]  # (frame box, disparity of the plane) of each layer
    for f in foregrounds:
        for thin in (False, True, True):
            L = _thin_layer(f, rng, hw) if thin else _foreground(f, rng, hw)
            ph, pw = L.src.shape[:2]
            cx, cy = (float(v[0]) for v in _apply(L.P, np.array([pw / 2]), np.array([ph / 2])))
            r = 0.5 * math.hypot(pw, ph)  # the patch's reach from its centre, rotated or not
            box = (max(0.0, cx - r), max(0.0, cy - r), min(W - 1.0, cx + r), min(H - 1.0, cy + r))
            under = 0.0
            for (x0, y0, x1, y1), d in placed:  # planes are affine: the largest value is at a corner
                ix0, iy0, ix1, iy1 = max(x0, box[0]), max(y0, box[1]), min(x1, box[2]), min(y1, box[3])
                if ix0 <= ix1 and iy0 <= iy1:
                    under = max(under, float(np.max(d(np.array([ix0, ix1, ix0, ix1]), np.array([iy0, iy0, iy1, iy1])))))
            dc = under + (rng.uniform(3, 20) if thin else rng.uniform(5, 60)) * k
            swing = 0.2 if thin else 0.3
            dc = min(dc, STEREO_MAX_DISP * W / (1 + swing))
            L.A, d = _slanted(rng, dc, cx, cy, r, r, swing)
            layers.append(L)
            placed.append((box, d))
    pair = render_layers(layers, hw, name, "stereo-slanted", photos)
    if unequal:
        pair.img1 = np.clip(pair.img1 + rng.normal(0, rng.uniform(1, 3) / 255.0, pair.img1.shape), 0, 1).astype(
            np.float32)
        pair.img2 = _unequal_cameras(pair.img2, rng)
    return pair, (-pair.flow[..., 0]).astype(np.float32)


# ----------------------------------------------------------------------------- pair sets


def _split_photos(split: str, cache: Path | str | None) -> list[Any]:
    from effiscene.data.photos import photos
    from effiscene.errors import InputError

    if split not in _SPLIT_PHOTOS:
        raise InputError(None, f"split must be 'tune' or 'val', got {split!r}")
    ph = photos(_SPLIT_PHOTOS[split], cache, strict=True)
    if len(ph) < 3:
        raise InputError(None, f"only {len(ph)} photographs in the {_SPLIT_PHOTOS[split]!r} split")
    return ph


def _draws(split: str, n: int, seed: int, cache: Path | str | None, tag: int) -> Any:
    """Yield ``(i, rng, background Photo, foreground Photos)`` for ``n`` pairs: backgrounds cycle
    through a seeded permutation of the split's photographs, foregrounds are other ones."""
    ph = _split_photos(split, cache)
    rng0 = np.random.default_rng([seed, tag, 0 if split == "tune" else 1])
    order = rng0.permutation(len(ph))
    for i in range(n):
        rng = np.random.default_rng([seed, tag, 0 if split == "tune" else 1, i + 1])
        bg = ph[order[i % len(ph)]]
        others = [p for p in ph if p.name != bg.name]
        fg = [others[j] for j in rng.choice(len(others), size=int(rng.integers(1, 3)), replace=False)]
        yield i, rng, bg, fg


def make_pairs(split: str, n: int = 8, seed: int = 0, hw: tuple[int, int] = PAIR_SIZE,
               cache: Path | str | None = None, families: Sequence[str] = FAMILIES) -> list[FlowPair]:
    """``n`` homography and ``n`` layered pairs of a split, plus the textureless pairs.

    Args:
        split: ``"tune"`` (tuning photographs) or ``"val"`` (reserved photographs: reporting only).
        n: pairs per photograph family.
        seed: same seed, same pairs.
        hw: frame size (H, W).
        cache: the opencv-doc photo cache (it must be fetched).
        families: which of :data:`FAMILIES` to draw.

    Raises:
        InputError: an unknown split or family, or the photographs are not installed.
    """
    from effiscene.errors import InputError

    bad = [f for f in families if f not in FAMILIES]
    if bad:
        raise InputError(None, f"unknown families {bad}; choose from {', '.join(FAMILIES)}")
    out: list[FlowPair] = []
    if "homography" in families:
        for i, rng, bg, _ in _draws(split, n, seed, cache, 1):
            out.append(homography_pair(bg.load(), rng, hw, f"{split}/homography/{i:02d}", (bg.name,)))
    if "layered" in families:
        for i, rng, bg, fg in _draws(split, n, seed, cache, 2):
            out.append(layered_pair(bg.load(), [f.load() for f in fg], rng, hw, f"{split}/layered/{i:02d}",
                                    (bg.name,) + tuple(f.name for f in fg)))
    if "textureless" in families:
        for p in textureless_pairs(hw, seed):
            p.name = f"{split}/textureless/{p.name}"
            out.append(p)
    return out


def make_stereo_pairs(split: str, n: int = 8, seed: int = 0, hw: tuple[int, int] = PAIR_SIZE,
                      cache: Path | str | None = None, family: str = "layered") -> list[tuple[FlowPair, np.ndarray]]:
    """``n`` stereo pairs of a split and one of :data:`STEREO_FAMILIES` (``"layered"``:
    :func:`stereo_pair`; ``"slanted"``: :func:`slanted_stereo_pair`), as ``(pair, gt_disparity)``.

    Raises:
        InputError: an unknown split or family, or the photographs are not installed.
    """
    from effiscene.errors import InputError

    if family not in STEREO_FAMILIES:
        raise InputError(None, f"unknown stereo family {family!r}; choose from {', '.join(STEREO_FAMILIES)}")
    make, tag, label = (stereo_pair, 3, "stereo") if family == "layered" else (slanted_stereo_pair, 4, "stereo-slanted")
    return [make(bg.load(), [f.load() for f in fg], rng, hw, f"{split}/{label}/{i:02d}",
                 (bg.name,) + tuple(f.name for f in fg))
            for i, rng, bg, fg in _draws(split, n, seed, cache, tag)]


# ----------------------------------------------------------------------------- running and scoring


def _at_working_size(pipe: Any, img1: np.ndarray, img2: np.ndarray,
                     fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
                     size_for: Callable[[int, int], tuple[int, int]] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    from effiscene.runtime.backends import resize_image

    hw = (size_for or pipe.working_size_for)(*img1.shape[:2])
    return np.asarray(fn(resize_image(img1, hw), resize_image(img2, hw)), np.float32), img1.shape[:2]


def runtime_flow(pipe: Any, img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
    """F^o of ``pipe`` (a :class:`~effiscene.runtime.pipeline.Pipeline`) at the input size,
    computed as the pipeline does (equal to ``pipe(...).flow_optical``) without its other stages."""
    from effiscene.runtime.backends import resize_flow

    f, hw = _at_working_size(pipe, img1, img2, pipe.optical_flow)
    return resize_flow(f, hw)


def runtime_disparity(pipe: Any, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The pipeline's disparity of ``left`` at the input size (0 = none), as the pipeline computes it
    (:meth:`~effiscene.runtime.pipeline.Pipeline.stereo_disparity`)."""
    return np.asarray(pipe.stereo_disparity(left, right), np.float32)


def score_flows(pairs: Sequence[FlowPair], flows: Sequence[np.ndarray]) -> dict[str, Any]:
    """Scores of predicted flows on their pairs: ``epe_all`` / ``epe_noc`` / ``fl_all`` / ``fl_all_per_image``
    (FlowAccumulator on ``valid`` / ``noc``), ``max_abs_flow`` and ``mean_abs_flow`` (px, over valid
    pixels; the invented motion on textureless pairs) and ``n`` pairs."""
    acc = FlowAccumulator()
    mx, means = 0.0, []
    for p, f in zip(pairs, flows, strict=True):
        f = np.asarray(f, np.float32)
        acc.add(f, p.flow, p.valid, p.flow, p.noc)
        mag = np.linalg.norm(f, axis=2)[p.valid]
        if mag.size:
            mx = max(mx, float(mag.max()))
            means.append(float(mag.mean()))
    r = acc.result()
    return {"n": len(pairs), "epe_all": r["epe_all"], "epe_noc": r["epe_noc"], "fl_all": r["fl_all"],
            "fl_all_per_image": r["fl_all_per_image"], "max_abs_flow": mx,
            "mean_abs_flow": float(np.mean(means)) if means else None}


def score_disparities(items: Sequence[tuple[FlowPair, np.ndarray]], preds: Sequence[np.ndarray],
                      among: Sequence[np.ndarray] | None = None) -> dict[str, Any]:
    """EPE (px) and bad-3 (%, KITTI D1: > 3 px and > 5 %) of disparities on each pair's ``noc`` pixels;
    invalid predictions (≤ 0) are filled as the KITTI devkit does (:func:`interpolate_background`).
    EPE is the mean of per-pair means, bad-3 pooled; ``invalid_pct`` the predictions' holes.

    With ``among`` (one ``(H, W)`` mask a pair: the pixels another method, SGBM, covers), also
    ``epe_among`` and ``bad3_among``: the same on the ``noc`` pixels that both it and the
    prediction cover, unfilled, as the motorcycle check scores the networks on SGBM's pixels
    (``benchmarks/real_motorcycle.py``); a method's own coverage as ``among`` gives its own figure.
    A pair with no such pixel is left out of ``epe_among`` (None where no pair has one)."""
    if among is not None and len(among) != len(items):
        raise ValueError(f"among must hold one mask a pair: {len(among)} masks for {len(items)} pairs")
    epes, bad, tot, holes = [], 0, 0, []
    epes_a, bad_a, tot_a = [], 0, 0
    for i, ((p, gt), d) in enumerate(zip(items, preds, strict=True)):
        d = np.asarray(d, np.float32)
        ok = np.isfinite(d) & (d > 0)
        holes.append(100.0 * (1 - ok.mean()))
        if among is not None:
            m = p.noc & ok & np.asarray(among[i], bool)
            e = np.abs(d[m] - gt[m])
            if e.size:  # a pair the two share no pixel of counts for nothing
                epes_a.append(float(e.mean()))
            bad_a += int(flow_outliers(e, gt[m]).sum())
            tot_a += e.size
        d = interpolate_background(np.where(ok, d, 0), ok)
        e = np.abs(d - gt)[p.noc]
        epes.append(float(e.mean()))
        bad += int(flow_outliers(e, gt[p.noc]).sum())
        tot += e.size
    out = {"n": len(items), "epe": float(np.mean(epes)), "bad3": 100.0 * bad / max(tot, 1),
           "invalid_pct": float(np.mean(holes))}
    if among is not None:
        out |= {"epe_among": float(np.mean(epes_a)) if epes_a else None,
                "bad3_among": 100.0 * bad_a / tot_a if tot_a else None}
    return out

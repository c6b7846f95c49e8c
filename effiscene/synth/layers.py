"""Layered synthetic scenes: photographs on planes, boxes and curved sheets, with exact GT.

The second scene family beside the streets (:mod:`effiscene.synth.scene`).
The streets teach one kind of world (a road, facades, cars, a camera driving
forward); this family teaches the geometry of everything else: surfaces at
any depth from close range to far, at any slant, seen by a rig that moves in
all six degrees of freedom, some of them moving on their own.

A scene (world frame = left camera at t: x right, y down, z forward):

- **background**: a large textured slab, fronto-parallel within ±10°, at
  15–200 m, so every ray hits a surface. It is box 0: its face 0 (the −x
  side, which the renderer reserves for the street's lane markings) lies far
  outside every view.
- **layers**, 4–11 of them, each a photograph on one of:
  *plane* (a thin slab), *box* (any orientation, every face textured) or
  *curved sheet* (a cylindrical section bent about its own x or y axis, made
  of thin flat facets whose texture runs on across the joints). The nearest
  layer's nearest point is at the depth of disparity ``f·W``: in 40 % of the
  scenes (close range) ``f`` is 0.15 to :data:`MAX_DISP_FRACTION` (a
  quarter of the width; capped by the KITTI disparity PNG's 255 px at large
  sizes), else 0.02–0.15; the other layers are spread log-uniformly in depth
  between it and the background.
- **rig motion** ``T_t1_t``: a random 3-D translation of 2–20 % of the
  nearest depth and a rotation of up to 4° about each axis.
- **independent motions**: in 80 % of the scenes some layers (each with
  probability 0.3–0.6, together covering at most ~40 % of the image) get
  their own rigid motion (rotation ≤ 8°, translation 1–12 % of their depth)
  that moves every part of them by at least :data:`MIN_MOTION_PX` (at
  KITTI's 375×1242) from where a static surface would be seen.

Everything is sized in units of the viewing frustum (KITTI's intrinsics
scaled to the image keep ``fx/W`` and ``fy/H`` fixed), so a scene is the
same at every image size except for the near-depth cap. Geometry and
appearance draw from separate generators, so the geometry and motions of a
scene do not depend on how many photographs are installed. Appearance: a
photograph per layer, scaled so that it spans about the layer, with a random
tint, gain and bias, and a constant Lambert shade per face from a random
light (per sheet, one shade for all its facets), so brightness constancy
holds exactly between views and times.

Photographs: ``effiscene.data.photos.photo_paths("train")`` (never the
reserved evaluation photographs); when that gives none, the street family's
bank of scikit-image photographs (:func:`effiscene.synth.textures.load_bank`).
A data set is reproducible for a seed given the same installed photographs.

Rendering and ground truth are the street renderer's
(:func:`effiscene.synth.render.render_scene`): exact flow (occ / noc),
disparity (occ / noc), ``obj_map``, ``T_t1_t``.
"""

from __future__ import annotations

import functools

from pathlib import Path

import numpy as np

from effiscene.synth.render import DISP_LIMIT, SynthPair, render_scene, scene_rng
from effiscene.synth.scene import (
    BASELINE,
    KITTI_K,
    KITTI_SIZE,
    Box,
    FaceLook,
    Scene,
    SceneObject,
    kitti_intrinsics,
    make_T,
    rot_xyz,
)
from effiscene.synth.textures import TextureBank, load_bank

__all__ = [
    "render_layers",
    "sample_layer_scene",
    "layer_bank",
    "training_photos",
    "near_depth",
    "MAX_DISP_FRACTION",
    "MIN_MOTION_PX",
]

#: Largest disparity of the nearest layer, as a fraction of the image width.
MAX_DISP_FRACTION = 0.25
#: A moving layer moves every part of itself by at least this many pixels (at
#: KITTI's 375×1242) from where it would be seen if it were static.
MIN_MOTION_PX = 3.0

#: ``scene_rng`` streams of the layered family (geometry, four image noises, looks;
#: the streets use 0–4), so the two families never share random numbers.
_STREAM = 100
_FX_W = KITTI_K[0, 0] / KITTI_SIZE[1]  # fx / W of kitti_intrinsics at every size
# Frustum in normalised coordinates x/z, y/z (size-independent, see module docstring).
_XN = (-KITTI_K[0, 2] / KITTI_K[0, 0], (KITTI_SIZE[1] - 1 - KITTI_K[0, 2]) / KITTI_K[0, 0])
_YN = (-KITTI_K[1, 2] / KITTI_K[1, 1], (KITTI_SIZE[0] - 1 - KITTI_K[1, 2]) / KITTI_K[1, 1])
_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]) * 2.0 - 1.0
_Z90 = rot_xyz(0.0, 0.0, np.pi / 2)


# --------------------------------------------------------------------------
# Photographs
# --------------------------------------------------------------------------
def training_photos() -> list[Path]:
    """Paths of the training photographs (empty when the photo module gives none).

    Defensive on top of the split: a reserved evaluation photograph (by file
    name) raises instead of ever becoming a training texture.
    """
    try:
        from effiscene.data import photos
    except ImportError:
        return []
    paths = list(photos.photo_paths("train"))
    reserved = set(photos.SKIMAGE_RESERVED) | set(photos.OPENCV_RESERVED)
    bad = [str(p) for p in paths if p.name in reserved or p.name.startswith("aloe")]
    if bad:
        raise RuntimeError(f"reserved evaluation photographs in the training split: {bad}")
    return paths


@functools.cache
def layer_bank() -> TextureBank:
    """The texture bank of the layered family (once per process): training photographs, else
    the street family's scikit-image bank."""
    paths = training_photos()
    if paths:
        from effiscene.synth.textures import load_photo_bank

        return load_photo_bank(paths)
    return load_bank()


# --------------------------------------------------------------------------
# Scene sampling
# --------------------------------------------------------------------------
def near_depth(size: tuple[int, int]) -> float:
    """Smallest depth (m) a layer may reach at ``size``: disparity at most
    ``MAX_DISP_FRACTION·W`` and below the disparity PNG's limit."""
    K = kitti_intrinsics(size)
    d_max = min(MAX_DISP_FRACTION * int(size[1]), DISP_LIMIT - 5.0)
    return float(K[0, 0] * BASELINE / d_max)


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


class _Layout:
    """Appearance helpers shared by the parts of one scene (one light, a photo order)."""

    def __init__(self, rng: np.random.Generator, bank: TextureBank) -> None:
        self.rng = rng
        self.bank = bank
        light = np.array([rng.uniform(-1, 1), rng.uniform(-1.5, -0.3), rng.uniform(-1, -0.2)])
        self.light = light / np.linalg.norm(light)
        self.ambient = float(rng.uniform(0.5, 0.7))
        self.order = rng.permutation(len(bank.names))
        self.next = 0

    def photo(self) -> int:
        """Next photograph id (all photographs are used before any repeats)."""
        tex = int(self.order[self.next % len(self.order)])
        self.next += 1
        return tex

    def shade(self, normal: np.ndarray) -> float:
        return self.ambient + (1.0 - self.ambient) * max(0.0, float(normal @ self.light))

    def tint(self) -> tuple[np.ndarray, np.ndarray]:
        """Random colour gain (3,) and bias (3,) of one surface."""
        rng = self.rng
        t = np.exp(rng.normal(0.0, 0.15, 3))
        gain = rng.uniform(0.8, 1.2) * t / t.mean()
        bias = rng.uniform(-0.05, 0.05, 3) + rng.uniform(-0.05, 0.05)
        return gain, bias

    def offset(self) -> tuple[float, float]:
        """Random texture origin (metres)."""
        return float(self.rng.uniform(0, 5)), float(self.rng.uniform(0, 5))

    def looks(self, tex: int, texel_m: float, R_wb: np.ndarray, offset_s: float = 0.0,
              shade: float | None = None, colour=None, off=None) -> list[FaceLook]:
        """Six face looks of one box: one photograph, texture origin ``off`` (random unless
        given) shifted by ``offset_s`` metres along s (a sheet's arc length), colour
        ``(gain, bias)`` random unless given, shade per face normal unless given."""
        gain, bias = colour if colour is not None else self.tint()
        off = self.offset() if off is None else off
        out = []
        for axis in range(3):
            for side in (0, 1):
                n = R_wb[:, axis] * (1.0 if side else -1.0)
                out.append(FaceLook(tex, texel_m, (off[0] + offset_s, off[1]), gain, bias,
                                    self.shade(n) if shade is None else shade))
        return out


def _texel(bank: TextureBank, tex: int, span_m: float, rng: np.random.Generator) -> float:
    """Metres per texel so that the photograph spans 0.6–1.6 × ``span_m``."""
    return span_m * float(rng.uniform(0.6, 1.6)) / float(bank.width[tex, 0])


def _parts(kind: str, rng: np.random.Generator, lay: _Layout, w: float,
           h: float) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """Parts of one layer in its own frame: ``(T_lp, half, look args)``; the layer faces −z.

    Shapes come from ``rng``, appearance from ``lay`` (its own generator).
    """
    tex = lay.photo()
    texel = _texel(lay.bank, tex, max(w, h), lay.rng)
    th = max(0.002, 0.01 * min(w, h))
    if kind == "plane":
        return [(np.eye(4), np.array([w / 2, h / 2, th / 2]), {"tex": tex, "texel_m": texel})]
    if kind == "box":
        d = w * float(rng.uniform(0.3, 1.0))
        return [(np.eye(4), np.array([w / 2, h / 2, d / 2]), {"tex": tex, "texel_m": texel})]
    # Curved sheet: bend phi about the local y axis (or x, via a quarter turn), convex
    # (bulging towards the camera) or concave. Facets touch the arc at their centres;
    # tangent planes of neighbours meet at (r ± th/2)·tan(dphi/2) from the touching
    # points (outer / inner face), so the outer half-width closes every joint.
    along_x = rng.random() < 0.6
    length, across = (w, h) if along_x else (h, w)
    phi = float(np.deg2rad(rng.uniform(40.0, 150.0)))
    sign = 1.0 if rng.random() < 0.6 else -1.0
    n_f = int(np.ceil(np.rad2deg(phi) / 8.0))
    r = length / phi
    dphi = phi / n_f
    half = np.array([(r + th / 2) * np.tan(dphi / 2), across / 2, th / 2])
    colour, off = lay.tint(), lay.offset()
    pre = np.eye(4) if along_x else make_T(_Z90, np.zeros(3))
    parts = []
    for i in range(n_f):
        theta = -phi / 2 + (i + 0.5) * dphi
        c = np.array([r * np.sin(theta), 0.0, sign * r * (1.0 - np.cos(theta))])
        T = pre @ make_T(rot_xyz(0.0, -sign * theta, 0.0), c)
        parts.append((T, half.copy(), {"tex": tex, "texel_m": texel, "offset_s": r * theta,
                                       "colour": colour, "off": off, "sheet": True}))
    return parts


def _corners(T: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of a box ``T`` (box-to-frame) with half sizes ``half``."""
    return (_CORNERS * half) @ T[:3, :3].T + T[:3, 3]


def _project_kitti(X: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) at KITTI's 375×1242 of camera points X (n, 3) (z > 0)."""
    return (X[:, :2] / X[:, 2:3]) * KITTI_K[[0, 1], [0, 1]] + KITTI_K[:2, 2]


def _motion(rng: np.random.Generator, T_wl: np.ndarray, pts_l: np.ndarray, z: float,
            T_c1w: np.ndarray) -> np.ndarray | None:
    """A rigid motion D (layer frame) that moves every sample point ``pts_l`` (n, 3) by at
    least MIN_MOTION_PX at t+1 relative to a static surface, or None after 10 tries."""
    P0 = pts_l @ T_wl[:3, :3].T + T_wl[:3, 3]
    static = P0 @ T_c1w[:3, :3].T + T_c1w[:3, 3]
    if (static[:, 2] < 0.3).any():
        return None
    for _ in range(10):
        ang = np.clip(rng.normal(0.0, np.deg2rad(3.0), 3), -np.deg2rad(8), np.deg2rad(8))
        d = rng.normal(size=3)
        d *= z * _loguniform(rng, 0.01, 0.12) / np.linalg.norm(d)
        D = make_T(rot_xyz(*ang), T_wl[:3, :3].T @ d)  # translation d in world axes
        T1 = T_wl @ D
        P1 = pts_l @ T1[:3, :3].T + T1[:3, 3]
        moved = P1 @ T_c1w[:3, :3].T + T_c1w[:3, 3]
        if (moved[:, 2] < 0.3).any():
            continue
        shift = np.linalg.norm(_project_kitti(moved) - _project_kitti(static), axis=1)
        if shift.min() >= MIN_MOTION_PX:
            return D
    return None


def _sample_points(parts) -> np.ndarray:
    """Corners, edge midpoints and centres of every part (in the layer frame): where the
    minimum-motion test of a moving layer looks."""
    g = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], float)
    return np.concatenate([(g * half) @ T[:3, :3].T + T[:3, 3] for T, half, _ in parts])


def sample_layer_scene(rng: np.random.Generator, look_rng: np.random.Generator,
                       bank: TextureBank,
                       size: tuple[int, int]) -> tuple[Scene, np.ndarray, np.ndarray]:
    """A layered scene for one frame pair (module docstring).

    Args:
        rng: the generator of the geometry and motions.
        look_rng: the generator of the appearance (photographs, texture scale
            and origin, tints, light): separate, so the geometry does not
            depend on how many photographs the bank holds.
        bank: the texture bank the looks index.
        size: ``(H, W)``: only sets the nearest allowed depth (:func:`near_depth`).

    Returns:
        ``(scene, T_wc_t, T_wc_t1)``: camera-to-world of the left camera at t
        (the identity: world = camera t) and at t+1.
    """
    lay = _Layout(look_rng, bank)
    z_min = near_depth(size)
    close = rng.random() < 0.4
    f0 = rng.uniform(0.15, 0.26) if close else _loguniform(rng, 0.02, 0.15)
    z0 = max(_FX_W * BASELINE / f0, z_min)
    z_bg = float(np.clip(z0 * _loguniform(rng, 8.0, 60.0), 15.0, 200.0))

    # Rig motion, 6-DoF.
    T_wc0 = np.eye(4)
    t_dir = rng.normal(size=3)
    t_rel = t_dir / np.linalg.norm(t_dir) * z0 * _loguniform(rng, 0.02, 0.2)
    ang = np.clip(rng.normal(0.0, np.deg2rad(1.5), 3), -np.deg2rad(4), np.deg2rad(4))
    T_wc1 = make_T(rot_xyz(*ang), t_rel)
    T_c1w = np.linalg.inv(T_wc1)

    objects = [SceneObject()]
    boxes: list[Box] = []
    # Background slab (box 0, see module docstring).
    R_bg = rot_xyz(*np.deg2rad(rng.uniform(-10, 10, 2)), float(rng.uniform(-np.pi, np.pi)))
    tex = lay.photo()
    half_bg = np.array([2.5 * z_bg, 2.5 * z_bg, 0.01 * z_bg])
    texel = _texel(bank, tex, (_XN[1] - _XN[0]) * z_bg, look_rng)
    boxes.append(Box(0, make_T(R_bg, np.array([0.0, 0.0, z_bg + 0.01 * z_bg])), half_bg,
                     lay.looks(tex, texel, R_bg)))

    n_layers = int(rng.integers(4, 12))
    p_move = 0.0 if rng.random() < 0.2 else float(rng.uniform(0.3, 0.6))
    moving_cover = 0.0
    span_x, span_y = _XN[1] - _XN[0], _YN[1] - _YN[0]
    for i in range(n_layers):
        kind = str(rng.choice(["plane", "box", "sheet"], p=[0.4, 0.3, 0.3]))
        z = z0 if i == 0 else _loguniform(rng, z0, 0.8 * z_bg)
        a = _loguniform(rng, 0.15, 0.6)
        w = a * span_x * z
        h = min(w * _loguniform(rng, 0.5, 2.0), 1.5 * span_y * z)
        inner = 0.25 if i == 0 else -0.1  # the nearest layer stays well inside the image
        xn = rng.uniform(_XN[0] + inner * span_x, _XN[1] - inner * span_x)
        yn = rng.uniform(_YN[0] + inner * span_y, _YN[1] - inner * span_y)
        if kind == "box":
            R = rot_xyz(*rng.uniform(-np.pi, np.pi, 3))
        else:
            R = rot_xyz(*np.deg2rad([rng.uniform(-40, 40), rng.uniform(-50, 50),
                                     rng.uniform(-25, 25)]))
        parts = _parts(kind, rng, lay, w, h)
        # Slide the layer along its centre ray so its nearest point is at depth >= z0 (the
        # nearest layer: exactly z0).
        R4 = make_T(R, np.zeros(3))
        dz = min(_corners(R4 @ T, half)[:, 2].min() for T, half, _ in parts)
        s = z0 - dz if i == 0 else max(z, z0 - dz)  # depth of the layer origin
        T_wl = make_T(R, np.array([xn * s, yn * s, s]))

        obj = 0
        cover = min(1.0, w / (z * span_x)) * min(1.0, h / (z * span_y))
        if rng.random() < p_move and moving_cover + cover <= 0.4:
            D = _motion(rng, T_wl, _sample_points(parts), s, T_c1w)
            if D is not None:
                objects.append(SceneObject(T_wl, D))
                obj = len(objects) - 1
                moving_cover += cover
        for T_lp, half, look in parts:
            T_ob = T_lp if obj else T_wl @ T_lp
            R_wb = (T_wl @ T_lp)[:3, :3]
            sheet = look.pop("sheet", False)
            shade = lay.shade(-R[:, 2]) if sheet else None
            boxes.append(Box(obj, T_ob, half, lay.looks(R_wb=R_wb, shade=shade, **look)))
    return Scene([], boxes, objects, road=(0.0, 0.0, 0.0, 0.0)), T_wc0, T_wc1


def render_layers(index: int, seed: int, size: tuple[int, int] = (375, 1242)) -> SynthPair:
    """Render layered scene ``index`` of the data set made with ``seed``.

    Like :func:`effiscene.synth.render.render_pair`: the scene, motions,
    textures and noise all come from ``scene_rng(seed, index, ·)`` (streams of
    their own), so scene ``index`` never depends on the other scenes or on
    the order they are made in.

    Returns:
        :class:`~effiscene.synth.render.SynthPair` at ``size``.
    """
    size = (int(size[0]), int(size[1]))
    bank = layer_bank()
    scene, T_wc0, T_wc1 = sample_layer_scene(scene_rng(seed, index, _STREAM),
                                             scene_rng(seed, index, _STREAM + 5), bank, size)
    noise = [scene_rng(seed, index, _STREAM + 1 + k) for k in range(4)]
    return render_scene(scene, T_wc0, T_wc1, size, bank, noise)

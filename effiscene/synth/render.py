"""Vectorised numpy ray casting of the synthetic street, and exact ground truth.

Rendering: for every pixel (centre at integer coordinates) the ray
``d_c = ((u − cx)/fx, (v − cy)/fy, 1)`` of the camera is cast against the
scene's planes (ground, back walls, end wall) and boxes (slab test in the box's
own frame, only inside the box's projected screen rectangle). Because
``d_c`` has unit z, the ray parameter of the nearest hit *is* the z-depth.
The hit's face gives the texture coordinates of the surface point in its
object's own frame, so the texture moves with the surface; the colour is a
trilinear mip-mapped lookup × a constant per-face shade, plus a little
independent Gaussian noise per image, rounded to 8 bits.

Ground truth for left t (see :func:`render_pair`): the 3-D point of each pixel
is moved by its object's motion (identity for static surfaces) and projected
into left t+1 → exact flow. A pixel is non-occluded when its target is in the
image and the ray of camera t+1 through the *exact sub-pixel target* first hits
the same face (or the same object within 1e-3 relative depth); the same test
against the right camera at t gives ``disp_noc``. No tolerance on a rasterised
depth map is involved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from effiscene.synth.scene import (
    BASELINE,
    Scene,
    kitti_intrinsics,
    make_T,
    sample_pair_scene,
)
from effiscene.synth.textures import TextureBank, load_bank

__all__ = ["SynthPair", "render_pair", "render_scene", "render_view", "cast", "FLOW_LIMIT",
           "DISP_LIMIT", "NOISE_SIGMA", "scene_rng"]

#: |u|, |v| must stay below this to fit a KITTI flow PNG (value·64 + 2**15 in uint16).
FLOW_LIMIT = 511.0
#: disparity must stay below this to fit a KITTI disparity PNG (value·256 in uint16).
DISP_LIMIT = 255.0
#: standard deviation of the per-image Gaussian noise (before 8-bit rounding).
NOISE_SIGMA = 0.008

_NEAR = 0.05
_EDGES = [(a, b) for a in range(8) for b in range(8) if a < b and bin(a ^ b).count("1") == 1]
_CORNER_SIGNS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]) * 2.0 - 1.0


@dataclass
class SynthPair:
    """One rendered frame pair with exact ground truth (all for the left camera at t).

    Attributes:
        left_t, left_t1, right_t, right_t1: ``(H, W, 3)`` float32 RGB in [0, 1],
            multiples of 1/255 (exactly what an 8-bit PNG holds).
        depth_t: ``(H, W)`` float32 z-depth (metres) of left t; every pixel sees a surface.
        flow: ``(H, W, 2)`` float32 flow left t → left t+1 (u right, v down, pixels).
        valid_occ: ``(H, W)`` bool, flow known (KITTI flow_occ; includes pixels
            leaving the image or occluded at t+1).
        valid_noc: ``(H, W)`` bool, target inside the image and visible at t+1.
        disp: ``(H, W)`` float32 disparity ``fx·B/depth_t`` (pixels).
        valid_disp_occ: ``(H, W)`` bool, disparity written to disp_occ_0.
        valid_disp_noc: ``(H, W)`` bool, also visible in right t (disp_noc_0).
        obj_map: ``(H, W)`` uint8, id 1..k of the moving object seen, 0 = static.
        K: ``(3, 3)`` float64 intrinsics of both cameras (rectified rig).
        baseline: metres; the right camera sits at +baseline along x of the left.
        T_t1_t: ``(4, 4)`` float64, points of left camera t → left camera t+1.
        n_moving: number of moving objects in the scene (some may be off-screen).
    """

    left_t: np.ndarray
    left_t1: np.ndarray
    right_t: np.ndarray
    right_t1: np.ndarray
    depth_t: np.ndarray
    flow: np.ndarray
    valid_occ: np.ndarray
    valid_noc: np.ndarray
    disp: np.ndarray
    valid_disp_occ: np.ndarray
    valid_disp_noc: np.ndarray
    obj_map: np.ndarray
    K: np.ndarray
    baseline: float
    T_t1_t: np.ndarray
    n_moving: int


def scene_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of scene ``index`` under ``seed`` (independent of workers/order)."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    return np.random.default_rng([int(seed), int(index), int(stream)])


# --------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------
def _ray_dirs(K: np.ndarray, T_wc: np.ndarray, u: np.ndarray, v: np.ndarray):
    """World ray directions (3 arrays shaped like u) with unit camera-z."""
    xc = ((u - K[0, 2]) / K[0, 0]).astype(np.float32)
    yc = ((v - K[1, 2]) / K[1, 1]).astype(np.float32)
    R = T_wc[:3, :3].astype(np.float32)
    dx = R[0, 0] * xc + R[0, 1] * yc + R[0, 2]
    dy = R[1, 0] * xc + R[1, 1] * yc + R[1, 2]
    dz = R[2, 0] * xc + R[2, 1] * yc + R[2, 2]
    return dx, dy, dz, xc, yc


def _combo(w: np.ndarray, arrays) -> np.ndarray:
    """``w[0]·a0 + w[1]·a1 + w[2]·a2`` in float32, skipping zero weights (axis-aligned boxes)."""
    out = None
    for wi, ai in zip(w, arrays):
        wi = float(wi)
        if abs(wi) < 1e-12:
            continue
        term = ai * np.float32(wi) if wi != 1.0 else ai.copy()
        out = term if out is None else np.add(out, term, out=out)
    if out is None:
        return np.zeros_like(arrays[0])
    return out


def _screen_rect(T_cw: np.ndarray, T_wb: np.ndarray, half: np.ndarray, K: np.ndarray,
                 W: int, H: int):
    """Pixel rectangle (x0, x1, y0, y1) covering the box, near-plane clipped; None if unseen."""
    corners_b = _CORNER_SIGNS * half
    M = T_cw @ T_wb
    X = corners_b @ M[:3, :3].T + M[:3, 3]
    z = X[:, 2]
    pts = [X[z > _NEAR]]
    for a, b in _EDGES:
        za, zb = z[a], z[b]
        if (za > _NEAR) != (zb > _NEAR):
            s = (_NEAR - za) / (zb - za)
            pts.append((X[a] + s * (X[b] - X[a]))[None])
    P = np.concatenate(pts, axis=0)
    if len(P) == 0:
        return None
    u = K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2]
    v = K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]
    x0, x1 = max(u.min() - 1.0, -1.0), min(u.max() + 1.0, W)
    y0, y1 = max(v.min() - 1.0, -1.0), min(v.max() + 1.0, H)
    if x0 > x1 or y0 > y1:
        return None
    return x0, x1, y0, y1


def cast(scene: Scene, time: int, T_wc: np.ndarray, K: np.ndarray, size: tuple[int, int],
         u: np.ndarray | None = None, v: np.ndarray | None = None, *, _rows=None):
    """Nearest hit along the rays of a camera.

    Args:
        scene: the scene; objects posed at ``time``.
        T_wc: ``(4, 4)`` camera-to-world.
        K: ``(3, 3)`` intrinsics; ``size = (H, W)``.
        u, v: optional 1-D float pixel coordinates of the rays to cast (any
            sub-pixel positions); default: every pixel centre of the image.

    Returns:
        ``(depth, face, dirs)``: z-depth float32 (``inf`` where nothing is hit),
        int32 face id (−1 where nothing), and the world ray directions
        ``(dx, dy, dz, xc, yc)``. Shapes ``(H, W)`` for the full image, else ``(n,)``.
    """
    H, W = size
    grid = u is None and _rows is None
    if _rows is not None:
        u, v, keys = _rows
    elif grid:
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    else:
        if u.ndim != 1 or v.shape != u.shape:
            raise ValueError(f"u, v must be 1-D of one length, got {u.shape} and {v.shape}")
        # Scattered rays: sort by row so a box's rows are one contiguous range.
        keys = np.floor(v).astype(np.int32)
        order = np.argsort(keys, kind="stable")
        lam_s, face_s, dirs_s = cast(scene, time, T_wc, K, size,
                                     _rows=(u[order], v[order], keys[order]))
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        return lam_s[inv], face_s[inv], tuple(d[inv] for d in dirs_s)
    dx, dy, dz, xc, yc = _ray_dirs(K, T_wc, u, v)
    C = T_wc[:3, 3]
    lam = np.full(u.shape, np.inf, np.float32)
    face = np.full(u.shape, -1, np.int32)
    plane_base, box_base = scene.face_base()
    x_c, road_half, curb_half, _ = scene.road
    d_all = (dx, dy, dz)
    f32 = np.float32
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for p, fb in zip(scene.planes, plane_base):
            # Python-float / float32 scalars only, so the arithmetic stays float32.
            den = _combo(p.n, d_all)
            t = f32(p.c - p.n @ C) / den
            hit = (t > _NEAR) & (t < lam)
            np.copyto(lam, t, where=hit)
            if p.kind == "ground":
                ax = np.abs(t * dx + f32(C[0] - x_c))
                fid = np.where(ax < f32(road_half), fb,
                               np.where(ax < f32(curb_half), fb + 1, fb + 2)).astype(np.int32)
                np.copyto(face, fid, where=hit)
            else:
                face[hit] = fb
        T_cw = np.linalg.inv(T_wc)
        for i, (bx, fb) in enumerate(zip(scene.boxes, box_base)):
            T_wb = scene.box_pose(i, time)
            rect = _screen_rect(T_cw, T_wb, bx.half, K, W, H)
            if rect is None:
                continue
            x0, x1, y0, y1 = rect
            if grid:
                c0, c1 = int(np.floor(max(x0, 0))), int(np.ceil(x1)) + 1
                r0, r1 = int(np.floor(max(y0, 0))), int(np.ceil(y1)) + 1
                if c0 >= W or r0 >= H or c1 <= 0 or r1 <= 0:
                    continue
                sel = (slice(r0, min(r1, H)), slice(c0, min(c1, W)))
            else:
                lo = int(np.searchsorted(keys, np.floor(y0), side="left"))
                hi = int(np.searchsorted(keys, np.floor(y1), side="right"))
                if hi <= lo:
                    continue
                us, vs = u[lo:hi], v[lo:hi]
                sel = lo + np.flatnonzero((us >= x0) & (us <= x1) & (vs >= y0) & (vs <= y1))
                if sel.size == 0:
                    continue
            R = T_wb[:3, :3]
            o = R.T @ (C - T_wb[:3, 3])  # camera centre in the box frame
            sub = (dx[sel], dy[sel], dz[sel])
            los, ds = [], []
            tf = None
            for a in range(3):
                d = _combo(R[:, a], sub)  # ray direction along box axis a
                inv = f32(1.0) / d
                t1 = f32(-bx.half[a] - o[a]) * inv
                t2 = f32(bx.half[a] - o[a]) * inv
                lo_a = np.minimum(t1, t2)
                hi_a = np.maximum(t1, t2)
                los.append(lo_a)
                ds.append(d)
                tf = hi_a if tf is None else np.minimum(tf, hi_a, out=tf)
            tn = np.maximum(np.maximum(los[0], los[1]), los[2])
            cur = lam[sel]
            hit = (tn <= tf) & (tn > _NEAR) & (tn < cur)
            k = np.flatnonzero(hit.ravel())
            if k.size == 0:
                continue
            # Entry face of the hits only: the axis whose slab is entered last.
            tk = tn.ravel()[k]
            axis = np.where(los[0].ravel()[k] == tk, 0,
                            np.where(los[1].ravel()[k] == tk, 1, 2)).astype(np.int32)
            dk = np.choose(axis, [d_.ravel()[k] for d_ in ds])
            fsub = face[sel].ravel()
            fsub[k] = fb + 2 * axis + (dk < 0)
            np.copyto(cur, tn, where=hit)
            lam[sel] = cur
            face[sel] = fsub.reshape(cur.shape)
    return lam, face, (dx, dy, dz, xc, yc)


# --------------------------------------------------------------------------
# Shading
# --------------------------------------------------------------------------
def _shade(scene: Scene, bank: TextureBank, tables: dict, T_wc: np.ndarray, K: np.ndarray,
           lam: np.ndarray, face: np.ndarray, dirs) -> np.ndarray:
    """Colour of every hit (flattened), float32 (n, 3), before noise."""
    dx, dy, dz, xc, yc = (a.reshape(-1) for a in dirs)
    lam = lam.reshape(-1)
    f = face.reshape(-1).astype(np.int32)
    C = T_wc[:3, 3].astype(np.float32)
    Px = C[0] + lam * dx
    Py = C[1] + lam * dy
    Pz = C[2] + lam * dz
    A, bb, nrm = tables["A"], tables["b"], tables["normal"]

    def per_face(col: np.ndarray) -> np.ndarray:
        return np.take(np.ascontiguousarray(col), f)

    s = per_face(A[:, 0, 0]) * Px + per_face(A[:, 0, 1]) * Py + per_face(A[:, 0, 2]) * Pz
    s += per_face(bb[:, 0])
    t = per_face(A[:, 1, 0]) * Px + per_face(A[:, 1, 1]) * Py + per_face(A[:, 1, 2]) * Pz
    t += per_face(bb[:, 1])
    dnorm = np.sqrt(dx * dx + dy * dy + dz * dz)
    cos = np.abs(per_face(nrm[:, 0]) * dx + per_face(nrm[:, 1]) * dy + per_face(nrm[:, 2]) * dz)
    cos /= dnorm
    np.maximum(cos, np.float32(0.02), out=cos)
    focal = np.float32(np.sqrt(K[0, 0] * K[1, 1]))
    fp_m = lam * dnorm / (focal * np.sqrt(cos))  # pixel footprint on the surface, metres
    rgb = bank.sample(per_face(tables["tex"].astype(np.int32)), s, t,
                      fp_m / per_face(tables["texel"]))
    shade = tables["shade"][:, None]
    rgb *= np.take(tables["gain"] * shade, f, axis=0)
    rgb += np.take(tables["bias"] * shade, f, axis=0)
    # Lane markings on the road face (face 0), anti-aliased by the pixel footprint.
    x_c, road_half, _, lane_w = scene.road
    road = np.flatnonzero(f == 0)
    if road.size:
        fx = fp_m[road]
        fz = fx / np.sqrt(cos[road])
        xr = Px[road] - np.float32(x_c)
        zr = Pz[road]

        def band(dist, half, fp):
            return np.clip((half - dist) / np.maximum(fp, 1e-4) + 0.5, 0.0, 1.0)

        m = np.mod(zr, 9.0)
        cov = band(np.abs(xr), 0.07, fx) * band(np.abs(m - 1.5), 1.5, fz)
        for edge in (-lane_w, lane_w):
            cov = np.maximum(cov, band(np.abs(xr - edge), 0.08, fx))
        cov = cov[:, None].astype(np.float32)
        paint = np.float32(0.82 * tables["shade"][0])
        rgb[road] = rgb[road] * (1 - cov) + paint * cov
    return rgb


def render_view(scene: Scene, bank: TextureBank, time: int, T_wc: np.ndarray, K: np.ndarray,
                size: tuple[int, int], noise_rng: np.random.Generator,
                tables: dict | None = None):
    """Render one camera: ``(image (H, W, 3) float32 multiple of 1/255, depth (H, W), face (H, W))``."""
    H, W = size
    tables = scene.face_tables(time) if tables is None else tables
    lam, face, dirs = cast(scene, time, T_wc, K, size)
    if (face < 0).any():  # cannot happen with the end wall; keep the image defined anyway
        lam = np.where(face < 0, np.float32(1e3), lam)
        face = np.where(face < 0, 0, face)
    rgb = _shade(scene, bank, tables, T_wc, K, lam, face, dirs).reshape(H, W, 3)
    rgb += noise_rng.standard_normal((H, W, 3), dtype=np.float32) * np.float32(NOISE_SIGMA)
    np.clip(rgb, 0.0, 1.0, out=rgb)
    img = np.round(rgb * 255.0).astype(np.float32) / np.float32(255.0)
    return img, lam, face


def _visible(scene: Scene, time: int, T_wc: np.ndarray, K: np.ndarray, size, u, v,
             face_src: np.ndarray, depth_src: np.ndarray, face_obj: np.ndarray) -> np.ndarray:
    """Whether the ray through sub-pixel (u, v) first hits face ``face_src`` at ``depth_src``."""
    lam, face, _ = cast(scene, time, T_wc, K, size, u.astype(np.float32), v.astype(np.float32))
    same_face = face == face_src
    near = np.abs(lam - depth_src) <= 1e-3 * depth_src + 1e-3
    same_obj = (face >= 0) & (face_obj[np.maximum(face, 0)] == face_obj[face_src])
    return same_face | (same_obj & near)


def render_pair(index: int, seed: int, size: tuple[int, int] = (375, 1242)) -> SynthPair:
    """Render scene ``index`` of the data set made with ``seed``.

    The scene, camera motion, textures and noise all come from
    ``scene_rng(seed, index)``, so a scene never depends on which other scenes
    were made or in which order (byte-identical for the same arguments).

    Args:
        index: scene number (>= 0).
        seed: data-set seed (>= 0).
        size: ``(H, W)`` of the images; K is KITTI's scaled to it
            (:func:`effiscene.synth.scene.kitti_intrinsics`).

    Returns:
        :class:`SynthPair` (arrays at ``size``).
    """
    bank = load_bank()
    scene, T_wc0, T_wc1 = sample_pair_scene(scene_rng(seed, index), bank)
    noise = [scene_rng(seed, index, 1 + k) for k in range(4)]
    return render_scene(scene, T_wc0, T_wc1, size, bank, noise)


def render_scene(scene: Scene, T_wc0: np.ndarray, T_wc1: np.ndarray, size: tuple[int, int],
                 bank: TextureBank, noise: list[np.random.Generator]) -> SynthPair:
    """Render the four views of any sampled scene and its exact ground truth.

    This is the part of :func:`render_pair` shared by every scene family: the
    street sampler and the layered one (:mod:`effiscene.synth.layers`) only
    differ in how they make ``scene`` and the camera poses.

    Args:
        scene: the scene (planes, boxes, objects).
        T_wc0, T_wc1: ``(4, 4)`` camera-to-world of the left camera at t and t+1.
        size: ``(H, W)``; K is KITTI's scaled to it.
        bank: the texture bank the scene's face looks index.
        noise: four generators, the image noise of left t, right t, left t+1, right t+1.

    Returns:
        :class:`SynthPair` (arrays at ``size``).
    """
    H, W = int(size[0]), int(size[1])
    K = kitti_intrinsics((H, W))
    B = BASELINE
    to_right = make_T(np.eye(3), np.array([B, 0.0, 0.0]))
    tab0, tab1 = scene.face_tables(0), scene.face_tables(1)
    face_obj = scene.face_objects()

    left_t, lam0, face0 = render_view(scene, bank, 0, T_wc0, K, (H, W), noise[0], tab0)
    right_t, _, _ = render_view(scene, bank, 0, T_wc0 @ to_right, K, (H, W), noise[1], tab0)
    left_t1, _, _ = render_view(scene, bank, 1, T_wc1, K, (H, W), noise[2], tab1)
    right_t1, _, _ = render_view(scene, bank, 1, T_wc1 @ to_right, K, (H, W), noise[3], tab1)

    # --- exact flow: move each surface point with its object, project into t+1.
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = lam0.astype(np.float64)
    Xc = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    Pw = Xc @ T_wc0[:3, :3].T + T_wc0[:3, 3]
    obj = face_obj[face0]
    for k in range(1, len(scene.objects)):
        m = obj == k
        if m.any():
            o = scene.objects[k]
            M = o.pose(1) @ np.linalg.inv(o.pose(0))
            Pw[m] = Pw[m] @ M[:3, :3].T + M[:3, 3]
    T_c1w = np.linalg.inv(T_wc1)
    X1 = Pw @ T_c1w[:3, :3].T + T_c1w[:3, 3]
    z1 = X1[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u1 = K[0, 0] * X1[..., 0] / z1 + K[0, 2]
        v1 = K[1, 1] * X1[..., 1] / z1 + K[1, 2]
    flow = np.stack([u1 - u, v1 - v], -1)
    valid_occ = (
        np.isfinite(depth) & (z1 > _NEAR) & (np.abs(flow) < FLOW_LIMIT).all(-1)
    )
    flow = np.where(valid_occ[..., None], flow, 0.0).astype(np.float32)
    inside = valid_occ & (u1 >= 0) & (u1 <= W - 1) & (v1 >= 0) & (v1 <= H - 1)
    idx = np.flatnonzero(inside)
    vis = _visible(scene, 1, T_wc1, K, (H, W), u1.reshape(-1)[idx], v1.reshape(-1)[idx],
                   face0.reshape(-1)[idx], z1.reshape(-1)[idx].astype(np.float32), face_obj)
    valid_noc = np.zeros(H * W, bool)
    valid_noc[idx[vis]] = True
    valid_noc = valid_noc.reshape(H, W)

    # --- disparity, and visibility in the right image at t.
    disp = (K[0, 0] * B / depth).astype(np.float32)
    valid_disp_occ = np.isfinite(depth) & (disp < DISP_LIMIT) & (disp > 0)
    ur = u - disp
    inside_r = valid_disp_occ & (ur >= 0)
    idx = np.flatnonzero(inside_r)
    vis = _visible(scene, 0, T_wc0 @ to_right, K, (H, W), ur.reshape(-1)[idx],
                   v.reshape(-1)[idx], face0.reshape(-1)[idx], lam0.reshape(-1)[idx], face_obj)
    valid_disp_noc = np.zeros(H * W, bool)
    valid_disp_noc[idx[vis]] = True
    valid_disp_noc = valid_disp_noc.reshape(H, W)
    disp = np.where(valid_disp_occ, disp, 0.0).astype(np.float32)

    obj_map = obj.astype(np.uint8)
    T_t1_t = T_c1w @ T_wc0
    return SynthPair(
        left_t=left_t, left_t1=left_t1, right_t=right_t, right_t1=right_t1,
        depth_t=lam0.astype(np.float32), flow=flow, valid_occ=valid_occ, valid_noc=valid_noc,
        disp=disp, valid_disp_occ=valid_disp_occ, valid_disp_noc=valid_disp_noc,
        obj_map=obj_map, K=K, baseline=B, T_t1_t=T_t1_t, n_moving=len(scene.objects) - 1,
    )

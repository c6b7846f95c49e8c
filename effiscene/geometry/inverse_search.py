"""F^o refined by a patch inverse search started from the network's flow (OpenCV's DIS).

The FastFlowCNN's flow is right to about a pixel on real photographs and keeps its learned
prior where it cannot match; DIS (dense inverse search) is right to a fraction of a pixel
where there is texture, but it starts from zero at a coarse level, so large motions and
textureless regions defeat it, and on a pair of flat noisy frames it matches the noise
(models/README.md: up to 31.5 px of invented motion). Started from the network's flow
(``calc`` with an initial flow), it keeps the network's reach and gains its precision; its
spatial propagation carries good vectors a few patches into the weakly textured regions around
them. :data:`DIS_SEARCHES` names the two searches on offer: ``"dis"`` stops at 1/2 of the
working size; ``"dis-fine"``, the networks' default, goes down to the working size itself,
which is more precise on real photographs.

Where the frame has no texture within reach (:func:`texture_weight`: no pixel within
:data:`DIS_TEXTURE_REACH` px whose local gradient energy exceeds :data:`DIS_TEXTURE_MIN`), the
search has nothing to match but noise: there F^o is the network's flow refined by the
variational energy alone (:func:`effiscene.geometry.variational.refine_flow_variational`, the
previous default), blended linearly over one more reach, and likewise where the flow leaves the
frame. Those pixels also get the search's correction of the trusted pixels next to them
(:func:`extend_correction`), at most :data:`DIS_EXTEND_MAX` px of it. A frame textured everywhere
skips that second refinement. ``Pipeline(flow_refine="dis-fine")`` (``--flow-refine dis-fine``, the
networks' default) or ``"dis"`` applies it at the working size. The levels, the gate and the
iteration counts were picked on the tuning split (models/README.md, "F^o refined by a patch
inverse search" and "The search down to the working size").
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import numpy as np

from .cv_cache import cached
from .lk import gray_pair

__all__ = [
    "DisSearch", "DIS_SEARCHES", "DIS_TEXTURE_WINDOW", "DIS_TEXTURE_MIN", "DIS_TEXTURE_REACH",
    "DIS_NOISE_FACTOR", "DIS_INSIDE_MARGIN", "DIS_EXTEND_WINDOW", "DIS_EXTEND_MAX", "extend_correction",
    "texture_energy", "noise_energy", "texture_weight", "inside_weight", "refine_flow_dis",
]

class DisSearch(NamedTuple):
    """One configuration of DIS's search: its finest and coarsest pyramid levels (0 = the working
    size itself, 1 = half of it, ...), its patch stride (px; the patches are the medium preset's
    8 px), its gradient-descent iterations per patch, and its own variational-refinement
    iterations per level."""

    scales: tuple[int, int]
    patch_stride: int
    descent_iterations: int
    variational_iterations: int


#: The searches :func:`refine_flow_dis` offers, by the ``flow_refine`` name that selects them.
#:
#: - ``"dis"``: the medium preset at 1/2 and 1/4. Down to the full size, the medium preset
#:   measured better on the real tuning pairs, but its flow stage cost 61 ms more than the
#:   default's instead of 16 (`benchmarks/bench_options.py`).
#: - ``"dis-fine"``: down to the working size, from 1/2. The network's flow is right to about a
#:   pixel, within a patch's reach, so no coarser level is needed. The medium preset at these
#:   levels took 41 ms a search on two threads, against 11.5 for ``"dis"``; these settings take
#:   17–20 ms. They were picked on the real tuning pairs: homography 0.229 → 0.143 px, layered
#:   0.799 → 0.549. With both searches' DIS objects kept per thread (:mod:`effiscene.geometry.cv_cache`),
#:   the pipeline measured 4–8 ms a frame slower than with ``"dis"`` on two cores. The grid and the
#:   figures are in models/README.md, "The search down to the working size".
DIS_SEARCHES = {
    "dis": DisSearch((1, 2), 3, 25, 5),
    "dis-fine": DisSearch((0, 1), 5, 12, 2),
}

#: The texture gate: the mean over a ``DIS_TEXTURE_WINDOW`` square of the squared central-
#: difference gradient ``((I(x+1) − I(x−1)) / 2)² + (…y…)²`` of the 8-bit grey frame t. The real
#: checks' flat frames with 2/255 noise (made at 375×1242, then resized) measure at most 0.53
#: here, the same noise made at the working size up to 3.2, the white background of a real
#: photograph 0.5–1.5 with texture a few patches away, texture tens to thousands.
DIS_TEXTURE_WINDOW = 9
#: grey levels²: above it a pixel is textured.
DIS_TEXTURE_MIN = 2.0
#: pixels of the working size: the search is trusted up to this far from a textured pixel, and
#: given way to the variational refinement linearly over as far again.
DIS_TEXTURE_REACH = 24.0
#: The gate also asks the energy to exceed ``DIS_NOISE_FACTOR`` × the local noise energy
#: (:func:`noise_energy`). White noise matches it (ratio about 1; at most 3.3 inside and 4.2 at the
#: border of 80 flat 96×240 frames with 2–10/255 noise), texture does not (a mean of 75–160 over
#: the textured pixels of the real tuning photographs at the working size; 5 keeps 98.6–99.6 %
#: of them). Without it, flat frames with 2/255 noise made at the working size itself passed the
#: fixed threshold and the search invented 8.5 px of motion there (models/README.md).
DIS_NOISE_FACTOR = 5.0
#: pixels: the search is trusted only where the starting flow ends at least this far inside frame
#: t+1, and given way to the variational refinement over as far again outside it. A pixel that
#: leaves the frame has nothing to match there (the image borders of a forward-moving camera).
DIS_INSIDE_MARGIN = 4.0
#: Where the search gives way (out of the frame, far from texture), the variational flow gets the
#: search's correction of its trusted neighbours (:func:`extend_correction`): their mean over a
#: ``DIS_EXTEND_WINDOW``-px square, weighted by the trust, at most ``DIS_EXTEND_MAX`` px long. The
#: network's bias is smooth where the scene is, and a search that cannot see a pixel corrects its
#: neighbours. Unbounded, the extended correction made the street tuning scenes' F^o 3–4 % worse:
#: their fast-moving road leaves the frame, and the search's corrections near its edge are large.
#: Bounded at 2 px, the real tuning pairs went from 0.143 to 0.131 px on the homographies and from
#: 0.549 to 0.532 on the layered pairs; the streets stayed within 0.2 % (models/README.md,
#: "The search's correction carried past its edge").
DIS_EXTEND_WINDOW = 15
DIS_EXTEND_MAX = 2.0


def texture_energy(gray: np.ndarray, window: int = DIS_TEXTURE_WINDOW) -> np.ndarray:
    """The local gradient energy of an 8-bit grey ``(H, W)`` frame (see :data:`DIS_TEXTURE_WINDOW`), float32."""
    import cv2

    g = np.asarray(gray, dtype=np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
    return cv2.boxFilter(gx * gx + gy * gy, -1, (int(window), int(window)))


def noise_energy(gray: np.ndarray, window: int = DIS_TEXTURE_WINDOW) -> np.ndarray:
    """What white noise alone would give :func:`texture_energy` at each pixel of an 8-bit grey frame:
    the mean over the same window of the squared response to ``[[1, −2, 1], [−2, 4, −2], [1, −2, 1]]``,
    over 36. That mask is the product of two second differences: it cancels smooth shading and
    straight edges, and scales white noise of variance σ² to 36σ², whose gradient energy here is σ²
    (Immerkær's noise estimator, taken locally); float32 ``(H, W)``."""
    import cv2

    mask = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    r = cv2.filter2D(np.asarray(gray, dtype=np.float32), -1, mask)
    return cv2.boxFilter(r * r, -1, (int(window), int(window))) * np.float32(1.0 / 36.0)


def texture_weight(gray: np.ndarray, *, min_energy: float = DIS_TEXTURE_MIN,
                   reach: float = DIS_TEXTURE_REACH, noise_factor: float = DIS_NOISE_FACTOR) -> np.ndarray:
    """How far the search is trusted at each pixel of an 8-bit grey frame: 1 within ``reach`` px of a
    textured pixel, falling linearly to 0 at ``2 × reach`` (and 0 everywhere on a frame with none);
    ``(H, W)`` float32. Textured: :func:`texture_energy` above ``min_energy`` and above
    ``noise_factor`` × :func:`noise_energy`."""
    import cv2

    energy = texture_energy(gray)
    textured = (energy > float(min_energy)) & (energy > float(noise_factor) * noise_energy(gray))
    if not textured.any():
        return np.zeros(textured.shape, np.float32)
    dist = cv2.distanceTransform((~textured).astype(np.uint8), cv2.DIST_L2, 3)
    return np.clip(2.0 - dist / float(reach), 0.0, 1.0).astype(np.float32)


def inside_weight(flow: np.ndarray, margin: float = DIS_INSIDE_MARGIN) -> np.ndarray:
    """1 where ``flow`` (H, W, 2) ends at least ``margin`` px inside the frame, falling linearly to 0
    at ``margin`` px outside it (and beyond); ``(H, W)`` float32."""
    H, W = flow.shape[:2]
    x = np.arange(W, dtype=np.float32)[None, :] + flow[..., 0]
    y = np.arange(H, dtype=np.float32)[:, None] + flow[..., 1]
    depth = np.minimum(x, np.float32(W - 1) - x)  # px inside the frame
    np.minimum(depth, y, out=depth)
    np.minimum(depth, np.float32(H - 1) - y, out=depth)
    m = np.float32(margin)
    depth += m
    depth *= np.float32(0.5) / m
    return np.clip(depth, 0.0, 1.0, out=depth)


def extend_correction(corr: np.ndarray, trust: np.ndarray, window: int = DIS_EXTEND_WINDOW,
                      max_px: float = DIS_EXTEND_MAX) -> np.ndarray:
    """The correction ``corr`` (H, W, 2) carried to every pixel from the trusted ones around it: the
    ``trust``-weighted mean of ``corr`` over a ``window``-px square (0 where no pixel in it is
    trusted), shortened to at most ``max_px`` px; float32 (H, W, 2). It is computed at half the
    size and brought back bilinearly, a smooth field where the trust is 0 (at the full size: the
    same figures on the real tuning pairs, 1.9 ms against 1.2 at 192×624)."""
    import cv2

    from effiscene.runtime.backends import resize_image

    H, W = trust.shape
    t = np.ascontiguousarray(trust, dtype=np.float32)
    weighted = cv2.multiply(np.ascontiguousarray(corr, dtype=np.float32), cv2.merge([t, t]))
    half = (max(1, H // 2), max(1, W // 2))
    box = (max(1, int(window) // 2),) * 2
    den, num = (cv2.boxFilter(resize_image(x, half), -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
                for x in (t, weighted))
    floor = 1e-3  # the trust summed over the window below which nothing is carried
    inv = cv2.divide(1.0, cv2.max(den, floor))
    inv[den <= np.float32(floor)] = 0.0
    ex, ey = (cv2.multiply(c, inv) for c in cv2.split(num))
    # the length by single rounded operations: cv2.magnitude's fused multiply-add runs on some
    # elements and not others, by their memory alignment, so its last bit changes from call to call
    length = cv2.sqrt(cv2.add(cv2.multiply(ex, ex), cv2.multiply(ey, ey)))
    scale = cv2.min(cv2.divide(float(max_px), cv2.max(length, 1e-6)), 1.0)
    return resize_image(cv2.merge([cv2.multiply(ex, scale), cv2.multiply(ey, scale)]), (H, W))


def _make_dis(search: DisSearch) -> Any:
    import cv2

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    finest, coarsest = search.scales
    dis.setFinestScale(int(finest))
    if hasattr(dis, "setCoarsestScale"):  # OpenCV >= 4.13; older ones pick the coarsest level by size
        dis.setCoarsestScale(int(coarsest))
    dis.setPatchStride(int(search.patch_stride))
    dis.setGradientDescentIterations(int(search.descent_iterations))
    dis.setVariationalRefinementIterations(int(search.variational_iterations))
    return dis


def _search(g0: np.ndarray, g1: np.ndarray, flow: np.ndarray, search: DisSearch) -> np.ndarray:
    # this thread's DIS for the configuration and size, its buffers kept from the last call
    dis = cached(("dis", search, g0.shape), lambda: _make_dis(search))
    # calc starts from the flow it is given (of the frames' size, float32) and writes into it
    return dis.calc(g0, g1, np.array(flow, dtype=np.float32, order="C", copy=True))


def refine_flow_dis(img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray, *,
                    smooth: np.ndarray | Callable[[], np.ndarray] | None = None,
                    search: str = "dis") -> np.ndarray:
    """Refine ``flow`` (t → t+1) by DIS's patch inverse search started from it, where frame t has texture.

    Args:
        img_t, img_t1: ``(H, W, 3)`` RGB (float in [0, 1] or uint8) or ``(H, W)`` grey frames.
        flow: ``(H, W, 2)`` flow in pixels, the starting point (non-finite values start at 0).
        smooth: the variational refinement of ``flow`` on the same frames, where the caller
            already has it (the pipeline does: PnP reads it), or a function that returns it,
            called after the search (the pipeline's runs the refinement in another thread
            meanwhile); computed here when needed and absent.
        search: a name in :data:`DIS_SEARCHES`.

    Returns:
        the refined ``(H, W, 2)`` float32 flow (a new array): the search's where the product ``w``
        of :func:`texture_weight` and :func:`inside_weight` is 1; elsewhere the variational
        refinement's plus ``w`` × the search's correction of it plus ``1 − w`` × that correction
        carried from the trusted pixels nearby (:func:`extend_correction`).

    Raises:
        ValueError: shapes that do not agree, or an unknown ``search``.
    """
    from .variational import refine_flow_variational

    if search not in DIS_SEARCHES:
        raise ValueError(f"search must be one of {tuple(DIS_SEARCHES)}, got {search!r}")
    config = DIS_SEARCHES[search]
    f = np.array(flow, dtype=np.float32, copy=True)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {f.shape}")
    g0, g1 = gray_pair(img_t, img_t1, f.shape[:2], ("img_t", "img_t1"), "flow")
    f[~np.isfinite(f)] = 0.0
    w = texture_weight(g0) * inside_weight(f)
    if w.min() >= 1.0:
        return _search(g0, g1, f, config)
    out = _search(g0, g1, f, config) if w.max() > 0.0 else None
    if smooth is None:
        smooth = refine_flow_variational(g0, g1, f)
    elif callable(smooth):
        smooth = smooth()
    if np.shape(smooth) != f.shape:
        raise ValueError(f"smooth must have the flow's shape {f.shape}, got {np.shape(smooth)}")
    smooth = np.asarray(smooth, dtype=np.float32)
    if out is None:
        return smooth.copy()
    out -= smooth  # the search's correction of the variational flow
    ext = extend_correction(out, w)
    out *= w[..., None]
    ext *= (np.float32(1.0) - w)[..., None]
    out += ext
    out += smooth
    return out

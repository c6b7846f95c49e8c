"""Natural-image textures for the synthetic scenes, with mip-mapped trilinear sampling.

The photographs are the sample images that ship inside the scikit-image wheel
(``skimage/data/*.png|jpg``), read straight from the installed package folder
with OpenCV (scikit-image itself is never imported). The motorcycle stereo pair
is reserved for evaluation and is never used as a texture. When scikit-image is
not installed, a deterministic procedural bank (band-limited noise) is used
instead and :attr:`TextureBank.natural` is ``False``. Any other list of
photograph files makes a bank the same way with :func:`load_photo_bank` (the
layered scene family's training photographs).

Every texture is normalised (mean ~0.5, std ~0.2 over all channels, so its
colours stay; a per-face tint is applied when rendering),
resized to power-of-two sides (128–512) and mip-mapped by exact 2×2 box
halving, so a texel of level L covers 2**L texels of level 0 with centres
aligned (``s_L = (s_0 + 0.5) / 2**L - 0.5``). All levels of all textures are
packed into one flat ``(N, 3)`` float32 array. Two samplers read it, both
trilinear (bilinear in the two mip levels around ``log2(footprint)``, then
blended) with mirrored repetition (period 2·w), so textures tile without
seams: :meth:`TextureBank.sample`, which the renderer uses, taps a uint8
atlas of every level with ``cv2.remap``; :meth:`TextureBank.sample_reference`
gathers the same 8-bit texels in numpy and is the tests' reference.

Texture coordinates (s, t) are in level-0 texels: s along the texture's
columns, t along its rows.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = [
    "TextureBank",
    "load_bank",
    "load_photo_bank",
    "pack_bank",
    "TEXTURE_FILES",
    "GROUP_ROAD",
    "GROUP_SIDEWALK",
    "GROUP_FACADE",
    "GROUP_OBJECT",
]

# file name -> is_colour. page.png is left out (its ICC profile makes libpng warn).
TEXTURE_FILES: tuple[str, ...] = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "cell.png",
    "chelsea.png",
    "coffee.png",
    "coins.png",
    "grass.png",
    "gravel.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "moon.png",
    "retina.jpg",
    "rocket.jpg",
    "text.png",
)
_RESERVED = ("motorcycle_left.png", "motorcycle_right.png")

# Which textures suit which surface (indices into TEXTURE_FILES, by name).
GROUP_ROAD = ("gravel.png", "moon.png", "grass.png")
GROUP_SIDEWALK = ("brick.png", "gravel.png", "coins.png", "grass.png", "cell.png")
GROUP_FACADE = (
    "astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "ihc.png",
    "retina.jpg", "rocket.jpg", "text.png", "coins.png", "hubble_deep_field.jpg",
    "cell.png",
)
GROUP_OBJECT = (
    "astronaut.png", "chelsea.png", "coffee.png", "rocket.jpg", "ihc.png", "retina.jpg",
    "camera.png", "coins.png", "brick.png",
)

_LEVELS = 6  # level 5 is 1/32 of the base: sides must be divisible by 32


@dataclass(frozen=True)
class TextureBank:
    """All textures, all mip levels, packed for vectorised sampling.

    Attributes:
        names: texture names, index = texture id.
        flat: ``(N, 3)`` float32 RGB texels of every level of every texture
            (``packed`` holds the same as RGBA8 in one uint32 per texel, used for sampling).
        offset: ``(T, L)`` int64 start row of (texture, level) in ``flat``.
        width, height: ``(T, L)`` int64 size of each level.
        levels: number of mip levels L.
        natural: ``True`` when the scikit-image photographs were found.
    """

    names: tuple[str, ...]
    flat: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    levels: int
    natural: bool
    packed: np.ndarray = field(init=False, repr=False)
    log2w: np.ndarray = field(init=False, repr=False)
    log2h: np.ndarray = field(init=False, repr=False)
    offset32: np.ndarray = field(init=False, repr=False)
    atlas: np.ndarray = field(init=False, repr=False)
    atlas_x: np.ndarray = field(init=False, repr=False)
    atlas_y: np.ndarray = field(init=False, repr=False)
    atlas_w: np.ndarray = field(init=False, repr=False)
    atlas_h: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.flat.shape[0] >= 2**31:
            raise ValueError(f"texture bank too large for int32 indices: {self.flat.shape}")
        rgba = np.zeros((self.flat.shape[0], 4), np.uint8)
        rgba[:, :3] = np.round(np.clip(self.flat, 0.0, 1.0) * 255.0)
        object.__setattr__(self, "packed", rgba.view(np.uint32).ravel())
        object.__setattr__(self, "log2w", np.log2(self.width).astype(np.int32))
        object.__setattr__(self, "log2h", np.log2(self.height).astype(np.int32))
        object.__setattr__(self, "offset32", self.offset.astype(np.int32))
        self._build_atlas()

    def _build_atlas(self) -> None:
        """One uint8 RGB image holding every level of every texture, each tile with a
        1-texel replicated border, so bilinear taps at the mirror fold are exact."""
        T, L = self.width.shape
        col_w = int(self.width[:, 0].max()) + 2
        heights = [int(self.height[:, lv].max()) + 2 for lv in range(L)]
        ys = np.cumsum([0] + heights[:-1])
        atlas = np.zeros((int(sum(heights)), T * col_w, 3), np.uint8)
        ax = np.zeros((T, L), np.float32)
        ay = np.zeros((T, L), np.float32)
        for i in range(T):
            for lv in range(L):
                w, h, off = int(self.width[i, lv]), int(self.height[i, lv]), int(self.offset[i, lv])
                tile = np.round(np.clip(self.flat[off:off + w * h], 0, 1) * 255).astype(np.uint8)
                tile = cv2.copyMakeBorder(tile.reshape(h, w, 3), 1, 1, 1, 1, cv2.BORDER_REPLICATE)
                x0, y0 = i * col_w, int(ys[lv])
                atlas[y0:y0 + h + 2, x0:x0 + w + 2] = tile
                ax[i, lv], ay[i, lv] = x0 + 1, y0 + 1
        if max(atlas.shape[:2]) >= 32767:
            raise ValueError(f"texture atlas too large for cv2.remap: {atlas.shape}")
        object.__setattr__(self, "atlas", atlas)
        object.__setattr__(self, "atlas_x", ax)
        object.__setattr__(self, "atlas_y", ay)
        object.__setattr__(self, "atlas_w", self.width.astype(np.float32))
        object.__setattr__(self, "atlas_h", self.height.astype(np.float32))

    def ids(self, group: tuple[str, ...]) -> np.ndarray:
        """Texture ids of the names in ``group`` that the bank holds (all ids if none)."""
        ids = [self.names.index(n) for n in group if n in self.names]
        return np.asarray(ids if ids else range(len(self.names)), dtype=np.int64)

    def sample(
        self, tex: np.ndarray, s: np.ndarray, t: np.ndarray, footprint: np.ndarray
    ) -> np.ndarray:
        """Trilinear, mirror-repeated lookup (``cv2.remap`` on the padded atlas).

        Args:
            tex: ``(n,)`` integer texture ids.
            s, t: ``(n,)`` float32 texture coordinates in level-0 texels (column, row).
            footprint: ``(n,)`` size of the screen pixel in level-0 texels; selects
                the mip level ``log2(footprint)`` (blend of the two nearest).

        Returns:
            ``(n, 3)`` float32 RGB in [0, 1]. Same as :meth:`sample_reference` up to
            OpenCV's 1/32-texel weight quantisation and 8-bit rounding per level.
        """
        a = self._mip_blend(self._remap, tex, s, t, footprint)
        a *= np.float32(1.0 / 255.0)
        return a

    def _mip_blend(self, lookup, tex, s, t, footprint) -> np.ndarray:
        """Check shapes, then blend ``lookup`` at the two mip levels around ``log2(footprint)``.

        ``lookup(tex, level, s, t) -> (n, C)`` float32 in [0, 255] is the bilinear
        tap of one level (:meth:`_remap` or :meth:`_bilinear`); the result is
        ``(n, C)`` float32 in [0, 255], ``(0, 3)`` for no samples.
        """
        tex = np.asarray(tex)
        if not (tex.shape == s.shape == t.shape == footprint.shape) or tex.ndim != 1:
            raise ValueError(
                f"tex, s, t, footprint must be 1-D of one length, got {tex.shape}, "
                f"{s.shape}, {t.shape}, {footprint.shape}"
            )
        if tex.shape[0] == 0:
            return np.zeros((0, 3), np.float32)
        tex = tex.astype(np.int32, copy=False)
        lev = np.log2(np.maximum(footprint, np.float32(1e-6)).astype(np.float32))
        np.clip(lev, 0.0, self.levels - 1.0, out=lev)
        l0 = np.minimum(lev.astype(np.int32), np.int32(self.levels - 2))
        frac = (lev - l0)[:, None]
        s = s.astype(np.float32, copy=False)
        t = t.astype(np.float32, copy=False)
        a = lookup(tex, l0, s, t)
        b = lookup(tex, l0 + np.int32(1), s, t)
        b -= a
        b *= frac
        a += b
        return a

    def _remap(self, tex: np.ndarray, lev: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Bilinear lookup at one level per sample via ``cv2.remap``: ``(n, 3)`` float32 in [0, 255]."""
        k = tex * np.int32(self.levels) + lev
        scale = np.ldexp(np.float32(1.0), -lev).astype(np.float32)
        w = self.atlas_w.ravel()[k]
        h = self.atlas_h.ravel()[k]
        mx = _fold((s + np.float32(0.5)) * scale - np.float32(0.5), w)
        mx += self.atlas_x.ravel()[k]
        my = _fold((t + np.float32(0.5)) * scale - np.float32(0.5), h)
        my += self.atlas_y.ravel()[k]
        n = mx.shape[0]
        cols = 1024
        rows = -(-n // cols)
        pad = rows * cols - n
        if pad:
            mx = np.concatenate([mx, np.zeros(pad, np.float32)])
            my = np.concatenate([my, np.zeros(pad, np.float32)])
        out = cv2.remap(self.atlas, mx.reshape(rows, cols), my.reshape(rows, cols),
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 3)[:n].astype(np.float32)

    def sample_reference(
        self, tex: np.ndarray, s: np.ndarray, t: np.ndarray, footprint: np.ndarray
    ) -> np.ndarray:
        """Pure-numpy trilinear, mirror-repeated lookup (reference for :meth:`sample`).

        Args:
            tex: ``(n,)`` integer texture ids.
            s, t: ``(n,)`` float32 texture coordinates in level-0 texels (column, row).
            footprint: ``(n,)`` size of the screen pixel in level-0 texels; selects
                the mip level ``log2(footprint)`` (blend of the two nearest).

        Returns:
            ``(n, 3)`` float32 RGB in [0, 1].
        """
        a = self._mip_blend(self._bilinear, tex, s, t, footprint)
        return a[:, :3] * np.float32(1.0 / 255.0)

    def _bilinear(self, tex: np.ndarray, lev: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Bilinear lookup at one level per sample: ``(n, 4)`` float32 in [0, 255]."""
        # Level sizes are powers of two: mirrored repetition is bit arithmetic.
        # Texels are packed RGBA8 in one uint32, so a tap is a single 4-byte gather.
        k = tex * np.int32(self.levels) + lev
        lw = self.log2w.ravel()[k]
        lh = self.log2h.ravel()[k]
        off = self.offset32.ravel()[k]
        scale = np.ldexp(np.float32(1.0), -lev).astype(np.float32)
        sl = (s + np.float32(0.5)) * scale - np.float32(0.5)
        tl = (t + np.float32(0.5)) * scale - np.float32(0.5)
        s0f = np.floor(sl)
        t0f = np.floor(tl)
        fs = (sl - s0f)[:, None]
        ft = (tl - t0f)[:, None]
        s0 = s0f.astype(np.int32)
        t0 = t0f.astype(np.int32)
        c0 = _mirror_pow2(s0, lw)
        c1 = _mirror_pow2(s0 + np.int32(1), lw)
        r0 = (_mirror_pow2(t0, lh) << lw) + off
        r1 = (_mirror_pow2(t0 + np.int32(1), lh) << lw) + off
        f = self.packed

        def tap(i: np.ndarray) -> np.ndarray:
            return f[i].view(np.uint8).reshape(-1, 4).astype(np.float32)

        top = tap(r0 + c0)
        x = tap(r0 + c1)
        x -= top
        x *= fs
        top += x
        bot = tap(r1 + c0)
        x = tap(r1 + c1)
        x -= bot
        x *= fs
        bot += x
        bot -= top
        bot *= ft
        top += bot
        return top


def _fold(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Mirrored repetition of a continuous texel coordinate into ``[-0.5, n - 0.5]``.

    Texel centres are at integers; the texture is reflected about −0.5 and
    n − 0.5 (period 2n): ``n − 0.5 − |((x + 0.5) mod 2n) − n|``.
    """
    p = 2 * n
    m = x + np.float32(0.5)
    m -= p * np.floor(m * (np.float32(1.0) / p))  # mod, cheaper than np.mod for float32
    m -= n
    np.abs(m, out=m)
    return (n - np.float32(0.5)) - m


def _mirror_pow2(i: np.ndarray, log2n: np.ndarray) -> np.ndarray:
    """Mirrored repetition of int32 index ``i`` into ``[0, 2**log2n)`` (period 2·n).

    With n a power of two: m = i mod 2n (bit mask, also right for negative i in
    two's complement); where m >= n the mirror 2n − 1 − m equals m XOR (2n − 1).
    """
    mask = (np.int32(2) << log2n) - np.int32(1)
    m = i & mask
    flip = -((m >> log2n) & np.int32(1)) & mask
    return m ^ flip


def _skimage_data_dir() -> str | None:
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        return None
    d = os.path.join(list(spec.submodule_search_locations)[0], "data")
    return d if os.path.isdir(d) else None


def _prepare(img: np.ndarray) -> np.ndarray:
    """uint8/uint16 gray/RGB(A) BGR image -> normalised float32 RGB, power-of-two sides."""
    if img.dtype == np.uint16:
        img = (img / 257.0).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, :3][:, :, ::-1])  # BGR(A) -> RGB
    h, w = img.shape[:2]
    # Power-of-two sides in [128, 512] (slight aspect change at most ×1.4).
    ph = int(2 ** np.clip(np.round(np.log2(h)), 7, 9))
    pw = int(2 ** np.clip(np.round(np.log2(w)), 7, 9))
    interp = cv2.INTER_AREA if ph * pw < h * w else cv2.INTER_CUBIC
    x = cv2.resize(img, (pw, ph), interpolation=interp).astype(np.float32) / 255.0
    # Contrast normalisation: same mean / spread for every photograph, so dark
    # ones (hubble, moon) are as textured as bright ones.
    # One mean / spread for all channels, so each photograph keeps its colours.
    mean = float(x.mean())
    std = float(x.std())
    x = 0.5 + (x - mean) * (0.2 / max(float(std), 1e-3))
    return np.clip(x, 0.02, 0.98).astype(np.float32)


def _procedural(seed: int) -> np.ndarray:
    """Band-limited colour noise, 256×256, used when scikit-image is absent."""
    rng = np.random.default_rng([7, seed])
    acc = np.zeros((256, 256, 3), np.float32)
    for octave in range(1, 7):
        n = 2**octave
        small = rng.random((n, n, 3), dtype=np.float32)
        acc += cv2.resize(small, (256, 256), interpolation=cv2.INTER_CUBIC) / octave
    acc -= acc.mean(axis=(0, 1), keepdims=True)
    acc *= 0.2 / max(float(acc.std()), 1e-3)
    return np.clip(acc + 0.5, 0.02, 0.98)


_BANK: TextureBank | None = None


def load_bank() -> TextureBank:
    """Load (once per process) and return the texture bank."""
    global _BANK
    if _BANK is not None:
        return _BANK
    d = _skimage_data_dir()
    imgs: list[np.ndarray] = []
    names: list[str] = []
    if d is not None:
        for name in TEXTURE_FILES:
            assert name not in _RESERVED
            p = os.path.join(d, name)
            im = cv2.imread(p, cv2.IMREAD_UNCHANGED) if os.path.isfile(p) else None
            if im is None:
                continue
            imgs.append(_prepare(im))
            names.append(name)
    natural = bool(imgs)
    if not natural:
        for i in range(12):
            imgs.append(_procedural(i))
            names.append(f"procedural_{i}")
    _BANK = pack_bank(names, imgs, natural)
    return _BANK


def pack_bank(names: list[str], imgs: list[np.ndarray], natural: bool) -> TextureBank:
    """Pack textures with their mip levels (exact 2×2 box halving) into one bank.

    Args:
        names: one name per texture (its id is its index).
        imgs: ``(h, w, 3)`` float32 RGB textures with power-of-two sides of at
            least ``2**(levels - 1)`` texels, as :func:`_prepare` makes them.
        natural: whether they are photographs (:attr:`TextureBank.natural`).
    """
    chunks: list[np.ndarray] = []
    T = len(imgs)
    offset = np.zeros((T, _LEVELS), np.int64)
    width = np.zeros((T, _LEVELS), np.int64)
    height = np.zeros((T, _LEVELS), np.int64)
    pos = 0
    for i, im in enumerate(imgs):
        lev = im
        for L in range(_LEVELS):
            if L:
                h, w = lev.shape[:2]
                lev = lev.reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))
            h, w = lev.shape[:2]
            offset[i, L], width[i, L], height[i, L] = pos, w, h
            chunks.append(lev.reshape(-1, 3))
            pos += h * w
    flat = np.ascontiguousarray(np.concatenate(chunks, axis=0), dtype=np.float32)
    return TextureBank(tuple(names), flat, offset, width, height, _LEVELS, natural)


_PHOTO_BANKS: dict[tuple[str, ...], TextureBank] = {}


def load_photo_bank(paths) -> TextureBank:
    """The bank of the photograph files ``paths``, in that order (names: the file names).

    Each file is prepared like the scikit-image photographs (normalised,
    power-of-two sides, mip-mapped); loaded once per process for one list of
    paths. Used by the layered scene family (:mod:`effiscene.synth.layers`)
    for its training photographs.

    Raises:
        FormatError: a file cannot be read as an image.
        ValueError: ``paths`` is empty.
    """
    key = tuple(str(p) for p in paths)
    if not key:
        raise ValueError("load_photo_bank needs at least one photograph")
    if key not in _PHOTO_BANKS:
        from effiscene.errors import FormatError

        imgs = []
        for p in key:
            im = cv2.imread(p, cv2.IMREAD_UNCHANGED)
            if im is None:
                raise FormatError(p, "cannot be read as an image")
            imgs.append(_prepare(im))
        _PHOTO_BANKS[key] = pack_bank([os.path.basename(p) for p in key], imgs, True)
    return _PHOTO_BANKS[key]

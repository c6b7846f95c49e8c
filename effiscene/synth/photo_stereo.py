"""A third scene family: real photographs on slanted planes and thin bars, as still stereo pairs.

The street and layered families are ray cast from 3-D scenes; this one is drawn in the image
(:func:`effiscene.metrics.realcheck.slanted_stereo_pair`, the real stereo check's slanted family):
a slanted background plane, per foreground photograph a star-shaped patch and two layers of thin
bars and fences of 2–6 px (at 1242 wide), each nearer than what it overlaps, and the right camera's
own gain, offset, gamma and noise. A plane's disparity is affine in a rectified image, so the right
image is an affine map of the left and the disparity is exact. The textures are the ``"train"``
photographs only (:func:`effiscene.data.photos.photos`), never the tuning or reserved ones.

The rig does not move: frame t+1 is frame t (flow 0, ``T_t1_t`` the identity, nothing moving), so
the family teaches DepthCNN's stereo loss and nothing of motion. K is KITTI's scaled
(:func:`effiscene.synth.scene.kitti_intrinsics`), the baseline :data:`~effiscene.synth.scene.BASELINE`,
and the depth ``fx·B / disparity``.

numpy + OpenCV, no torch.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from effiscene.synth.render import SynthPair
from effiscene.synth.scene import BASELINE, kitti_intrinsics

__all__ = ["render_photo_stereo", "train_photos"]


@lru_cache(maxsize=1)
def train_photos() -> tuple:
    """The ``"train"`` photographs the family draws from, sorted by name (once per process).

    Raises:
        InputError: the opencv-doc photographs are not installed (``effiscene photos fetch``).
    """
    from effiscene.data.photos import photos

    return tuple(photos("train", strict=True))


@lru_cache(maxsize=64)
def _load(name: str) -> np.ndarray:
    return next(p for p in train_photos() if p.name == name).load()


def _u8(img: np.ndarray) -> np.ndarray:
    """``img`` as an 8-bit PNG holds it (multiples of 1/255), float32."""
    return (np.round(np.clip(img, 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)


def render_photo_stereo(index: int, seed: int, size: tuple[int, int] = (375, 1242)) -> SynthPair:
    """Scene ``index`` of the family (module docstring); it depends only on ``(seed, index, size)``.

    Raises:
        InputError: the opencv-doc photographs are not installed (``effiscene photos fetch``): the
            scenes would otherwise depend on what happens to be on the machine.
    """
    from effiscene.metrics.realcheck import slanted_stereo_pair

    H, W = int(size[0]), int(size[1])
    ph = train_photos()
    rng = np.random.default_rng([int(seed), int(index)])
    bg = ph[int(rng.integers(len(ph)))]
    others = [p for p in ph if p.name != bg.name]
    fg = [others[j] for j in rng.choice(len(others), size=int(rng.integers(1, 3)), replace=False)]
    pair, disp = slanted_stereo_pair(_load(bg.name), [_load(f.name) for f in fg], rng, (H, W),
                                     name=f"{index:06d}", photos=(bg.name,) + tuple(f.name for f in fg))
    K = kitti_intrinsics((H, W))
    left, right = _u8(pair.img1), _u8(pair.img2)
    everywhere = np.ones((H, W), bool)
    return SynthPair(
        left_t=left, left_t1=left.copy(), right_t=right, right_t1=right.copy(),
        depth_t=(K[0, 0] * BASELINE / np.maximum(disp, 1e-3)).astype(np.float32),
        flow=np.zeros((H, W, 2), np.float32), valid_occ=everywhere, valid_noc=everywhere.copy(),
        disp=disp.astype(np.float32), valid_disp_occ=pair.valid.copy(), valid_disp_noc=pair.noc.copy(),
        obj_map=np.zeros((H, W), np.uint8), K=K, baseline=BASELINE, T_t1_t=np.eye(4), n_moving=0,
    )

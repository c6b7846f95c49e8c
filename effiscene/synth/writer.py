"""Write synthetic scenes in the KITTI 2015 layout (docs/ARCHITECTURE.md, "Dataset layouts").

For scene ``i`` (name ``NNNNNN = f"{i:06d}"``) under ``ROOT/training/``:

- ``image_2/NNNNNN_10.png``, ``NNNNNN_11.png``: left t, t+1 (8-bit RGB);
  ``image_3/…``: right t, t+1.
- ``flow_occ/NNNNNN_10.png`` / ``flow_noc/…``: KITTI flow PNG of the exact flow
  with ``valid_occ`` / ``valid_noc``.
- ``disp_occ_0/NNNNNN_10.png`` / ``disp_noc_0/…``: KITTI disparity PNG,
  ``fx·B/depth`` with ``valid_disp_occ`` / ``valid_disp_noc``.
- ``obj_map/NNNNNN_10.png``: uint8 ids of the moving objects (0 = static).
- ``calib_cam_to_cam/NNNNNN.txt``: ``P_rect_02 = K[I|0]``,
  ``P_rect_03 = K[I|(−B, 0, 0)]`` (baseline B along +x of the left camera).
- ``pose/NNNNNN.txt``: ``T_t1_t`` of the left camera (12 numbers, row-major 3×4).

Scene ``i`` depends only on ``(family, seed, i, size)``: the number of
workers and the order in which scenes finish never change a byte. The
family (:data:`FAMILIES`) is the scene generator: ``"streets"``
(:func:`effiscene.synth.render.render_pair`), ``"layers"``
(:func:`effiscene.synth.layers.render_layers`) or ``"slanted"`` (still stereo pairs of real
photographs, :func:`effiscene.synth.photo_stereo.render_photo_stereo`); all write this one layout.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from effiscene.synth.layers import render_layers
from effiscene.synth.photo_stereo import render_photo_stereo, train_photos
from effiscene.synth.render import SynthPair, render_pair
from effiscene.progress import reporter
from effiscene.sizes import parse_hw

__all__ = ["write_kitti2015", "write_pair", "projection_matrices", "parse_size", "reporter",
           "FAMILIES"]

#: Scene families ``write_kitti2015`` can make (the first is the default).
FAMILIES = ("streets", "layers", "slanted")

PathArg = str | os.PathLike[str]


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` (e.g. ``"375x1242"``) → ``(H, W)`` of a size the renderer can make; ``ValueError`` otherwise."""
    size = parse_hw(text, "size")
    check_size(size)
    return size


def check_size(size: tuple[int, int]) -> None:
    """Reject sizes the renderer cannot make (sides 16..4096)."""
    if len(size) != 2 or not all(16 <= int(s) <= 4096 for s in size):
        raise ValueError(f"image size (H, W) must have sides in [16, 4096], got {tuple(size)!r}")


def projection_matrices(K: np.ndarray, baseline: float) -> tuple[np.ndarray, np.ndarray]:
    """``(P2, P3)``, both (3, 4): left ``K[I|0]``, right ``K[I|(−B, 0, 0)]``."""
    P2 = np.zeros((3, 4))
    P2[:, :3] = K
    P3 = P2.copy()
    P3[0, 3] = -K[0, 0] * baseline
    return P2, P3


def write_pair(base: PathArg, name: str, p: SynthPair) -> None:
    """Write one rendered pair as KITTI 2015 files under ``base`` (the ``training/`` folder)."""
    from effiscene import io

    b = Path(base)
    io.write_image(b / "image_2" / f"{name}_10.png", p.left_t)
    io.write_image(b / "image_2" / f"{name}_11.png", p.left_t1)
    io.write_image(b / "image_3" / f"{name}_10.png", p.right_t)
    io.write_image(b / "image_3" / f"{name}_11.png", p.right_t1)
    io.write_flow_png(b / "flow_occ" / f"{name}_10.png", p.flow, p.valid_occ)
    io.write_flow_png(b / "flow_noc" / f"{name}_10.png", p.flow, p.valid_noc)
    io.write_disp_png(b / "disp_occ_0" / f"{name}_10.png", p.disp, p.valid_disp_occ)
    io.write_disp_png(b / "disp_noc_0" / f"{name}_10.png", p.disp, p.valid_disp_noc)
    io.write_image(b / "obj_map" / f"{name}_10.png", p.obj_map.astype(np.uint8))
    P2, P3 = projection_matrices(p.K, p.baseline)
    io.write_calib_cam_to_cam(b / "calib_cam_to_cam" / f"{name}.txt", P2, P3,
                              image_hw=p.left_t.shape[:2])
    io.write_pose_3x4(b / "pose" / f"{name}.txt", p.T_t1_t)


def _job(base: str, index: int, seed: int, size: tuple[int, int],
         family: str = "streets") -> tuple[int, int]:
    # looked up at the call, so that a test can stand in for a renderer
    render = {"streets": render_pair, "layers": render_layers, "slanted": render_photo_stereo}[family]
    p = render(index, seed, size)
    write_pair(base, f"{index:06d}", p)
    return index, p.n_moving


def write_kitti2015(
    root: PathArg,
    n: int,
    seed: int = 0,
    size: tuple[int, int] = (375, 1242),
    workers: int = 1,
    progress: Any = None,
    start: int = 0,
    family: str = "streets",
) -> dict:
    """Render and write scenes ``start .. start+n−1`` into ``ROOT/training/``.

    Args:
        root: data-set root (created if missing).
        n: number of scenes (>= 1).
        seed: data-set seed (>= 0).
        size: ``(H, W)`` of the images.
        workers: processes rendering in parallel (1 = in this process).
        progress: None, a rich ``Progress`` (a task is added) or ``f(done, total, name)``.
        start: index of the first scene (to extend a data set).
        family: scene generator, one of :data:`FAMILIES`.

    Returns:
        ``{"root", "n", "seed", "size", "family", "moving_objects"}`` (moving
        objects summed over scenes).
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    check_size(size)
    size = (int(size[0]), int(size[1]))
    if family == "slanted":  # its photographs must be there before a worker starts on them
        train_photos()
    base = Path(root) / "training"
    base.mkdir(parents=True, exist_ok=True)
    report = reporter(progress, "synth", n)
    indices = range(int(start), int(start) + int(n))
    moving = 0
    done = 0
    if workers == 1 or n == 1:
        for i in indices:
            _, k = _job(str(base), i, seed, size, family)
            moving += k
            done += 1
            report(done, n, f"{i:06d}")
    else:
        ctx = mp.get_context("spawn")  # never fork a process that runs a progress thread
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx) as pool:
            futs = [pool.submit(_job, str(base), i, seed, size, family) for i in indices]
            try:
                for fut in as_completed(futs):
                    i, k = fut.result()
                    moving += k
                    done += 1
                    report(done, n, f"{i:06d}")
            except BaseException:
                for f in futs:
                    f.cancel()
                raise
    return {"root": str(root), "n": int(n), "seed": int(seed), "size": list(size),
            "family": family, "moving_objects": int(moving)}

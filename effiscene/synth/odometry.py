"""Synthetic KITTI odometry sequences: a stereo rig driving down a long street.

Layout (docs/ARCHITECTURE.md): ``ROOT/sequences/SS/image_2|image_3/NNNNNN.png``,
``ROOT/sequences/SS/calib.txt`` (``P0 = P2 = K[I|0]``, ``P1 = P3 = K[I|(−B,0,0)]``),
``ROOT/sequences/SS/times.txt`` (10 Hz) and ``ROOT/poses/SS.txt``: per frame
the camera-to-world pose of the left camera with the world = the first
camera's frame (so the first line is the identity), 12 numbers a line.

The street is static except for traffic that keeps to its lanes; the camera
moves ~0.65–1.45 m a frame with a gentle lateral weave and ≤ ~1° of
pitch/roll oscillation. Frame ``k`` depends only on ``(seed, seq, k, size)``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from effiscene.synth.render import render_view
from effiscene.synth.scene import BASELINE, kitti_intrinsics, make_T, sample_odometry_scene
from effiscene.synth.textures import load_bank
from effiscene.synth.writer import check_size, projection_matrices, reporter

__all__ = ["write_odometry", "odometry_trajectory", "render_odometry_frame"]

PathArg = str | os.PathLike[str]
_ODO_STREAM = 0x0D0  # keeps odometry seeds apart from the pair scenes of the same seed


def _rng(seed: int, seq: int, stream: int) -> np.random.Generator:
    if seed < 0 or seq < 0:
        raise ValueError(f"seed and seq must be >= 0, got seed={seed}, seq={seq}")
    return np.random.default_rng([_ODO_STREAM, int(seed), int(seq), int(stream)])


def _scene(seed: int, seq: int, frames: int):
    return sample_odometry_scene(_rng(seed, seq, 0), load_bank(), frames)


def odometry_trajectory(frames: int, seed: int = 0, seq: int = 0) -> np.ndarray:
    """``(frames, 4, 4)`` ground-truth poses as written: ``T_c0_ck`` (first = identity)."""
    _, T_wc = _scene(seed, seq, frames)
    poses = np.linalg.inv(T_wc[0])[None] @ T_wc
    poses[0] = np.eye(4)
    return poses


def render_odometry_frame(k: int, frames: int, seed: int = 0, seq: int = 0,
                          size: tuple[int, int] = (375, 1242)) -> tuple[np.ndarray, np.ndarray]:
    """Left and right image ``(H, W, 3)`` float32 of frame ``k`` of a ``frames``-long sequence."""
    scene, T_wc = _scene(seed, seq, frames)
    return _render(scene, T_wc, k, seed, seq, size)


def _render(scene, T_wc, k, seed, seq, size):
    K = kitti_intrinsics(size)
    bank = load_bank()
    tables = scene.face_tables(k)
    to_right = make_T(np.eye(3), np.array([BASELINE, 0.0, 0.0]))
    left, _, _ = render_view(scene, bank, k, T_wc[k], K, size, _rng(seed, seq, 1 + 2 * k), tables)
    right, _, _ = render_view(scene, bank, k, T_wc[k] @ to_right, K, size,
                              _rng(seed, seq, 2 + 2 * k), tables)
    return left, right


def _job(seq_dir: str, ks: list[int], frames: int, seed: int, seq: int, size) -> list[int]:
    from effiscene import io

    scene, T_wc = _scene(seed, seq, frames)
    for k in ks:
        left, right = _render(scene, T_wc, k, seed, seq, size)
        io.write_image(Path(seq_dir) / "image_2" / f"{k:06d}.png", left)
        io.write_image(Path(seq_dir) / "image_3" / f"{k:06d}.png", right)
    return ks


def write_odometry(
    root: PathArg,
    frames: int,
    seed: int = 0,
    size: tuple[int, int] = (375, 1242),
    *,
    seq: int = 0,
    workers: int = 1,
    progress: Any = None,
) -> dict:
    """Render a ``frames``-long stereo sequence ``SS = f"{seq:02d}"`` under ``root``.

    Args:
        root: odometry root (``sequences/`` and ``poses/`` are created in it).
        frames: number of frames (>= 2).
        seed: seed (>= 0); seq: sequence number (>= 0).
        size: ``(H, W)``; workers: processes; progress: None, rich Progress or
            ``f(done, total, name)``.

    Returns:
        ``{"root", "seq", "frames", "seed", "size", "length_m"}``.
    """
    if int(frames) < 2:
        raise ValueError(f"frames must be >= 2, got {frames}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    check_size(size)
    size = (int(size[0]), int(size[1]))
    from effiscene import io

    name = f"{int(seq):02d}"
    seq_dir = Path(root) / "sequences" / name
    scene, T_wc = _scene(seed, seq, frames)
    poses = np.linalg.inv(T_wc[0])[None] @ T_wc
    poses[0] = np.eye(4)  # exactly, not to rounding
    K = kitti_intrinsics(size)
    P2, P3 = projection_matrices(K, BASELINE)
    (seq_dir / "image_2").mkdir(parents=True, exist_ok=True)
    (seq_dir / "image_3").mkdir(parents=True, exist_ok=True)
    io.write_calib_txt(seq_dir / "calib.txt", P2, P3, P2, P3)
    io.atomic_write_text(seq_dir / "times.txt", "".join(f"{0.1 * k:.6e}\n" for k in range(frames)))
    io.write_poses(Path(root) / "poses" / f"{name}.txt", poses)
    report = reporter(progress, f"odometry {name}", frames)
    done = 0
    if workers == 1:
        for k in range(frames):
            _job(str(seq_dir), [k], frames, seed, seq, size)
            done += 1
            report(done, frames, f"{k:06d}")
    else:
        chunk = max(1, min(16, frames // (4 * int(workers)) or 1))
        parts = [list(range(a, min(frames, a + chunk))) for a in range(0, frames, chunk)]
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx) as pool:
            futs = [pool.submit(_job, str(seq_dir), p, frames, seed, seq, size) for p in parts]
            try:
                for fut in as_completed(futs):
                    ks = fut.result()
                    done += len(ks)
                    report(done, frames, f"{ks[-1]:06d}")
            except BaseException:
                for f in futs:
                    f.cancel()
                raise
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    return {"root": str(root), "seq": name, "frames": int(frames), "seed": int(seed),
            "size": list(size), "length_m": length}

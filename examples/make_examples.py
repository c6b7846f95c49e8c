"""Regenerate the bundled example frames (a synthetic KITTI-like stereo pair).

    python examples/make_examples.py [--size 256x832] [--index 0] [--seed 0]

Writes next to this script: ``left_t.png``, ``left_t1.png``, ``right_t.png``
(8-bit RGB), ``calib.txt`` (KITTI odometry / 2012 format: ``P0..P3``, the
right camera at +baseline along x) and ``pose_gt.txt`` (the true ``T_t1_t``,
3×4, for checking the output's ``pose.txt``). The scene comes from
``effiscene.synth.render_pair`` and is byte-identical for the same arguments.
Try it with::

    effiscene infer examples/left_t.png examples/left_t1.png examples/right_t.png \\
        --calib examples/calib.txt -o out/            # add --classical without models
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from effiscene.sizes import parse_hw


def make(out: Path, size: tuple[int, int] = (256, 832), index: int = 0, seed: int = 0) -> None:
    """Render scene ``index`` of ``seed`` at ``size`` (H, W) and write the example files into ``out``."""
    from effiscene.io import write_calib_txt, write_image, write_pose_3x4
    from effiscene.synth.render import render_pair

    p = render_pair(index, seed, size=size)
    out.mkdir(parents=True, exist_ok=True)
    write_image(out / "left_t.png", p.left_t)
    write_image(out / "left_t1.png", p.left_t1)
    write_image(out / "right_t.png", p.right_t)
    K = np.asarray(p.K, dtype=np.float64)
    P2 = np.hstack([K, np.zeros((3, 1))])
    P3 = np.hstack([K, np.array([[-K[0, 0] * p.baseline], [0.0], [0.0]])])
    write_calib_txt(out / "calib.txt", P2, P3, P2, P3)
    write_pose_3x4(out / "pose_gt.txt", p.T_t1_t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=parse_hw, default=(256, 832), help="HxW of the frames")
    ap.add_argument("--index", type=int, default=0, help="scene index")
    ap.add_argument("--seed", type=int, default=0, help="data-set seed")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    a = ap.parse_args()
    make(a.out, a.size, a.index, a.seed)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()

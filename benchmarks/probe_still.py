"""The motion a FlowCNN invents on still pairs of the training kind: the tuning probe for L_z.

The report's textureless pairs (``effiscene.metrics.realcheck.textureless_pairs``) are
three fixed frames; to choose between checkpoints without reading them, this probe
draws its own still pairs the way training does (:func:`effiscene.train.dataset.make_still`
with ``textureless=1``: a flat colour, a faint ramp, independent noise per frame, from
seeds the trainer never uses) and runs each CKPT's FlowCNN on them in torch at each
``--size`` (the network's own input, no resizing). Zero is the right answer: the
table gives the mean and the largest |F| in pixels of that size, over all pairs, and
the largest |F| more than ``--margin`` pixels from the border (where it comes from).

    python benchmarks/probe_still.py models/fast_flow.pt runs/fast_still_avg.ckpt --size 192x624 --size 256x832
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

SEEDS = range(100, 112)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpts", nargs="+", help="checkpoints (or weights.pt) with a FlowCNN")
    ap.add_argument("--size", action="append", help="HxW the network runs at (repeatable; default 192x624)")
    ap.add_argument("--margin", type=int, default=16, help="border width left out of the inner max (pixels)")
    a = ap.parse_args()
    torch.set_num_threads(2)
    from effiscene.sizes import parse_hw
    from effiscene.train.checkpoint import load_nets
    from effiscene.train.dataset import make_still

    sizes = [parse_hw(s, "--size") for s in (a.size or ["192x624"])]
    print("| checkpoint | size | pairs | mean \\|F\\| px | max \\|F\\| px | max beyond the margin px |")
    print("|---|---|---:|---:|---:|---:|")
    for c in a.ckpts:
        net = load_nets(c, require=("flow",))["flow"].eval()
        for H, W in sizes:
            means, maxes, inner = [], [], []
            blank = [np.zeros((H, W, 3), np.float32)] * 3  # make_still reads only the frames' size
            m = a.margin
            for seed in SEEDS:
                im1, im2, _ = make_still(blank, np.random.default_rng(seed), 1.0)
                t = [torch.from_numpy(np.ascontiguousarray(im.transpose(2, 0, 1), dtype=np.float32))[None] for im in (im1, im2)]
                with torch.inference_mode():
                    mag = net(*t)[0].norm(dim=0).numpy()
                means.append(mag.mean())
                maxes.append(mag.max())
                inner.append(mag[m:H - m, m:W - m].max())
            print(f"| {c} | {H}x{W} | {len(means)} | {np.mean(means):.3f} | {max(maxes):.2f} | {max(inner):.2f} |", flush=True)


if __name__ == "__main__":
    main()

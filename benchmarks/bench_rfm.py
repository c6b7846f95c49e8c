"""Speed of the runtime's RfM + fusion stage (``effiscene.rfm.numpy_ops.rfm_fuse``).

Times ``rfm_fuse`` on a street-like scene (smooth rigid flow, 0.3 px noise, two
moving boxes, 15 % invalid rigid flow and no depth in the sky) in the two ways
the runtime calls it: with the motion-evidence rule (``evidence=``, the shipped
models; about a tenth of the pixels in the statistics) and without it (the
paper's layer, every valid pixel in the statistics). Prints the median [p10,
p90] of ``--runs`` runs after warm-up in milliseconds, with the load average so
a busy machine is visible. Run with one thread (numpy's ufuncs are single-threaded;
``OMP_NUM_THREADS=1`` keeps BLAS from spinning up):

    OMP_NUM_THREADS=1 python benchmarks/bench_rfm.py [--runs 50] [--size 256x832]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from effiscene.rfm import BoundaryMLP, rfm_fuse


def scene(H: int, W: int, seed: int = 0):
    """``(flow_o, flow_r, valid, evidence)`` of a synthetic street-like frame pair."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    # expansion-like rigid flow growing towards the image border, as for forward motion
    cx, cy = 0.49 * W, 0.46 * H
    fr = np.stack([(xs - cx) * 0.03, (ys - cy) * 0.03 + 0.5], -1).astype(np.float32)
    fo = fr + rng.normal(0, 0.3, fr.shape).astype(np.float32)
    moving = np.zeros((H, W), bool)
    moving[H // 3 : H // 2, W // 5 : W // 3] = moving[H // 2 : 3 * H // 4, W // 2 : 3 * W // 5] = True
    fo[H // 3 : H // 2, W // 5 : W // 3] += np.float32([6.0, -1.0])
    fo[H // 2 : 3 * H // 4, W // 2 : 3 * W // 5] += np.float32([-3.0, 0.5])
    valid = rng.random((H, W)) > 0.15
    valid[: H // 6] = False  # sky: no depth
    fr[~valid] = 0.0  # as rigid_flow writes it
    evidence = moving | (rng.random((H, W)) < 0.03)  # the movers and a few scattered pixels
    return fo, fr, valid, evidence


def timeit(fn, runs: int, warm: int = 5) -> tuple[float, float, float]:
    """(median, p10, p90) milliseconds of ``fn()``."""
    for _ in range(warm):
        fn()
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        t.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(t)), float(np.percentile(t, 10)), float(np.percentile(t, 90))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--size", default="256x832")
    args = ap.parse_args()
    H, W = (int(v) for v in args.size.split("x"))
    fo, fr, valid, evidence = scene(H, W)
    rng = np.random.default_rng(1)
    mlp = BoundaryMLP(rng.normal(0, 0.1, (32, 100)), np.zeros(32), rng.normal(0, 0.1, (1, 32)), np.zeros(1))
    print(f"size {H}x{W}, {args.runs} runs, loadavg {os.getloadavg()[0]:.2f} (of {os.cpu_count()} CPUs), "
          f"numpy {np.__version__}")
    share = float(np.mean(valid & evidence))
    for name, ev in ((f"rfm_fuse, evidence ({share:.0%} of pixels)", evidence), ("rfm_fuse, paper's layer", None)):
        med, p10, p90 = timeit(lambda: rfm_fuse(fo, fr, valid, mlp, evidence=ev), args.runs)
        print(f"{name:<36}{med:8.3f} ms [{p10:.2f}, {p90:.2f}]")
    print(f"loadavg at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

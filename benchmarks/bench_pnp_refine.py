"""What each PnP refinement (``Pipeline(pnp_refine=...)``) costs the pipeline, in one run.

Runs the shipped pipeline (``models/``, its default working size, torch-free) on the
bundled example frames once per refinement of ``effiscene.geometry.lk.PNP_REFINES``,
round-robin so that a change in the machine's load falls on every row alike, and prints
the median (and min / max) of the ``pose`` stage and of the whole call in milliseconds,
with the load average. ``--scenes DIR`` runs a KITTI-layout folder's first frame pair
instead of the examples.

    python benchmarks/bench_pnp_refine.py [--runs 30] [--threads 2] [--models models]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from effiscene.geometry.lk import PNP_REFINES
    from effiscene.io import read_calib, read_image
    from effiscene.runtime import Pipeline

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    args = ap.parse_args()
    ex = ROOT / "examples"
    calib = read_calib(ex / "calib.txt")
    imgs = [read_image(ex / f"{n}.png") for n in ("left_t", "left_t1", "right_t")]
    pipes = {r: Pipeline.from_dir(args.models, threads=args.threads, pnp_refine=r) for r in PNP_REFINES}
    times: dict[str, dict[str, list[float]]] = {r: {"pose": [], "total": []} for r in PNP_REFINES}
    for i in range(args.warmup + args.runs):
        for r, pl in pipes.items():
            t0 = time.perf_counter()
            res = pl(*imgs, calib.K, calib.baseline)
            total = (time.perf_counter() - t0) * 1000.0
            if i >= args.warmup:
                times[r]["pose"].append(res.timings_ms["pose"])
                times[r]["total"].append(total)
    h, w = imgs[0].shape[:2]
    print(f"example frames {w}x{h}, working size {res.working_size[1]}x{res.working_size[0]}, "
          f"{args.threads} threads, {args.runs} runs, load average {os.getloadavg()[0]:.2f}")
    print("| pnp_refine | pose stage ms, median (min-max) | pipeline ms, median (min-max) |")
    print("|---|---|---|")
    for r in PNP_REFINES:
        p, t = (np.asarray(times[r][k]) for k in ("pose", "total"))
        print(f"| {r} | {np.median(p):.2f} ({p.min():.2f}-{p.max():.2f}) | {np.median(t):.1f} ({t.min():.1f}-{t.max():.1f}) |")


if __name__ == "__main__":
    main()

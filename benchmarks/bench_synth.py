"""Seconds per synthetic frame pair (``effiscene.synth.render_pair``), and the stages.

Renders scenes ``0..runs-1`` of one seed at each size (4 views + exact GT) and
reports median / min / max seconds per pair, the share of the main stages
(ray casting, shading, GT) from one profiled pair, and the seconds per pair
including writing the KITTI files. Prints the load average before and after:
on a shared machine the figures are only as good as the idle time.

    python benchmarks/bench_synth.py [--sizes 375x1242,256x832] [--runs 8] [--json FILE]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import tempfile
import time

from effiscene.synth import parse_size, render_pair, write_pair
from effiscene.synth.textures import load_bank


def _stages(size: tuple[int, int]) -> dict[str, float]:
    prof = cProfile.Profile()
    prof.enable()
    render_pair(0, 123, size)
    prof.disable()
    st = pstats.Stats(prof)
    out = {}
    for (_, _, name), row in st.stats.items():  # type: ignore[attr-defined]
        if name in ("cast", "_shade", "sample", "render_pair", "_visible"):
            out[name] = out.get(name, 0.0) + row[3]  # cumulative seconds
    return {k: round(v, 4) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="375x1242,256x832")
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    t = time.perf_counter()
    load_bank()
    bank_s = time.perf_counter() - t
    load0 = os.getloadavg()
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}; "
          f"CPUs {os.cpu_count()}; texture bank load {bank_s:.2f} s (once per process)")
    rows = []
    for text in args.sizes.split(","):
        size = parse_size(text)
        render_pair(0, args.seed, size)  # warm-up
        times, wtimes = [], []
        with tempfile.TemporaryDirectory() as d:
            for i in range(args.runs):
                t = time.perf_counter()
                p = render_pair(i, args.seed, size)
                times.append(time.perf_counter() - t)
                write_pair(d, f"{i:06d}", p)
                wtimes.append(time.perf_counter() - t)
        row = {
            "size": list(size),
            "runs": args.runs,
            "render_s_median": round(statistics.median(times), 4),
            "render_s_min": round(min(times), 4),
            "render_s_max": round(max(times), 4),
            "render_and_write_s_median": round(statistics.median(wtimes), 4),
            "profiled_stages_s": _stages(size),
        }
        rows.append(row)
        print(f"{size[0]}x{size[1]}: render {row['render_s_median']:.3f} s/pair "
              f"(min {row['render_s_min']:.3f}, max {row['render_s_max']:.3f}, {args.runs} pairs), "
              f"render+write {row['render_and_write_s_median']:.3f} s/pair; "
              f"profiled stages (cumulative s, one pair): {row['profiled_stages_s']}")
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"load_before": load0, "load_after": load1, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()

"""What pipeline options cost, in one run: the shipped pipeline with each set of options.

Runs ``Pipeline.from_dir(models)`` (its default working size, torch-free) on the bundled
example frames once per row, round-robin so that a change in the machine's load falls on
every row alike, and prints the median (and min / max) of the ``flow``, ``depth`` and ``pose`` stages
and of the whole call in milliseconds, with the load average. Rows: the defaults, then one
per ``--row KEY=VALUE[,KEY=VALUE...]`` (keyword arguments of ``Pipeline.from_dir``; values are
strings, ``true`` / ``false`` booleans, ``HxW`` sizes; ``models=DIR`` takes another models folder for that row;
``classical=true`` is the OpenCV peer as ``--classical`` runs it, at its own default working size;
``beside=false`` runs that row's depth stage in turn after the flow stage, DepthCNN's session on
all the threads: the pipeline as it ran before the two overlapped, to the byte). Without ``--row``:
every PnP refinement (``pnp_refine``) and the variational refinement of F^o (``flow_refine=variational``).

    python benchmarks/bench_options.py [--runs 30] [--threads 2] [--models models] [--row pnp_refine=lk ...]
"""

from __future__ import annotations

import argparse
import os
import re
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _row(spec: str) -> dict[str, str]:
    out = {}
    for part in spec.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key:
            raise argparse.ArgumentTypeError(f"--row takes KEY=VALUE[,KEY=VALUE...], got {spec!r}")
        v = value.strip()
        if re.fullmatch(r"\d+x\d+", v):  # a size HxW, as Pipeline.from_dir takes it
            out[key.strip()] = tuple(int(n) for n in v.split("x"))
            continue
        out[key.strip()] = {"true": True, "false": False}.get(v.lower(), v)  # booleans as such
    return out


def main() -> None:
    from effiscene.geometry.lk import PNP_REFINES
    from effiscene.io import read_calib, read_image
    from effiscene.runtime import Pipeline

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--row", type=_row, action="append", default=None)
    args = ap.parse_args()
    rows = args.row if args.row is not None else (
        [{"pnp_refine": r} for r in PNP_REFINES if r != "stereo"] + [{"flow_refine": "variational"}]
    )
    rows = [{}] + rows
    ex = ROOT / "examples"
    calib = read_calib(ex / "calib.txt")
    imgs = [read_image(ex / f"{n}.png") for n in ("left_t", "left_t1", "right_t")]
    names = ["defaults"] + [",".join(f"{k}={v}" for k, v in r.items()) for r in rows[1:]]
    own = ("models", "classical", "beside")

    def build(r: dict) -> Pipeline:
        kw = {k: v for k, v in r.items() if k not in own}
        if r.get("classical") is True:
            from effiscene.runtime.classical import ClassicalPipeline

            pl = ClassicalPipeline(threads=args.threads, models_dir=Path(r.get("models", args.models)), **kw)
        else:
            pl = Pipeline.from_dir(Path(r.get("models", args.models)), threads=args.threads, **kw)
        if r.get("beside", True) is False:
            pl.backend.depth_beside_flow = False
            model = getattr(pl.backend, "depth_model", None)
            if model is not None:  # DepthCNN back on every thread, as when the stages ran in turn
                from effiscene.runtime.models import load_model

                pl.backend.depth_model = load_model(model.info.path, "depth", threads=args.threads)
        return pl

    pipes = [build(r) for r in rows]
    times = [{"flow": [], "depth": [], "pose": [], "total": []} for _ in rows]
    for i in range(args.warmup + args.runs):
        for t, pl in zip(times, pipes):
            t0 = time.perf_counter()
            res = pl(*imgs, calib.K, calib.baseline)
            total = (time.perf_counter() - t0) * 1000.0
            if i >= args.warmup:
                t["flow"].append(res.timings_ms["flow"])
                t["depth"].append(res.timings_ms["depth"])
                t["pose"].append(res.timings_ms["pose"])
                t["total"].append(total)
    h, w = imgs[0].shape[:2]
    print(f"example frames {w}x{h}, working size {pipes[0].working_size_for(h, w)[1]}x{pipes[0].working_size_for(h, w)[0]}, "
          f"{args.threads} threads, {args.runs} runs, load average {os.getloadavg()[0]:.2f}")
    print("| options | flow stage ms, median (min-max) | depth stage ms | pose stage ms | pipeline ms |")
    print("|---|---|---|---|---|")
    for name, t in zip(names, times):
        f, d, p, a = (np.asarray(t[k]) for k in ("flow", "depth", "pose", "total"))
        print(f"| {name} | {np.median(f):.1f} ({f.min():.1f}-{f.max():.1f}) | {np.median(d):.1f} ({d.min():.1f}-{d.max():.1f}) "
              f"| {np.median(p):.2f} ({p.min():.2f}-{p.max():.2f}) "
              f"| {np.median(a):.1f} ({a.min():.1f}-{a.max():.1f}) |")


if __name__ == "__main__":
    main()

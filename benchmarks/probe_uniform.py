"""The motion a pipeline invents on identical uniform frames, from black to white.

Issue 12's featureless bar asks for |F^o| < 1 px on a textureless pair. The real checks'
textureless pairs (``effiscene.metrics.realcheck.textureless_pairs``) are mid-grey; a camera
also sees black frames (a covered lens, night) and white ones (over-exposure), where a
network's border prior can differ. This prints, for each grey level, the largest |F^o| at
the input size (375×1242 by default) of the learned pipeline (its default options, without
the brightness guard, without the variational refinement, without either; and any other
models folder given with ``--also``, without either) beside the OpenCV peer, as the runtime
computes F^o (``runtime_flow``).

    python benchmarks/probe_uniform.py [--models models] [--also DIR ...] [--size 375x1242]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LEVELS = (0.0, 0.02, 0.25, 0.5, 0.75, 0.98, 1.0)


def main() -> None:
    from effiscene.metrics.realcheck import runtime_flow
    from effiscene.runtime.classical import ClassicalPipeline
    from effiscene.runtime.pipeline import Pipeline
    from effiscene.sizes import parse_hw

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--also", type=Path, action="append", default=[],
                    help="another models folder (without the refinement and the guard)")
    ap.add_argument("--size", type=parse_hw, default=(375, 1242), help="input HxW")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    name = lambda d: os.path.relpath(d)  # noqa: E731
    rows = {
        f"{name(a.models)} (default)": Pipeline.from_dir(a.models, threads=a.threads),
        f"{name(a.models)}, no brightness guard": Pipeline.from_dir(a.models, threads=a.threads, brightness_guard=False),
        f"{name(a.models)}, --flow-refine none": Pipeline.from_dir(a.models, threads=a.threads, flow_refine="none"),
        f"{name(a.models)}, neither": Pipeline.from_dir(a.models, threads=a.threads, flow_refine="none",
                                                        brightness_guard=False),
        **{f"{name(d)}, neither": Pipeline.from_dir(d, threads=a.threads, flow_refine="none", brightness_guard=False)
           for d in a.also},
        "OpenCV (DIS)": ClassicalPipeline(threads=a.threads),
    }
    h, w = a.size
    print(f"max |F^o| px at {w}x{h} on two identical uniform frames of grey level v (RGB, 0 = black)")
    print("| pipeline | " + " | ".join(f"v = {v:g}" for v in LEVELS) + " |")
    print("|---|" + "---|" * len(LEVELS))
    for name, pl in rows.items():
        cells = []
        for v in LEVELS:
            g = np.full((h, w, 3), v, np.float32)
            cells.append(f"{float(np.linalg.norm(runtime_flow(pl, g, g), axis=-1).max()):.2f}")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

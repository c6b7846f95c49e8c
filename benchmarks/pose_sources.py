"""Which input limits the pipeline's PnP pose: the flow, the depth, or the refinement before PnP.

Runs the pipeline (``effiscene.runtime.Pipeline``, variant ``pnp``) on the scenes of a
KITTI-layout folder with ground-truth poses (``effiscene synth`` output), with the flow and
the disparity each taken from either the shipped networks or OpenCV (DIS medium, SGBM), and
the PnP points read from F^o as it is or refined by Lucas–Kanade
(``effiscene.geometry.lk``). Prints the mean rotation error (°) and relative translation
error (%) of each row, and their medians.

Rows: ``net+net`` (the networks' pipeline), ``net+sgbm``, ``dis+net``, ``dis+sgbm`` at the
networks' working size, and ``classical`` (the OpenCV peer as ``--classical`` runs it, at
its own 256×832 working size), each with ``--refine`` none and lk.

Usage::

    python benchmarks/pose_sources.py data/synth_train --start 1460 --stop 1500   # tuning split
    python benchmarks/pose_sources.py data/synth_val [--models models] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


class _Mixed:
    """A backend whose flow and disparity come from two others (the rest from the first)."""

    def __init__(self, flow_from, disp_from):
        self._f, self._d = flow_from, disp_from

    def __getattr__(self, name):
        return getattr(self._f, name)

    def flow(self, a, b):
        return self._f.flow(a, b)

    def disparity(self, left, right):
        return self._d.disparity(left, right)


def main(argv: list[str] | None = None) -> int:
    from effiscene.data.kitti import Kitti2015
    from effiscene.metrics.pose import relative_pose_error
    from effiscene.runtime import Pipeline
    from effiscene.runtime.classical import ClassicalPipeline

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="KITTI-layout folder with pose/ (effiscene synth output)")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--stop", type=int, default=None)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--rows", default="net+net,net+sgbm,dis+net,dis+sgbm,classical")
    ap.add_argument("--refine", default="none,lk", help="comma-separated pnp_refine values")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)

    ds = Kitti2015(a.root)
    idx = list(range(a.start, min(a.stop or len(ds), len(ds))))
    if not idx:
        ap.error(f"{a.root}: no scenes in [{a.start}, {a.stop})")
    net = Pipeline.from_dir(a.models, threads=2)
    cl = ClassicalPipeline(threads=2)
    nb, cb = net.backend, cl.backend
    sources = {"net": nb, "dis": cb, "sgbm": cb}
    out = {}
    for row in a.rows.split(","):
        for refine in a.refine.split(","):
            if row == "classical":
                pl = ClassicalPipeline(threads=2, pnp_refine=refine)
            else:
                f, d = row.split("+")
                ours = d == "net"
                pl = Pipeline(_Mixed(sources[f], sources[d]), working_size=net.working_size, pnp_refine=refine,
                              depth_working_size=net.depth_working_size if ours else None)
            rot, rel = [], []
            for i in idx:
                s = ds[i]
                r = pl(s.left_t, s.left_t1, s.right_t, s.K, s.baseline)
                e = relative_pose_error(r.T_t1_t, s.T_t1_t)
                rot.append(e[0])
                rel.append(100.0 * e[2])
            key = f"{row} {refine}"
            out[key] = {"rot_deg": float(np.mean(rot)), "trans_pct": float(np.nanmean(rel)),
                        "rot_deg_median": float(np.median(rot)), "trans_pct_median": float(np.nanmedian(rel)),
                        "n": len(idx)}
            print(f"{key:22s} rot {np.mean(rot):.4f} deg  trans {np.nanmean(rel):.3f} %  "
                  f"(medians {np.median(rot):.4f} / {np.nanmedian(rel):.3f}; {len(idx)} scenes)", flush=True)
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

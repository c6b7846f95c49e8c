"""Per-scene pose errors of the learned pipeline beside the OpenCV peer, on a KITTI-layout folder.

``effiscene eval`` reports the mean rotation and relative translation errors; on 40 scenes a
mean is moved by one or two scenes where PnP fails (too close for the DepthCNN's disparity
range, a moving layer that fills the view). This prints the mean, the median, the scenes where
PnP found no pose, and the worst scenes, for ``models/`` (its default options) and the OpenCV
peer (``--classical``'s pipeline), run on the same frames.

    python benchmarks/pose_per_scene.py data/synth_layers_val [--start 0] [--stop 40] [--models models]
        [--worst 8] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from effiscene.data import Kitti2015
    from effiscene.geometry import pose_error
    from effiscene.runtime.classical import ClassicalPipeline
    from effiscene.runtime.pipeline import Pipeline

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--stop", type=int, default=None)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--worst", type=int, default=8)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ds = Kitti2015(a.data)
    stop = len(ds) if a.stop is None else min(a.stop, len(ds))
    pipes = {"effiscene": Pipeline.from_dir(a.models, threads=a.threads), "opencv": ClassicalPipeline(threads=a.threads)}
    rows: dict[str, list[dict]] = {k: [] for k in pipes}
    for i in range(a.start, stop):
        s = ds[i]
        if s.T_t1_t is None:
            raise SystemExit(f"error: {a.data}: scene {i} has no pose file (pose/{i:06d}.txt)")
        for k, pl in pipes.items():
            r = pl(s.left_t, s.left_t1, s.right_t, s.K, s.baseline)
            rot, _, rel = pose_error(r.T_t1_t, s.T_t1_t)
            rows[k].append({"scene": i, "rot_deg": float(rot), "trans_pct": float(100 * rel),
                            "valid": bool(r.pose_valid), "inliers": int(r.pnp_inliers)})
    print(f"{a.data}, scenes {a.start}-{stop - 1}: pose error, rotation ° / translation %")
    print("| pipeline | mean | median | no pose found |")
    print("|---|---|---|---|")
    summary = {}
    for k, rs in rows.items():
        rot = np.array([r["rot_deg"] for r in rs])
        tr = np.array([r["trans_pct"] for r in rs])
        failed = [r["scene"] for r in rs if not r["valid"]]
        summary[k] = {"mean": [float(rot.mean()), float(tr.mean())], "median": [float(np.median(rot)), float(np.median(tr))],
                      "failed": failed}
        print(f"| {k} | {rot.mean():.4f} / {tr.mean():.2f} | {np.median(rot):.4f} / {np.median(tr):.2f} | "
              f"{', '.join(map(str, failed)) or 'none'} |")
    print(f"\nworst {a.worst} scenes of effiscene by translation, beside the OpenCV peer's:")
    print("| scene | effiscene ° / % (inliers) | OpenCV ° / % (inliers) |")
    print("|---|---|---|")
    peer = {r["scene"]: r for r in rows["opencv"]}
    for r in sorted(rows["effiscene"], key=lambda r: -r["trans_pct"])[: a.worst]:
        p = peer[r["scene"]]
        print(f"| {r['scene']} | {r['rot_deg']:.3f} / {r['trans_pct']:.1f} ({r['inliers']}) | "
              f"{p['rot_deg']:.3f} / {p['trans_pct']:.1f} ({p['inliers']}) |")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"data": str(a.data), "summary": summary, "scenes": rows}, indent=1))


if __name__ == "__main__":
    main()

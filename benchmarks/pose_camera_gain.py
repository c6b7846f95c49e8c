"""Pose when the two cameras of the rig, or the two frames, differ in brightness, or the rig's
rectification is off by a row offset or an in-plane rotation, beside the OpenCV peer.

Rendered scenes have two views and two frames of the same exposure; a real rig's cameras differ in
gain, offset and gamma, and auto-exposure changes a camera's brightness between frames. This runs
the learned pipeline (``models/``, its defaults) and the OpenCV peer (``--classical``'s pipeline)
on a KITTI-layout folder with one image (``--image right``, the default, or ``--image t1``, frame
t+1 of the left camera) changed as ``clip(gain · image^gamma + offset, 0, 1)`` for each
``--change GAIN,OFFSET,GAMMA``, or with the right image shifted down by ``--dy`` pixels or rotated
by ``--roll`` degrees about its centre (bilinear, borders replicated: rectification errors; a
roll of 0.1° moves the rows at the ends of an 832-px-wide image by 0.73 px), and prints the mean rotation (°) and
relative translation (%) errors of the pose (``effiscene eval`` scores the depth by the KITTI
protocol; this script does not).

    python benchmarks/pose_camera_gain.py data/tune_streets [--image right|t1] [--change 0.7,0,1 ...]
        [--dy 1.0 ...] [--roll 0.1 ...] [--stop 40] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CHANGES = ((1.0, 0.0, 1.0), (0.8, 0.05, 1.0), (0.7, 0.0, 1.0), (1.0, 0.0, 0.8))


def _change(spec: str) -> tuple[float, float, float]:
    try:
        g, o, gm = (float(v) for v in spec.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--change takes GAIN,OFFSET,GAMMA, got {spec!r}") from None
    if g <= 0 or gm <= 0:
        raise argparse.ArgumentTypeError(f"--change: gain and gamma must be > 0, got {spec!r}")
    return g, o, gm


def _shift_down(img: np.ndarray, dy: float) -> np.ndarray:
    """``img`` moved down by ``dy`` pixels (bilinear; the top rows repeat the first row)."""
    import cv2

    h, w = img.shape[:2]
    m = np.float32([[1.0, 0.0, 0.0], [0.0, 1.0, dy]])
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _roll(img: np.ndarray, deg: float) -> np.ndarray:
    """``img`` rotated by ``deg`` degrees (counter-clockwise as displayed) about its centre
    (bilinear; borders replicated)."""
    import cv2

    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), float(deg), 1.0)
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def main() -> None:
    from effiscene.data import Kitti2015
    from effiscene.geometry import pose_error
    from effiscene.runtime.classical import ClassicalPipeline
    from effiscene.runtime.pipeline import Pipeline

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--image", choices=("right", "t1"), default="right", help="the image changed (default right)")
    ap.add_argument("--change", type=_change, action="append", default=None)
    ap.add_argument("--dy", type=float, action="append", default=None,
                    help="shift the right image down by DY px instead of changing its brightness (repeatable)")
    ap.add_argument("--roll", type=float, action="append", default=None,
                    help="rotate the right image by DEG degrees about its centre instead (repeatable)")
    ap.add_argument("--stop", type=int, default=None)
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    ds = Kitti2015(a.data)
    stop = len(ds) if a.stop is None else min(a.stop, len(ds))
    pipes = {"effiscene": Pipeline.from_dir(a.models, threads=a.threads), "opencv": ClassicalPipeline(threads=a.threads)}
    if (a.dy or a.roll) and a.image != "right":
        raise SystemExit("error: --dy and --roll move the right image; they do not go with --image t1")
    conditions = [(f"gain {g:g}, offset {o:g}, gamma {gm:g}", {"gain": g, "offset": o, "gamma": gm},
                   lambda img, g=g, o=o, gm=gm: np.clip(g * np.power(img, gm) + o, 0.0, 1.0).astype(np.float32))
                  for g, o, gm in (a.change or (() if a.dy or a.roll else DEFAULT_CHANGES))]
    conditions += [(f"{dy:g} px lower", {"dy": dy}, lambda img, dy=dy: _shift_down(img, dy)) for dy in a.dy or ()]
    conditions += [(f"rolled {r:g}°", {"roll": r}, lambda img, r=r: _roll(img, r)) for r in a.roll or ()]
    rows = []
    for label, params, change in conditions:
        for name, pl in pipes.items():
            rot, tr = [], []
            for i in range(stop):
                s = ds[i]
                if s.T_t1_t is None:
                    raise SystemExit(f"error: {a.data}: scene {i} has no pose file (pose/{i:06d}.txt)")
                if a.image == "right":
                    r = pl(s.left_t, s.left_t1, change(s.right_t), s.K, s.baseline)
                else:
                    r = pl(s.left_t, change(s.left_t1), s.right_t, s.K, s.baseline)
                e_rot, _, rel = pose_error(r.T_t1_t, s.T_t1_t)
                rot.append(float(e_rot))
                tr.append(100.0 * float(rel))
            rows.append({**params, "change": label, "pipeline": name, "rot_deg": float(np.mean(rot)),
                         "trans_pct": float(np.mean(tr))})
    name = "right image" if a.image == "right" else "frame t+1"
    print(f"{a.data}, scenes 0-{stop - 1}: {name} changed (gain · {name}^gamma + offset, shifted down or rolled)")
    print(f"| {name} | pipeline | pose ° / % |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r['change']} | {r['pipeline']} | {r['rot_deg']:.4f} / {r['trans_pct']:.2f} |")
    if a.json:
        a.json.write_text(json.dumps({"data": str(a.data), "image": a.image, "rows": rows}, indent=2) + "\n")

if __name__ == "__main__":
    main()

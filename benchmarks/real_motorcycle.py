"""Real-image checks on the Middlebury motorcycle pair that ships in scikit-image.

Two checks, each for the learned networks (ONNX, through the torch-free
runtime backends) beside the OpenCV peers, on the same inputs:

1. **Stereo**: DepthCNN disparity vs SGBM vs the ground-truth disparity
   (``skimage.data.stereo_motorcycle``; invalid GT pixels are ``inf``).
2. **Flow**: the same left/right pair used as a flow pair (left → right).
   For a rectified pair the ground truth is ``u = −disparity, v = 0``.
   FlowCNN F^o vs OpenCV DIS (medium).

Each network runs at the working size the runtime gives it by default, the
aspect ratio kept (``effiscene.data.transforms.fit_size`` to about the area
its model declares: ``working_size``, else ``train_size``, else 256×832;
sides a multiple of the models' divisor), and its output is resized back to
the full 500×741 before scoring, exactly as the runtime does. Scores: EPE (px) over valid GT pixels
and the bad-3 rate. A disparity is scored three ways, since SGBM leaves holes (about 18 % of the
pixels here, most of them the hard ones: occluded, or next to a depth edge):
- dense, the project's protocol (docs/DESIGN.md §4, as on the KITTI server): holes filled by the
  devkit's background interpolation, every valid GT pixel scored;
- on the pixels the method itself covers (SGBM's own figure);
- the networks' disparity on the pixels SGBM covers, the same pixels as SGBM's own figure.
The bad-3 rate is (EPE > 3 px and > 5 % of |GT|, the KITTI D1/Fl rule), in
percent.

The motorcycle pair has disparities of 7–60 px at 741 px width; the shipped
models were trained on synthetic street scenes only, so this is a
domain-transfer check, not a benchmark.

Usage::

    python benchmarks/real_motorcycle.py [--models models/] [--flow-net NAME] [--flow-refine none] [--depth-refine R]
        [--depth-size model|same] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _score(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    err = np.abs(pred - gt) if pred.ndim == 2 else np.linalg.norm(pred - gt, axis=-1)
    mag = np.abs(gt) if gt.ndim == 2 else np.linalg.norm(gt, axis=-1)
    e = err[valid]
    bad = (e > 3.0) & (e > 0.05 * mag[valid])
    return {"epe": float(e.mean()), "bad3_pct": float(100.0 * bad.mean()), "pixels": int(valid.sum())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=Path(__file__).resolve().parent.parent / "models")
    ap.add_argument("--flow-net", default=None, help="the models folder's flow_NAME.onnx instead of flow.onnx")
    from effiscene.runtime.pipeline import DEPTH_REFINES, FLOW_REFINES

    ap.add_argument("--flow-refine", default=None, choices=FLOW_REFINES,
                    help="EffiScene's F^o as Pipeline(flow_refine=...) makes it (default: the pipeline's own; "
                    "the OpenCV row is unchanged)")
    ap.add_argument("--depth-refine", default=None, choices=DEPTH_REFINES,
                    help="EffiScene's disparity as Pipeline(depth_refine=...) makes it (default: the pipeline's own; "
                    "the OpenCV row is unchanged)")
    ap.add_argument("--depth-size", default="model", choices=("model", "same"),
                    help="DepthCNN's working size, as infer's --depth-size: its model's own (default) or the flow's "
                    "working size (the OpenCV row is unchanged)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from skimage import data as skdata

    from effiscene.data.transforms import fit_size
    from effiscene.metrics.flow import interpolate_background
    from effiscene.runtime.backends import OnnxBackend, resize_flow, resize_image
    from effiscene.runtime.classical import ClassicalBackend
    from effiscene.runtime.pipeline import Pipeline

    left_u8, right_u8, disp_gt = skdata.stereo_motorcycle()
    left = left_u8.astype(np.float32) / 255.0
    right = right_u8.astype(np.float32) / 255.0
    H, W = disp_gt.shape
    valid = np.isfinite(disp_gt) & (disp_gt > 0)
    disp_gt = np.where(valid, disp_gt, 0).astype(np.float32)
    flow_gt = np.stack([-disp_gt, np.zeros_like(disp_gt)], axis=-1)

    backends = {"opencv": ClassicalBackend(dis_preset="medium", threads=args.threads)}
    try:
        backends["effiscene"] = OnnxBackend.from_dir(args.models, threads=args.threads, flow_net=args.flow_net)
    except Exception as exc:  # noqa: BLE001 - report and go on with the peer
        print(f"note: no learned models ({exc}); only the OpenCV row", file=sys.stderr)

    rows, disps = {}, {}
    def size_of(be, attr: str) -> tuple[int, int]:
        """The runtime's default working size of one network of ``be`` (``Pipeline.from_dir``'s rule)."""
        info = getattr(getattr(be, attr, None), "info", None)
        return fit_size(H, W, (info.working_size if info is not None else None) or (256, 832), be.size_divisor)

    for name, be in backends.items():
        hw = size_of(be, "flow_model")
        dhw = hw if (args.depth_size == "same" and name == "effiscene") else size_of(be, "depth_model")
        # the pipeline's own depth and flow stages, with the backend's defaults unless an option is given
        opts = {k: v for k, v in (("flow_refine", args.flow_refine), ("depth_refine", args.depth_refine))
                if v is not None and name == "effiscene"}
        pl = Pipeline(be, working_size=hw, depth_working_size=dhw, **opts)
        assert pl.working_size_for(H, W) == tuple(hw) and pl.depth_size_for(H, W) == tuple(dhw)
        disp = disps[name] = pl.stereo_disparity(left, right)
        l_w, r_w = resize_image(left, hw), resize_image(right, hw)
        flow = resize_flow(pl.optical_flow(l_w, r_w), (H, W))
        covered = np.isfinite(disp) & (disp > 0)
        rows[name] = {
            "working_size": list(hw),
            "depth_working_size": list(dhw),
            "disparity": _score(disp, disp_gt, valid & covered) | {"coverage_pct": float(100 * (valid & covered).sum() / valid.sum())},
            "disparity_dense": _score(interpolate_background(np.where(covered, disp, 0).astype(np.float32), covered),
                                      disp_gt, valid),
            "flow_left_to_right": _score(flow, flow_gt, valid),
        }

    # SGBM leaves holes where it finds no match, and its EPE is over the pixels it covers, the
    # easier ones; the networks' disparity is scored there too, on the same pixels
    if "effiscene" in rows:
        rows["effiscene"]["disparity_on_opencv_pixels"] = _score(disps["effiscene"], disp_gt,
                                                                 valid & (disps["opencv"] > 0) & (disps["effiscene"] > 0))
    print(f"Middlebury motorcycle (skimage), {H}x{W}, GT valid {valid.mean():.1%}")
    print(f"{'method':<10} {'flow at':>9} {'disp EPE':>9} {'disp bad3%':>10} {'cover%':>7} {'dense EPE':>9} "
          f"{'dense bad3%':>11} {'flow EPE':>9} {'flow bad3%':>10}")
    for name, r in rows.items():
        d, dd, f = r["disparity"], r["disparity_dense"], r["flow_left_to_right"]
        print(
            f"{name:<10} {r['working_size'][0]:>4}x{r['working_size'][1]:<4} {d['epe']:>9.2f} {d['bad3_pct']:>10.1f} "
            f"{d['coverage_pct']:>7.1f} {dd['epe']:>9.2f} {dd['bad3_pct']:>11.1f} {f['epe']:>9.2f} {f['bad3_pct']:>10.1f}"
        )
    print("disp: on the pixels the method covers; dense: holes filled as the KITTI devkit does, every pixel")
    if "effiscene" in rows:
        d = rows["effiscene"]["disparity_on_opencv_pixels"]
        print(f"effiscene disparity on the pixels SGBM covers: EPE {d['epe']:.2f}, bad-3 {d['bad3_pct']:.1f} %")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

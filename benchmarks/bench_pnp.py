"""Speed of ``effiscene.geometry.pnp.pnp_from_flow`` at the working size.

Builds a KITTI-like street (ground, two walls, far wall) at 256×832, exact
rigid flow for a known pose, adds 0.3 px noise and 30 % random outliers, and
times ``pnp_from_flow`` (point selection + RANSAC + LM) with the default
settings and a few variants. Prints medians (and min/max) in milliseconds plus
the pose error, with the load average so a busy machine is visible.

    python benchmarks/bench_pnp.py [--runs 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from effiscene.geometry import exp_so3, from_rt, pose_error, rigid_flow
from effiscene.geometry.pnp import pnp_from_flow
from effiscene.sizes import parse_hw


def street(H: int, W: int, K: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    xn, yn = (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        c = [
            np.full((H, W), 60.0),
            np.where(yn > 0, 1.65 / yn, np.inf),
            np.where(xn < 0, -5.0 / xn, np.inf),
            np.where(xn > 0, 7.0 / xn, np.inf),
        ]
    return np.min(c, axis=0).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", type=parse_hw, default=(256, 832), help="HxW")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    H, W = args.size
    K = np.array([[721.5 * W / 1242, 0, 609.6 * W / 1242], [0, 721.5 * H / 375, 172.9 * H / 375], [0, 0, 1]])
    T = from_rt(exp_so3(np.deg2rad([0.2, 0.8, -0.1])), [0.05, -0.01, 1.0])
    depth = street(H, W, K)
    flow, _ = rigid_flow(depth, T, K)
    rng = np.random.default_rng(0)
    flow += rng.normal(0, 0.3, flow.shape).astype(np.float32)
    bad = rng.random((H, W)) < 0.3
    flow[bad] = rng.uniform(-30, 30, (int(bad.sum()), 2)).astype(np.float32)

    print(f"size {H}x{W}, cv2 {cv2.__version__}, threads {args.threads}, runs {args.runs}, "
          f"loadavg {os.getloadavg()[0]:.2f}")
    variants = [
        ("default (EPNP, step 4, cap 4000)", {}),
        ("SQPNP", {"flags": cv2.SOLVEPNP_SQPNP}),
        ("cap 1000", {"max_points": 1000}),
        ("step 2, cap 20000", {"step": 2, "max_points": 20000}),
    ]
    for name, kw in variants:
        pnp_from_flow(flow, depth, K, **kw)  # warm-up
        ts = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            res = pnp_from_flow(flow, depth, K, **kw)
            ts.append((time.perf_counter() - t0) * 1e3)
        rot, tr, rel = pose_error(res.T_t1_t, T)
        print(f"{name:36s} median {np.median(ts):6.2f} ms  [min {min(ts):6.2f}, max {max(ts):6.2f}]  "
              f"n={res.n_points} inl={res.inliers} rot={rot:.4f} deg trans={tr * 1e3:.2f} mm ({rel * 100:.2f} %)")


    # The other numpy geometry/RfM stages of the runtime at the same size.
    from effiscene import rfm
    from effiscene.geometry import fb_consistency, warp_backward

    img = rng.random((H, W, 3)).astype(np.float32)
    fr, valid = rigid_flow(depth, T, K)
    C = rfm.residual_map(flow, fr, valid)
    stages = [
        ("rigid_flow", lambda: rigid_flow(depth, T, K)),
        ("warp_backward (H, W, 3)", lambda: warp_backward(img, flow)),
        ("fb_consistency", lambda: fb_consistency(flow, -flow)),
        ("rfm residual+hist+map+fuse", lambda: rfm.fuse(
            rfm.rigid_map(rfm.residual_map(flow, fr, valid), 0.5), fr, flow)),
        ("rfm soft_histogram", lambda: rfm.soft_histogram(C, valid)),
    ]
    for name, fn in stages:
        fn()
        ts = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
        print(f"{name:36s} median {np.median(ts):6.2f} ms  [min {min(ts):6.2f}, max {max(ts):6.2f}]")


if __name__ == "__main__":
    main()

"""Quick accuracy probe of a training checkpoint (torch), beside OpenCV DIS / SGBM.

Runs FlowCNN and DepthCNN of CKPT on the first N pairs of a KITTI-layout
dataset at a given size and prints flow EPE (all valid GT pixels, per-image
mean) and disparity EPE, with DIS (medium) and SGBM on the same resized
inputs. Meant for watching a run, not for reporting (use `effiscene eval`).

    python benchmarks/probe_ckpt.py runs/ship_s1/last.ckpt data/synth_val --n 8 --size 128x416
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ckpt")
    ap.add_argument("data")
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--size", default="128x416")
    ap.add_argument("--iters", type=int, default=None, help="RAFT iterations (default: the checkpoint's)")
    a = ap.parse_args()
    torch.set_num_threads(2)
    from effiscene.data import Kitti2015, resize_sample
    from effiscene.runtime.classical import ClassicalBackend
    from effiscene.sizes import parse_hw
    from effiscene.train.checkpoint import load_nets

    nets = load_nets(a.ckpt, flow_iters=a.iters)
    flow_net, depth_net = nets["flow"], nets["depth"]
    H, W = parse_hw(a.size, "--size")
    ds = Kitti2015(a.data)
    cl = ClassicalBackend("medium", threads=2)
    rows = []
    for i in range(min(a.n, len(ds))):
        s = resize_sample(ds[i], (H, W))
        t = lambda im: torch.from_numpy(np.ascontiguousarray(im.transpose(2, 0, 1)))[None]
        with torch.inference_mode():
            f = flow_net(t(s.left_t), t(s.left_t1))[0].permute(1, 2, 0).numpy()
            d = depth_net(t(s.left_t), t(s.right_t))[0, 0].numpy()
        v = s.valid_occ
        epe = np.linalg.norm(f - s.flow_occ, axis=-1)[v].mean()
        epe_dis = np.linalg.norm(cl.flow(s.left_t, s.left_t1) - s.flow_occ, axis=-1)[v].mean()
        vd = s.valid_disp
        ds_ = cl.disparity(s.left_t, s.right_t)
        derr = np.abs(d - s.disp)[vd].mean()
        derr_sgbm = np.abs(ds_ - s.disp)[vd & (ds_ > 0)].mean()
        zero = np.linalg.norm(s.flow_occ, axis=-1)[v].mean()
        rows.append((epe, epe_dis, zero, derr, derr_sgbm))
    r = np.mean(rows, axis=0)
    print(f"flow EPE net {r[0]:.2f}  DIS {r[1]:.2f}  zero-flow {r[2]:.2f} | disp EPE net {r[3]:.2f}  SGBM {r[4]:.2f}")


if __name__ == "__main__":
    main()

"""Training speed: optimiser steps per second for each stage and working size.

Not a test. Renders a few synthetic scenes at each size (no resize, no
augmentation), then for every (size, stage) builds the stage's StageModel
(fresh weights, so in stages 2–3 PnP runs on untrained outputs — same cost,
often an identity pose) and AdamW, warms up, and times full steps
(forward, backward, clipping, AdamW step). Reports the median, min and max
over the timed steps, with threads, device and the load average at start.

    python benchmarks/bench_train.py                        # 128x416 b4 and 256x832 b2, stages 1-3
    python benchmarks/bench_train.py --sizes 128x416 --batch 4 --steps 5 --json bench_train.json
    python benchmarks/bench_train.py --sizes 128x416 --batch 4 --stages 1 --flow-kind fast   # issue 13
    python benchmarks/bench_train.py --device cuda

On a shared CPU machine set OMP_WAIT_POLICY=PASSIVE and run it alone.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import default_collate

from effiscene.sizes import parse_hw
from effiscene.synth import write_kitti2015
from effiscene.train.config import default_config, model_choices
from effiscene.train.dataset import PairDataset, open_dataset
from effiscene.train.distributed import resolve_device
from effiscene.train.stages import StageModel
from effiscene.train.trainer import make_optimizer


def bench(stage: int, size: tuple[int, int], batch: int, root: Path, steps: int, warmup: int, device, args) -> dict:
    cfg = default_config(stage)
    cfg.data.size = list(size)
    cfg.data.batch = batch
    cfg.model.flow_kind = args.flow_kind
    cfg.model.flow_preset = cfg.model.depth_preset = args.preset
    if args.flow_iters:
        cfg.model.flow_iters = args.flow_iters
    torch.manual_seed(0)
    model = StageModel(cfg).to(device)
    model.step = 10**9  # occlusion masking on, as in a real run past warm-up
    opt = make_optimizer(model, cfg)
    ds = PairDataset(open_dataset(root), list(range(batch)), cfg.data, train=False)
    b = default_collate([ds[i] for i in range(batch)])
    b.pop("index")
    b = {k: v.to(device) for k, v in b.items()}
    times = []
    for i in range(warmup + steps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        out = model(b)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        for g in opt.param_groups:
            torch.nn.utils.clip_grad_norm_(g["params"], cfg.optim.grad_clip)
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {
        "stage": stage,
        "size": list(size),
        "batch": batch,
        "steps_per_s": round(1.0 / med, 4),
        "pairs_per_s": round(batch / med, 4),
        "step_s_median": round(med, 4),
        "step_s_min": round(min(times), 4),
        "step_s_max": round(max(times), 4),
        "timed_steps": len(times),
        "loss": float(out["loss"].detach()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="128x416,256x832", help="comma-separated HxW")
    ap.add_argument("--batch", default="4,2", help="batch per size (comma-separated, same order)")
    ap.add_argument("--stages", default="1,2,3")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per row")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--flow-kind", default="raft", choices=model_choices("flow_kind"))
    ap.add_argument("--preset", default="small", choices=("small", "full"))
    ap.add_argument("--flow-iters", type=int, default=0, help="raft / fast refinements (0 = preset's)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    sizes = [parse_hw(s, "--sizes") for s in args.sizes.split(",")]
    batches = [int(x) for x in args.batch.split(",")]
    if len(batches) == 1:
        batches = batches * len(sizes)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    header = {
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "threads": args.threads,
        "torch": torch.__version__,
        "flow": f"{args.flow_kind}/{args.preset}" + (f" iters={args.flow_iters}" if args.flow_iters else ""),
        "depth": args.preset,
        "load_avg_1m_at_start": load,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }
    print(json.dumps(header))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size, batch in zip(sizes, batches):
            root = Path(tmp) / f"{size[0]}x{size[1]}"
            write_kitti2015(root, batch, seed=0, size=size)
            for stage in (int(s) for s in args.stages.split(",")):
                row = bench(stage, size, batch, root, args.steps, args.warmup, device, args)
                rows.append(row)
                print(json.dumps(row), flush=True)
    print(f"\n{'stage':>5} {'size':>9} {'batch':>5} {'steps/s':>8} {'pairs/s':>8} {'median s':>9} {'min':>7} {'max':>7}")
    for r in rows:
        print(f"{r['stage']:>5} {r['size'][0]}x{r['size'][1]:<5} {r['batch']:>5} {r['steps_per_s']:>8.3f} {r['pairs_per_s']:>8.3f} "
              f"{r['step_s_median']:>9.3f} {r['step_s_min']:>7.3f} {r['step_s_max']:>7.3f}")
    if args.json:
        args.json.write_text(json.dumps({**header, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

"""Torch eager vs onnxruntime on the same FlowCNN (and DepthCNN) weights, CPU.

Usage::

    python benchmarks/bench_flow_ort.py                      # small RAFT preset, 256×832, 2 threads
    python benchmarks/bench_flow_ort.py --preset full --runs 5
    python benchmarks/bench_flow_ort.py --model depth        # DepthCNN
    python benchmarks/bench_flow_ort.py --model pwc          # PWC-style FlowCNN
    python benchmarks/bench_flow_ort.py --profile prof       # onnxruntime profile JSON

Random weights (speed does not depend on them). The model is exported with the
legacy exporter (``dynamo=False``, opset 17, dynamic batch/height/width), then
torch eager (``torch.set_num_threads(threads)``, ``inference_mode``) and
onnxruntime (``intra_op_num_threads=threads``, ``session.intra_op.allow_spinning=0``,
CPUExecutionProvider, all graph optimisations) are timed *interleaved* —
one torch run, one onnxruntime run, repeated — after warm-up, so that load on
a shared machine hits both alike. Prints medians, min/max, the speed-up and
the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from effiscene.sizes import parse_hw


def _build(model: str, preset: str, iters: int | None):
    from effiscene.nn.factory import build_depth_net, build_flow_net

    if model == "depth":
        return build_depth_net(preset=preset)
    kw = {} if iters is None else {"iters": iters}
    return build_flow_net(kind="raft" if model == "raft" else "pwc", preset=preset, **kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=["raft", "pwc", "depth"], default="raft")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--iters", type=int, default=None, help="override the preset's iteration count")
    ap.add_argument("--size", type=parse_hw, default=(256, 832), help="HxW")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--no-torch", action="store_true", help="time onnxruntime only")
    ap.add_argument("--profile", default=None, help="write an onnxruntime profile with this prefix")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument(
        "--omp-passive",
        action="store_true",
        help="set OMP_WAIT_POLICY=PASSIVE for torch (steadier on a loaded machine, slower when idle)",
    )
    args = ap.parse_args(argv)

    h, w = args.size
    load_before = os.getloadavg()
    if args.omp_passive:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"  # must precede the torch import

    import numpy as np
    import onnxruntime as ort
    import torch

    from effiscene.nn.common import count_parameters

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = _build(args.model, args.preset, args.iters).eval()
    params = count_parameters(net)
    a = torch.rand(1, 3, h, w)
    b = torch.rand(1, 3, h, w)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        t0 = time.perf_counter()
        torch.onnx.export(
            net,
            (a, b),
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["image1", "image2"],
            output_names=["out"],
            dynamic_axes={"image1": {0: "B", 2: "H", 3: "W"}, "image2": {0: "B", 2: "H", 3: "W"}, "out": {0: "B", 2: "H", 3: "W"}},
        )
        export_s = time.perf_counter() - t0
        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if args.profile:
            so.enable_profiling = True
            so.profile_file_prefix = args.profile
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        providers = sess.get_providers()
        feed = {"image1": a.numpy(), "image2": b.numpy()}

        with torch.inference_mode():
            ref = net(a, b).numpy()
        out = sess.run(None, feed)[0]
        max_diff = float(np.abs(out - ref).max())

        t_torch: list[float] = []
        t_ort: list[float] = []
        with torch.inference_mode():
            for i in range(args.warmup + args.runs):
                if not args.no_torch:
                    t0 = time.perf_counter()
                    net(a, b)
                    dt_t = (time.perf_counter() - t0) * 1e3
                t0 = time.perf_counter()
                sess.run(None, feed)
                dt_o = (time.perf_counter() - t0) * 1e3
                if i >= args.warmup:
                    t_ort.append(dt_o)
                    if not args.no_torch:
                        t_torch.append(dt_t)
        if args.profile:
            print("profile:", sess.end_profiling())

    load_after = os.getloadavg()

    def stats(v: list[float]) -> dict:
        return {"median_ms": statistics.median(v), "min_ms": min(v), "max_ms": max(v)} if v else {}

    res = {
        "model": args.model,
        "preset": args.preset,
        "iters": getattr(net, "iters", None),
        "size": [h, w],
        "threads": args.threads,
        "runs": args.runs,
        "params": params,
        "provider": providers[0],
        "export_s": round(export_s, 1),
        "max_abs_diff": max_diff,
        "torch": stats(t_torch),
        "onnxruntime": stats(t_ort),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
        "loadavg_before": load_before,
        "loadavg_after": load_after,
    }
    if t_torch:
        res["speedup"] = res["torch"]["median_ms"] / res["onnxruntime"]["median_ms"]
    print(
        f"{args.model}/{args.preset} iters={res['iters']} {h}x{w} threads={args.threads} params={params:,} "
        f"provider={providers[0]} |ort-torch|max={max_diff:.2e}"
    )
    if t_torch:
        print(f"  torch eager : median {res['torch']['median_ms']:.1f} ms  [{res['torch']['min_ms']:.1f}, {res['torch']['max_ms']:.1f}]")
    print(f"  onnxruntime : median {res['onnxruntime']['median_ms']:.1f} ms  [{res['onnxruntime']['min_ms']:.1f}, {res['onnxruntime']['max_ms']:.1f}]")
    if t_torch:
        print(f"  speed-up ort/torch: {res['speedup']:.2f}x")
    print(f"  loadavg before {tuple(round(x, 2) for x in load_before)} after {tuple(round(x, 2) for x in load_after)}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

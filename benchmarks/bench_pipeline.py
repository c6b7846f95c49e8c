"""Whole-pipeline and FlowCNN timing: onnxruntime fp32 vs int8 vs torch eager, same weights.

Usage (from the repository root, venv active)::

    python benchmarks/bench_pipeline.py                     # random weights, 256x832, 2 threads
    python benchmarks/bench_pipeline.py --ckpt runs/s3/last.pt --runs 10 --json bench_pipeline.json
    python benchmarks/bench_pipeline.py --profile prof/     # + onnxruntime profile of flow.onnx
    python benchmarks/bench_pipeline.py --flow-kind fast    # with issue 13's FastFlowCNN

What it does:

1. builds the networks from ``--ckpt`` (else the default config's small
   presets with random weights, FlowCNN of ``--flow-kind``, −dnn variant so
   PoseNet is included), exports
   them with ``effiscene.export.onnx_export.export_all`` into ``--models`` (a
   temporary folder by default) with int8 twins calibrated on generated
   scenes at ``--size``;
2. times FlowCNN alone, round-robin: torch eager (``torch.inference_mode``,
   ``torch.set_num_threads(threads)``, ``OMP_WAIT_POLICY=PASSIVE``) vs the
   onnxruntime fp32 and int8 sessions of the runtime's session factory, and
   reports the onnxruntime / torch speed-up;
3. times the whole pipeline with :func:`effiscene.runtime.bench.run_bench`
   (all the rows of ``effiscene bench``).

The load average is printed before and after: another busy process makes
every figure slower and noisier, and on a machine with few cores it takes a
large share of the time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts its thread pool


from effiscene.runtime.bench import load_avg, machine_busy, print_bench, run_bench, time_rows  # noqa: E402
from effiscene.sizes import parse_hw  # noqa: E402


def _random_checkpoint(path: Path, iters: int | None, flow_kind: str = "raft") -> Path:
    import torch

    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.config import default_config
    from effiscene.train.stages import build_nets

    cfg = default_config(stage=3, pose="posenet")
    cfg.model.flow_kind = flow_kind
    if iters is not None:
        cfg.model.flow_iters = iters
    cfg.data.root = "random weights (benchmark)"
    torch.manual_seed(0)
    nets = build_nets(cfg.model)
    save_checkpoint(path, nets=nets, config=cfg, step=0)
    return path


def time_flow(models: Path, ckpt: Path, size: tuple[int, int], runs: int, warmup: int, threads: int) -> dict:
    """FlowCNN alone: torch eager vs onnxruntime fp32 / int8, round-robin, medians in ms."""
    import torch

    from effiscene.export.onnx_export import wrap_network
    from effiscene.export.quantize import calibration_frames, feeds_from_frames
    from effiscene.runtime.models import load_model, model_path
    from effiscene.train.checkpoint import load_nets

    torch.set_num_threads(threads)
    nets = load_nets(ckpt)
    flow = wrap_network("flow", nets["flow"]).eval()
    feeds = feeds_from_frames("flow", calibration_frames(None, size, n=1, seed=99))[0]
    ta, tb = torch.from_numpy(feeds["image1"]), torch.from_numpy(feeds["image2"])
    runners = {}
    with torch.inference_mode():
        runners["torch eager"] = lambda: flow(ta, tb)
        fp32 = load_model(model_path(models, "flow"), "flow", threads=threads)
        runners["onnxruntime fp32"] = lambda: fp32.run(feeds["image1"], feeds["image2"])
        if model_path(models, "flow", int8=True).is_file():
            q = load_model(model_path(models, "flow", int8=True), "flow", threads=threads)
            runners["onnxruntime int8"] = lambda: q.run(feeds["image1"], feeds["image2"])
        out = time_rows(runners, runs, warmup)
    t = out["torch eager"]["median_ms"]
    for k in out:
        out[k]["speedup_vs_torch"] = t / out[k]["median_ms"]
    return out


def profile_flow(models: Path, size: tuple[int, int], threads: int, folder: Path, int8: bool = False) -> list:
    """Run flow.onnx under onnxruntime's profiler; return the top op types by total time."""
    import onnxruntime as ort

    from effiscene.export.quantize import calibration_frames, feeds_from_frames
    from effiscene.runtime.models import model_path

    folder.mkdir(parents=True, exist_ok=True)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.enable_profiling = True
    opts.profile_file_prefix = str(folder / ("flow_int8" if int8 else "flow_fp32"))
    sess = ort.InferenceSession(str(model_path(models, "flow", int8=int8)), opts, providers=["CPUExecutionProvider"])
    feeds = feeds_from_frames("flow", calibration_frames(None, size, n=1, seed=99))[0]
    for _ in range(3):
        sess.run(None, feeds)
    prof = sess.end_profiling()
    events = json.loads(Path(prof).read_text())
    by_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            by_op[op] = by_op.get(op, 0.0) + e.get("dur", 0) / 1000.0 / 3
    return sorted(((k, round(v, 2)) for k, v in by_op.items()), key=lambda kv: -kv[1])[:12]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", type=Path, help="trainer checkpoint (default: random weights)")
    ap.add_argument("--models", type=Path, help="models folder to export into (default: a temp folder)")
    ap.add_argument("--size", type=parse_hw, default=(256, 832), help="HxW")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=None, help="flow refinements (random weights only)")
    ap.add_argument("--flow-kind", default="raft", choices=("raft", "pwc", "fast"),
                    help="FlowCNN of the random-weight checkpoint (fast: issue 13's CPU-shaped net)")
    ap.add_argument("--no-int8", action="store_true")
    ap.add_argument("--no-pipeline", action="store_true", help="FlowCNN timing only")
    ap.add_argument("--profile", type=Path, help="write onnxruntime profiles of flow.onnx here")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    size = args.size
    load0 = load_avg()
    print(f"load average before: {load0} on {os.cpu_count()} CPUs", flush=True)
    if machine_busy(load0):
        print("warning: the machine is busy; timings will be pessimistic and noisy", file=sys.stderr)
    tmp = tempfile.TemporaryDirectory(prefix="effiscene-bench-")
    models = args.models or Path(tmp.name) / "models"
    ckpt = args.ckpt or _random_checkpoint(Path(tmp.name) / "random.pt", args.iters, args.flow_kind)

    from effiscene.export.onnx_export import export_all
    from effiscene.export.quantize import calibration_frames
    from effiscene.train.checkpoint import load_nets_and_config

    t0 = time.perf_counter()
    run_cfg, nets = load_nets_and_config(ckpt)
    cfg = run_cfg.to_dict()
    frames = None if args.no_int8 else calibration_frames(None, size, n=8)
    report = export_all(nets, models, size=size, config=cfg, int8=not args.no_int8, calib_frames=frames,
                        weights_from=ckpt)
    print(f"export + verify{' + int8' if not args.no_int8 else ''}: {time.perf_counter() - t0:.1f} s", flush=True)
    for kind, q in report.int8.items():
        print(f"  int8 {kind}: error {q['error']:.4g} ({q['metric']}), bar {q['bar']}, "
              f"{'written' if q['file'] else 'NOT written'}; strategy: {q['strategy']}")
    result: dict = {"size": list(size), "threads": args.threads, "runs": args.runs, "load_avg_before": load0,
                    "params": report.params, "int8": report.int8}
    flow = time_flow(models, ckpt, size, args.runs, args.warmup, args.threads)
    result["flow"] = flow
    print(f"\nFlowCNN alone at {size[0]}x{size[1]}, {args.threads} threads, median of {args.runs}:")
    for k, v in flow.items():
        print(f"  {k:18s} {v['median_ms']:8.1f} ms  (min {v['min_ms']:.1f}, max {v['max_ms']:.1f})  "
              f"x{v['speedup_vs_torch']:.2f} vs torch")
    if args.profile:
        result["profile_fp32"] = profile_flow(models, size, args.threads, args.profile)
        print("  onnxruntime fp32 top ops (ms/run):", result["profile_fp32"])
        if not args.no_int8 and (models / "flow.int8.onnx").is_file():
            result["profile_int8"] = profile_flow(models, size, args.threads, args.profile, int8=True)
            print("  onnxruntime int8 top ops (ms/run):", result["profile_int8"])
    if not args.no_pipeline:
        bench = run_bench(size=size, runs=args.runs, warmup=args.warmup, threads=args.threads,
                          models_dir=models, ckpt=ckpt)
        result["pipeline"] = bench
        print_bench(bench)
    result["load_avg_after"] = load_avg()
    print(f"load average after: {result['load_avg_after']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

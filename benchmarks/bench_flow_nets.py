"""FlowCNN alone, RAFT-small vs FastFlowCNN (issue 13): torch eager, onnxruntime fp32 and int8.

Usage (from the repository root, venv active)::

    python benchmarks/bench_flow_nets.py                         # 256x832 and 128x416, 2 threads, 7 runs
    python benchmarks/bench_flow_nets.py --runs 5 --json flow_nets.json
    python benchmarks/bench_flow_nets.py --raft-models models    # RAFT rows from the shipped flow_raft(.int8).onnx

For each network (``--nets``, default ``raft,fast``: RAFT-small with 8 iterations,
the shipped shape, and the small FastFlowCNN with 3 refinements; random
weights, ``torch.manual_seed(0)``) and each size:

1. parameters and GFLOPs (``torch.utils.flop_counter``: convolutions and
   matrix products, 2 FLOPs per multiply-add);
2. the ONNX graph the exporter writes (dynamic shapes, traced at the size) and
   its static QDQ int8 twin with the exporter's first recipe
   (``export.onnx_export.INT8_STRATEGIES[0]``: convolutions and elementwise
   ops, the refinement block included) calibrated on generated scenes, with
   its int8-vs-fp32 error (``export.quantize.output_error``) on a frame not
   used for calibration;
3. timings, round-robin (run i of every row before run i+1 of any, so slow
   periods of a shared machine hit all rows alike): torch eager
   (``torch.inference_mode``, ``torch.set_num_threads``) and onnxruntime fp32 /
   int8 sessions of the runtime's own session factory
   (:func:`effiscene.runtime.session.make_session`: CPUExecutionProvider,
   ``--threads`` intra-op threads, no spinning). Median, min and max in ms.

``--raft-models DIR`` times ``DIR/flow_raft.onnx`` / ``DIR/flow_raft.int8.onnx`` (the
shipped RAFT-small; ``DIR/flow.onnx`` in a folder without them; its int8 error is the one its metadata records) instead of the
random-weight export for the RAFT onnxruntime rows (the torch row keeps the
random weights of the same shape). The load
average is printed before and after: on a shared machine every figure is
pessimistic and noisy.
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


from effiscene.runtime.bench import time_rows  # noqa: E402
from effiscene.sizes import format_hw, parse_hw  # noqa: E402

NETS = {"raft": ("raft", "small"), "fast": ("fast", "small")}


def gflops(net, size: tuple[int, int]) -> float:
    """Forward GFLOPs of ``net`` on one pair at ``size`` (convolutions and matmuls)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.rand(1, 3, *size)
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        net(x, x)
    return fc.get_total_flops() / 1e9


def export_pair(net, size: tuple[int, int], folder: Path, int8: bool) -> dict:
    """``flow.onnx`` (+ ``flow.int8.onnx``) of ``net`` in ``folder``; the int8 error vs fp32."""
    from effiscene.export.onnx_export import INT8_STRATEGIES, export_to_model, wrap_network
    from effiscene.export.quantize import calibration_frames, feeds_from_frames, quantize_model

    folder.mkdir(parents=True, exist_ok=True)
    model = export_to_model("flow", wrap_network("flow", net), size, dynamic=True)
    (folder / "flow.onnx").write_bytes(model.SerializeToString())
    out = {"fp32": folder / "flow.onnx"}
    if int8:
        frames = calibration_frames(None, size, n=4)
        label, ops, excl = INT8_STRATEGIES[0]
        res = quantize_model("flow", model, folder / "flow.int8.onnx", feeds_from_frames("flow", frames[:3]),
                             feeds_from_frames("flow", frames[3:]), op_types=ops, exclude=excl, write_if_worse=True)
        out.update(int8=folder / "flow.int8.onnx", int8_error_px=res.error, int8_recipe=label)
    return out


def shipped_pair(folder: Path, int8: bool) -> dict:
    """The RAFT-small FlowCNN of ``folder`` (``flow_raft.onnx`` where the folder has it, as the bundled
    one does, else ``flow.onnx``), its int8 twin, and the int8 error its metadata records."""
    from effiscene.export.metadata import read_metadata
    from effiscene.runtime.models import model_path

    net = "raft" if model_path(folder, "flow", flow_net="raft").is_file() else None
    out = {"fp32": model_path(folder, "flow", flow_net=net)}
    twin = model_path(folder, "flow", int8=True, flow_net=net)
    if int8 and twin.is_file():
        out["int8"] = twin
        out["int8_error_px"] = float(read_metadata(out["int8"]).get("effiscene.int8_epe_vs_fp32", "nan"))
    return out

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="256x832,128x416", help="comma-separated HxW")
    ap.add_argument("--nets", default="raft,fast", help=f"comma-separated, of {', '.join(NETS)}")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-int8", action="store_true")
    ap.add_argument("--no-torch", action="store_true", help="skip the torch-eager rows")
    ap.add_argument("--raft-models", type=Path, help="folder with the shipped RAFT-small flow_raft.onnx (or flow.onnx) and its int8 twin")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import torch

    from effiscene.export.quantize import calibration_frames, feeds_from_frames
    from effiscene.nn import build_flow_net, count_parameters
    from effiscene.runtime.bench import load_avg, machine_busy
    from effiscene.runtime.session import make_session

    torch.set_num_threads(args.threads)
    sizes = [parse_hw(s, "--sizes") for s in args.sizes.split(",")]
    names = [n.strip() for n in args.nets.split(",")]
    for n in names:
        if n not in NETS:
            ap.error(f"unknown net {n!r}; expected {', '.join(NETS)}")
    load0 = load_avg()
    print(f"load average before: {load0} on {os.cpu_count()} CPUs; {args.threads} threads, median of {args.runs}",
          flush=True)
    if machine_busy(load0):
        print("warning: the machine is busy; timings will be pessimistic and noisy", file=sys.stderr)
    result: dict = {"threads": args.threads, "runs": args.runs, "load_avg_before": load0, "nets": {}, "rows": []}
    nets = {}
    for n in names:
        torch.manual_seed(0)
        nets[n] = build_flow_net(*NETS[n]).eval()
        result["nets"][n] = {"class": type(nets[n]).__name__, "params": count_parameters(nets[n]),
                             "iters": int(nets[n].iters), "size_divisor": int(nets[n].size_divisor)}
    with tempfile.TemporaryDirectory(prefix="effiscene-flownets-") as tmp:
        for size in sizes:
            feeds = feeds_from_frames("flow", calibration_frames(None, size, n=1, seed=99))[0]
            ta, tb = torch.from_numpy(feeds["image1"]), torch.from_numpy(feeds["image2"])
            runners, info = {}, {}
            for n, net in nets.items():
                t0 = time.perf_counter()
                if n == "raft" and args.raft_models is not None:
                    files = shipped_pair(args.raft_models, int8=not args.no_int8)
                else:
                    files = export_pair(net, size, Path(tmp) / n / format_hw(size), int8=not args.no_int8)
                info[n] = {"gflops": gflops(net, size), "export_s": time.perf_counter() - t0,
                           "int8_error_px": files.get("int8_error_px"), "onnx": str(files["fp32"])}
                print(f"{n} at {format_hw(size)}: {info[n]['gflops']:.2f} GFLOPs, export"
                      f"{' + int8' if 'int8' in files else ''} {info[n]['export_s']:.0f} s"
                      + (f", int8 error {files['int8_error_px']:.4f} px" if "int8" in files else ""), flush=True)
                if not args.no_torch:
                    runners[(n, "torch eager fp32")] = (lambda net=net: net(ta, tb))
                for prec in ("fp32", "int8"):
                    if prec in files:
                        sess = make_session(files[prec], threads=args.threads)
                        runners[(n, f"onnxruntime {prec}")] = (lambda s=sess: s.run(None, feeds))
            with torch.inference_mode():
                times = time_rows(runners, args.runs, args.warmup)
            for (n, backend), t in times.items():
                result["rows"].append({"net": n, "size": list(size), "backend": backend, **t, **info[n]})
    result["load_avg_after"] = load_avg()
    print(f"\n{'net':6} {'size':>8} {'backend':18} {'median ms':>10} {'min':>8} {'max':>8} {'GFLOPs':>7} {'params':>9}")
    for r in result["rows"]:
        print(f"{r['net']:6} {format_hw(tuple(r['size'])):>8} {r['backend']:18} {r['median_ms']:10.1f} "
              f"{r['min_ms']:8.1f} {r['max_ms']:8.1f} {r['gflops']:7.2f} {result['nets'][r['net']]['params']:9d}")
    print(f"load average after: {result['load_avg_after']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""FastFlowCNN shapes side by side in onnxruntime: parameters, GFLOPs, time, and where the time goes.

Usage (from the repository root, venv active; nothing else running)::

    python benchmarks/bench_fast_variants.py                       # small and wide, 256x832, 2 threads
    python benchmarks/bench_fast_variants.py --variant r128=refine_dim=128,hidden_dim=96 --profile
    python benchmarks/bench_fast_variants.py --preset small --variant enc=enc_channels=16:32:64:128,enc_blocks=2:3

Each variant is a preset (``--preset NAME``, any of ``effiscene.nn.flow_fast.PRESETS``)
or ``NAME=KEY=VALUE,KEY=VALUE`` overrides of the small preset (tuples written
``a:b:c``). Random weights (speed does not depend on them), exported at one static
size (``export_to_model(..., dynamic=False)``), timed round-robin by sessions of the
runtime's own factory (:func:`effiscene.runtime.session.make_session`) through the
bench's :func:`effiscene.runtime.bench.time_rows`. ``--profile``
adds onnxruntime's per-operator profile: milliseconds per run by operator type and
the costliest nodes. The load average is printed: figures from a busy machine are
pessimistic and noisy.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from effiscene.sizes import parse_hw  # noqa: E402


def _value(text: str):
    if ":" in text:
        return tuple(int(v) for v in text.split(":"))
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_variant(text: str) -> tuple[str, dict]:
    """``"r128=refine_dim=128,hidden_dim=96"`` → ``("r128", {"refine_dim": 128, "hidden_dim": 96})``."""
    name, sep, rest = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=KEY=VALUE[,KEY=VALUE], got {text!r}")
    kw = {}
    for item in rest.split(","):
        key, sep, val = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"{text!r}: {item!r} is not KEY=VALUE")
        kw[key.strip()] = _value(val.strip())
    return name, kw


def profile(path: Path, feeds: dict, threads: int, runs: int, top: int) -> tuple[dict, dict]:
    """Milliseconds per run by operator type and by node, from onnxruntime's profiler."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        so.profile_file_prefix = str(Path(tmp) / "prof")
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        for _ in range(runs):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    by_op, by_node = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by_op[e["args"]["op_name"]] += e["dur"] / 1e3 / runs
            by_node[e["name"][: -len("_kernel_time")]] += e["dur"] / 1e3 / runs
    return dict(by_op.most_common(top)), dict(by_node.most_common(top))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", action="append", default=None, help="a FastFlowConfig preset (repeatable)")
    ap.add_argument("--variant", action="append", type=parse_variant, default=[],
                    help="NAME=KEY=VALUE,...: small-preset overrides (repeatable)")
    ap.add_argument("--size", type=parse_hw, default=(256, 832), help="HxW")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=9)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--profile", action="store_true", help="per-operator profile of each variant")
    ap.add_argument("--top", type=int, default=10, help="operator types / nodes listed by --profile")
    a = ap.parse_args(argv)

    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_flow_nets import gflops

    from effiscene.export.onnx_export import export_to_model, wrap_network
    from effiscene.nn.flow_fast import PRESETS, FastFlowCNN
    from effiscene.runtime.bench import time_rows
    from effiscene.runtime.session import make_session

    presets = a.preset if a.preset is not None else (["small", "wide"] if not a.variant else [])
    variants = [(p, PRESETS[p]()) for p in presets] + [(n, PRESETS["small"](**kw)) for n, kw in a.variant]
    if not variants:
        ap.error("nothing to time")
    print(f"load average before: {os.getloadavg()}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in variants:
            torch.manual_seed(0)
            net = FastFlowCNN(cfg).eval()
            model = export_to_model("flow", wrap_network("flow", net), a.size, dynamic=False)
            path = Path(tmp) / f"{name}.onnx"
            path.write_bytes(model.SerializeToString())
            sess = make_session(path, threads=a.threads)
            rng = np.random.default_rng(0)
            feeds = {i.name: rng.random([d if isinstance(d, int) else 1 for d in i.shape], dtype=np.float32)
                     for i in sess.get_inputs()}
            rows.append({"name": name, "path": path, "sess": sess, "feeds": feeds,
                         "params_m": sum(p.numel() for p in net.parameters()) / 1e6, "gflops": gflops(net, a.size)})
        # round-robin, so that slow periods of a shared machine hit every variant alike
        t = time_rows({r["name"]: (lambda r=r: r["sess"].run(None, r["feeds"])) for r in rows}, a.runs, a.warmup)
        print(f"load average after: {os.getloadavg()}")
        print(f"{a.size[0]}x{a.size[1]}, {a.threads} threads, median of {a.runs}:")
        for r in rows:
            m = t[r["name"]]
            print(f"  {r['name']:10s} {r['params_m']:.3f} M params  {r['gflops']:.2f} GFLOPs  "
                  f"{m['median_ms']:6.1f} ms  (min {m['min_ms']:.1f}, max {m['max_ms']:.1f})")
        if a.profile:
            for r in rows:
                ops, nodes = profile(r["path"], r["feeds"], a.threads, a.runs, a.top)
                print(f"{r['name']}: by operator (ms/run): " + ", ".join(f"{k} {v:.1f}" for k, v in ops.items()))
                print("  costliest nodes: " + ", ".join(f"{k} {v:.2f}" for k, v in nodes.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Single convolutions, onnxruntime fp32 vs static int8: what int8 can buy on this CPU (issue 13).

Usage (from the repository root, venv active, nothing else running)::

    python benchmarks/bench_int8_conv.py                  # 2 threads, 30 runs per layer
    python benchmarks/bench_int8_conv.py --threads 1 --runs 50 --json int8_conv.json

Issue 13 asks for an int8 FlowCNN at least 1.3x faster than fp32. A whole network
mixes convolutions with ops int8 cannot speed up (the warp's gathers, the
correlation MatMuls, softmax) and pays Quantize/Dequantize at every boundary, so
this script asks the simpler question first: how much faster is one
convolution, alone, when it is int8? For each layer shape (the FastFlowCNN's
layers at 256x832, and a large dense one as the best case for int8) it builds a
one-Conv ONNX graph with random weights, quantizes it with the exporter's recipe
(:func:`export.quantize.quantize_qdq`: QDQ, per-channel signed weights, unsigned
activations, calibrated on 8 random inputs), opens both with the runtime's session factory
(:func:`effiscene.runtime.session.make_session`) and times them round-robin
(median of ``--runs``). The CPU's int8 dot-product extensions (VNNI) are read
from ``/proc/cpuinfo`` and printed: without them MLAS multiplies u8 x s8 with
AVX2 ``vpmaddubsw``, whose 16-bit intermediate sums need extra work, and fp32
NCHWc convolutions are already close to the FMA peak.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

#: (name, C_in, C_out, kernel (kh, kw), groups, H, W): the FastFlowCNN's layers at
#: 256x832 (1/8 = 32x104, 1/16 = 16x52) and a large dense layer.
LAYERS = (
    ("enc 1/2 3x3 3->16 s1 at 128x416", 3, 16, (3, 3), 1, 128, 416),
    ("1/8 pointwise 64->64", 64, 64, (1, 1), 1, 32, 104),
    ("1/8 depthwise 1x7, 64", 64, 64, (1, 7), 64, 32, 104),
    ("1/8 3x3 96->64 (refinement input)", 96, 64, (3, 3), 1, 32, 104),
    ("1/16 pointwise 96->96", 96, 96, (1, 1), 1, 16, 52),
    ("large dense 3x3 128->128 at 64x208", 128, 128, (3, 3), 1, 64, 208),
)


def vnni_flags() -> list[str]:
    """The VNNI-like CPU flags present (``avx512_vnni``, ``avx_vnni``, ``amx_int8``), from /proc/cpuinfo."""
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")).split()
    except (OSError, StopIteration):
        return []
    return [f for f in ("avx512_vnni", "avx_vnni", "amx_int8") if f in flags]


def conv_model(c_in: int, c_out: int, k: tuple[int, int], groups: int, h: int, w: int, seed: int):
    """A one-Conv fp32 ONNX model (input ``x`` (1, c_in, h, w), output ``y``), random weights, 'same' padding."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    wt = (rng.standard_normal((c_out, c_in // groups, *k)) * (2.0 / (c_in // groups * k[0] * k[1])) ** 0.5).astype(np.float32)
    b = (rng.standard_normal(c_out) * 0.1).astype(np.float32)
    pads = [k[0] // 2, k[1] // 2, k[0] // 2, k[1] // 2]
    node = helper.make_node("Conv", ["x", "w", "b"], ["c"], kernel_shape=list(k), pads=pads, group=groups)
    relu = helper.make_node("Relu", ["c"], ["y"])
    graph = helper.make_graph(
        [node, relu], "conv",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, c_in, h, w])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, c_out, h, w])],
        initializer=[numpy_helper.from_array(wt, "w"), numpy_helper.from_array(b, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    return model


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args(argv)

    import onnx

    from effiscene.export.quantize import quantize_qdq
    from effiscene.runtime.session import make_session

    rows = []
    with tempfile.TemporaryDirectory(prefix="int8_conv_") as tmp:
        sessions = []
        for i, (name, ci, co, k, g, h, w) in enumerate(LAYERS):
            fp32, q8 = Path(tmp) / f"{i}.onnx", Path(tmp) / f"{i}.int8.onnx"
            onnx.save(conv_model(ci, co, k, g, h, w, seed=i), fp32)
            rng = np.random.default_rng(100 + i)
            calib = [{"x": np.abs(rng.standard_normal((1, ci, h, w))).astype(np.float32)} for _ in range(8)]
            quantize_qdq(fp32, q8, calib)
            x = np.abs(np.random.default_rng(200 + i).standard_normal((1, ci, h, w))).astype(np.float32)
            s32, s8 = make_session(fp32, threads=a.threads), make_session(q8, threads=a.threads)
            err = float(np.abs(s32.run(None, {"x": x})[0] - s8.run(None, {"x": x})[0]).mean())
            sessions.append((name, ci, co, k, g, h, w, s32, s8, x, err))
        times = {n: ([], []) for n, *_ in sessions}
        for _ in range(3):  # warm-up
            for name, *_, s32, s8, x, _err in sessions:
                s32.run(None, {"x": x}), s8.run(None, {"x": x})
        for _ in range(a.runs):  # round-robin: a slow moment hits every row alike
            for name, *_, s32, s8, x, _err in sessions:
                for sess, sink in ((s32, times[name][0]), (s8, times[name][1])):
                    t0 = time.perf_counter()
                    sess.run(None, {"x": x})
                    sink.append((time.perf_counter() - t0) * 1e3)
        for name, ci, co, k, g, h, w, *_rest, err in sessions:
            t32, t8 = statistics.median(times[name][0]), statistics.median(times[name][1])
            macs = h * w * co * (ci // g) * k[0] * k[1]
            rows.append({"layer": name, "mmacs": macs / 1e6, "fp32_ms": t32, "int8_ms": t8,
                         "speedup": t32 / t8, "mean_abs_err": err})

    flags = vnni_flags()
    print(f"CPU int8 dot-product flags: {', '.join(flags) or 'none (AVX2 only)'}; {a.threads} threads, median of {a.runs}")
    print(f"{'layer':40s} {'MMACs':>8s} {'fp32 ms':>8s} {'int8 ms':>8s} {'fp32/int8':>9s}")
    for r in rows:
        print(f"{r['layer']:40s} {r['mmacs']:8.1f} {r['fp32_ms']:8.3f} {r['int8_ms']:8.3f} {r['speedup']:9.2f}")
    if a.json:
        a.json.write_text(json.dumps({"threads": a.threads, "runs": a.runs, "cpu_flags": flags, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of the runtime's RfM + fusion stage (``effiscene.rfm.numpy_ops``) at 256×832.

Times, on a street-like scene (smooth rigid flow, 0.3 px noise, two moving
boxes, 15 % invalid rigid flow), each op the runtime calls and the whole stage
(residual_map + soft_histogram + boundary + rigid_map + fuse, as in
``runtime/pipeline.py`` step 7–8), for

- ``old``: the implementation before the speed-up (float64, ``np.quantile``,
  fresh temporaries), kept below for comparison (computing the current
  formula, ``C_F = r / (r + max(quantile_q(r), floor_px))`` with the defaults
  q = 0.5, floor 0.5 px, so the results can be compared);
- ``new``: the current separate functions;
- ``rfm_fuse``: the one-call fast path (also with caller-owned outputs, and
  alone: back to back with warm caches; the rows above take turns with the
  old code, whose ~30 MB of temporaries evict the caches and churn the heap).

Prints medians [p10, p90] of ``--runs`` runs after warm-up, in milliseconds
(old and new take turns run by run, so both see the same load), with the load
average so a busy machine is visible, and the differences of the results.

    python benchmarks/bench_rfm.py [--runs 100] [--size 256x832]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from effiscene.rfm import numpy_ops as R

# ---------------------------------------------------------------- the implementation before


def old_residual_map(flow_o, flow_r, valid=None, q=0.5, floor_px=0.5):
    valid = np.ones(flow_o.shape[:2], bool) if valid is None else valid.astype(bool, copy=False)
    d = flow_o.astype(np.float64) - flow_r.astype(np.float64)
    r = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    valid = valid & np.isfinite(r)
    scale = float(floor_px)
    if valid.any():
        scale = max(float(np.quantile(r[valid], q)), scale)
    r = np.where(valid, r, 0.0)
    return (r / (r + scale)).astype(np.float32)


def old_soft_histogram(C, valid=None, bins=100):
    valid = np.ones(C.shape, bool) if valid is None else valid.astype(bool, copy=False)
    x = C.astype(np.float64)[valid & np.isfinite(C)]
    h = np.zeros(bins, np.float64)
    if x.size == 0:
        h[0] = 1.0
        return h.astype(np.float32)
    x = np.clip(x, 0.0, 1.0) * (bins - 1)
    i0 = np.minimum(np.floor(x).astype(np.int64), bins - 2)
    frac = x - i0
    h += np.bincount(i0, weights=1.0 - frac, minlength=bins)
    h += np.bincount(i0 + 1, weights=frac, minlength=bins)
    return (h / x.size).astype(np.float32)


def old_rigid_map(C, g, alpha=20.0):
    C = np.asarray(C, dtype=np.float64)
    z = float(alpha) * (C - np.asarray(g, dtype=np.float64))
    return (0.5 * (1.0 - np.tanh(0.5 * z))).astype(np.float32)


def old_fuse(M_R, flow_r, flow_o):
    m = M_R.astype(np.float32)[..., None]
    return (m * flow_r.astype(np.float32) + (1.0 - m) * flow_o.astype(np.float32)).astype(np.float32)


# ---------------------------------------------------------------- scene


def scene(H: int, W: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    # expansion-like rigid flow growing towards the image border, as for forward motion
    cx, cy = 0.49 * W, 0.46 * H
    fr = np.stack([(xs - cx) * 0.03, (ys - cy) * 0.03 + 0.5], -1).astype(np.float32)
    fo = fr + rng.normal(0, 0.3, fr.shape).astype(np.float32)
    fo[H // 3 : H // 2, W // 5 : W // 3] += np.float32([6.0, -1.0])
    fo[H // 2 : 3 * H // 4, W // 2 : 3 * W // 5] += np.float32([-3.0, 0.5])
    valid = rng.random((H, W)) > 0.15
    valid[: H // 6] = False  # sky: no depth
    fr[~valid] = 0.0  # as rigid_flow writes it
    return fo, fr, valid


def boundary_fn():
    rng = np.random.default_rng(1)
    return R.BoundaryMLP(rng.normal(0, 0.1, (32, 100)), np.zeros(32), rng.normal(0, 0.1, (1, 32)), np.zeros(1))


def timeit(*fns, runs: int, warm: int = 5) -> list[tuple[float, float, float]]:
    """(median, p10, p90) ms of each fn; the fns take turns, so a busy machine slows all alike."""
    for _ in range(warm):
        for fn in fns:
            fn()
    ts = [[] for _ in fns]
    for _ in range(runs):
        for fn, t in zip(fns, ts):
            t0 = time.perf_counter()
            fn()
            t.append((time.perf_counter() - t0) * 1e3)
    return [(float(np.median(t)), float(np.percentile(t, 10)), float(np.percentile(t, 90))) for t in ts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--size", default="256x832")
    args = ap.parse_args()
    H, W = (int(v) for v in args.size.split("x"))
    fo, fr, valid = scene(H, W)
    mlp = boundary_fn()
    alpha, q, floor_px = 20.0, 0.5, 0.5  # the defaults (C_F = r / (r + max(median r, 0.5 px)))

    # results and equality old == new == rfm_fuse
    C0 = old_residual_map(fo, fr, valid, q, floor_px)
    h0 = old_soft_histogram(C0, valid)
    g0 = float(mlp(h0))
    M0 = old_rigid_map(C0, g0, alpha)
    F0 = old_fuse(M0 * valid, fr, fo)
    M0[~valid] = 1.0
    C1 = R.residual_map(fo, fr, valid, q, floor_px)
    h1 = R.soft_histogram(C1, valid)
    g1 = float(mlp(h1))
    M1 = R.rigid_map(C1, g1, alpha)
    F1 = R.fuse(M1 * valid, fr, fo)
    M1[~valid] = 1.0
    res = R.rfm_fuse(fo, fr, valid, mlp, alpha=alpha, q=q, floor_px=floor_px)
    print(
        "max |new - old|: C %.1e  hist %.1e  g %.1e  M_R %.1e  fused %.1e px"
        % tuple(float(np.abs(a - b).max()) for a, b in ((C1, C0), (h1, h0), (g1, g0), (M1, M0), (F1, F0)))
    )
    same = all(np.array_equal(a, b) for a, b in ((res.C, C1), (res.hist, h1), (res.M_R, M1))) and res.g == g1
    print(
        f"rfm_fuse vs new sequence: C, hist, g, M_R bit for bit: {same}; "
        f"max |fused diff| {float(np.abs(res.fused - F1).max()):.1e} px"
    )

    def stage(rm, sh, rig, fu):
        def run():
            C = rm(fo, fr, valid, q, floor_px)
            h = sh(C, valid)
            g = float(mlp(h))
            M = rig(C, g, alpha)
            F = fu(M * valid, fr, fo)
            M[~valid] = 1.0
            return F

        return run

    g = g1
    rows = [
        (
            "residual_map",
            lambda: old_residual_map(fo, fr, valid, q, floor_px),
            lambda: R.residual_map(fo, fr, valid, q, floor_px),
        ),
        ("soft_histogram", lambda: old_soft_histogram(C0, valid), lambda: R.soft_histogram(C1, valid)),
        ("boundary MLP", lambda: mlp(h0), lambda: mlp(h1)),
        ("rigid_map", lambda: old_rigid_map(C0, g, alpha), lambda: R.rigid_map(C1, g, alpha)),
        ("fuse", lambda: old_fuse(M0, fr, fo), lambda: R.fuse(M1, fr, fo)),
        (
            "stage (5 calls)",
            stage(old_residual_map, old_soft_histogram, old_rigid_map, old_fuse),
            stage(R.residual_map, R.soft_histogram, R.rigid_map, R.fuse),
        ),
    ]
    load = os.getloadavg()[0]
    print(f"size {H}x{W}, {args.runs} runs, loadavg {load:.2f} (of {os.cpu_count()} CPUs), numpy {np.__version__}")
    print(f"{'op':<18}{'old ms':>22}{'new ms':>22}{'speed-up':>10}")
    for name, f_old, f_new in rows:
        o, n = timeit(f_old, f_new, runs=args.runs)
        cols = f"{o[0]:8.3f} [{o[1]:5.2f},{o[2]:5.2f}]{n[0]:8.3f} [{n[1]:5.2f},{n[2]:5.2f}]"
        print(f"{name:<18}{cols}{o[0] / n[0]:9.1f}x")
    fast = lambda: R.rfm_fuse(fo, fr, valid, mlp, alpha=alpha, q=q, floor_px=floor_px)  # noqa: E731
    o, n = timeit(rows[-1][1], fast, runs=args.runs)
    cols = f"{o[0]:8.3f} [{o[1]:5.2f},{o[2]:5.2f}]{n[0]:8.3f} [{n[1]:5.2f},{n[2]:5.2f}]"
    print(f"{'rfm_fuse (1 call)':<18}{cols}{o[0] / n[0]:9.1f}x   (old: the 5 old calls)")
    bufs = (np.empty((H, W), np.float32), np.empty((H, W), np.float32), np.empty((H, W, 2), np.float32))
    fast_out = lambda: R.rfm_fuse(fo, fr, valid, mlp, alpha=alpha, q=q, floor_px=floor_px, out=bufs)  # noqa: E731
    o, n = timeit(rows[-1][1], fast_out, runs=args.runs)
    cols = f"{o[0]:8.3f} [{o[1]:5.2f},{o[2]:5.2f}]{n[0]:8.3f} [{n[1]:5.2f},{n[2]:5.2f}]"
    print(f"{'rfm_fuse out=':<18}{cols}{o[0] / n[0]:9.1f}x   (caller-owned output arrays)")
    (n,) = timeit(fast, runs=args.runs)
    print(f"{'rfm_fuse alone':<18}{'':>22}{n[0]:8.3f} [{n[1]:5.2f},{n[2]:5.2f}]   (warm caches: nothing in between)")
    print(f"loadavg at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

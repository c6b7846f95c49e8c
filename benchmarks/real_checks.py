"""Real-photograph known-motion checks: learned F^o vs OpenCV DIS vs zero flow, in one run.

Pairs (``effiscene.metrics.realcheck``): real photographs under a seeded
homography, layered pairs (a background photograph and one or two masked
foreground patches of others, each under its own motion, occlusions exact),
and textureless grey pairs (the right answer is zero flow). ``--split val``
draws from the reserved photographs (reporting only), ``--split tune`` from
the tuning ones; both need ``effiscene photos fetch`` first.

Each method runs as the runtime does, at a working size (``--size``, repeatable;
``default`` = each pipeline's own: the flow model's declared working size,
else its training size, for the networks, 256×832 for OpenCV; ``--flow-net
NAME`` takes the models folder's ``flow_NAME.onnx``), its flow resized back to the pair's 375×1242
and scored there: EPE-all (valid pixels incl. occluded), EPE-noc, Fl-all
(pooled, KITTI: > 3 px and > 5 %), and max |F| (on textureless pairs: the
motion a method invents). ``--stereo`` adds the stereo pairs of both
families (``effiscene.metrics.realcheck.STEREO_FAMILIES``: layered fronto-parallel
planes, and slanted planes with thin structure in front seen by unequal cameras):
DepthCNN vs SGBM, disparity EPE and bad-3 on pixels visible in both (SGBM's holes filled as the
KITTI devkit does), and again on the pixels SGBM covers (unfilled: SGBM's own figure, and the
networks' on the same pixels, the motorcycle check's protocol).

Prints a markdown table per split and writes everything (and the load
average, since the machine may be shared: timings, not accuracy, depend on
it) to ``--json``.

Usage::

    python benchmarks/real_checks.py --split val --split tune --size default --size 256x832 --stereo \\
        --json out/real_checks.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _pipelines(models: Path, threads: int, size: str, flow_net: str | None = None, flow_refine: str | None = None,
               depth_refine: str | None = None, depth_size: str = "model") -> dict:
    """``{method: pipeline or None}`` for one ``--size`` (None: zero flow)."""
    from effiscene.runtime.classical import ClassicalPipeline
    from effiscene.runtime.pipeline import Pipeline
    from effiscene.sizes import parse_hw

    ws = None if size == "default" else parse_hw(size)
    out: dict = {}
    try:
        # "default": the networks as infer runs them (DepthCNN at its own size, its disparity brought
        # to the working size and refined there; --depth-size same: at the working size); an explicit
        # --size runs both networks at it
        out["learned"] = Pipeline.from_dir(models, threads=threads, working_size=ws,
                                          depth_working_size=depth_size if ws is None else "same",
                                          flow_net=flow_net,
                                          **{k: v for k, v in (("flow_refine", flow_refine), ("depth_refine", depth_refine))
                                             if v is not None})
    except Exception as exc:  # noqa: BLE001 - report and go on with the peers
        print(f"note: no learned models ({exc}); only the OpenCV and zero rows", file=sys.stderr)
    out["dis"] = ClassicalPipeline(threads=threads, working_size=ws)
    out["zero"] = None
    return out


def _flow_rows(pairs: list, pipes: dict, size: str) -> list[dict]:
    from effiscene.metrics.realcheck import FAMILIES, runtime_flow, score_flows

    rows = []
    for method, pipe in pipes.items():
        t0 = time.perf_counter()
        flows = [np.zeros_like(p.flow) if pipe is None else runtime_flow(pipe, p.img1, p.img2) for p in pairs]
        ms = 1000.0 * (time.perf_counter() - t0) / max(1, len(pairs))
        ws = None if pipe is None else "x".join(map(str, pipe.working_size_for(*pairs[0].img1.shape[:2])))
        for fam in FAMILIES:
            idx = [i for i, p in enumerate(pairs) if p.family == fam]
            if idx:
                r = score_flows([pairs[i] for i in idx], [flows[i] for i in idx])
                per_pair = {pairs[i].name: score_flows([pairs[i]], [flows[i]]) for i in idx}
                rows.append({"family": fam, "size": size, "working_size": ws, "method": method,
                             "ms_per_pair": round(ms, 1), **r,
                             "per_pair": {k: {"epe_all": v["epe_all"], "max_abs_flow": v["max_abs_flow"]}
                                          for k, v in per_pair.items()}})
    return rows


def _stereo_rows(items: list, pipes: dict, size: str, family: str) -> list[dict]:
    from effiscene.metrics.realcheck import runtime_disparity, score_disparities

    rows, covers = [], None
    # the OpenCV peer ("dis": DIS and SGBM) first: every row is also scored on the pixels SGBM
    # covers (its own figure, and the motorcycle check's protocol for the networks)
    for method in (m for m in ("dis", "learned") if pipes.get(m) is not None):
        pipe = pipes[method]
        preds = [runtime_disparity(pipe, p.img1, p.img2) for p, _ in items]
        if method == "dis":
            covers = [d > 0 for d in preds]
        hw = items[0][0].img1.shape[:2]
        ws, ds = ("x".join(map(str, f(*hw))) for f in (pipe.working_size_for, pipe.depth_size_for))
        ws = ws if ds == ws else f"{ws} (depth {ds})"
        rows.append({"family": family, "size": size, "working_size": ws,
                     "method": "depthcnn" if method == "learned" else "sgbm",
                     **score_disparities(items, preds, among=covers)})
    return rows


#: The stereo table's name of each family.
_STEREO_LABEL = {"layered": "layered planes", "slanted": "slanted + thin, unequal cameras"}


def _fmt(v: object, nd: int = 2) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def _print_tables(split: str, flow_rows: list[dict], stereo_rows: list[dict], n_pairs: dict) -> None:
    print(f"\n### split `{split}` ({', '.join(f'{k}: {v}' for k, v in n_pairs.items())} pairs, 375x1242)\n")
    print("| family | --size | working | method | EPE-all px | EPE-noc px | Fl-all % | max abs F px |")
    print("|---|---|---|---|---:|---:|---:|---:|")
    for r in flow_rows:
        print(f"| {r['family']} | {r['size']} | {r['working_size'] or '–'} | {r['method']} | {_fmt(r['epe_all'])} | "
              f"{_fmt(r['epe_noc'])} | {_fmt(r['fl_all'], 1)} | {_fmt(r['max_abs_flow'], 1)} |")
    if stereo_rows:
        print("\n| stereo | --size | working | method | disp EPE px | bad-3 % | holes % | on SGBM's pixels: EPE px | bad-3 % |")
        print("|---|---|---|---|---:|---:|---:|---:|---:|")
        for r in stereo_rows:
            print(f"| {_STEREO_LABEL[r['family']]} | {r['size']} | {r['working_size']} | {r['method']} | {_fmt(r['epe'])} | "
                  f"{_fmt(r['bad3'], 1)} | {_fmt(r['invalid_pct'], 1)} | {_fmt(r.get('epe_among'))} | "
                  f"{_fmt(r.get('bad3_among'), 1)} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=ROOT / "models")
    ap.add_argument("--flow-net", default=None, help="the models folder's flow_NAME.onnx instead of flow.onnx")
    from effiscene.runtime.pipeline import DEPTH_REFINES, FLOW_REFINES

    ap.add_argument("--flow-refine", default=None, choices=FLOW_REFINES,
                    help="the learned pipeline's flow_refine (default: the pipeline's own; the OpenCV peer is unchanged)")
    ap.add_argument("--depth-refine", default=None, choices=DEPTH_REFINES,
                    help="the learned pipeline's depth_refine (default: the pipeline's own)")
    ap.add_argument("--depth-size", default="model", choices=("model", "same"),
                    help="with --size default: DepthCNN at its model's own size (default) or at the flow's "
                    "working size, as infer's --depth-size")
    ap.add_argument("--split", action="append", choices=("val", "tune"), help="repeatable; default val")
    ap.add_argument("--size", action="append", help="working size HxW or 'default'; repeatable")
    ap.add_argument("-n", type=int, default=8, help="pairs per photograph family (default 8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stereo", action="store_true", help="also the stereo checks of both families (DepthCNN vs SGBM)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None, help="opencv-doc photo cache (default: as photos fetch)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from effiscene.errors import InputError
    from effiscene.metrics.realcheck import STEREO_FAMILIES, make_pairs, make_stereo_pairs

    splits = args.split or ["val"]
    sizes = args.size or ["default"]
    report: dict = {"command": " ".join(["python", "benchmarks/real_checks.py", *(argv or sys.argv[1:])]),
                    "loadavg": os.getloadavg(), "n": args.n, "seed": args.seed, "splits": {}}
    for split in splits:
        try:
            pairs = make_pairs(split, n=args.n, seed=args.seed, cache=args.cache)
            stereo = {fam: make_stereo_pairs(split, n=args.n, seed=args.seed, cache=args.cache, family=fam)
                      for fam in (STEREO_FAMILIES if args.stereo else ())}
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        flow_rows, stereo_rows = [], []
        for size in sizes:
            pipes = _pipelines(args.models, args.threads, size, args.flow_net, args.flow_refine, args.depth_refine,
                               args.depth_size)
            flow_rows += _flow_rows(pairs, pipes, size)
            for fam, items in stereo.items():
                stereo_rows += _stereo_rows(items, pipes, size, fam)
        n_pairs = {f: sum(p.family == f for p in pairs) for f in dict.fromkeys(p.family for p in pairs)}
        for fam, items in stereo.items():
            n_pairs[f"stereo {fam}"] = len(items)
        _print_tables(split, flow_rows, stereo_rows, n_pairs)
        report["splits"][split] = {"pairs": {p.name: list(p.photos) for p in pairs},
                                   "flow": flow_rows, "stereo": stereo_rows}
    report["loadavg_end"] = os.getloadavg()
    print(f"\nload average (1/5/15 min) at start {report['loadavg'][0]:.2f}, end {report['loadavg_end'][0]:.2f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

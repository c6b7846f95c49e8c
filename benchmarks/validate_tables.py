"""Print the tables of models/README.md from the JSON files of benchmarks/validate_shipped.sh.

    python benchmarks/validate_tables.py [runs/validate] [--compare runs/validate_r1]

Flow (EPE px, Fl-all % pooled), depth / segmentation / pose, and the bench rows, as
Markdown. ``--compare DIR`` adds the rows of an earlier round's folder (e.g. the first
round's figures) labelled "(previous)".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROWS = [
    ("eval_effiscene.json", "EffiScene (shipped, default working size)"),
    ("eval_effiscene_paper_rfm.json", "EffiScene, paper's RfM (no evidence rule)"),
    ("eval_effiscene_int8.json", "EffiScene, int8 twins"),
    ("eval_effiscene_256x832.json", "EffiScene forced to 256×832"),
    ("eval_classical.json", "OpenCV classical (256×832)"),
    ("eval_classical_paper_rfm.json", "OpenCV classical, paper's RfM"),
]
FLOWS = [("flow_optical", "F^o"), ("flow_rigid", "F^r"), ("flow", "F (fused)")]


def _load(folder: Path, name: str) -> dict | None:
    p = folder / name
    return json.loads(p.read_text()) if p.is_file() else None


def _evals(sets: list[tuple[Path, str]]):
    """``(label, eval JSON)`` of every row present, in table order."""
    for folder, tag in sets:
        for name, label in ROWS:
            d = _load(folder, name)
            if d is not None:
                yield label + tag, d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", nargs="?", default="runs/validate")
    ap.add_argument("--compare", default=None)
    a = ap.parse_args()
    sets = [(Path(a.folder), "")] + ([(Path(a.compare), " (previous)")] if a.compare else [])
    print("| pipeline | flow | EPE-all | EPE-noc | EPE-occ | EPE-move | EPE-static | Fl-all |")
    print("|---|---|---|---|---|---|---|---|")
    for label, d in _evals(sets):
        for i, (key, fl) in enumerate(FLOWS):
            f = d.get(key)
            if f is not None:
                print(f"| {label if i == 0 else ''} | {fl} | {f['epe_all']:.2f} | {f['epe_noc']:.2f} | "
                      f"{f['epe_occ']:.2f} | {f['epe_move']:.2f} | {f['epe_static']:.2f} | {f['fl_all']:.1f} |")
    print()
    print("| pipeline | AbsRel | SqRel | RMSE (m) | RMSlog | δ<1.25 | D1-all % | seg pixel acc | mean IoU | rot err ° | trans err m (rel.) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, d in _evals(sets):
        dp, sg, po = d.get("depth", {}), d.get("seg", {}), d.get("pose", {})
        print(f"| {label} | {dp.get('abs_rel', 0):.3f} | {dp.get('sq_rel', 0):.2f} | {dp.get('rmse', 0):.2f} | "
              f"{dp.get('rmse_log', 0):.3f} | {dp.get('a1', 0):.3f} | {dp.get('d1_all', 0):.1f} | "
              f"{sg.get('pixel_acc', 0):.3f} | {sg.get('mean_iou', 0):.3f} | {po.get('rot_err_deg', 0):.3f} | "
              f"{po.get('trans_err_m', 0):.3f} ({100 * po.get('trans_err_rel', 0):.1f} %) |")
    for bname in ("bench.json", "bench_model.json"):
        b = _load(Path(a.folder), bname)
        if b is None:
            continue
        print()
        print(f"{bname}: input {b['size'][0]}x{b['size'][1]}, {b['threads']} threads, {b['runs']} runs, "
              f"load average {b.get('load_avg')}")
        print()
        print("| method | backend | networks at | ms (min–max) | FPS | flow | depth | pose | rigid | evidence | rfm |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in b["rows"]:
            s = r["stages_ms"]
            ws = r.get("working_size", b["size"])
            print(f"| {r['method']} | {r['backend']} | {ws[0]}×{ws[1]} | {r['runtime_ms']:.1f} "
                  f"({r['runtime_ms_min']:.0f}–{r['runtime_ms_max']:.0f}) | {r['fps']:.2f} | {s['flow']:.1f} | "
                  f"{s['depth']:.1f} | {s['pose']:.1f} | {s['rigid']:.1f} | {s.get('evidence', 0):.1f} | "
                  f"{s['rfm']:.1f} |")
    m = _load(Path(a.folder), "motorcycle.json")
    if m is not None:
        print()
        print("| method | working size | disparity EPE | disparity bad-3 % | flow EPE | flow bad-3 % |")
        print("|---|---|---|---|---|---|")
        for k, label in (("opencv", "OpenCV (SGBM / DIS medium)"), ("effiscene", "EffiScene (shipped)")):
            r = m.get(k)
            if r:
                ws = r["working_size"]
                print(f"| {label} | {ws[0]}×{ws[1]} | {r['disparity']['epe']:.2f} | {r['disparity']['bad3_pct']:.1f} | "
                      f"{r['flow_left_to_right']['epe']:.2f} | {r['flow_left_to_right']['bad3_pct']:.1f} |")


if __name__ == "__main__":
    main()

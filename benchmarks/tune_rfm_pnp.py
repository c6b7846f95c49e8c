"""Sweeps on the tuning split (training scenes, never validation): the RfM evidence rule and PnP options.

Runs the shipped models through the runtime (``Pipeline``) on scenes ``--start`` to
``--stop`` of a KITTI-layout folder (default ``data/synth_train`` 1460–1499, the split
every rule and threshold of models/README.md was picked on) and prints, per setting,
mean IoU and fused EPE (``--evidence TAU,DELTA ...``; ``0,0`` = rule off) or the pose
errors (``--pnp JSON ...``, keyword arguments of ``Pipeline``, e.g.
``'{"pnp_mask": "fb"}'`` or ``'{"pnp_kwargs": {"reproj_px": 2.0}}'``).

    python benchmarks/tune_rfm_pnp.py --evidence 0.03,0.01 0.03,0.03
    python benchmarks/tune_rfm_pnp.py --pnp '{}' '{"pnp_mask": "fb"}'
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/synth_train")
    ap.add_argument("--models", default="models")
    ap.add_argument("--start", type=int, default=1460)
    ap.add_argument("--stop", type=int, default=1500)
    ap.add_argument("--evidence", nargs="*", default=[])
    ap.add_argument("--pnp", nargs="*", default=[])
    a = ap.parse_args()
    from effiscene.data import Kitti2015
    from effiscene.metrics import FlowAccumulator, SegAccumulator
    from effiscene.metrics.pose import PoseAccumulator
    from effiscene.runtime.pipeline import Pipeline

    ds = Kitti2015(a.data)
    samples = [ds[i] for i in range(a.start, min(a.stop, len(ds)))]
    runs = [("evidence", s) for s in a.evidence] + [("pnp", s) for s in a.pnp]
    for kind, spec in runs:
        kw = json.loads(spec) if kind == "pnp" else {}
        p = Pipeline.from_dir(a.models, threads=2, **kw)
        if kind == "evidence":
            tau, delta = (float(v) for v in spec.split(","))
            p.backend.rfm_evidence = None if tau == 0 else (tau, delta)
        seg, fl, po = SegAccumulator(), FlowAccumulator(), PoseAccumulator()
        for s in samples:
            r = p(s.left_t, s.left_t1, s.right_t, s.K, s.baseline)
            seg.add(r.motion > 0.5, np.asarray(s.obj_map) > 0)
            fl.add(r.flow, s.flow_occ, s.valid_occ, s.flow_noc, s.valid_noc, s.obj_map)
            po.add(r.T_t1_t[:3], s.T_t1_t)
        f, sg, ps = fl.result(), seg.result(), po.result()
        print(f"{kind} {spec}: mean IoU {sg['mean_iou']:.3f}, fused EPE-all {f['epe_all']:.2f} px, "
              f"rot {ps['rot_err_deg']:.4f} deg, trans {100 * ps['trans_err_rel']:.2f} %", flush=True)


if __name__ == "__main__":
    main()

"""F^o Fl-all / EPE of training checkpoints at the input resolution, on a range of scenes.

For watching and choosing FlowCNN checkpoints on a tuning split (for example the
last 40 scenes of the training set, which the trainer also holds aside): each
CKPT's FlowCNN runs in torch at --size, its flow is resized back to the scene's
own resolution (``resize_flow``, as the runtime does) and scored with
``FlowAccumulator`` (KITTI's Fl: EPE > 3 px and > 5 % of |GT|). ``--dis`` adds
OpenCV DIS (medium) on the full-resolution images. Several CKPTs given with
``--average`` are scored once more as the mean of their FlowCNN weights.
Synthetic scenes are not KITTI; report with ``effiscene eval``.

    python benchmarks/probe_flow_fl.py runs/r4b_s1/step_0003000.ckpt runs/r4b_s1/last.ckpt data/synth_train --start 1460 --stop 1500 --dis
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def _score(flows, full):
    from effiscene.metrics.flow import FlowAccumulator

    acc = FlowAccumulator()
    for f, s in zip(flows, full, strict=True):
        acc.add(f, s.flow_occ, s.valid_occ, s.flow_noc, s.valid_noc, s.obj_map)
    r = acc.result()
    return r["fl_all"], r["epe_all"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ckpts", nargs="+", help="checkpoints, then the dataset folder last")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--stop", type=int, default=None)
    ap.add_argument("--size", default="128x416")
    ap.add_argument("--dis", action="store_true", help="also score OpenCV DIS (medium)")
    ap.add_argument("--average", action="store_true", help="also score the mean of the FlowCNN weights")
    ap.add_argument("--iters", type=int, nargs="*", default=None,
                    help="score each checkpoint once per refinement count given (raft or fast FlowCNN)")
    a = ap.parse_args()
    *ckpts, data = a.ckpts
    torch.set_num_threads(2)
    from effiscene.data import Kitti2015, resize_sample
    from effiscene.runtime.backends import resize_flow
    from effiscene.sizes import parse_hw
    from effiscene.train.checkpoint import load_nets
    from effiscene.train.ckpt_tools import average_state_dicts

    H, W = parse_hw(a.size, "--size")

    ds = Kitti2015(data)
    idx = list(range(a.start, min(a.stop or len(ds), len(ds))))
    full = [ds[i] for i in idx]  # read once: every checkpoint is scored on the same samples
    small = [resize_sample(s, (H, W)) for s in full]
    t = lambda im: torch.from_numpy(np.ascontiguousarray(im.transpose(2, 0, 1)))[None]

    def run(net):
        out = []
        with torch.inference_mode():
            for s, f_s in zip(small, full, strict=True):
                f = net(t(s.left_t), t(s.left_t1))[0].permute(1, 2, 0).numpy()
                out.append(resize_flow(f, f_s.left_t.shape[:2]))
        return out

    nets = []
    for c in ckpts:
        net = load_nets(c, require=("flow",))["flow"]
        nets.append(net)
        own = getattr(net, "iters", None)
        if a.iters and own is None:
            ap.error(f"{c}: its FlowCNN has no refinement count (--iters is for raft and fast)")
        for it in a.iters or [own]:
            if it is not None:
                net.iters = it
            fl, epe = _score(run(net), full)
            label = f"{c} ({it} iterations)" if it is not None else c
            print(f"{label}: Fl-all {fl:.2f} %  EPE {epe:.2f} px  ({len(idx)} scenes {a.start}..{idx[-1]})",
                  flush=True)
        if own is not None:
            net.iters = own
    if a.average and len(nets) > 1:
        avg = nets[0]  # already scored; reused as the container of the mean
        avg.load_state_dict(average_state_dicts([n.state_dict() for n in nets], name="flow"))
        fl, epe = _score(run(avg), full)
        print(f"average of {len(nets)}: Fl-all {fl:.2f} %  EPE {epe:.2f} px", flush=True)
    if a.dis:
        from effiscene.runtime.classical import ClassicalBackend

        cl = ClassicalBackend("medium", threads=2)
        fl, epe = _score([cl.flow(s.left_t, s.left_t1) for s in full], full)
        print(f"DIS medium: Fl-all {fl:.2f} %  EPE {epe:.2f} px", flush=True)


if __name__ == "__main__":
    main()

"""F^o Fl-all / EPE of training checkpoints at the input resolution, on a range of scenes.

For watching and choosing FlowCNN checkpoints on a tuning split (for example the
last 40 scenes of the training set, which the trainer also holds aside): each
CKPT's FlowCNN runs in torch at --size, its flow is resized back to the scene's
own resolution (``resize_flow``, as the runtime does) and scored with
``FlowAccumulator`` (KITTI's Fl: EPE > 3 px and > 5 % of |GT|). ``--dis`` adds
OpenCV DIS (medium) on the full-resolution images. Several CKPTs given with
``--average`` are scored once more as the mean of their FlowCNN weights.
Synthetic scenes are not KITTI; report with ``effiscene eval``.

``--match-prior L`` gives a FastFlowCNN's 1/16 match the zero-motion prior λ = L at probe time
(``model.flow_match_prior``; no weights change): what the prior costs a net trained without it.
``--textureless`` also reports the motion each net invents on the textureless pairs of the real
checks (``effiscene.metrics.realcheck.textureless_pairs``: uniform grey, faint noise; the right
answer is 0), run at --size and scored at their 375×1242: mean and max |F|.

``--regions`` splits each score by where the outliers fall (:func:`regions`):
occluded pixels, motion boundaries, moving objects, large motions and the rest,
each with its share of the pixels, its Fl and its share of all outliers.

    python benchmarks/probe_flow_fl.py runs/r4b_s1/step_0003000.ckpt runs/r4b_s1/last.ckpt data/synth_train --start 1460 --stop 1500 --dis
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


#: Region of a pixel, first match wins (``--regions``).
REGIONS = ("occluded", "boundary", "moving", "large", "rest")
#: A motion boundary: the ground-truth flow's Sobel magnitude above this (px), dilated by 9x9.
BOUNDARY_SOBEL = 8.0
#: A large motion (px at the scene's resolution).
LARGE_PX = 60.0


def regions(s) -> dict[str, np.ndarray]:
    """Disjoint boolean masks of the valid pixels of scene ``s``, in :data:`REGIONS` order.

    occluded: valid in the all-pixels map, not in the non-occluded one; boundary:
    within 4 px of a motion boundary; moving: on a moving object; large: |flow| > 60 px;
    rest: every other valid pixel.
    """
    import cv2

    valid, noc = s.valid_occ > 0, s.valid_noc > 0
    gt = s.flow_occ.astype(np.float32)
    sob = sum(np.abs(cv2.Sobel(gt, cv2.CV_32F, dx, 1 - dx)).sum(-1) for dx in (0, 1))
    bnd = cv2.dilate((sob > BOUNDARY_SOBEL).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    moving = s.obj_map > 0 if s.obj_map is not None else np.zeros_like(valid)
    large = np.linalg.norm(gt, axis=-1) > LARGE_PX
    out, left = {}, valid.copy()
    for name, m in zip(REGIONS, (valid & ~noc, bnd, moving, large, np.ones_like(valid)), strict=True):
        out[name] = left & m
        left &= ~m
    return out


def _score(flows, full, by_region: bool = False):
    from effiscene.metrics.flow import FlowAccumulator, flow_epe, flow_outliers

    acc = FlowAccumulator()
    counts = {k: [0, 0] for k in REGIONS}
    for f, s in zip(flows, full, strict=True):
        acc.add(f, s.flow_occ, s.valid_occ, s.flow_noc, s.valid_noc, s.obj_map)
        if by_region:
            bad = flow_outliers(flow_epe(f, s.flow_occ), np.linalg.norm(s.flow_occ, axis=-1))
            for k, m in regions(s).items():
                counts[k][0] += int(m.sum())
                counts[k][1] += int((bad & m).sum())
    r = acc.result()
    if not by_region:
        return r["fl_all"], r["epe_all"], ""
    n = sum(c[0] for c in counts.values())
    nbad = max(sum(c[1] for c in counts.values()), 1)
    text = "; ".join(f"{k} {100 * c[0] / n:.1f} % of px: Fl {100 * c[1] / max(c[0], 1):.1f} %, "
                     f"{100 * c[1] / nbad:.0f} % of outliers" for k, c in counts.items())
    return r["fl_all"], r["epe_all"], "\n    " + text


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
    ap.add_argument("--regions", action="store_true", help="split Fl by where the outliers fall (occluded, ...)")
    ap.add_argument("--match-prior", type=float, default=None,
                    help="a FastFlowCNN's match prior lambda, set at probe time")
    ap.add_argument("--textureless", action="store_true", help="also mean / max |F| on the textureless pairs")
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

    def textureless(net) -> str:
        from effiscene.metrics.realcheck import textureless_pairs
        from effiscene.runtime.backends import resize_image

        mags = []
        with torch.inference_mode():
            for p in textureless_pairs():
                f = net(t(resize_image(p.img1, (H, W))), t(resize_image(p.img2, (H, W))))[0]
                mags.append(np.linalg.norm(resize_flow(f.permute(1, 2, 0).numpy(), p.img1.shape[:2]), axis=-1))
        return (f"; textureless |F| mean {np.mean([m.mean() for m in mags]):.2f} px, "
                f"max {max(m.max() for m in mags):.1f} px ({len(mags)} pairs)")

    nets = []
    for c in ckpts:
        net = load_nets(c, require=("flow",))["flow"]
        if a.match_prior is not None:
            from effiscene.nn.flow_fast import Matcher

            if not hasattr(net, "matcher"):
                ap.error(f"{c}: --match-prior is for the fast FlowCNN")
            net.matcher = Matcher(net.matcher.mode, net.matcher.radius, a.match_prior, outside=net.matcher.outside)
        nets.append(net)
        own = getattr(net, "iters", None)
        if a.iters and own is None:
            ap.error(f"{c}: its FlowCNN has no refinement count (--iters is for raft and fast)")
        for it in a.iters or [own]:
            if it is not None:
                net.iters = it
            fl, epe, extra = _score(run(net), full, a.regions)
            extra = (textureless(net) if a.textureless else "") + extra
            label = f"{c} ({it} iterations)" if it is not None else c
            print(f"{label}: Fl-all {fl:.2f} %  EPE {epe:.2f} px  ({len(idx)} scenes {a.start}..{idx[-1]}){extra}",
                  flush=True)
        if own is not None:
            net.iters = own
    if a.average and len(nets) > 1:
        avg = nets[0]  # already scored; reused as the container of the mean
        avg.load_state_dict(average_state_dicts([n.state_dict() for n in nets], name="flow"))
        fl, epe, extra = _score(run(avg), full, a.regions)
        print(f"average of {len(nets)}: Fl-all {fl:.2f} %  EPE {epe:.2f} px{extra}", flush=True)
    if a.dis:
        from effiscene.runtime.classical import ClassicalBackend

        cl = ClassicalBackend("medium", threads=2)
        fl, epe, extra = _score([cl.flow(s.left_t, s.left_t1) for s in full], full, a.regions)
        print(f"DIS medium: Fl-all {fl:.2f} %  EPE {epe:.2f} px{extra}", flush=True)


if __name__ == "__main__":
    main()

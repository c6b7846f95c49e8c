"""Write a models folder whose FlowCNN is the CPU-shaped fast net, beside the shipped DepthCNN and RfM.

What ``effiscene bench --fps --flow-models DIR`` needs to time the fast FlowCNN
against the shipped RAFT-small one in the same run:

    python benchmarks/make_fast_models.py /tmp/fast_models --int8
    effiscene bench --fps --flow-models /tmp/fast_models --working-size model,256x832

``--ckpt`` exports a trained checkpoint whose ``model.flow_kind`` is ``"fast"`` (its DepthCNN
and RfM, untrained in a flow-only run, are replaced by the shipped files as below).
Without it, a freshly initialised fast FlowCNN (fixed seed) is merged
(``effiscene ckpt merge``) into the shipped checkpoint (``models/weights.pt``),
so the folder holds an untrained flow net with the shipped depth and RfM
networks: the run time of a network does not depend on its weights, so that
folder is good for timing and memory, not for accuracy. The exported
``depth*.onnx`` and ``rfm_boundary.onnx`` are then replaced by copies of the
shipped files, so only the flow network differs from ``models/``.

``--int8`` writes the static-int8 twins through ``effiscene export --int8``:
calibrated on ``--calib-data`` (a KITTI layout) when given, else on frames the
exporter generates itself (``effiscene.synth`` scenes). The shipped folder is
never written to.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models"
#: Files taken verbatim from the shipped folder (everything but the flow network).
SHIPPED_COPIES = ("depth.onnx", "depth.int8.onnx", "rfm_boundary.onnx")


def fresh_fast_checkpoint(base: Path, out: Path, seed: int = 0, iters: int | None = None) -> Path:
    """``out``: checkpoint ``base`` with its FlowCNN replaced by a freshly initialised fast FlowCNN."""
    import torch

    from effiscene.train.checkpoint import load_checkpoint, save_checkpoint
    from effiscene.train.ckpt_tools import merge_checkpoints
    from effiscene.train.config import config_from_dict
    from effiscene.train.stages import build_nets

    cfg = config_from_dict(load_checkpoint(base)["config"])
    cfg.model.flow_kind = "fast"
    cfg.model.flow_iters = iters
    cfg.model.flow_upsample = cfg.model.flow_mask_dim = None  # the fast preset's own choices
    torch.manual_seed(seed)
    fast = save_checkpoint(out.with_name("fast_flow_only.pt"), nets=build_nets(cfg.model), config=cfg, step=0)
    return merge_checkpoints(base, {"flow": fast}, out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="models folder to write (e.g. /tmp/fast_models); not models/")
    ap.add_argument("--ckpt", type=Path, default=None,
                    help="checkpoint with a fast FlowCNN (default: a fresh one merged into models/weights.pt)")
    ap.add_argument("--base", type=Path, default=SHIPPED / "weights.pt",
                    help="checkpoint giving depth and rfm when --ckpt is not given")
    ap.add_argument("--size", default="256x832", help="HxW the graphs are traced and calibrated at")
    ap.add_argument("--int8", action="store_true", help="also write the static-int8 twins")
    ap.add_argument("--calib-data", type=Path, default=None, help="KITTI layout for int8 calibration")
    ap.add_argument("--flow-iters", type=int, default=None, help="refinements to export (default: the net's)")
    ap.add_argument("--working-size", default=None,
                    help="HxW the runtime runs the flow network at by default (flow.onnx metadata)")
    ap.add_argument("--keep-exported-depth", action="store_true",
                    help="keep the re-exported depth/rfm instead of copying the shipped files")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    if out == SHIPPED.resolve():
        ap.error("refusing to write into the shipped models/ folder")
    with tempfile.TemporaryDirectory(prefix="fast_models_") as tmp:
        ckpt = args.ckpt or fresh_fast_checkpoint(args.base, Path(tmp) / "fast_merged.pt", iters=args.flow_iters)
        cmd = [sys.executable, "-c", "from effiscene.cli.main import app; app()", "export", "--ckpt", str(ckpt),
               "-o", str(out), "--size", args.size, "--json", str(out.parent / f"{out.name}.export.json")]
        cmd += ["--int8"] * args.int8
        cmd += ["--calib-data", str(args.calib_data)] if args.calib_data else []
        cmd += ["--flow-iters", str(args.flow_iters)] if args.flow_iters and args.ckpt else []
        cmd += ["--working-size", args.working_size] if args.working_size else []
        print("+", " ".join(cmd), flush=True)
        rc = subprocess.call(cmd)
        if rc:
            return rc
    # a flow-only run (the FastFlowCNN rounds) leaves its DepthCNN and RfM untrained: the shipped
    # ones go in, so the folder differs from models/ in its flow network alone
    if not args.keep_exported_depth:
        for name in SHIPPED_COPIES:
            src, dst = SHIPPED / name, out / name
            if src.is_file() and (dst.is_file() or not name.endswith(".int8.onnx") or args.int8):
                shutil.copy2(src, dst)
                print(f"copied shipped {name}")
    print(f"wrote {out}: {', '.join(sorted(p.name for p in out.iterdir()))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

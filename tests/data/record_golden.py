"""Record the runtime's outputs on the bundled example frames into golden_examples.npz.

Run from the repository root (``python tests/data/record_golden.py``) only when
an output change is intended; ``tests/test_golden_examples.py`` compares the
current pipeline against this file. Flows and disparities are kept on a strided
grid (every 2nd pixel for the default pipeline, every 4th for the others) to
keep the file small; the motion masks are kept whole (bit-packed). ``default`` runs the
bundled default FlowCNN (the FastFlowCNN since 2026-12-22), ``raft`` and ``raft_int8``
the paper's RAFT-small of ``flow_raft.onnx``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(__file__).resolve().parent / "golden_examples.npz"

#: tag -> (classical?, from_dir keyword arguments, grid stride)
CASES = {
    "default": (False, {}, 2),
    "classical": (True, {}, 4),
    "noevidence": (False, {"evidence": False}, 4),
    "int8": (False, {"int8": True}, 4),
    "full": (False, {"working_size": (256, 832), "depth_working_size": "same"}, 4),
    "raft": (False, {"flow_net": "raft"}, 4),
    "raft_int8": (False, {"flow_net": "raft", "int8": True}, 4),
}


def build(tag: str):
    from effiscene.runtime import Pipeline
    from effiscene.runtime.classical import ClassicalPipeline

    classical, kwargs, _ = CASES[tag]
    if classical:
        return ClassicalPipeline(threads=2, **kwargs)
    return Pipeline.from_dir(ROOT / "models", threads=2, **kwargs)


def example_inputs():
    from effiscene.io import read_calib, read_image

    calib = read_calib(ROOT / "examples" / "calib.txt")
    imgs = [read_image(ROOT / "examples" / f"{n}.png") for n in ("left_t", "left_t1", "right_t")]
    return imgs, calib.K, calib.baseline


def main() -> None:
    imgs, K, baseline = example_inputs()
    out = {}
    for tag, (_, _, st) in CASES.items():
        r = build(tag)(*imgs, K, baseline)
        out[f"{tag}_flow"] = r.flow[::st, ::st].astype(np.float32)
        out[f"{tag}_flow_optical"] = r.flow_optical[::st, ::st].astype(np.float32)
        out[f"{tag}_disp"] = r.disp[::st, ::st].astype(np.float32)
        out[f"{tag}_motion"] = np.packbits(r.moving)
        out[f"{tag}_T"] = r.T_t1_t
        out[f"{tag}_stride"] = np.int64(st)
    np.savez_compressed(OUT, **out)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

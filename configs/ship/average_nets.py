"""Average one network's weights over several checkpoints of a run (Polyak / SWA-style).

    python configs/ship/average_nets.py OUT.ckpt flow runs/r4b_s1/step_0002500.ckpt ... runs/r4b_s1/last.ckpt

Writes OUT: the last checkpoint given, with network NET's floating-point tensors
(weights, biases, BatchNorm running statistics) replaced by their mean over all the
checkpoints, and optimizer / scheduler / RNG states dropped (the result is meant for
``merge_nets.py`` or ``--init``). Integer tensors (BatchNorm's batch counter) keep the
last checkpoint's value. The fourth round's FlowCNN is such an average of six checkpoints: its
per-checkpoint F^o Fl-all on the tuning split moved by ±0.6 points from one checkpoint
to the next, and the average scored 24.53 % (models/README.md). The checkpoints must hold the same architecture.
"""

from __future__ import annotations

import io
import sys


def main(argv: list[str]) -> None:
    if len(argv) < 4:
        sys.exit("usage: average_nets.py OUT NET CKPT CKPT [CKPT ...]")
    import torch

    from effiscene.io.atomic import atomic_write_bytes
    from effiscene.errors import ModelError
    from effiscene.train.checkpoint import average_state_dicts, load_checkpoint, load_nets

    out, net, *paths = argv
    cks = [load_checkpoint(p) for p in paths]
    try:
        avg = average_state_dicts([c["nets"][net]["state_dict"] for c in cks], name=net)
    except ModelError as exc:
        sys.exit(str(exc))
    res = {k: v for k, v in cks[-1].items() if k not in ("optimizer", "scheduler", "rng")}
    res["nets"] = dict(cks[-1]["nets"])
    res["nets"][net] = dict(cks[-1]["nets"][net], state_dict=avg)
    res["averaged_from"] = {"net": net, "checkpoints": list(paths), "steps": [int(c["step"]) for c in cks]}
    load_nets(res)  # refuse a result that does not load
    buf = io.BytesIO()
    torch.save(res, buf)
    print(atomic_write_bytes(out, buf.getvalue()))


if __name__ == "__main__":
    main(sys.argv[1:])

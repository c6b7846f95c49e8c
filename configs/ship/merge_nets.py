"""Merge networks from several training checkpoints into one ``--init`` checkpoint.

    python configs/ship/merge_nets.py OUT.ckpt BASE.ckpt depth=runs/r2_depth/last.ckpt

The second round's recipe (configs/ship/train.sh) takes FlowCNN from the stage-1 run and
DepthCNN from the depth-only run (effiscene.train.checkpoint.merge_checkpoints).
"""

from __future__ import annotations

import sys

from effiscene.train.checkpoint import merge_checkpoints


def main(argv: list[str]) -> None:
    if len(argv) < 3 or any("=" not in a for a in argv[2:]):
        sys.exit("usage: merge_nets.py OUT BASE NET=CKPT [NET=CKPT ...]")
    out, base, *pairs = argv
    take = dict(p.split("=", 1) for p in pairs)
    print(merge_checkpoints(base, take, out))


if __name__ == "__main__":
    main(sys.argv[1:])

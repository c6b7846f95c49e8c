"""Copy a training run to a new folder with some saved config keys changed, to ``--resume``.

    python configs/ship/fork_run.py runs/r3_s1c runs/r4_s1 loss.lambda_d=0 val_every=0

``--resume`` refuses a config other than the saved one (beyond run-control keys), and
``--init`` starts a fresh optimizer state, which set FlowCNN back (models/README.md).
The fourth round continued round 3's stage-1 run (FlowCNN + the old PWC DepthCNN) as
FlowCNN alone: the copy keeps the networks, the optimizer and scheduler state, the
step and the logs, and only the named keys of its saved config change. Values are
parsed as TOML values (``0``, ``0.5``, ``true``, ``"text"``). The copy's
``last.ckpt`` is written atomically; an existing destination is refused.
"""

from __future__ import annotations

import shutil
import sys
import tomllib
from pathlib import Path


def main(argv: list[str]) -> None:
    if len(argv) < 3 or any("=" not in a for a in argv[2:]):
        sys.exit("usage: fork_run.py SRC_RUN DST_RUN KEY=VALUE [KEY=VALUE ...]")
    import io

    import torch

    from effiscene.io.atomic import atomic_write_bytes
    from effiscene.train.checkpoint import load_checkpoint
    from effiscene.train.config import config_from_dict, config_to_toml

    src, dst, *pairs = argv
    src, dst = Path(src), Path(dst)
    if dst.exists():
        sys.exit(f"{dst}: exists; refusing to overwrite a run")
    ckpt = load_checkpoint(src / "last.ckpt")
    cfg = ckpt["config"]
    for pair in pairs:
        key, text = pair.split("=", 1)
        value = tomllib.loads(f"v = {text}")["v"]
        node = cfg
        *path, last = key.split(".")
        for p in path:
            node = node[p]
        if last not in node:
            sys.exit(f"{key}: not a key of the saved config")
        node[last] = value
    cfg = config_from_dict(cfg).validate()  # the edited config must still be valid
    ckpt["config"] = cfg.to_dict()
    ckpt["forked_from"] = {"run": str(src), "step": int(ckpt["step"]), "changed": list(pairs)}
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in ("log.jsonl", "val.jsonl"):
        if (src / name).is_file():
            shutil.copy2(src / name, tmp / name)
    (tmp / "config.toml").write_text(config_to_toml(cfg))
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(tmp / "last.ckpt", buf.getvalue())
    tmp.rename(dst)
    print(dst / "last.ckpt")


if __name__ == "__main__":
    main(sys.argv[1:])

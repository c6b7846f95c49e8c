"""DDP: ``effiscene train`` under torchrun with 2 CPU processes (gloo) stays in sync."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from effiscene.train.trainer import read_log


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    from effiscene.synth import write_kitti2015

    root = tmp_path_factory.mktemp("ddp_scenes")
    write_kitti2015(root, 8, seed=5, size=(64, 128))
    return root


def test_two_process_ddp_keeps_ranks_in_sync(scenes, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", EFFISCENE_TRACEBACK="1")
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "effiscene.cli.main", "train", "--stage", "1", "--data", str(scenes), "--steps", "3",
        "--size", "64x128", "--batch", "2", "--flow-iters", "1", "--workers", "0", "--log-every", "1",
        "--threads", "1", "--device", "cpu", "--out", str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3
    a, b = summary["param_checksums"]
    assert a == b  # DDP's all-reduced gradients kept the parameters identical
    sa, sb = summary["state_checksums"]
    assert sa == sb and summary["in_sync"]  # and the buffers after rank 0's broadcast
    # the ranks trained on different pairs (DistributedSampler), yet hold the same parameters
    first0, first1 = summary["first_batch_indices"]
    assert len(first0) == len(first1) == 2 and not set(first0) & set(first1)
    # only rank 0 logs: one line per step
    rows = read_log(out / "log.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert (out / "last.ckpt").is_file()

"""The process memory policy (effiscene.runtime.memory): freed large blocks reused, not faulted in again."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

PROBE = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from effiscene.runtime.memory import freed_memory_kept, keep_freed_memory
    took = keep_freed_memory()
    assert freed_memory_kept() == took

    def frame():  # a frame's arrays: eight 4 MiB blocks alive at once, touched, then all freed
        blocks = [np.ones(1 << 20, np.float32) for _ in range(8)]
        del blocks

    for _ in range(3):  # warm up: glibc's thresholds follow the first blocks freed
        frame()
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        frame()
    print(int(took), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
""")


def _run(keep: str) -> tuple[int, int]:
    env = dict(os.environ, EFFISCENE_KEEP_MEMORY=keep)
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    took, faults = out.stdout.split()
    return int(took), int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_with_the_policy_and_faulted_in_again_without():
    took, kept = _run("1")
    off, default = _run("0")
    assert took == 1 and off == 0
    # 10 frames of 8 blocks of 1024 pages: with glibc's defaults the freed heap top is handed
    # back and most pages fault in again each frame; kept, almost none do
    assert default > 20000, default
    assert kept < 1000, kept


def test_the_command_applies_it_at_start(monkeypatch):
    from typer.testing import CliRunner

    import effiscene.runtime.memory as memory
    from effiscene.cli.main import app

    calls = []
    monkeypatch.setattr(memory, "keep_freed_memory", lambda: calls.append(1) or True)
    res = CliRunner().invoke(app, ["photos", "--help"])
    assert res.exit_code == 0, res.output
    assert calls == [1]

"""The shell recipes under benchmarks/ and configs/: they parse, name only scripts that exist, and
refuse bad arguments before doing any work (what a recipe runs is tested where it lives)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RECIPES = sorted([*(REPO / "benchmarks").glob("*.sh"), *(REPO / "configs").rglob("*.sh")])


def test_there_are_recipes_to_check():
    names = {p.relative_to(REPO).as_posix() for p in RECIPES}
    assert {"benchmarks/measure_fast.sh", "benchmarks/validate_shipped.sh", "configs/fast/train.sh"} <= names


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.relative_to(REPO).as_posix())
def test_recipe_parses_and_names_existing_scripts(path):
    subprocess.run(["bash", "-n", str(path)], check=True)
    named = set(re.findall(r"benchmarks/[\w.]+\.(?:py|sh)", path.read_text()))
    assert all((REPO / n).is_file() for n in named), sorted(n for n in named if not (REPO / n).is_file())


@pytest.mark.parametrize("args", [[], ["only-one"]])
def test_measure_fast_wants_two_arguments(args):
    r = subprocess.run(["bash", str(REPO / "benchmarks" / "measure_fast.sh"), *args], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("usage:")


def test_measure_fast_names_a_missing_checkpoint_and_writes_nothing(tmp_path):
    out = tmp_path / "out"
    ckpt = tmp_path / "nope.ckpt"
    r = subprocess.run(["bash", str(REPO / "benchmarks" / "measure_fast.sh"), str(ckpt), str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"error: {ckpt}: no such file"]
    assert not out.exists()

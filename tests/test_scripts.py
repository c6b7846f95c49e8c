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


MEAN_INPUTS = REPO / "configs" / "fast" / "mean_inputs.sh"


def _run_dir(tmp_path, steps):
    d = tmp_path / "run"
    d.mkdir()
    for n in steps:
        (d / f"step_{n:07d}.ckpt").touch()
    (d / "last.ckpt").touch()
    (d / "config.toml").touch()
    return d


def _mean_inputs(d, steps):
    return subprocess.run(["bash", str(MEAN_INPUTS), str(d), str(steps)], capture_output=True, text=True)


def test_mean_of_a_finished_run_ends_with_last_ckpt(tmp_path):
    # a finished run: step files every 250 steps up to 6,250; the last step (6,500) is only in last.ckpt
    d = _run_dir(tmp_path, range(250, 6500, 250))
    r = _mean_inputs(d, 6500)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [str(d / f"step_{n:07d}.ckpt") for n in (5500, 5750, 6000, 6250)] + [str(d / "last.ckpt")]


def test_mean_of_a_run_stopped_at_its_last_step_takes_that_state_once(tmp_path):
    # a run stopped by hand at 6,500 of a longer plan also has step_0006500.ckpt, the same state as last.ckpt
    d = _run_dir(tmp_path, range(250, 6750, 250))
    r = _mean_inputs(d, 6500)
    assert r.returncode == 0, r.stderr
    names = [Path(p).name for p in r.stdout.split()]
    assert names == ["step_0005500.ckpt", "step_0005750.ckpt", "step_0006000.ckpt", "step_0006250.ckpt", "last.ckpt"]


def test_mean_inputs_refuses_a_run_with_too_few_step_files(tmp_path):
    d = _run_dir(tmp_path, range(5750, 6500, 250))
    r = _mean_inputs(d, 6500)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [f"error: {d}: 3 step files before step 6500, need 4"]


def test_mean_inputs_refuses_a_run_without_last_ckpt(tmp_path):
    d = _run_dir(tmp_path, range(250, 6500, 250))
    (d / "last.ckpt").unlink()
    r = _mean_inputs(d, 6500)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [f"error: {d}: no last.ckpt"]


def test_flow_nets_names_a_missing_checkpoint_and_leaves_models_alone(tmp_path):
    models = REPO / "models"
    before = {p.name: p.stat().st_mtime_ns for p in models.iterdir()}
    missing = tmp_path / "nope.ckpt"
    r = subprocess.run(["bash", str(REPO / "configs" / "ship" / "flow_nets.sh")], capture_output=True, text=True,
                       env={"PATH": "/usr/bin:/bin", "FAST": str(missing)})
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"error: {missing}: no such file (bash configs/fast/train.sh)"]
    assert {p.name: p.stat().st_mtime_ns for p in models.iterdir()} == before

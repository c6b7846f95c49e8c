"""``effiscene bench --fps``: the paper's complexity table (Table 5) measured here.

The rows, the timing method and the JSON are :mod:`effiscene.runtime.bench`
(``run_bench``); this module parses the options, warns when the machine is
busy before the run, prints the tables and writes ``--json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ._common import JsonOpt, ModelsOpt, ThreadsOpt, console, err_console, guarded, hw_param, write_json

__all__ = ["register", "bench_cmd"]


@guarded
def bench_cmd(
    fps: Annotated[bool, typer.Option("--fps", help="Measure run time / FPS (Table 5; the default mode).")] = True,
    size: Annotated[str, typer.Option("--size", help="Input (and by default working) size HxW.")] = "256x832",
    working_size: Annotated[
        Optional[str],
        typer.Option("--working-size", help="HxW the EffiScene networks run at, or 'model' (the size the "
                     "flow model was trained at, as `infer` does); default: --size."),
    ] = None,
    runs: Annotated[int, typer.Option("--runs", min=1, help="Timed runs per row (median reported).")] = 10,
    warmup: Annotated[int, typer.Option("--warmup", min=0, help="Untimed warm-up runs per row.")] = 2,
    threads: ThreadsOpt = 2,
    models: ModelsOpt = None,
    ckpt: Annotated[
        Optional[Path], typer.Option("--ckpt", help="Torch weights for the torch rows (default MODELS/weights.pt).")
    ] = None,
    classical_only: Annotated[bool, typer.Option("--classical-only", help="Only the OpenCV row.")] = False,
    no_torch: Annotated[bool, typer.Option("--no-torch", help="Skip the torch-eager rows.")] = False,
    no_int8: Annotated[bool, typer.Option("--no-int8", help="Skip the int8 rows.")] = False,
    json_out: JsonOpt = None,
) -> None:
    """Time the whole pipeline (paper Table 5): onnxruntime, int8, torch eager and OpenCV rows.

    Example: effiscene bench --fps --size 256x832 --runs 10 --threads 2 --json bench.json
    """
    from effiscene.runtime.bench import load_avg, machine_busy, print_bench, run_bench

    hw = hw_param(size, "--size")
    wsz: tuple[int, int] | str | None = None
    if working_size is not None:
        wsz = "model" if working_size.strip().lower() == "model" else hw_param(working_size, "--working-size")
    la = load_avg()
    if machine_busy(la):
        err_console.print(f"[yellow]warning:[/] load average {la[0]:.2f}: the machine is busy, "
                          "timings will be noisy", highlight=False)
    with err_console.status("benchmarking") as status:
        result = run_bench(size=hw, runs=runs, warmup=warmup, threads=threads, models_dir=models, ckpt=ckpt,
                           classical_only=classical_only, torch_rows=not no_torch, int8_rows=not no_int8,
                           working_size=wsz, log=lambda m: status.update(f"benchmarking: {m}"))
    print_bench(result, console, err_console, skip_busy_note=True)
    if json_out is not None:
        write_json(json_out, result)


def register(app: typer.Typer) -> None:
    """Add the ``bench`` command to the ``effiscene`` app."""
    app.command("bench", help=bench_cmd.__doc__)(bench_cmd)

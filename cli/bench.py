"""``effiscene bench --fps``: the paper's complexity table (Table 5) measured here.

The rows, the timing method and the JSON are :mod:`effiscene.runtime.bench`
(``run_bench``); this module parses the options, warns when the machine is
busy before the run, prints the tables and writes ``--json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from effiscene.errors import InputError

from ._common import (CalibrationOptions, JsonOpt, ModelsOpt, ThreadsOpt, calibration_options, console, err_console,
                      guarded, hw_param, read_frames, write_json)

__all__ = ["register", "bench_cmd"]

#: ``--depth-refine`` of the bench: infer's values, several at once.
DepthRefinesOpt = Annotated[Optional[str], typer.Option(
    "--depth-refine", help="The EffiScene rows' --depth-refine, as for infer (default: the networks' own, "
    "match+select); comma-separated for one set of rows per value, e.g. match+select,match+select+full to "
    "time an option beside the default in one run.")]


@guarded
@calibration_options
def bench_cmd(
    fps: Annotated[bool, typer.Option("--fps/--no-fps", help="Measure run time / FPS (Table 5; the default "
                                      "mode; --no-fps with --memory: only the memory figure).")] = True,
    size: Annotated[Optional[str], typer.Option("--size", help="Input (and by default working) size HxW "
                                                "[default: 256x832, or the size of --frames].")] = None,
    frames: Annotated[
        Optional[tuple[Path, Path, Path]],
        typer.Option("--frames", help="LEFT_T LEFT_T1 RIGHT_T: time every row on these images (your own "
                     "footage, with --calib or --fx --fy --cx --cy --baseline as for infer) instead of the "
                     "bench's rendered street scene."),
    ] = None,
    cal: CalibrationOptions = CalibrationOptions(),
    working_size: Annotated[
        Optional[str],
        typer.Option("--working-size", help="HxW the EffiScene networks run at, or 'model' (the size the "
                     "flow model was trained at, as `infer` does); comma-separated for one set of rows "
                     "per size, e.g. model,256x832; default: --size."),
    ] = None,
    depth_refine: DepthRefinesOpt = None,
    flow_models: Annotated[
        Optional[list[Path]],
        typer.Option("--flow-models", help="Another flow model to time beside the --models folder's own "
                     "(repeatable): a models folder, or a folder of flow*.onnx only, whose other models "
                     "come from --models. Rows are then labelled by each flow model's name."),
    ] = None,
    memory: Annotated[bool, typer.Option("--memory", help="Also report the peak RSS of one `effiscene infer` "
                                         "per flow model (fp32 and int8) at --memory-size, in a fresh process: at infer's "
                                         "default working size and at each HxW of --working-size.")] = False,
    memory_size: Annotated[str, typer.Option("--memory-size", help="Input HxW of the --memory run.")] = "375x1242",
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

    Example (two flow networks at two working sizes, and the memory of infer):
    effiscene bench --fps --flow-models /tmp/fast_models --working-size model,256x832 --memory

    Example (your own frames): effiscene bench --working-size model --frames examples/left_t.png
    examples/left_t1.png examples/right_t.png --calib examples/calib.txt

    Example (the depth options beside the default): effiscene bench --working-size model --no-torch
    --depth-refine match+select,match+select+tiles,match+select+full
    """
    from effiscene.runtime.bench import load_avg, machine_busy, print_bench, run_bench

    label = frames_in = None
    if frames is None:
        if cal.given():
            raise InputError(None, "--calib and --fx ... describe --frames: give the frames too, or drop them")
        hw = hw_param(size or "256x832", "--size")
    else:
        if size is not None:
            raise InputError(None, "--frames sets the input size: drop --size")
        K, B = cal.resolve()
        imgs = read_frames(*frames)
        cal.check(K, B, imgs[0].shape[:2])
        hw = tuple(int(v) for v in imgs[0].shape[:2])
        frames_in, label = (*imgs, K, B), ", ".join(str(p) for p in frames)
    wsz: list[tuple[int, int] | str | None] | None = None
    if working_size is not None:
        parts = [w.strip() for w in working_size.split(",") if w.strip()] or [working_size]
        wsz = ["model" if w.lower() == "model" else hw_param(w, "--working-size") for w in parts]
    refines = None
    if depth_refine is not None:
        from effiscene.runtime.pipeline import DEPTH_REFINES

        refines = [r.strip() for r in depth_refine.split(",") if r.strip()]
        bad = [r for r in refines if r not in DEPTH_REFINES] or ([] if refines else [depth_refine])
        if bad:
            raise InputError(None, f"--depth-refine takes values among {', '.join(DEPTH_REFINES)}, got {bad[0]!r}")
    mem_hw = hw_param(memory_size, "--memory-size")
    la = load_avg()
    if machine_busy(la):
        err_console.print(f"[yellow]warning:[/] load average {la[0]:.2f}: the machine is busy, "
                          "timings will be noisy", highlight=False)
    with err_console.status("benchmarking") as status:
        result = run_bench(size=hw, runs=runs, warmup=warmup, threads=threads, models_dir=models, ckpt=ckpt,
                           classical_only=classical_only, torch_rows=not no_torch, int8_rows=not no_int8,
                           working_size=wsz, flow_models=flow_models, fps=fps, memory=memory,
                           memory_size=mem_hw, frames=frames_in, frames_label=label, depth_refine=refines,
                           log=lambda m: status.update(f"benchmarking: {m}"))
    print_bench(result, console, err_console, skip_busy_note=True)
    if json_out is not None:
        write_json(json_out, result)


def register(app: typer.Typer) -> None:
    """Add the ``bench`` command to the ``effiscene`` app."""
    app.command("bench", help=bench_cmd.__doc__)(bench_cmd)

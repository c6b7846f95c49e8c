"""``effiscene bench --fps``: the paper's complexity table (Table 5) measured here.

Rows (each the whole pipeline of ``effiscene.runtime.Pipeline`` on one
stereo frame pair at ``--size``, K and baseline of a KITTI-like rig):

- ``EffiScene`` / ``EffiScene (-dnn)`` under onnxruntime (the models folder);
- the same with the static-int8 twins (``*.int8.onnx``) when the folder has them;
- the same under torch eager, same weights (``--ckpt``, else the folder's
  ``weights.pt`` written by ``effiscene export``); torch is imported only here;
- ``OpenCV (DIS + SGBM)``: the classical peer, same PnP / RfM / fusion;
- the paper's row (93 ms, 10.74 FPS on a P40 GPU), printed for reference.

Method: the load average is read first (a warning when the machine is busy:
timings on a shared 2-core machine are not trustworthy then); every pipeline
is built, warmed up ``--warmup`` times, then timed ``--runs`` times in
round-robin order (run i of every row before run i+1 of any), so slow
periods of a shared machine hit every row alike. RunTime is the median wall
time of the call, with min/max as spread; FPS = 1000 / median; the stage
breakdown is the median of each stage's own timer; ``io`` is the rest of the
call (resizing in and out, input checks, array conversions).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from ._common import JsonOpt, ModelsOpt, ThreadsOpt, console, default_models_dir, err_console, guarded, write_json

__all__ = ["register", "bench_cmd", "run_bench", "bench_frames", "PAPER_ROW", "STAGES"]

#: The paper's Table 5 row (P40 GPU), for reference.
PAPER_ROW = {"method": "EffiScene (paper)", "device": "P40 GPU", "runtime_ms": 93.0, "fps": 10.74,
             "params_m": None, "seg_params_m": 0.0032}
#: Stage keys of ``stages_ms`` (DESIGN §6, plus ``io``).
STAGES = ("flow", "depth", "pose", "rigid", "evidence", "rfm", "fusion", "io")
_PIPE_STAGES = ("flow", "depth", "pose", "rigid", "evidence", "rfm", "fusion")


def bench_frames(size: tuple[int, int], seed: int = 7) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """``(left_t, left_t1, right_t, K, baseline)`` at ``size`` (H, W).

    A generated street scene (``effiscene.synth``) when available, so that
    PnP and RfM see realistic flow and depth; else image-like textures with a
    KITTI-like K scaled to ``size`` and a 0.54 m baseline.
    """
    h, w = size
    try:
        from effiscene.synth.render import render_pair

        p = render_pair(0, seed, size=(h, w))
        return p.left_t, p.left_t1, p.right_t, np.asarray(p.K, np.float64), float(p.baseline)
    except Exception:  # noqa: BLE001 - synth missing: textures are enough to time
        from effiscene.export.verify import make_inputs

        f = make_inputs("flow", (h, w), seed=seed)
        d = make_inputs("depth", (h, w), seed=seed)
        img = lambda a: np.ascontiguousarray(a[0].transpose(1, 2, 0))  # noqa: E731
        sx, sy = w / 1242.0, h / 375.0
        K = np.array([[721.5 * sx, 0, 609.6 * sx], [0, 721.5 * sy, 172.9 * sy], [0, 0, 1]], np.float64)
        return img(f["image1"]), img(f["image2"]), img(d["right"]), K, 0.54


def _params_from_models(models: dict[str, dict[str, Any]], variant: str) -> tuple[float, float]:
    kinds = ["flow", "depth", "rfm_boundary"] + (["pose"] if variant == "dnn" else [])

    def p(kind: str) -> float:
        try:
            return float(models.get(kind, {}).get("params", 0)) / 1e6
        except (TypeError, ValueError):
            return 0.0

    return sum(p(k) for k in kinds), p("rfm_boundary")


def _load_avg() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        return []


def run_bench(
    *,
    size: tuple[int, int] = (256, 832),
    runs: int = 10,
    warmup: int = 2,
    threads: int = 2,
    models_dir: Path | None = None,
    ckpt: Path | None = None,
    classical_only: bool = False,
    torch_rows: bool = True,
    int8_rows: bool = True,
    working_size: tuple[int, int] | str | None = None,
    log: Any = None,
) -> dict[str, Any]:
    """Build every pipeline, time it, and return the bench JSON (DESIGN §6 + extras).

    ``working_size``: where the EffiScene rows run their networks: None = ``size``
    (input and working size alike, the paper's setting), ``"model"`` = the size the
    flow model declares it was trained at (what ``effiscene infer`` does by default),
    or an ``(H, W)``. The OpenCV row always works at ``size``. Each row reports its
    ``working_size``.

    Raises:
        ModelError: the models folder lacks a required model (unless ``classical_only``).
    """
    from effiscene.errors import ModelError
    from effiscene.runtime import ClassicalPipeline, Pipeline
    from effiscene.runtime.models import REQUIRED_KINDS, model_path

    say = log or (lambda msg: None)
    notes: list[str] = []
    load_before = _load_avg()
    ncpu = os.cpu_count() or 1
    if load_before and load_before[0] > max(0.5, 0.25 * ncpu):
        notes.append(
            f"machine busy: load average {load_before[0]:.2f} on {ncpu} CPUs before the run; "
            "timings are pessimistic and noisy"
        )
    left_t, left_t1, right_t, K, baseline = bench_frames(size)
    pipelines: list[tuple[dict[str, Any], Any]] = []
    models = Path(models_dir) if models_dir is not None else default_models_dir()
    ws = None if working_size == "model" else (size if working_size is None else tuple(working_size))

    if not classical_only:
        missing = [model_path(models, k).name for k in REQUIRED_KINDS if not model_path(models, k).is_file()]
        if missing:
            raise ModelError(
                models,
                f"no {', '.join(missing)} in this folder: export models first "
                "(effiscene export --ckpt CKPT -o DIR) or run with --classical-only",
            )
        has_pose = model_path(models, "pose").is_file()
        variants = [("EffiScene", "pnp")] + ([("EffiScene (-dnn)", "dnn")] if has_pose else [])
        if not has_pose:
            notes.append(f"{models}: no pose.onnx, so no EffiScene (-dnn) rows")
        for method, variant in variants:
            pipe = Pipeline.from_dir(models, threads=threads, variant=variant, working_size=ws)
            ws = pipe.working_size  # "model": the declared size, for the int8 and torch rows too
            pm, sm = _params_from_models(pipe.models, variant)
            pipelines.append(({"method": method, "backend": "onnxruntime", "precision": "fp32",
                               "params_m": pm, "seg_params_m": sm, "providers": pipe.providers}, pipe))
        int8_present = [k for k in ("flow", "depth", "pose") if model_path(models, k, int8=True).is_file()]
        if int8_rows and int8_present:
            for method, variant in variants:
                pipe = Pipeline.from_dir(models, threads=threads, variant=variant, working_size=ws, int8=True)
                pm, sm = _params_from_models(pipe.models, variant)
                used = [k for k in int8_present if variant == "dnn" or k != "pose"]
                pipelines.append(({"method": method, "backend": "onnxruntime-int8",
                                   "precision": "int8 (" + ", ".join(used) + ")",
                                   "params_m": pm, "seg_params_m": sm, "providers": pipe.providers}, pipe))
        if torch_rows:
            from effiscene.export.onnx_export import WEIGHTS_FILE

            src = Path(ckpt) if ckpt is not None else models / WEIGHTS_FILE
            if src.is_file():
                os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
                from effiscene.export.torch_bench import count_params_m, torch_backend_from_checkpoint

                say(f"torch weights: {src}")
                from effiscene.errors import InputError

                try:
                    tb = torch_backend_from_checkpoint(src, threads=threads)
                except InputError as exc:  # stale weights.pt (networks changed since export)
                    tb = None
                    notes.append(f"no torch rows: {exc}")
                for method, variant in variants if tb is not None else []:
                    if variant == "dnn" and not tb.has_pose:
                        notes.append(f"{src}: no PoseNet weights, so no torch EffiScene (-dnn) row")
                        continue
                    pm, sm = count_params_m(tb, variant)
                    pipelines.append(({"method": method, "backend": "torch", "precision": "fp32",
                                       "params_m": pm, "seg_params_m": sm, "providers": tb.providers},
                                      Pipeline(tb, variant=variant, working_size=ws)))
            else:
                notes.append(f"no torch weights ({src} missing; pass --ckpt): no torch rows")
    classical = ClassicalPipeline(threads=threads, models_dir=models if models.is_dir() else None, working_size=size)
    seg = _params_from_models(classical.models, "pnp")[1]
    pipelines.append(({"method": "OpenCV (DIS + SGBM)", "backend": "opencv", "precision": "fp32",
                       "params_m": seg, "seg_params_m": seg, "providers": classical.providers}, classical))

    def once(pipe: Any) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        res = pipe(left_t, left_t1, right_t, K, baseline)
        wall = (time.perf_counter() - t0) * 1000.0
        tm = dict(res.timings_ms)
        st = {k: float(tm.get(k, 0.0)) for k in _PIPE_STAGES}
        st["io"] = max(0.0, wall - sum(st.values()))
        return wall, st

    for i in range(max(0, warmup)):
        say(f"warm-up {i + 1}/{warmup}")
        for _, pipe in pipelines:
            once(pipe)
    walls: list[list[float]] = [[] for _ in pipelines]
    stages: list[list[dict[str, float]]] = [[] for _ in pipelines]
    for i in range(runs):
        say(f"run {i + 1}/{runs}")
        for j, (_, pipe) in enumerate(pipelines):
            wall, st = once(pipe)
            walls[j].append(wall)
            stages[j].append(st)
    rows = []
    for j, (info, pipe) in enumerate(pipelines):
        med = float(np.median(walls[j]))
        row = {
            "method": info["method"],
            "backend": info["backend"],
            "runtime_ms": round(med, 2),
            "runtime_ms_min": round(float(np.min(walls[j])), 2),
            "runtime_ms_max": round(float(np.max(walls[j])), 2),
            "fps": round(1000.0 / med, 2) if med > 0 else 0.0,
            "params_m": round(info["params_m"], 4),
            "seg_params_m": round(info["seg_params_m"], 4),
            "stages_ms": {k: round(float(np.median([s[k] for s in stages[j]])), 2) for k in STAGES},
            "precision": info["precision"],
            "providers": info["providers"],
            "working_size": [int(v) for v in pipe.working_size_for(*size)],
        }
        rows.append(row)
    providers: list[str] = []
    for info, _ in pipelines:
        if info["backend"].startswith("onnxruntime"):
            for p in info["providers"]:
                if p not in providers:
                    providers.append(p)
    load_after = _load_avg()
    if load_after and load_after[0] > max(0.5, 0.25 * ncpu) and not any("busy" in n for n in notes):
        notes.append(f"machine busy during the run: load average {load_after[0]:.2f} after it")
    return {
        "threads": threads,
        "size": [int(size[0]), int(size[1])],
        "runs": runs,
        "warmup": warmup,
        "rows": rows,
        "reference": [PAPER_ROW],
        "providers": providers,
        "load_avg": load_before,
        "load_avg_after": load_after,
        "cpu_count": ncpu,
        "models": str(models),
        "notes": notes,
    }


def _print_table(result: dict[str, Any]) -> None:
    from rich.table import Table

    h, w = result["size"]
    wss = sorted({tuple(r.get("working_size", (h, w))) for r in result["rows"]} - {(h, w)})
    at = f"{h}x{w}" + (" input, networks at " + ", ".join(f"{a}x{b}" for a, b in wss) if wss else "")
    title = (f"EffiScene complexity (paper Table 5) at {at}, {result['threads']} threads, "
             f"median of {result['runs']} runs after {result['warmup']} warm-up")
    table = Table(title=title)

    def columns(t: Table, names: tuple[str, ...]) -> None:
        for col in names:
            if col == "Method":
                t.add_column(col, min_width=19)
            elif col == "Backend":
                t.add_column(col, no_wrap=True)
            else:  # numbers: never truncated; headers wrap at spaces
                t.add_column(col, justify="right", min_width=max(len(w) for w in col.split()))

    columns(table, ("Method", "Backend", "RunTime (ms)", "min–max", "FPS", "#Params (M)", "#SegParams (M)"))
    stages = Table(title="per-stage median (ms); io = resizing, checks, conversions")
    columns(stages, ("Method", "Backend", *STAGES))
    for r in result["rows"]:
        table.add_row(r["method"], r["backend"], f"{r['runtime_ms']:.1f}",
                      f"{r['runtime_ms_min']:.0f}–{r['runtime_ms_max']:.0f}", f"{r['fps']:.2f}",
                      f"{r['params_m']:.3f}", f"{r['seg_params_m']:.4f}")
        stages.add_row(r["method"], r["backend"], *(f"{r['stages_ms'][k]:.1f}" for k in STAGES))
    ref = result["reference"][0]
    table.add_row(ref["method"], ref["device"], f"{ref['runtime_ms']:.0f}", "", f"{ref['fps']:.2f}", "",
                  f"{ref['seg_params_m']:.4f}", style="dim")
    wide = max(console.width, 112)  # never squeeze the figures into ellipses
    console.print(table, width=wide, crop=False)
    console.print(stages, width=wide, crop=False)
    console.print(f"onnxruntime providers: {', '.join(result['providers']) or '-'}; "
                  f"load average before/after: {result['load_avg']} / {result['load_avg_after']}",
                  highlight=False)
    for n in result["notes"]:
        if n.startswith("machine busy: load average"):  # already warned before the run
            continue
        err_console.print(f"[yellow]note:[/] {n}", highlight=False)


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
    from effiscene.export.metadata import parse_hw

    try:
        hw = parse_hw(size)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--size") from None
    wsz: tuple[int, int] | str | None = None
    if working_size is not None:
        try:
            wsz = "model" if working_size.strip().lower() == "model" else parse_hw(working_size)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--working-size") from None
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch's pool starts (CPU_NOTES)
    la = _load_avg()
    if la and la[0] > max(0.5, 0.25 * (os.cpu_count() or 1)):
        err_console.print(f"[yellow]warning:[/] load average {la[0]:.2f}: the machine is busy, "
                          "timings will be noisy", highlight=False)
    with err_console.status("benchmarking") as status:
        result = run_bench(size=hw, runs=runs, warmup=warmup, threads=threads, models_dir=models, ckpt=ckpt,
                           classical_only=classical_only, torch_rows=not no_torch, int8_rows=not no_int8,
                           working_size=wsz,
                           log=lambda m: status.update(f"benchmarking: {m}"))
    _print_table(result)
    if json_out is not None:
        write_json(json_out, result)


def register(app: typer.Typer) -> None:
    """Add the ``bench`` command to the ``effiscene`` app."""
    app.command("bench", help=bench_cmd.__doc__)(bench_cmd)

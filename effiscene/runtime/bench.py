"""The paper's complexity table (Table 5) measured on this machine: what ``effiscene bench`` runs.

Rows, each the whole pipeline of :class:`~effiscene.runtime.pipeline.Pipeline`
on one stereo frame pair (:func:`bench_frames`) at the bench size:

- ``EffiScene`` / ``EffiScene (-dnn)`` under onnxruntime (the models folder);
- the same with the static-int8 twins (``*.int8.onnx``) when the folder has them;
- the same under torch eager with the same weights (a checkpoint, else the
  folder's ``weights.pt`` written by ``effiscene export``), through
  :mod:`effiscene.export.torch_bench`; torch is imported only for these rows,
  so the rest of this module needs no torch;
- ``OpenCV (DIS + SGBM)``: the classical peer, same PnP / RfM;
- the paper's row (:data:`PAPER_ROW`), printed for reference.

Method: every pipeline is built, warmed up, then timed in round-robin order
(run i of every row before run i+1 of any), so that slow periods of a busy
machine hit every row alike. RunTime is the median wall time of the call,
min/max its spread, FPS = 1000 / median. The stage breakdown is the median of
each stage's own timer (the keys of ``SceneResult.timings_ms``, in pipeline
order) and ``io``, the rest of the call (resizing in and out, input checks,
array conversions). The load average is read before and after: a busy machine
makes every figure pessimistic and noisy, and the result says so in ``notes``.
The JSON layout is the bench contract of docs/DESIGN.md §6.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from effiscene.runtime.result import TIMING_KEYS

__all__ = [
    "PAPER_ROW",
    "STAGES",
    "bench_frames",
    "load_avg",
    "machine_busy",
    "run_bench",
    "bench_tables",
    "print_bench",
]

#: The paper's Table 5 row (P40 GPU), for reference.
PAPER_ROW = {"method": "EffiScene (paper)", "device": "P40 GPU", "runtime_ms": 93.0, "fps": 10.74,
             "params_m": None, "seg_params_m": 0.0032}
#: Stages timed by the pipeline itself: every timer but the total (``resize`` is both the
#: resizing to the working size and back to the input size).
_PIPE_STAGES = tuple(k for k in TIMING_KEYS if k != "total")
#: Keys of each row's ``stages_ms``: the pipeline's stages, then ``io`` (the rest of the call:
#: input checks, uint8 → float conversion, building the result).
STAGES = _PIPE_STAGES + ("io",)

Say = Callable[[str], None]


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


def load_avg() -> list[float]:
    """The 1, 5 and 15 minute load averages, rounded (empty where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        return []


def machine_busy(load: list[float]) -> bool:
    """True when the 1-minute load is above a quarter of the CPUs (and above 0.5)."""
    return bool(load) and load[0] > max(0.5, 0.25 * (os.cpu_count() or 1))


def _params_m(models: dict[str, dict[str, Any]], variant: str) -> tuple[float, float]:
    """(#Params, #SegParams) in millions from the models' metadata, for the pnp / dnn variant."""
    kinds = ["flow", "depth", "rfm_boundary"] + (["pose"] if variant == "dnn" else [])

    def p(kind: str) -> float:
        try:
            return float(models.get(kind, {}).get("params", 0)) / 1e6
        except (TypeError, ValueError):
            return 0.0

    return sum(p(k) for k in kinds), p("rfm_boundary")


def _row(method: str, backend: str, precision: str, params: tuple[float, float], pipe: Any,
         providers: list[str]) -> tuple[dict[str, Any], Any]:
    return ({"method": method, "backend": backend, "precision": precision, "params_m": params[0],
             "seg_params_m": params[1], "providers": providers}, pipe)


def _torch_rows(src: Path, variants: list[tuple[str, str]], threads: int, ws: Any, notes: list[str],
                say: Say) -> list[tuple[dict[str, Any], Any]]:
    """The torch-eager rows from a checkpoint or ``weights.pt`` (torch imported here only)."""
    from effiscene.errors import InputError
    from effiscene.export.torch_bench import count_params_m, torch_backend_from_checkpoint
    from effiscene.runtime.pipeline import Pipeline

    say(f"torch weights: {src}")
    try:
        tb = torch_backend_from_checkpoint(src, threads=threads)
    except InputError as exc:  # stale weights.pt (networks changed since export)
        notes.append(f"no torch rows: {exc}")
        return []
    rows = []
    for method, variant in variants:
        if variant == "dnn" and not tb.has_pose:
            notes.append(f"{src}: no PoseNet weights, so no torch EffiScene (-dnn) row")
            continue
        rows.append(_row(method, "torch", "fp32", count_params_m(tb, variant),
                         Pipeline(tb, variant=variant, working_size=ws), tb.providers))
    return rows


def _learned_rows(models: Path, threads: int, ws: Any, ckpt: Optional[Path], torch_rows: bool, int8_rows: bool,
                  notes: list[str], say: Say) -> tuple[list[tuple[dict[str, Any], Any]], Any]:
    """The EffiScene rows (onnxruntime fp32, int8, torch) and the working size they settled on."""
    from effiscene.errors import ModelError
    from effiscene.runtime.models import REQUIRED_KINDS, model_path
    from effiscene.runtime.pipeline import Pipeline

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
    rows = []
    for method, variant in variants:
        pipe = Pipeline.from_dir(models, threads=threads, variant=variant, working_size=ws)
        ws = pipe.working_size  # None ("model"): the declared size, for the int8 and torch rows too
        rows.append(_row(method, "onnxruntime", "fp32", _params_m(pipe.models, variant), pipe, pipe.providers))
    int8_present = [k for k in ("flow", "depth", "pose") if model_path(models, k, int8=True).is_file()]
    if int8_rows and int8_present:
        for method, variant in variants:
            pipe = Pipeline.from_dir(models, threads=threads, variant=variant, working_size=ws, int8=True)
            used = [k for k in int8_present if variant == "dnn" or k != "pose"]
            rows.append(_row(method, "onnxruntime-int8", "int8 (" + ", ".join(used) + ")",
                             _params_m(pipe.models, variant), pipe, pipe.providers))
    if torch_rows:
        from effiscene.export.onnx_export import WEIGHTS_FILE

        src = Path(ckpt) if ckpt is not None else models / WEIGHTS_FILE
        if src.is_file():
            rows += _torch_rows(src, variants, threads, ws, notes, say)
        else:
            notes.append(f"no torch weights ({src} missing; pass --ckpt): no torch rows")
    return rows, ws


def _time_rows(pipelines: list[tuple[dict[str, Any], Any]], frames: tuple, runs: int, warmup: int,
               say: Say) -> tuple[list[list[float]], list[list[dict[str, float]]]]:
    """Wall times (ms) and per-stage times of every row, warm-up first, then round-robin."""

    def once(pipe: Any) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        res = pipe(*frames)
        wall = (time.perf_counter() - t0) * 1000.0
        st = {k: float(res.timings_ms.get(k, 0.0)) for k in _PIPE_STAGES}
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
    return walls, stages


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
    log: Say | None = None,
) -> dict[str, Any]:
    """Build every pipeline, time it, and return the bench JSON (docs/DESIGN.md §6).

    Args:
        size: input size (H, W) of the frame pair.
        runs / warmup: timed and untimed calls per row.
        threads: CPU threads of every backend.
        models_dir: the ONNX models (default: :func:`~effiscene.runtime.models.default_models_dir`).
        ckpt: torch weights for the torch rows (default ``MODELS/weights.pt``).
        classical_only: only the OpenCV row.
        torch_rows / int8_rows: include those rows when their files exist.
        working_size: where the EffiScene rows run their networks: None = ``size``
            (input and working size alike, the paper's setting), ``"model"`` = the
            size the flow model declares it was trained at (what ``effiscene infer``
            does by default), or an ``(H, W)``. The OpenCV row always works at
            ``size``. Each row reports its ``working_size``.
        log: called with a short progress message before each phase.

    Raises:
        ModelError: the models folder lacks a required model (unless ``classical_only``).
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported (torch_bench)
    from effiscene.runtime.classical import ClassicalPipeline
    from effiscene.runtime.models import default_models_dir

    say = log or (lambda msg: None)
    notes: list[str] = []
    load_before = load_avg()
    ncpu = os.cpu_count() or 1
    if machine_busy(load_before):
        notes.append(
            f"machine busy: load average {load_before[0]:.2f} on {ncpu} CPUs before the run; "
            "timings are pessimistic and noisy"
        )
    frames = bench_frames(size)
    models = Path(models_dir) if models_dir is not None else default_models_dir()
    ws = None if working_size == "model" else (size if working_size is None else tuple(working_size))
    pipelines: list[tuple[dict[str, Any], Any]] = []
    if not classical_only:
        pipelines, ws = _learned_rows(models, threads, ws, ckpt, torch_rows, int8_rows, notes, say)
    classical = ClassicalPipeline(threads=threads, models_dir=models if models.is_dir() else None, working_size=size)
    seg = _params_m(classical.models, "pnp")[1]
    pipelines.append(_row("OpenCV (DIS + SGBM)", "opencv", "fp32", (seg, seg), classical, classical.providers))

    walls, stages = _time_rows(pipelines, frames, runs, warmup, say)
    rows = []
    for (info, pipe), wall, st in zip(pipelines, walls, stages):
        med = float(np.median(wall))
        rows.append({
            "method": info["method"],
            "backend": info["backend"],
            "runtime_ms": round(med, 2),
            "runtime_ms_min": round(float(np.min(wall)), 2),
            "runtime_ms_max": round(float(np.max(wall)), 2),
            "fps": round(1000.0 / med, 2) if med > 0 else 0.0,
            "params_m": round(info["params_m"], 4),
            "seg_params_m": round(info["seg_params_m"], 4),
            "stages_ms": {k: round(float(np.median([s[k] for s in st])), 2) for k in STAGES},
            "precision": info["precision"],
            "providers": info["providers"],
            "working_size": [int(v) for v in pipe.working_size_for(*size)],
        })
    providers: list[str] = []
    for info, _ in pipelines:
        if info["backend"].startswith("onnxruntime"):
            providers += [p for p in info["providers"] if p not in providers]
    load_after = load_avg()
    if machine_busy(load_after) and not any("busy" in n for n in notes):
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


def bench_tables(result: dict[str, Any]) -> tuple[Any, Any]:
    """The two rich tables of a :func:`run_bench` result: Table 5 (with the paper's row) and the stages."""
    from rich.table import Table

    h, w = result["size"]
    wss = sorted({tuple(r.get("working_size", (h, w))) for r in result["rows"]} - {(h, w)})
    at = f"{h}x{w}" + (" input, networks at " + ", ".join(f"{a}x{b}" for a, b in wss) if wss else "")
    title = (f"EffiScene complexity (paper Table 5) at {at}, {result['threads']} threads, "
             f"median of {result['runs']} runs after {result['warmup']} warm-up")
    stage_keys = list(result["rows"][0]["stages_ms"]) if result["rows"] else list(STAGES)

    def table(title: str, names: tuple[str, ...]) -> Table:
        t = Table(title=title)
        for col in names:
            if col == "Method":
                t.add_column(col, min_width=19)
            elif col == "Backend":
                t.add_column(col, no_wrap=True)
            else:  # numbers: never truncated; headers wrap at spaces
                t.add_column(col, justify="right", min_width=max(len(w) for w in col.split()))
        return t

    main = table(title, ("Method", "Backend", "RunTime (ms)", "min–max", "FPS", "#Params (M)", "#SegParams (M)"))
    stages = table("per-stage median (ms); resize = to the working size and back; io = checks, conversions", ("Method", "Backend", *stage_keys))
    for r in result["rows"]:
        main.add_row(r["method"], r["backend"], f"{r['runtime_ms']:.1f}",
                     f"{r['runtime_ms_min']:.0f}–{r['runtime_ms_max']:.0f}", f"{r['fps']:.2f}",
                     f"{r['params_m']:.3f}", f"{r['seg_params_m']:.4f}")
        stages.add_row(r["method"], r["backend"], *(f"{r['stages_ms'][k]:.1f}" for k in stage_keys))
    ref = result["reference"][0]
    main.add_row(ref["method"], ref["device"], f"{ref['runtime_ms']:.0f}", "", f"{ref['fps']:.2f}", "",
                 f"{ref['seg_params_m']:.4f}", style="dim")
    return main, stages


def print_bench(result: dict[str, Any], console: Any = None, notes_console: Any = None,
                skip_busy_note: bool = False) -> None:
    """Print :func:`bench_tables`, the providers and load, then the notes (on ``notes_console``).

    ``skip_busy_note``: leave out the "machine busy before the run" note (a caller
    that warned before the run already said it).
    """
    from rich.console import Console

    console = console or Console()
    notes_console = notes_console or Console(stderr=True)
    wide = max(console.width, 112)  # never squeeze the figures into ellipses
    for t in bench_tables(result):
        console.print(t, width=wide, crop=False)
    console.print(f"onnxruntime providers: {', '.join(result['providers']) or '-'}; "
                  f"load average before/after: {result['load_avg']} / {result['load_avg_after']}",
                  highlight=False)
    for n in result["notes"]:
        if skip_busy_note and n.startswith("machine busy: load average"):
            continue
        notes_console.print(f"[yellow]note:[/] {n}", highlight=False)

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

Flow networks side by side: each other flow network of the models folder
(``flow_NAME.onnx``, :func:`flow_net_view`) and each extra flow model of
``flow_models`` (a models folder, or a folder holding only ``flow*.onnx`` whose
other models come from the models folder, :func:`flow_source`) gets its own
EffiScene rows beside the models folder's ``flow.onnx``, labelled by the flow model's metadata name, e.g.
``EffiScene [FastFlowCNN (fast-small)]`` and ``EffiScene [FlowCNN (raft-small)]``,
so that both networks are timed in one round-robin run. Several working sizes
(e.g. the model's own and 256×832) give one set of rows each.

Peak memory (``memory``): one ``effiscene infer`` per flow model (fp32, and
int8 where twins exist) in a fresh process on a generated pair at
``memory_size`` (375×1242, KITTI's frame), its peak RSS read from the child's
resource usage (:func:`infer_peak_rss`): what a user's process needs, imports
included, not what the parent happens to hold.

Beyond the contract's keys, each row has ``flow_model`` (the flow model's
metadata name; None for OpenCV), ``flow_file`` (the flow ONNX file it ran),
``depth_working_size`` and ``pose_working_size`` (where DepthCNN and, in the
−dnn rows, PoseNet ran; None in the others; the torch rows run them at the
sizes of the onnxruntime rows),
and the result has ``flow_models`` (the folders benched) and, with ``memory``,
``memory``: ``size``, ``limit_mb``, ``threads``, ``peak_rss_mb`` (the largest)
and ``runs`` (per flow model, backend and working size: ``peak_rss_kib``,
``peak_rss_mb``, ``wall_s``, ``exit_code``, ``working_size``).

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

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from effiscene.runtime.result import TIMING_KEYS
from effiscene.runtime.session import resolve_spinning

__all__ = [
    "BENCH_INPUT",
    "PAPER_ROW",
    "STAGES",
    "MEMORY_LIMIT_MB",
    "bench_frames",
    "time_rows",
    "flow_source",
    "infer_peak_rss",
    "load_avg",
    "machine_busy",
    "run_bench",
    "bench_tables",
    "print_bench",
]

#: The paper's Table 5 row (P40 GPU), for reference.
PAPER_ROW = {"method": "EffiScene (paper)", "device": "P40 GPU", "runtime_ms": 93.0, "fps": 10.74,
             "params_m": None, "seg_params_m": 0.0032}
#: Stages timed by the pipeline itself: every timer but the total and the overlap (``resize`` is
#: both the resizing to the working size and back to the input size).
_PIPE_STAGES = tuple(k for k in TIMING_KEYS if k not in ("total", "overlap"))
#: Keys of each row's ``stages_ms``: the pipeline's stages, ``overlap`` (the depth stage's time
#: spent beside the flow stage, which the wall time does not pay again), then ``io`` (the rest of
#: the call: input checks, uint8 → float conversion, building the result).
STAGES = _PIPE_STAGES + ("overlap", "io")

#: The bar for the peak RSS of ``effiscene infer`` at 375×1242 (a laptop-class budget).
MEMORY_LIMIT_MB = 1024.0

Say = Callable[[str], None]
#: A working size: (H, W), ``"model"`` (the flow model's declared size) or None (the input size).
WorkingSize = Optional[tuple[int, int] | str]


#: The JSON's ``input`` when no ``frames`` are given: :func:`bench_frames`.
BENCH_INPUT = "the bench's own frames (a rendered street scene)"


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


def time_rows(runners: dict, runs: int, warmup: int) -> dict:
    """Round-robin timings of ``{label: callable}`` (every callable once a round, so drift in the
    machine's load hits all alike): ``{label: {median_ms, min_ms, max_ms}}``."""
    for _ in range(warmup):
        for f in runners.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(runs):
        for k, f in runners.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1000.0)
    return {k: {"median_ms": float(np.median(v)), "min_ms": float(np.min(v)), "max_ms": float(np.max(v))}
            for k, v in times.items()}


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


def _torch_rows(src: Path, variants: list[tuple[str, str]], threads: int, ws: Any, own: dict[str, Any],
                notes: list[str], say: Say, flow_meta: dict[str, Any] | None = None,
                refine: dict[str, Any] | None = None) -> list[tuple[dict[str, Any], Any]]:
    """The torch-eager rows from a checkpoint or ``weights.pt`` (torch imported here only).

    ``own``: the ``depth_working_size`` / ``pose_working_size`` of the onnxruntime rows
    (the sizes their models declare), so that the torch rows run every network at the
    same size as the rows they are compared with. ``flow_meta``: the onnxruntime rows'
    flow model metadata; weights whose FlowCNN has another parameter count give no rows
    (they are another network, e.g. a folder whose flow.onnx was replaced).
    """
    from effiscene.errors import InputError
    from effiscene.export.torch_bench import count_params_m, torch_backend_from_checkpoint
    from effiscene.runtime.pipeline import Pipeline

    say(f"torch weights: {src}")
    try:
        tb = torch_backend_from_checkpoint(src, threads=threads)
    except InputError as exc:  # stale weights.pt (networks changed since export)
        notes.append(f"no torch rows: {exc}")
        return []
    declared = (flow_meta or {}).get("params")
    if declared not in (None, "") and str(tb.params.get("flow")) != str(declared):
        notes.append(f"no torch rows: {src} holds a FlowCNN of {tb.params.get('flow')} parameters, "
                     f"the flow model of these rows has {declared}")
        return []
    rows = []
    for method, variant in variants:
        if variant == "dnn" and not tb.has_pose:
            notes.append(f"{src}: no PoseNet weights, so no torch EffiScene (-dnn) row")
            continue
        rows.append(_row(method, "torch", "fp32", count_params_m(tb, variant),
                         Pipeline(tb, variant=variant, working_size=ws, **own, **(refine or {})), tb.providers))
    return rows


def _learned_rows(models: Path, threads: int, ws: Any, ckpt: Optional[Path], torch_rows: bool, int8_rows: bool,
                  notes: list[str], say: Say, refine: dict[str, Any] | None = None
                  ) -> tuple[list[tuple[dict[str, Any], Any]], Any]:
    """The EffiScene rows (onnxruntime fp32, int8, torch) and the working size they settled on;
    ``refine``: more ``Pipeline`` keywords of every row (``depth_refine``)."""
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
    own: dict[str, Any] = {}
    refine = refine or {}
    for method, variant in variants:
        pipe = Pipeline.from_dir(models, threads=threads, variant=variant, working_size=ws, **refine)
        ws = pipe.working_size  # None ("model"): the declared size, for the int8 and torch rows too
        own = {"depth_working_size": pipe.depth_working_size, "pose_working_size": pipe.pose_working_size}
        rows.append(_row(method, "onnxruntime", "fp32", _params_m(pipe.models, variant), pipe, pipe.providers))
    int8_present = [k for k in ("flow", "depth", "pose") if model_path(models, k, int8=True).is_file()]
    if int8_rows and int8_present:
        for method, variant in variants:
            used = [k for k in int8_present if variant == "dnn" or k != "pose"]
            if not used:  # it would time the fp32 row again under an int8 label
                notes.append(f"{models}: no int8 twin of a network {method} runs, so no int8 row for it")
                continue
            pipe = Pipeline.from_dir(models, threads=threads, variant=variant, working_size=ws, int8=True, **refine)
            info, pipe = _row(method, "onnxruntime-int8", "int8 (" + ", ".join(used) + ")",
                              _params_m(pipe.models, variant), pipe, pipe.providers)
            rows.append((dict(info, int8_networks=used), pipe))
    if torch_rows:
        from effiscene.export.onnx_export import WEIGHTS_FILE

        src = Path(ckpt) if ckpt is not None else models / WEIGHTS_FILE
        if src.is_file():
            rows += _torch_rows(src, variants, threads, ws, own, notes, say, rows[0][1].models.get("flow"), refine)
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
        st["overlap"] = float(res.timings_ms.get("overlap", 0.0))
        st["io"] = max(0.0, wall - (sum(st[k] for k in _PIPE_STAGES) - st["overlap"]))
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


def flow_source(flow_dir: Path, models: Path, tmp: Path) -> Path:
    """The models folder that a ``flow_models`` entry stands for.

    ``flow_dir`` itself when it holds every required model; else a folder
    under ``tmp`` of links: ``flow.onnx`` (and ``flow.int8.onnx``) from
    ``flow_dir``, every other kind from ``flow_dir`` where it has that kind,
    else from ``models``. A kind's fp32 file and its int8 twin always come from
    the same folder, so that one export's twin never stands beside another's
    network.

    Raises:
        ModelError: ``flow_dir`` has no ``flow.onnx``, or neither folder has a required model.
    """
    from effiscene.errors import ModelError
    from effiscene.runtime.models import KINDS, REQUIRED_KINDS, model_path

    flow_dir, models = Path(flow_dir), Path(models)
    if not model_path(flow_dir, "flow").is_file():
        raise ModelError(flow_dir, "no flow.onnx in this --flow-models folder")
    if all(model_path(flow_dir, k).is_file() for k in REQUIRED_KINDS):
        return flow_dir
    missing = [model_path(models, k).name for k in REQUIRED_KINDS
               if not model_path(flow_dir, k).is_file() and not model_path(models, k).is_file()]
    if missing:
        raise ModelError(flow_dir, f"holds no {', '.join(missing)}, and neither does the models folder {models}")
    Path(tmp).mkdir(parents=True, exist_ok=True)
    out = Path(tmp) / f"{sum(1 for _ in Path(tmp).iterdir()):02d}-{flow_dir.name or 'flow'}"
    out.mkdir()
    for kind in KINDS:
        src = flow_dir if kind == "flow" or model_path(flow_dir, kind).is_file() else models
        for int8 in (False, True):
            f = model_path(src, kind, int8=int8)
            if f.is_file():
                model_path(out, kind, int8=int8).symlink_to(f.resolve())
    return out


def flow_net_view(models: Path, net: str, tmp: Path) -> Path:
    """A models folder (of links, under ``tmp``) whose ``flow.onnx`` is ``models``' ``flow_NET.onnx``.

    Its ``flow.int8.onnx`` is ``flow_NET.int8.onnx`` where that exists (never the
    default network's twin); every other kind links to ``models``' own files.
    """
    from effiscene.runtime.models import KINDS, model_path

    Path(tmp).mkdir(parents=True, exist_ok=True)
    out = Path(tmp) / f"{sum(1 for _ in Path(tmp).iterdir()):02d}-flow_{net}"
    out.mkdir()
    for kind in KINDS:
        for int8 in (False, True):
            f = model_path(models, kind, int8=int8, flow_net=net)
            if f.is_file():
                model_path(out, kind, int8=int8).symlink_to(f.resolve())
    return out


def _flow_meta(folder: Path) -> dict[str, str]:
    """The metadata of a folder's flow model (empty when it cannot be read)."""
    from effiscene.runtime.models import load_model, model_path

    try:
        return dict(load_model(model_path(folder, "flow"), "flow", threads=1).info.meta)
    except Exception:  # noqa: BLE001 - reported by the rows' own loading, with its reason
        return {}


def _working_sizes(working_size: WorkingSize | list[WorkingSize], size: tuple[int, int]) -> list[Any]:
    """The distinct working sizes asked for, as ``Pipeline.from_dir`` takes them (None = the model's)."""
    items = working_size if isinstance(working_size, list) else [working_size]
    out: list[Any] = []
    for w in items or [None]:
        v = None if w == "model" else (tuple(size) if w is None else tuple(int(x) for x in w))
        if v not in out:
            out.append(v)
    return out


#: Runs ``argv[2:]`` and writes its peak RSS (``ru_maxrss`` of the waited-for child; KiB on
#: Linux, bytes on macOS) to ``argv[1]``. A plain interpreter of a few MB: on Linux a child's
#: ``ru_maxrss`` also counts the memory of the process it was forked from (the parent's copy it
#: held until ``exec``), so forking ``infer`` straight from a bench that holds every pipeline
#: would report the bench's size, not ``infer``'s.
_LAUNCHER = (
    "import resource, subprocess, sys\n"
    "rc = subprocess.call(sys.argv[2:])\n"
    "kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n"
    "open(sys.argv[1], 'w').write(str(kib // 1024 if sys.platform == 'darwin' else kib))\n"
    "sys.exit(rc)\n"
)


def infer_peak_rss(models: Path, size: tuple[int, int], threads: int = 2, int8: bool = False,
                   working_size: Optional[tuple[int, int]] = None, timeout_s: float = 900.0) -> dict[str, Any]:
    """Peak RSS of one ``effiscene infer`` on a generated ``size`` pair, run in a fresh process.

    The pair and its calibration are :func:`bench_frames`; the child is the
    ``effiscene`` entry point of this interpreter with the ``infer`` defaults
    (working size: the flow model's, unless ``working_size``), writing into a
    temporary folder. Its peak
    RSS is read by a small launcher process (:data:`_LAUNCHER`) from its own
    children's resource usage, so neither this process's size nor its earlier
    children count. Returns ``peak_rss_kib``, ``peak_rss_mb``, ``wall_s``,
    ``exit_code``, ``working_size`` (what ``infer`` reports it ran at) and,
    when it failed, ``error`` (the end of its output).
    """
    import subprocess
    import sys

    from effiscene.io import write_image

    lt, lt1, rt, K, baseline = bench_frames(size)
    with tempfile.TemporaryDirectory(prefix="effiscene-mem-") as tmp:
        t = Path(tmp)
        paths = [write_image(t / f"{n}.png", img) for n, img in (("left_t", lt), ("left_t1", lt1), ("right_t", rt))]
        cmd = [sys.executable, "-c", "from effiscene.cli.main import main; main()", "infer", *map(str, paths),
               "-o", str(t / "out"), "--models", str(models), "--threads", str(threads),
               "--fx", repr(float(K[0, 0])), "--fy", repr(float(K[1, 1])), "--cx", repr(float(K[0, 2])),
               "--cy", repr(float(K[1, 2])), "--baseline", repr(float(baseline))] + ["--int8"] * int8
        if working_size is not None:
            cmd += ["--size", f"{working_size[0]}x{working_size[1]}"]
        t0 = time.perf_counter()
        with open(t / "log.txt", "wb") as log:
            proc = subprocess.Popen([sys.executable, "-c", _LAUNCHER, str(t / "rss.txt"), *cmd], stdout=log,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
            try:
                code = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:  # the launcher and its infer child: their own session
                os.killpg(proc.pid, 9)
                proc.wait()
                code = 124
        wall = time.perf_counter() - t0
        rss = t / "rss.txt"
        kib = int(rss.read_text()) if rss.is_file() else 0
        res: dict[str, Any] = {"peak_rss_kib": kib, "peak_rss_mb": round(kib / 1024.0, 1),
                               "wall_s": round(wall, 2), "exit_code": code, "working_size": None}
        try:
            res["working_size"] = json.loads((t / "out" / "report.json").read_text())["working_size"]
        except (OSError, ValueError, KeyError):
            pass
        if code != 0:
            res["error"] = (t / "log.txt").read_text(errors="replace").strip()[-400:]
    return res


def _memory(sources: list[dict[str, Any]], size: tuple[int, int], wss: list[Any], threads: int, int8_rows: bool,
            notes: list[str], say: Say) -> dict[str, Any]:
    """The ``memory`` entry of the result: :func:`infer_peak_rss` per flow model, working size
    (None: ``infer``'s default) and precision (fp32, and int8 where twins exist)."""
    from effiscene.runtime.models import model_path

    runs = []
    for src in sources:
        has_int8 = any(model_path(src["folder"], k, int8=True).is_file() for k in ("flow", "depth"))
        for ws in wss:
            for int8 in (False, True) if int8_rows and has_int8 else (False,):
                backend = "onnxruntime-int8" if int8 else "onnxruntime"
                say(f"memory: infer at {size[0]}x{size[1]}, {src['method']}, {backend}")
                r = infer_peak_rss(src["folder"], size, threads=threads, int8=int8, working_size=ws)
                runs.append({"method": src["method"], "flow_model": src["name"], "backend": backend,
                             "models": str(src["shown"]), **r})
                if r["exit_code"] != 0:
                    notes.append(f"memory: {src['method']} {backend}: infer failed ({r['exit_code']}): "
                                 f"{r.get('error', '')}")
    ok = [r["peak_rss_mb"] for r in runs if r["exit_code"] == 0]
    return {"size": [int(size[0]), int(size[1])], "limit_mb": MEMORY_LIMIT_MB, "threads": threads,
            "runs": runs, "peak_rss_mb": max(ok) if ok else None}


def _sources(models: Path, flow_models: Optional[list[Path]], tmp: Path) -> list[dict[str, Any]]:
    """The flow models to bench: the models folder's ``flow.onnx``, its other flow networks
    (``flow_NAME.onnx``, :func:`flow_net_view`), then each ``flow_models`` entry (deduplicated).

    Each: ``folder`` (what the pipeline loads), ``shown`` (what the user named),
    ``name`` (the flow model's metadata name), ``label`` (the name, made unique
    with the folder name where two are alike; None when there is one flow model:
    the rows keep their plain method names), ``own_weights`` (the folder's
    ``weights.pt`` matches its flow model: torch rows are possible).
    """
    from effiscene.runtime.models import flow_nets, model_path

    out: list[dict[str, Any]] = [{"folder": models, "shown": models, "own_weights": True, "is_models": True}]
    for net in flow_nets(models):
        out.append({"folder": flow_net_view(models, net, tmp), "shown": model_path(models, "flow", flow_net=net),
                    "own_weights": False, "is_models": False})
    seen = {models.resolve()}
    for d in flow_models or []:
        d = Path(d)
        if d.resolve() in seen:
            continue
        seen.add(d.resolve())
        folder = flow_source(d, models, tmp)
        out.append({"folder": folder, "shown": d, "own_weights": folder == d, "is_models": False})
    metas = [_flow_meta(src["folder"]) for src in out]
    plain = [m.get("name") for m in metas]
    names: list[str] = []
    for src, meta in zip(out, metas):
        src["name"] = meta.get("name")
        label = src["name"] or Path(src["shown"]).name
        if plain.count(src["name"]) > 1 and meta.get("iters"):  # one network exported twice: by refinements
            label = f"{label}, {meta['iters']} iters"
        if label in names:
            label = f"{label} ({Path(src['shown']).name})"
        names.append(label)
        src["label"] = label if len(out) > 1 else None
        src["method"] = f"EffiScene [{label}]" if len(out) > 1 else "EffiScene"
    return out


def _source_rows(src: dict[str, Any], wss: list[Any], threads: int, ckpt: Optional[Path], torch_rows: bool,
                 int8_rows: bool, notes: list[str], say: Say,
                 depth_refines: list[str | None] | None = None) -> list[tuple[dict[str, Any], Any]]:
    """Every row of one flow model: :func:`_learned_rows` at each working size and depth refinement
    (None: the backend's own), labelled."""
    from effiscene.runtime.models import model_path

    use_torch = torch_rows and src["own_weights"]
    if torch_rows and not use_torch:
        notes.append(f"{src['shown']}: flow models only, no torch rows for {src['method']}")
    rows, done = [], []
    for refine in depth_refines or [None]:
        for ws in wss:
            got, resolved = _learned_rows(src["folder"], threads, ws, ckpt if src["is_models"] else None, use_torch,
                                          int8_rows, notes, say, {} if refine is None else {"depth_refine": refine})
            if (tuple(resolved), refine) in done:  # "model" is the same size as an explicit one
                continue
            done.append((tuple(resolved), refine))
            if refine is not None:
                for info, _ in got:
                    info["method"] = f"{info['method']} (depth {refine})"
            rows += got
    for info, _ in rows:
        int8 = info["backend"] == "onnxruntime-int8" and model_path(src["folder"], "flow", int8=True).is_file()
        info["flow_model"] = src["name"]
        info["flow_file"] = str(model_path(src["folder"], "flow", int8=int8).resolve())
        if src["label"] is not None:
            info["method"] = f"{info['method']} [{src['label']}]"
    return rows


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
    working_size: WorkingSize | list[WorkingSize] = None,
    flow_models: Optional[list[Path]] = None,
    fps: bool = True,
    memory: bool = False,
    memory_size: tuple[int, int] = (375, 1242),
    frames: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None = None,
    frames_label: str | None = None,
    depth_refine: str | list[str] | None = None,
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
            ``size``. Each row reports its ``working_size``. A list of these gives
            one set of EffiScene rows per distinct size (e.g. ``["model", (256, 832)]``).
        flow_models: more flow models to time beside the models folder's own
            (:func:`flow_source`); the EffiScene rows are then labelled by each
            flow model's metadata name. Torch rows only for folders whose
            ``weights.pt`` goes with their flow model.
        fps: time the rows (False: only the memory figure, ``rows`` empty).
        memory: also measure the peak RSS of ``effiscene infer`` at
            ``memory_size`` for each flow model (:func:`infer_peak_rss`), as
            ``memory`` in the result: at ``infer``'s default working size, and
            at each explicit ``working_size`` given.
        frames: ``(left_t, left_t1, right_t, K, baseline)`` to time every row on instead of
            :func:`bench_frames`' rendered street scene (``effiscene bench --frames``: a user's
            own footage); its images must be ``size``.
        frames_label: what ``frames`` are, the JSON's ``input`` (:data:`BENCH_INPUT` without
            ``frames``).
        depth_refine: the EffiScene rows' ``Pipeline(depth_refine=)`` (None: the backend's own,
            ``match+select``); a list gives one set of rows per value, labelled by it, to time an
            option beside the default in one run. Each row reports its ``depth_refine``.
        log: called with a short progress message before each phase.

    Raises:
        ModelError: the models folder lacks a required model (unless ``classical_only``).
        ValueError: ``frames`` whose images are not ``size``, or a ``depth_refine`` not among
            :data:`~effiscene.runtime.pipeline.DEPTH_REFINES`.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported (torch_bench)
    from effiscene.runtime.classical import ClassicalPipeline
    from effiscene.runtime.models import default_models_dir
    from effiscene.runtime.pipeline import DEPTH_REFINES

    refines = None if depth_refine is None else ([depth_refine] if isinstance(depth_refine, str) else list(depth_refine))
    bad = [r for r in refines or [] if r not in DEPTH_REFINES]
    if bad:
        raise ValueError(f"depth_refine must be among {', '.join(DEPTH_REFINES)}, got {', '.join(map(repr, bad))}")

    if frames is not None and any(np.asarray(a).shape[:2] != tuple(size) for a in frames[:3]):
        raise ValueError(f"frames must be {size[0]}x{size[1]} like size, got "
                         f"{[np.asarray(a).shape[:2] for a in frames[:3]]}")
    say = log or (lambda msg: None)
    notes: list[str] = []
    load_before = load_avg()
    ncpu = os.cpu_count() or 1
    if machine_busy(load_before):
        notes.append(
            f"machine busy: load average {load_before[0]:.2f} on {ncpu} CPUs before the run; "
            "timings are pessimistic and noisy"
        )
    models = Path(models_dir) if models_dir is not None else default_models_dir()
    wss = _working_sizes(working_size, size)
    with tempfile.TemporaryDirectory(prefix="effiscene-bench-") as tmp:
        sources = [] if classical_only else _sources(models, flow_models, Path(tmp))
        pipelines: list[tuple[dict[str, Any], Any]] = []
        if fps:
            for src in sources:
                pipelines += _source_rows(src, wss, threads, ckpt, torch_rows, int8_rows, notes, say, refines)
            classical = ClassicalPipeline(threads=threads, models_dir=models if models.is_dir() else None,
                                          working_size=size)
            seg = _params_m(classical.models, "pnp")[1]
            pipelines.append(_row("OpenCV (DIS + SGBM)", "opencv", "fp32", (seg, seg), classical, classical.providers))
        if memory and sources:  # at infer's own default, and at each working size asked for
            mem_ws = [None] + [w for w in wss if w is not None] if working_size is not None else [None]
            mem = _memory(sources, memory_size, mem_ws, threads, int8_rows, notes, say)
        else:
            mem = None
    if memory and not sources:
        notes.append("no memory figure: it measures the EffiScene models (not with --classical-only)")
    walls, stages = (_time_rows(pipelines, frames if frames is not None else bench_frames(size), runs, warmup, say)
                     if pipelines else ([], []))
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
            "int8_networks": info.get("int8_networks"),  # None: an fp32 row
            "providers": info["providers"],
            "working_size": [int(v) for v in pipe.working_size_for(*size)],
            "depth_working_size": [int(v) for v in pipe.depth_size_for(*size)],
            "pose_working_size": [int(v) for v in pipe.pose_size_for(*size)] if pipe.variant == "dnn" else None,
            "depth_refine": pipe.depth_refine,
            "flow_model": info.get("flow_model"),
            "flow_file": info.get("flow_file"),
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
        "spinning": resolve_spinning(),
        "size": [int(size[0]), int(size[1])],
        "input": (frames_label or "frames given") if frames is not None else BENCH_INPUT,
        "runs": runs,
        "warmup": warmup,
        "rows": rows,
        "reference": [PAPER_ROW],
        "providers": providers,
        "load_avg": load_before,
        "load_avg_after": load_after,
        "cpu_count": ncpu,
        "models": str(models),
        "flow_models": [str(src["shown"]) for src in sources],
        **({"memory": mem} if mem is not None else {}),
        "notes": list(dict.fromkeys(notes)),
    }


def bench_tables(result: dict[str, Any]) -> tuple[Any, ...]:
    """The rich tables of a :func:`run_bench` result: Table 5 (with the paper's row), the stages,
    and the peak memory when the result has it.

    With rows at several working sizes, both timing tables get a "Working size" column.
    """
    from rich.table import Table

    h, w = result["size"]
    rows = result["rows"]
    wss = sorted({tuple(r.get("working_size", (h, w))) for r in rows} - {(h, w)})
    at = f"{h}x{w}" + (" input, networks at " + ", ".join(f"{a}x{b}" for a, b in wss) if wss else "")
    if result.get("input") not in (None, BENCH_INPUT):
        at += f" ({result['input']})"
    title = (f"EffiScene complexity (paper Table 5) at {at}, {result['threads']} threads"
             f"{' (spinning)' if result.get('spinning') else ''}, "
             f"median of {result['runs']} runs after {result['warmup']} warm-up")
    stage_keys = list(rows[0]["stages_ms"]) if rows else list(STAGES)
    def size_label(r: dict[str, Any]) -> str:
        ws = r.get("working_size", (h, w))
        ds = r.get("depth_working_size", ws)
        return f"{ws[0]}x{ws[1]}" + ("" if list(ds) == list(ws) else f" (depth {ds[0]}x{ds[1]})")

    by_size = len({size_label(r) for r in rows}) > 1
    methods = [r["method"] for r in rows + list((result.get("memory") or {}).get("runs", []))]
    lead = ("Method", "Backend") + (("Working size",) if by_size else ())

    def table(title: str, names: tuple[str, ...]) -> Table:
        t = Table(title=title)
        for col in names:
            if col == "Method":
                t.add_column(col, min_width=min(40, max(19, *(len(m) for m in methods))))
            elif col in ("Backend", "Working size"):
                t.add_column(col, no_wrap=True)
            else:  # numbers: never truncated; headers wrap at spaces
                t.add_column(col, justify="right", min_width=max(len(w) for w in col.split()))
        return t

    def backend(r: dict[str, Any]) -> str:
        # an int8 row whose folder has no flow twin runs only some networks in int8: say which
        nets = r.get("int8_networks")
        return f"{r['backend']} ({', '.join(nets)} only)" if nets and "flow" not in nets else r["backend"]

    def first(r: dict[str, Any]) -> list[str]:
        return [r["method"], backend(r)] + ([size_label(r)] if by_size else [])

    main = table(title, lead + ("RunTime (ms)", "min–max", "FPS", "#Params (M)", "#SegParams (M)"))
    stages = table("per-stage median (ms); resize = to the working size and back; io = checks, conversions",
                   lead + tuple(stage_keys))
    for r in rows:
        main.add_row(*first(r), f"{r['runtime_ms']:.1f}",
                     f"{r['runtime_ms_min']:.0f}–{r['runtime_ms_max']:.0f}", f"{r['fps']:.2f}",
                     f"{r['params_m']:.3f}", f"{r['seg_params_m']:.4f}")
        stages.add_row(*first(r), *(f"{r['stages_ms'][k]:.1f}" for k in stage_keys))
    ref = result["reference"][0]
    main.add_row(ref["method"], ref["device"], *([""] if by_size else []), f"{ref['runtime_ms']:.0f}", "",
                 f"{ref['fps']:.2f}", "", f"{ref['seg_params_m']:.4f}", style="dim")
    tables: tuple[Any, ...] = (main, stages) if rows else ()
    mem = result.get("memory")
    if mem:
        mh, mw = mem["size"]
        mt = table(f"peak memory (RSS) of one `effiscene infer` at {mh}x{mw} in a fresh process, "
                   f"{mem['threads']} threads (bar: {mem['limit_mb'] / 1024:.0f} GB)",
                   ("Method", "Backend", "Working size", "Peak RSS (MB)", "Wall (s)", "Under bar"))
        for r in mem["runs"]:
            ok, mws = r["exit_code"] == 0, r.get("working_size")
            mt.add_row(r["method"], r["backend"], f"{mws[0]}x{mws[1]}" if mws else "-",
                       f"{r['peak_rss_mb']:.0f}" if ok else "failed", f"{r['wall_s']:.1f}",
                       ("yes" if r["peak_rss_mb"] < mem["limit_mb"] else "NO") if ok else "-")
        tables += (mt,)
    return tables


def print_bench(result: dict[str, Any], console: Any = None, notes_console: Any = None,
                skip_busy_note: bool = False) -> None:
    """Print :func:`bench_tables`, the providers and load, then the notes (on ``notes_console``).

    ``skip_busy_note``: leave out the "machine busy before the run" note (a caller
    that warned before the run already said it).
    """
    from rich.console import Console

    console = console or Console()
    notes_console = notes_console or Console(stderr=True)
    from rich.measure import Measurement

    saved = console.width
    for t in bench_tables(result):  # as wide as the table needs: never squeeze the figures into ellipses
        # (print's own width= is capped at the console's width, hence the console widened for the table)
        console.width = max(saved, Measurement.get(console, console.options.update(width=1000), t).maximum)
        try:
            console.print(t, crop=False)
        finally:
            console.width = saved
    console.print(f"onnxruntime providers: {', '.join(result['providers']) or '-'}; "
                  f"load average before/after: {result['load_avg']} / {result['load_avg_after']}",
                  highlight=False)
    for n in result["notes"]:
        if skip_busy_note and n.startswith("machine busy: load average"):
            continue
        notes_console.print(f"[yellow]note:[/] {n}", highlight=False)

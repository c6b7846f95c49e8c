"""Resumable dataset runs: frame by frame into the final layout, in one or several processes (no torch).

``effiscene infer --kitti``, ``effiscene odometry`` and ``effiscene eval
kitti2015 --out`` run through :func:`run_dataset`:

- **Per frame, atomically, in the final layout.** Each frame's files are
  written (temp file + rename, ``effiscene.io``) as soon as the frame is done;
  a small per-frame record is written *last*, so a frame interrupted half-way
  has no record and is redone.
- **Resume, checked.** On a rerun a frame is skipped only if its record and
  every one of its output files parse with the readers and have the size of
  the frame's input image (:meth:`KittiTask.is_done`,
  :meth:`OdometryTask.is_done`); anything else is recomputed.
- **What produced OUT** is recorded in ``OUT/run.json`` (:func:`run_record`):
  the layout, the dataset folder, the effiscene version and the pipeline's
  fingerprint (backend, variant, working size, PnP mask, evidence rule, and
  each model file's name, metadata and SHA-256). :func:`prepare_out` refuses
  to resume an OUT recorded with anything else (one line naming what
  differs); ``overwrite=True`` removes what an earlier run wrote first. The
  thread and worker counts are not part of it: they change speed, not the
  files (for the OpenCV peer and onnxruntime on CPU at a fixed thread count;
  the per-frame results of a model at another thread count may differ in the
  last bits of float arithmetic).
- **Interrupt.** SIGINT (Ctrl-C) sets a flag: the frames in flight finish and
  are written, no new frame starts, and the summary says ``interrupted``
  (the CLI exits 130). A second SIGINT aborts at once (still consistent: a
  frame without its record is redone on the next run).
- **Failures.** A frame that raises (corrupt image, missing or implausible
  calibration, …) is reported through ``on_failure`` and skipped; the run goes
  on and the summary lists it (the CLI exits 1).
- **Workers.** ``workers > 1`` runs frames in that many processes (:data:`START_METHOD`),
  each with its own pipeline from ``factory`` (the CLI splits the threads
  between them); the parent keeps the one progress bar and writes nothing
  but ``run.json``. A frame's files do not depend on which process made them.

Dataset runs write no timings into OUT (so the same inputs give the same
bytes); the per-frame timings are in the returned summary (``--json``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from effiscene.errors import InputError
from effiscene.io.atomic import file_sha256
from effiscene.progress import reporter as _reporter

__all__ = [
    "RUN_FILE",
    "RECORDS_DIR",
    "PAIRS_DIR",
    "RunSummary",
    "KittiTask",
    "OdometryTask",
    "run_record",
    "prepare_out",
    "run_dataset",
    "image_hw",
    "one_line",
    "split_threads",
]

#: The record of what produced an output folder.
RUN_FILE = "run.json"
#: Format of :data:`RUN_FILE`.
RUN_FORMAT = 1
#: Per-frame records of the KITTI submission layout (``frames/NNNNNN.json``, written last).
RECORDS_DIR = "frames"
#: How worker processes start: ``fork`` on Linux (no second import of numpy, OpenCV and
#: onnxruntime, about a second of CPU per worker, which is what 2 workers gain on a
#: 40-frame run on 2 cores); each worker opens its own onnxruntime sessions after the
#: fork and never touches the parent's. ``spawn`` elsewhere, or with
#: ``$EFFISCENE_MP_START=spawn``.
START_METHOD = os.environ.get("EFFISCENE_MP_START") or ("fork" if sys.platform == "linux" else "spawn")
#: Per-pair poses of an odometry run (``pairs/NNNNNN.txt``: 3×4 ``T_t1_t`` of frame NNNNNN → next).
PAIRS_DIR = "pairs"


# ----------------------------------------------------------------------------- small helpers


def one_line(exc: BaseException) -> str:
    """An exception as the one line the CLI prints."""
    if isinstance(exc, FileNotFoundError) and exc.filename:
        return f"{exc.filename}: no such file or directory"
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def image_hw(path: str | os.PathLike[str]) -> tuple[int, int]:
    """``(H, W)`` of an image file: from the PNG header when it is a PNG, else by decoding it."""
    p = Path(path)
    with open(p, "rb") as f:
        head = f.read(24)
    if len(head) == 24 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(h), int(w)
    from effiscene.io import read_image

    return tuple(read_image(p).shape[:2])  # type: ignore[return-value]


def split_threads(threads: int, workers: int) -> int:
    """Threads each of ``workers`` processes gets out of ``threads``: ``threads // workers``, at least 1."""
    return max(1, int(threads) // max(1, int(workers)))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, Path):
        return str(x)
    return x


def _write_json(path: Path, obj: Any) -> None:
    from effiscene.io import atomic_write_text

    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=True) + "\n")


# ----------------------------------------------------------------------------- what produced OUT


def pipeline_fingerprint(pipeline: Any) -> dict[str, Any]:
    """Everything about ``pipeline`` that decides its output files (not threads)."""
    b = pipeline.backend
    models: dict[str, Any] = {}
    files = False
    for attr in ("flow_model", "depth_model", "pose_model", "rfm_model"):
        m = getattr(b, attr, None)
        info = getattr(m, "info", None)
        if info is None:
            continue
        files = True
        path = Path(info.path)
        models[info.kind] = {"file": path.name, "sha256": file_sha256(path), "meta": dict(info.meta)}
    for kind, meta in dict(getattr(b, "models", {}) or {}).items():
        models.setdefault(kind, dict(meta))  # non-ONNX stages (OpenCV): their names and versions
    rule = pipeline.evidence_rule
    fp: dict[str, Any] = {
        "backend": b.name,
        "variant": pipeline.variant,
        "working_size": [int(v) for v in pipeline.working_size],
        "depth_working_size": None if pipeline.depth_working_size is None
        else [int(v) for v in pipeline.depth_working_size],
        "pnp_mask": pipeline.pnp_mask,
        "pnp_refine": pipeline.pnp_refine,
        "photo_thresh": float(pipeline.photo_thresh),
        "pnp_kwargs": dict(pipeline.pnp_kwargs),
        "rfm_evidence": None if rule is None else [float(v) for v in rule],
        "models": models,
    }
    for key in ("flow_refine", "depth_refine"):  # absent when off: the peer's older runs stay valid
        if getattr(pipeline, key, "none") != "none":
            fp[key] = getattr(pipeline, key)
    if getattr(pipeline, "brightness_guard", False):
        fp["brightness_guard"] = True
    if getattr(pipeline, "exposure_match", False):
        fp["exposure_match"] = True
    if getattr(pipeline, "wide_depth", False):
        fp["wide_depth"] = True
    if not files and hasattr(b, "dis_preset"):
        fp["dis_preset"] = b.dis_preset
    return _jsonable(fp)


def run_record(layout: str, dataset: str | os.PathLike[str], pipeline: Any) -> dict[str, Any]:
    """The ``run.json`` object of a run of ``pipeline`` over ``dataset`` into ``layout``."""
    import effiscene

    return {
        "effiscene_run": RUN_FORMAT,
        "layout": layout,
        "dataset": str(Path(dataset).resolve()),
        "effiscene_version": effiscene.__version__,
        "pipeline": pipeline_fingerprint(pipeline),
    }


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new), key=str):
            out += _differences(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    if old != new:
        def short(v: Any) -> str:
            s = json.dumps(v) if not isinstance(v, str) else v
            return s if len(s) <= 40 else s[:16] + "…" + s[-8:]

        return [f"{prefix.rstrip('.')} {short(old)} → {short(new)}"]
    return []


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def prepare_out(out: str | os.PathLike[str], record: dict[str, Any], owned: Sequence[str],
                overwrite: bool = False) -> str:
    """Make ``out`` ready for a run described by ``record`` and write ``out/run.json``.

    Args:
        out: the output folder.
        record: :func:`run_record` of this run.
        owned: the entries (files, folders) of ``out`` this kind of run writes besides run.json.
        overwrite: remove those (and run.json) first: start afresh.

    Returns:
        ``"new"`` (nothing to resume), ``"resume"`` (an earlier run with the same
        record) or ``"overwrite"``.

    Raises:
        InputError: ``out`` is a file; its run.json is unreadable or records another
            run (naming what differs); or it holds outputs but no run.json.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a directory")
    run = out / RUN_FILE
    state = "new"
    if overwrite and out.is_dir():
        for name in (RUN_FILE, *owned):
            _remove(out / name)
        state = "overwrite"
    elif run.exists():
        try:
            old = json.loads(run.read_text())
        except (OSError, ValueError, UnicodeDecodeError):
            raise InputError(run, "is not a readable run record: use --overwrite to start afresh") from None
        diff = _differences(old, record)
        if diff:
            more = f" (+{len(diff) - 2} more)" if len(diff) > 2 else ""
            raise InputError(
                run, f"the outputs here were made by another run ({'; '.join(diff[:2])}{more}): rerun with "
                "the same models and options, pass --overwrite to start afresh, or choose another -o")
        state = "resume"
    elif out.is_dir() and any((out / n).exists() for n in owned):
        raise InputError(out, f"holds outputs but no {RUN_FILE} (not made by this version of effiscene?): "
                         "pass --overwrite to start afresh, or choose another -o")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(run, record)
    return state


# ----------------------------------------------------------------------------- tasks


class KittiTask:
    """The frames of a KITTI 2015 / 2012 / synth layout → the submission layout of
    :mod:`effiscene.runtime.batch` plus ``frames/NNNNNN.json`` records."""

    layout = "kitti-submission"

    def __init__(self, root: str | os.PathLike[str], out: str | os.PathLike[str]) -> None:
        self.root = self.dataset = Path(root)
        self.out = Path(out)
        self._ds: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {"root": self.root, "dataset": self.dataset, "out": self.out, "_ds": None}

    @property
    def owned(self) -> tuple[str, ...]:
        from effiscene.runtime.batch import SUBMISSION_DIRS

        return (*SUBMISSION_DIRS, RECORDS_DIR)

    @property
    def ds(self) -> Any:
        if self._ds is None:
            from effiscene.data import Kitti2015

            self._ds = Kitti2015(self.root, load_gt=False)
        return self._ds

    def names(self) -> list[str]:
        """The frames, in dataset order."""
        return list(self.ds.names)

    def record_path(self, name: str) -> Path:
        return self.out / RECORDS_DIR / f"{name}.json"

    def is_done(self, name: str) -> bool:
        """Record and every output of ``name`` parse and have the input's size."""
        import cv2

        from effiscene.io import read_disp_png, read_flow_png, read_pose_3x4
        from effiscene.runtime.batch import kitti_frame_paths

        try:
            rec = json.loads(self.record_path(name).read_text())
            hw = image_hw(self.ds.left_dir / f"{name}_10.png")
            if rec.get("name") != name or list(rec.get("input_size", [])) != list(hw):
                return False
            p = kitti_frame_paths(self.out, name)
            for key in ("flow", "flow_optical", "flow_rigid"):
                if read_flow_png(p[key])[0].shape[:2] != hw:
                    return False
            if read_disp_png(p["disp_0"])[0].shape != hw:
                return False
            m = cv2.imread(str(p["motion"]), cv2.IMREAD_UNCHANGED)
            if m is None or m.shape != hw or m.dtype != np.uint8:
                return False
            return bool(np.all(np.isfinite(read_pose_3x4(p["pose"]))))
        except Exception:  # noqa: BLE001 - anything unreadable means "not done"
            return False

    def run(self, pipeline: Any, name: str) -> dict[str, Any]:
        """Compute frame ``name``, write its files, then its record; return the record with timings."""
        from effiscene.runtime.batch import write_kitti_frame
        from effiscene.runtime.checks import check_calibration, check_image_size

        ds = self.ds
        s = ds.load(name)
        hw = s.left_t.shape[:2]
        check_image_size(hw, ds.left_dir / f"{name}_10.png")
        check_calibration(s.K, s.baseline, hw, ds.calib_path(name))
        r = pipeline(s.left_t, s.left_t1, s.right_t, s.K, s.baseline)
        write_kitti_frame(self.out, name, r)
        rec = {"name": name, "input_size": [int(v) for v in hw], "working_size": [int(v) for v in r.working_size],
               "pose_valid": bool(r.pose_valid), "pnp_inliers": int(r.pnp_inliers)}
        _write_json(self.record_path(name), rec)
        return {**rec, "timings_ms": {k: round(float(v), 3) for k, v in r.timings_ms.items()}}

    def done_record(self, name: str) -> dict[str, Any]:
        """The record of a finished frame (no timings: it was not computed by this run)."""
        return json.loads(self.record_path(name).read_text())


class OdometryTask:
    """The pairs (frame i → i+1) of a KITTI odometry sequence → ``pairs/NNNNNN.txt`` (3×4 ``T_t1_t``).

    The trajectory is not written here: :meth:`chain` reads it back from the
    pair files, so an interrupted and resumed run chains the same numbers as an
    uninterrupted one.
    """

    layout = "odometry"
    owned = (PAIRS_DIR, "poses.txt", "trajectory.png")

    def __init__(self, seq_dir: str | os.PathLike[str], out: str | os.PathLike[str]) -> None:
        from effiscene.runtime.batch import odometry_frames

        self.seq_dir = self.dataset = Path(seq_dir)
        self.out = Path(out)
        self.lefts, self.rights, self.calib_path = odometry_frames(self.seq_dir)
        self._index = {p.stem: i for i, p in enumerate(self.lefts)}
        self.hw = image_hw(self.lefts[0])
        self._calib: Any = None

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_calib"] = None
        return d

    @property
    def calib(self) -> Any:
        if self._calib is None:
            from effiscene.io import read_calib

            self._calib = read_calib(self.calib_path)
        return self._calib

    def check(self) -> None:
        """Whole-sequence checks (one calibration for every frame): size of frame 0 and the calibration.

        Raises:
            InputError: naming the image or calib.txt.
        """
        from effiscene.runtime.checks import check_calibration, check_image_size

        check_image_size(self.hw, self.lefts[0])
        check_calibration(self.calib.K, self.calib.baseline, self.hw, self.calib_path)

    def names(self) -> list[str]:
        """One name per pair: the stem of its first frame."""
        return [p.stem for p in self.lefts[:-1]]

    def pair_path(self, name: str) -> Path:
        return self.out / PAIRS_DIR / f"{name}.txt"

    def is_done(self, name: str) -> bool:
        from effiscene.io import read_pose_3x4

        try:
            T = read_pose_3x4(self.pair_path(name))
            return T.shape == (4, 4) and bool(np.all(np.isfinite(T)))
        except Exception:  # noqa: BLE001
            return False

    def run(self, pipeline: Any, name: str) -> dict[str, Any]:
        from effiscene.io import read_image, write_pose_3x4

        i = self._index[name]
        imgs = []
        for p in (self.lefts[i], self.lefts[i + 1], self.rights[i]):
            a = read_image(p)
            if a.shape[:2] != self.hw:
                raise InputError(p, f"size {a.shape[1]}x{a.shape[0]} differs from {self.lefts[0].name} "
                                 f"({self.hw[1]}x{self.hw[0]})")
            imgs.append(a)
        c = self.calib
        r = pipeline(imgs[0], imgs[1], imgs[2], c.K, c.baseline)
        write_pose_3x4(self.pair_path(name), r.T_t1_t)
        return {"name": name, "next": self.lefts[i + 1].stem, "pose_valid": bool(r.pose_valid),
                "pnp_inliers": int(r.pnp_inliers), "timings_ms": {k: round(float(v), 3) for k, v in r.timings_ms.items()}}

    def done_record(self, name: str) -> dict[str, Any]:
        return {"name": name}

    def chain(self) -> np.ndarray:
        """``(N, 4, 4)`` camera-to-world poses chained from every pair file (all must be done)."""
        from effiscene.io import read_pose_3x4
        from effiscene.runtime.batch import chain_poses

        return chain_poses([read_pose_3x4(self.pair_path(n)) for n in self.names()])


# ----------------------------------------------------------------------------- running


@dataclass
class RunSummary:
    """What :func:`run_dataset` did.

    Attributes:
        names: every frame, in dataset order.
        computed: frames computed by this run; ``resumed``: frames found done and skipped.
        failed: ``(name, one-line error)`` of the frames that failed.
        interrupted: SIGINT stopped the run before every frame was tried.
        records: per frame, its record (with ``timings_ms`` when computed by this run).
        wall_s: seconds spent computing (after the resume check).
        workers: processes used.
    """

    names: list[str]
    computed: list[str] = field(default_factory=list)
    resumed: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    interrupted: bool = False
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    wall_s: float = 0.0
    workers: int = 1

    @property
    def complete(self) -> bool:
        """Every frame has its outputs."""
        return len(self.computed) + len(self.resumed) == len(self.names)

    @property
    def exit_code(self) -> int:
        """130 interrupted, 1 a frame failed, else 0."""
        return 130 if self.interrupted else (1 if self.failed else 0)

    @property
    def frames_per_s(self) -> float | None:
        return len(self.computed) / self.wall_s if self.computed and self.wall_s > 0 else None

    def as_dict(self) -> dict[str, Any]:
        ms = [r["timings_ms"]["total"] for r in self.records.values() if "timings_ms" in r]
        return {
            "n": len(self.names),
            "computed": list(self.computed),
            "resumed": list(self.resumed),
            "failed": [{"name": n, "error": e} for n, e in self.failed],
            "interrupted": self.interrupted,
            "workers": self.workers,
            "wall_s": round(self.wall_s, 3),
            "frames_per_s": None if self.frames_per_s is None else round(self.frames_per_s, 4),
            "total_ms_median": float(np.median(ms)) if ms else None,
            "frames": [self.records[n] for n in self.names if n in self.records],
        }


_WORKER: dict[str, Any] = {}


def _worker_init(task: Any, factory: Callable[[], Any]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    _WORKER["task"] = task
    _WORKER["pipeline"] = factory()


def _attempt(task: Any, pipeline: Any, name: str) -> tuple[str, str, Any]:
    try:
        return "done", name, task.run(pipeline, name)
    except Exception as exc:  # noqa: BLE001 - a frame's failure is reported, the run goes on
        if os.environ.get("EFFISCENE_TRACEBACK"):
            import traceback

            traceback.print_exc()
        return "failed", name, one_line(exc)


def _worker_run(name: str) -> tuple[str, str, Any]:
    return _attempt(_WORKER["task"], _WORKER["pipeline"], name)


class _Stop:
    """SIGINT → a flag (the first time); the second SIGINT raises KeyboardInterrupt."""

    def __init__(self, on_stop: Optional[Callable[[], None]] = None) -> None:
        self.flag = False
        self.on_stop = on_stop
        self._prev: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.flag:
            raise KeyboardInterrupt
        self.flag = True
        if self.on_stop is not None:
            self.on_stop()

    def __enter__(self) -> "_Stop":
        if threading.current_thread() is threading.main_thread():
            self._prev = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._prev is not None:
            signal.signal(signal.SIGINT, self._prev)


def run_dataset(
    task: Any,
    pipeline: Any = None,
    *,
    factory: Optional[Callable[[], Any]] = None,
    workers: int = 1,
    progress: Any = None,
    description: str = "frames",
    on_failure: Optional[Callable[[str, str], None]] = None,
    on_stop: Optional[Callable[[], None]] = None,
) -> RunSummary:
    """Run ``task`` over its frames, skipping those already done (module docstring).

    Args:
        task: a :class:`KittiTask` or :class:`OdometryTask` (``names()``, ``is_done``, ``run``).
        pipeline: the pipeline to use in this process (``workers == 1``).
        factory: a picklable zero-argument callable that builds a pipeline in a
            worker process (``workers > 1``; also used when ``pipeline`` is None).
        workers: processes to run frames in (1: this process).
        progress: rich Progress, ``f(done, total, name)`` or None.
        description: the progress task's name.
        on_failure: called with ``(name, error)`` for each frame that fails.
        on_stop: called when the first SIGINT arrives.

    Returns:
        :class:`RunSummary`.
    """
    names = task.names()
    summary = RunSummary(names=names, workers=max(1, int(workers)))
    n = len(names)
    report = _reporter(progress, description, n)
    todo = []
    # Checked, not assumed: every output of a frame is read back (PNG decoding releases the
    # GIL, so a few threads check several frames at once).
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        for name, ok in zip(names, pool.map(task.is_done, names)):
            if ok:
                summary.resumed.append(name)
                summary.records[name] = task.done_record(name)
                report(len(summary.resumed), n, f"checked {name}")
            else:
                todo.append(name)
    done = len(summary.resumed)
    report(done, n, f"{done} already done" if done else "")

    def handle(outcome: tuple[str, str, Any]) -> None:
        nonlocal done
        status, name, payload = outcome
        if status == "done":
            summary.computed.append(name)
            summary.records[name] = payload
        else:
            summary.failed.append((name, payload))
            if on_failure is not None:
                on_failure(name, payload)
        done += 1
        report(done, n, name)

    t0 = time.perf_counter()
    with _Stop(on_stop) as stop:
        if summary.workers == 1 or len(todo) <= 1:
            summary.workers = 1
            pipe = pipeline if pipeline is not None else factory()  # type: ignore[misc]
            for name in todo:
                if stop.flag:
                    break
                handle(_attempt(task, pipe, name))
        else:
            _run_pool(task, factory, summary.workers, todo, stop, handle)
        tried = len(summary.computed) + len(summary.failed) + len(summary.resumed)
        summary.interrupted = stop.flag and tried < n
    summary.wall_s = time.perf_counter() - t0
    order = {name: i for i, name in enumerate(names)}
    summary.computed.sort(key=order.__getitem__)
    summary.failed.sort(key=lambda f: order[f[0]])
    return summary


def _run_pool(task: Any, factory: Any, workers: int, todo: list[str], stop: _Stop,
              handle: Callable[[tuple[str, str, Any]], None]) -> None:
    import multiprocessing as mp
    from collections import deque
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    if factory is None:
        raise ValueError("workers > 1 needs a picklable pipeline factory")
    queue = deque(todo)
    inflight: dict[Any, str] = {}
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(START_METHOD),
                             initializer=_worker_init, initargs=(task, factory))
    clean = False
    try:
        while inflight or (queue and not stop.flag):
            while queue and not stop.flag and len(inflight) < workers:
                name = queue.popleft()
                inflight[ex.submit(_worker_run, name)] = name
            finished, _ = wait(list(inflight), timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in finished:
                name = inflight.pop(fut)
                try:
                    handle(fut.result())
                except BrokenProcessPool:
                    raise
                except Exception as exc:  # noqa: BLE001 - e.g. a result that could not be pickled
                    handle(("failed", name, one_line(exc)))
        clean = True
    except BrokenProcessPool as exc:
        if not stop.flag:
            raise RuntimeError(f"a worker process died ({one_line(exc)})") from None
    finally:
        ex.shutdown(wait=clean, cancel_futures=True)

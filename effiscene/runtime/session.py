"""One factory for onnxruntime sessions (no torch).

Every ONNX model of the runtime is opened through :func:`make_session`, so the
execution providers, thread count and spinning policy are set in one place:

- providers are explicit (``["CPUExecutionProvider"]`` unless given) and the
  providers the session actually obtained are checked afterwards;
- ``intra_op_num_threads`` comes from the argument, else ``$EFFISCENE_THREADS``,
  else 2; ``inter_op_num_threads`` is 1 (the graphs run sequentially);
- ``session.intra_op.allow_spinning = 0`` unless ``$EFFISCENE_SPIN`` is ``1``:
  worker threads that busy-wait between kernels steal CPU time from every other
  thread and process (OpenCV's, a second session's), which costs more than the
  wake-up latency they save on a machine with few cores and a shared load;
  ``EFFISCENE_SPIN=1`` trades that for the latency on a machine given to the
  pipeline alone (``effiscene bench`` records the setting in its report);
- graph optimisation level ALL.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

from effiscene.errors import ModelError

__all__ = ["DEFAULT_THREADS", "DEFAULT_PROVIDERS", "resolve_threads", "resolve_spinning", "make_session",
           "session_providers"]

#: Thread count when neither the argument nor ``$EFFISCENE_THREADS`` gives one.
DEFAULT_THREADS = 2
#: Providers used when none are given.
DEFAULT_PROVIDERS = ("CPUExecutionProvider",)


def resolve_threads(threads: int | None = None) -> int:
    """The intra-op thread count: ``threads`` if given, else ``$EFFISCENE_THREADS``, else 2.

    Raises:
        ValueError: ``threads`` (or the environment variable) is not a positive integer.
    """
    if threads is None:
        env = os.environ.get("EFFISCENE_THREADS", "").strip()
        if not env:
            return DEFAULT_THREADS
        try:
            threads = int(env)
        except ValueError:
            raise ValueError(f"EFFISCENE_THREADS must be a positive integer, got {env!r}") from None
    threads = int(threads)
    if threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads}")
    return threads


def resolve_spinning(spin: bool | None = None) -> bool:
    """Whether onnxruntime's worker threads busy-wait: ``spin`` if given, else ``$EFFISCENE_SPIN``
    (``0`` or ``1``), else no.

    Raises:
        ValueError: the environment variable is set to anything but ``0`` or ``1``.
    """
    if spin is not None:
        return bool(spin)
    env = os.environ.get("EFFISCENE_SPIN", "").strip()
    if env not in ("", "0", "1"):
        raise ValueError(f"EFFISCENE_SPIN must be 0 or 1, got {env!r}")
    return env == "1"


def make_session(
    path: str | os.PathLike[str],
    threads: int | None = None,
    providers: Sequence[str] | None = None,
    spin: bool | None = None,
) -> Any:
    """Open an ONNX model as an ``onnxruntime.InferenceSession``.

    Args:
        path: the ``.onnx`` file.
        threads: intra-op threads (``None``: ``$EFFISCENE_THREADS`` or 2).
        providers: execution providers in priority order (default CPU only).
        spin: whether worker threads busy-wait between kernels (``None``:
            :func:`resolve_spinning`).

    Returns:
        The session. ``session.effiscene_providers`` (also
        :func:`session_providers`) lists the providers actually obtained.

    Raises:
        ModelError: the file is missing or onnxruntime cannot load it, or none
            of the requested providers was obtained.
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ModelError(path, "no such model file")
    wanted = list(providers) if providers else list(DEFAULT_PROVIDERS)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = resolve_threads(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if resolve_spinning(spin) else "0")
    opts.log_severity_level = 3  # errors only: no warnings on stderr for users
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=wanted)
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(path, f"not a loadable ONNX model ({first[:200]})") from None
    got = list(sess.get_providers())
    if not any(p in got for p in wanted):
        raise ModelError(path, f"none of the providers {wanted} is available (got {got})")
    try:
        sess.effiscene_providers = got  # type: ignore[attr-defined]
    except AttributeError:  # pragma: no cover - pybind objects normally accept attributes
        pass
    return sess


def session_providers(sess: Any) -> list[str]:
    """The execution providers a session actually runs with."""
    return list(getattr(sess, "effiscene_providers", None) or sess.get_providers())

"""Model-file names, tensor names and metadata of the exported ONNX models.

The runtime (``effiscene.runtime.models``, torch-free) owns the file and
tensor names; this module re-exports them for the exporter and adds the
helpers that build and read the metadata.

Every exported file carries string ``metadata_props``:

``effiscene.kind``            ``flow`` | ``depth`` | ``rfm_boundary`` | ``pose``
``effiscene.format_version``  ``"1"`` (bumped when inputs/outputs change meaning)
``effiscene.version``         the effiscene version that wrote the file
``effiscene.name``            network name, e.g. ``raft-small``
``effiscene.train_size``      ``"HxW"`` the network was trained at
``effiscene.size_divisor``    H and W must be multiples of this
``effiscene.iters``           refinement iterations baked into the graph
``effiscene.params``          parameter count (integer as text)
``effiscene.normalisation``   what happens to the [0, 1] RGB input inside the graph
``effiscene.train_data``      what the weights were trained on
rfm_boundary only: ``effiscene.alpha``, ``effiscene.residual_q``, ``effiscene.floor_px``,
``effiscene.evidence_tau``, ``effiscene.evidence_delta`` (the motion-evidence rule; tau 0 = off)
int8 twins only: ``effiscene.quantization``, ``effiscene.int8_epe_vs_fp32``,
``effiscene.int8_error_metric``, ``effiscene.int8_calib_size`` (``"HxW"``).
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

from effiscene.errors import FormatError, ModelError
from effiscene.sizes import format_hw, parse_hw  # re-exported: the one HxW parser

__all__ = [
    "FORMAT_VERSION",
    "KINDS",
    "MODEL_FILES",
    "INT8_FILES",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "META_PREFIX",
    "int8_file",
    "build_metadata",
    "set_metadata",
    "read_metadata",
    "format_hw",
    "parse_hw",
]

from effiscene.runtime.models import (
    FORMAT_VERSION,
    INPUT_NAMES,
    INT8_FILES,
    KINDS,
    META_PREFIX,
    MODEL_FILES,
)
from effiscene.runtime.models import OUTPUT_NAMES as _OUTPUT_NAMES_TUPLES

#: The single output name of each kind (the runtime lists them as 1-tuples).
OUTPUT_NAMES: dict[str, str] = {k: v[0] for k, v in _OUTPUT_NAMES_TUPLES.items()}


def int8_file(kind: str) -> str:
    """File name of the int8 twin of ``kind`` (``flow`` -> ``flow.int8.onnx``)."""
    return INT8_FILES[kind]


def build_metadata(
    kind: str,
    *,
    name: str,
    params: int,
    train_size: tuple[int, int] | None,
    size_divisor: int,
    iters: int | None = None,
    normalisation: str = "none (input RGB in [0, 1])",
    train_data: str = "unknown",
    extra: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """The ``metadata_props`` of one exported model, as ``{key: str}``.

    ``extra`` keys may be given with or without the ``effiscene.`` prefix
    (e.g. ``{"alpha": α}`` for rfm_boundary).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {KINDS}")
    from effiscene import __version__

    meta = {
        "effiscene.kind": kind,
        "effiscene.format_version": FORMAT_VERSION,
        "effiscene.version": __version__,
        "effiscene.name": str(name),
        "effiscene.train_size": format_hw(train_size) if train_size else "unknown",
        "effiscene.size_divisor": str(int(size_divisor)),
        "effiscene.iters": str(int(iters)) if iters is not None else "0",
        "effiscene.params": str(int(params)),
        "effiscene.normalisation": str(normalisation),
        "effiscene.train_data": str(train_data),
    }
    for key, value in (extra or {}).items():
        full = key if key.startswith(META_PREFIX) else META_PREFIX + key
        meta[full] = value if isinstance(value, str) else repr(value) if isinstance(
            value, float
        ) else str(value)
    return meta


def set_metadata(model: Any, meta: Mapping[str, str]) -> None:
    """Replace/insert ``meta`` in an ``onnx.ModelProto``'s metadata_props (in place)."""
    existing = {p.key: p for p in model.metadata_props}
    for key, value in meta.items():
        if key in existing:
            existing[key].value = str(value)
        else:
            entry = model.metadata_props.add()
            entry.key = key
            entry.value = str(value)


def read_metadata(path: str | PathLike[str]) -> dict[str, str]:
    """Read an ONNX file's ``metadata_props`` with onnxruntime (no torch, no onnx).

    Raises ``ModelError`` for a missing file and ``FormatError`` for a file
    onnxruntime cannot parse.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(path, "no such model file")
    try:
        import onnx
    except ImportError:  # runtime-only install: fall back to onnxruntime
        onnx = None
    if onnx is not None:
        try:
            model = onnx.load(str(path), load_external_data=False)
        except Exception as exc:  # noqa: BLE001
            raise FormatError(path, f"not a loadable ONNX model ({type(exc).__name__})") from None
        return {p.key: p.value for p in model.metadata_props}
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001
        raise FormatError(path, f"not a loadable ONNX model ({type(exc).__name__})") from None
    return dict(sess.get_modelmeta().custom_metadata_map)

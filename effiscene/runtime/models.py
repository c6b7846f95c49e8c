"""The model registry: file names, tensor names and metadata of the ONNX models (no torch).

This module is THE single definition of what a models folder contains; the
exporter (``effiscene.export``) imports these constants to write the files and
the runtime reads them back with :func:`load_model`.

A models folder holds::

    flow.onnx           FlowCNN        image1, image2 (B,3,H,W) RGB [0,1] -> flow (B,2,H,W)
    depth.onnx          DepthCNN       left, right    (B,3,H,W) RGB [0,1] -> disp (B,1,H,W)
    rfm_boundary.onnx   RfM boundary   hist (B,100)                       -> g (B,1)
    pose.onnx           PoseNet (opt.) image_t, image_t1 (B,3,H,W)        -> T_t1_t (B,4,4)
    flow.int8.onnx ...  optional static-int8 twins of any of the above
    flow_NAME.onnx      optional other FlowCNNs (and their flow_NAME.int8.onnx twins),
                        chosen with ``--flow-net NAME`` in place of flow.onnx

Images are float32 RGB in [0, 1]; any normalisation happens inside the graph.
``flow`` is in pixels of the input (channel 0 = u to the right, 1 = v down),
``disp`` in pixels of the left image, ``T_t1_t`` maps camera-t points into
camera t+1 (metres).

Every file carries ``metadata_props`` (keys prefixed ``effiscene.``):
``kind`` (one of :data:`KINDS`), ``format_version`` (:data:`FORMAT_VERSION`),
``version``, ``name``, ``train_size`` ("HxW"), ``size_divisor``, ``iters``,
``params``, ``normalisation``, ``train_data``; a flow model may carry
``working_size`` ("HxW", the size the runtime runs it at when none is asked
for; without it, ``train_size``); ``rfm_boundary`` also carries
``alpha``, ``residual_q``, ``floor_px`` (the RfM constants it was trained with).
A missing file, a wrong kind, a missing/unknown ``format_version``, wrong
tensor names, or a file that is not ONNX is a :class:`~effiscene.errors.ModelError`.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from effiscene.errors import ModelError
from effiscene.rfm.constants import ALPHA, EVIDENCE_DELTA, FLOOR_PX, N_BINS, RESIDUAL_Q
from effiscene.runtime.session import make_session, session_providers
from effiscene.sizes import parse_hw

__all__ = [
    "FORMAT_VERSION",
    "KINDS",
    "REQUIRED_KINDS",
    "MODEL_FILES",
    "INT8_FILES",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "META_PREFIX",
    "META_KEYS",
    "RFM_META_KEYS",
    "HIST_BINS",
    "meta_key",
    "model_path",
    "flow_nets",
    "FLOW_NET_RE",
    "default_models_dir",
    "ModelInfo",
    "LoadedModel",
    "parse_metadata",
    "load_model",
]

#: Version of the file contract above; bump it when names or semantics change.
FORMAT_VERSION = "1"
#: Model kinds, in pipeline order.
KINDS = ("flow", "depth", "rfm_boundary", "pose")
#: Kinds a models folder must have for the default (PnP) variant.
REQUIRED_KINDS = ("flow", "depth", "rfm_boundary")
#: File name of each kind inside a models folder.
MODEL_FILES = {k: f"{k}.onnx" for k in KINDS}
#: File name of the optional static-int8 twin of each kind.
INT8_FILES = {k: f"{k}.int8.onnx" for k in KINDS}
#: Graph input names, in positional order.
INPUT_NAMES: dict[str, tuple[str, ...]] = {
    "flow": ("image1", "image2"),
    "depth": ("left", "right"),
    "rfm_boundary": ("hist",),
    "pose": ("image_t", "image_t1"),
}
#: Graph output names.
OUTPUT_NAMES: dict[str, tuple[str, ...]] = {
    "flow": ("flow",),
    "depth": ("disp",),
    "rfm_boundary": ("g",),
    "pose": ("T_t1_t",),
}
#: Name of an extra flow network: ``flow_NAME.onnx`` beside ``flow.onnx`` (lower case, digits, '-').
FLOW_NET_RE = re.compile(r"[a-z0-9][a-z0-9-]*")
#: Prefix of every metadata key.
META_PREFIX = "effiscene."
#: Metadata keys (without prefix) every model carries.
META_KEYS = (
    "kind",
    "format_version",
    "version",
    "name",
    "train_size",
    "size_divisor",
    "iters",
    "params",
    "normalisation",
    "train_data",
)
#: Extra metadata keys of the ``rfm_boundary`` model.
RFM_META_KEYS = ("alpha", "residual_q", "floor_px", "evidence_tau", "evidence_delta")
#: Length of the RfM histogram (``hist`` input).
HIST_BINS = N_BINS


def meta_key(name: str) -> str:
    """Full metadata key of ``name``: ``meta_key("kind") == "effiscene.kind"``."""
    return name if name.startswith(META_PREFIX) else META_PREFIX + name


def model_path(models_dir: str | os.PathLike[str], kind: str, int8: bool = False,
               flow_net: str | None = None) -> Path:
    """Path of the ``kind`` model inside ``models_dir`` (the int8 twin when ``int8``).

    ``flow_net`` names one of the folder's extra flow networks (:func:`flow_nets`):
    ``flow_NAME.onnx`` (``flow_NAME.int8.onnx``) instead of ``flow.onnx``; it is
    ignored for the other kinds, which every flow network shares.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind == "flow" and flow_net is not None:
        if not FLOW_NET_RE.fullmatch(flow_net):
            raise ValueError(f"flow network names are lower-case letters, digits and '-', got {flow_net!r}")
        return Path(models_dir) / (f"flow_{flow_net}.int8.onnx" if int8 else f"flow_{flow_net}.onnx")
    return Path(models_dir) / (INT8_FILES if int8 else MODEL_FILES)[kind]


def flow_nets(models_dir: str | os.PathLike[str]) -> list[str]:
    """The names of the extra flow networks of a folder (its ``flow_NAME.onnx`` files), sorted."""
    d = Path(models_dir)
    if not d.is_dir():
        return []
    names = (p.name[len("flow_"):-len(".onnx")] for p in d.glob("flow_*.onnx"))
    return sorted(n for n in names if FLOW_NET_RE.fullmatch(n))


def default_models_dir() -> Path:
    """The models folder used when none is given: ``$EFFISCENE_MODELS``, else the repository's ``models/``."""
    env = os.environ.get("EFFISCENE_MODELS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "models"


def _as_int(v: str | None, default: int) -> int:
    try:
        return int(float(v)) if v not in (None, "") else default
    except ValueError:
        return default


def _as_float(v: str | None, default: float) -> float:
    try:
        return float(v) if v not in (None, "") else default
    except ValueError:
        return default


@dataclass(frozen=True)
class ModelInfo:
    """What a model file declares about itself (parsed ``effiscene.*`` metadata).

    Attributes:
        path: the ``.onnx`` file.
        kind: one of :data:`KINDS`.
        meta: every ``effiscene.*`` key, prefix stripped, values as strings.
        size_divisor: input sides must be multiples of it (1 if not declared).
    """

    path: Path
    kind: str
    meta: dict[str, str] = field(default_factory=dict)
    size_divisor: int = 1

    @property
    def name(self) -> str:
        return self.meta.get("name", self.kind)

    @property
    def version(self) -> str:
        return self.meta.get("version", "unknown")

    @property
    def train_size(self) -> tuple[int, int] | None:
        """``(H, W)`` the network was trained at (``None`` if not declared or malformed)."""
        try:
            return parse_hw(self.meta.get("train_size", ""), "train_size")
        except ValueError:
            return None

    @property
    def working_size(self) -> tuple[int, int] | None:
        """``(H, W)`` the runtime runs this network at by default: ``working_size`` if
        declared (chosen by measurement at export), else :attr:`train_size`."""
        try:
            return parse_hw(self.meta["working_size"], "working_size")
        except (KeyError, ValueError):
            return self.train_size

    @property
    def alpha(self) -> float:
        """RfM hardness α (``rfm_boundary`` only; :data:`~effiscene.rfm.constants.ALPHA` if not declared)."""
        return _as_float(self.meta.get("alpha"), ALPHA)

    @property
    def residual_q(self) -> float:
        """Quantile (as a fraction) of the RfM residual used as its scale s (``RESIDUAL_Q`` if not declared)."""
        return _as_float(self.meta.get("residual_q"), RESIDUAL_Q)

    @property
    def floor_px(self) -> float:
        """Floor (pixels) of the RfM residual scale s (``FLOOR_PX`` if not declared)."""
        return _as_float(self.meta.get("floor_px"), FLOOR_PX)

    @property
    def evidence(self) -> tuple[float, float] | None:
        """``(tau, delta)`` of the motion-evidence rule the boundary was trained with
        (:mod:`effiscene.rfm.evidence`), or None (not declared, or tau 0: the paper's layer)."""
        tau = _as_float(self.meta.get("evidence_tau"), 0.0)
        if not tau > 0:
            return None
        return tau, max(_as_float(self.meta.get("evidence_delta"), EVIDENCE_DELTA), 0.0)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for ``report.json``)."""
        return {"file": self.path.name, "kind": self.kind, **self.meta}


def parse_metadata(
    path: str | os.PathLike[str], props: Mapping[str, str], expected_kind: str | None = None
) -> ModelInfo:
    """Validate a model's ``metadata_props`` and return its :class:`ModelInfo`.

    Args:
        path: the file (for messages).
        props: the raw metadata map (keys with the ``effiscene.`` prefix).
        expected_kind: the kind the caller needs, or ``None`` to accept any.

    Raises:
        ModelError: ``kind`` missing/unknown/not the expected one, or
            ``format_version`` missing or not :data:`FORMAT_VERSION`.
    """
    path = Path(path)
    meta = {k[len(META_PREFIX):]: str(v) for k, v in props.items() if k.startswith(META_PREFIX)}
    kind = meta.get("kind")
    if kind is None:
        raise ModelError(path, f"not an effiscene model (no {meta_key('kind')} metadata)")
    if kind not in KINDS:
        raise ModelError(path, f"unknown model kind {kind!r} (expected one of {', '.join(KINDS)})")
    if expected_kind is not None and kind != expected_kind:
        raise ModelError(path, f"is a {kind!r} model, expected a {expected_kind!r} model")
    fv = meta.get("format_version")
    if fv is None:
        raise ModelError(path, f"missing {meta_key('format_version')} metadata")
    if fv != FORMAT_VERSION:
        raise ModelError(
            path, f"unsupported format_version {fv!r} (this effiscene reads {FORMAT_VERSION!r})"
        )
    return ModelInfo(path=path, kind=kind, meta=meta, size_divisor=max(1, _as_int(meta.get("size_divisor"), 1)))


@dataclass
class LoadedModel:
    """An open onnxruntime session together with its :class:`ModelInfo`."""

    session: Any
    info: ModelInfo

    @property
    def providers(self) -> list[str]:
        return session_providers(self.session)

    def run(self, *inputs: Any) -> list[Any]:
        """Run the graph with positional inputs in :data:`INPUT_NAMES` order."""
        names = INPUT_NAMES[self.info.kind]
        if len(inputs) != len(names):
            raise ValueError(f"{self.info.kind} model takes {len(names)} inputs, got {len(inputs)}")
        return self.session.run(list(OUTPUT_NAMES[self.info.kind]), dict(zip(names, inputs)))


def load_model(
    path: str | os.PathLike[str],
    kind: str,
    threads: int | None = None,
    providers: Sequence[str] | None = None,
) -> LoadedModel:
    """Open and validate one model file.

    Checks, in order: the file exists; onnxruntime can load it; its metadata
    (:func:`parse_metadata`) says ``kind`` and format :data:`FORMAT_VERSION`;
    its graph inputs/outputs include the names of :data:`INPUT_NAMES` /
    :data:`OUTPUT_NAMES`.

    Raises:
        ModelError: any check fails (one-line message naming the file).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    path = Path(path)
    if not path.is_file():
        raise ModelError(path, f"no such model file (the {kind!r} model)")
    sess = make_session(path, threads=threads, providers=providers)
    info = parse_metadata(path, sess.get_modelmeta().custom_metadata_map, expected_kind=kind)
    ins = {i.name for i in sess.get_inputs()}
    outs = {o.name for o in sess.get_outputs()}
    missing_in = [n for n in INPUT_NAMES[kind] if n not in ins]
    missing_out = [n for n in OUTPUT_NAMES[kind] if n not in outs]
    if missing_in or missing_out:
        raise ModelError(
            path,
            f"graph lacks {kind} tensors {missing_in + missing_out} "
            f"(has inputs {sorted(ins)}, outputs {sorted(outs)})",
        )
    return LoadedModel(session=sess, info=info)

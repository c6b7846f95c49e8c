"""Pluggable backends for the learned stages of the pipeline (no torch).

A backend provides, at the *working* resolution:

- ``flow(img1, img2) -> (H, W, 2)`` float32 optical flow img1 → img2 (pixels);
- ``disparity(left, right) -> (H, W)`` float32 disparity of ``left`` (pixels, 0 = invalid);
- ``pose(img_t, img_t1) -> (4, 4)`` float64 ``T_t1_t`` (only when ``has_pose``; the
  −dnn variant);
- ``boundary(hist (N_BINS,)) -> g`` the RfM boundary value in [0, 1];
- ``size_divisor``: the working sides must be multiples of it;
- ``rfm_alpha``, ``rfm_q``, ``rfm_floor_px``: the RfM constants (from the
  rfm_boundary model's metadata when there is one);
- ``providers`` and ``models`` (metadata per kind) for the report.

Images are ``(H, W, 3)`` float32 RGB in [0, 1]. Three backends exist:
:class:`OnnxBackend` (the exported networks through onnxruntime),
``ClassicalBackend`` (OpenCV DIS + SGBM, in :mod:`effiscene.runtime.classical`)
and :class:`GroundTruthBackend` (returns given arrays; for tests).

This module also holds the array helpers every backend shares (the torch
backend of ``effiscene.export.torch_bench`` included): resizing, where an
image resized from (H, W) to (H', W') with ``cv2.resize`` has
``sx = W'/W, sy = H'/H`` and flow *values* scale by (sx, sy), disparity by sx
(docs/DESIGN.md §2); padding to the networks' size divisor
(:func:`pad_to_multiple`); and the NCHW layout of the network inputs
(:func:`to_nchw`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from effiscene.errors import ModelError
from effiscene.rfm.constants import ALPHA, FLOOR_PX, RESIDUAL_Q
from effiscene.runtime.models import (
    FLOW_NET_RE,
    HIST_BINS,
    REQUIRED_KINDS,
    LoadedModel,
    flow_nets,
    load_model,
    model_path,
)

__all__ = [
    "FIXED_G",
    "Backend",
    "OnnxBackend",
    "GroundTruthBackend",
    "resize_image",
    "resize_flow",
    "resize_disp",
    "resize_scalar",
    "zero_invalid_flow",
    "pad_to_multiple",
    "scale_flow",
    "to_nchw",
    "lcm",
]

#: The boundary g used when a backend has no learned boundary model. C_F is
#: ``r / (r + s)`` with s the image's median residual (at least 0.5 px), so
#: g = 0.5 calls a pixel moving when its residual exceeds that scale.
FIXED_G = 0.5


def lcm(values: Sequence[int]) -> int:
    """Least common multiple of positive integers (1 for an empty sequence)."""
    out = 1
    for v in values:
        v = int(v)
        if v < 1:
            raise ValueError(f"divisors must be positive integers, got {v}")
        out = out * v // math.gcd(out, v)
    return out


# ----------------------------------------------------------------------------- resizing


def _interp(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> int:
    import cv2

    shrink = dst_hw[0] < src_hw[0] and dst_hw[1] < src_hw[1]
    return cv2.INTER_AREA if shrink else cv2.INTER_LINEAR


def resize_image(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize ``(H, W, C)`` or ``(H, W)`` to ``hw = (H', W')`` with cv2 (area when shrinking).

    Returns float32 (values are not rescaled); a no-op copy when the size already matches.
    """
    import cv2

    img = np.asarray(img)
    if img.ndim not in (2, 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, C), got {img.shape}")
    h, w = int(hw[0]), int(hw[1])
    if img.shape[:2] == (h, w):
        return np.ascontiguousarray(img, dtype=np.float32)
    out = cv2.resize(img.astype(np.float32, copy=False), (w, h), interpolation=_interp(img.shape[:2], (h, w)))
    return out.reshape((h, w) + img.shape[2:]).astype(np.float32, copy=False)


def resize_flow(flow: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a flow field ``(H, W, 2)`` to ``hw`` and rescale its values by ``(W'/W, H'/H)``.

    Returns ``(H', W', 2)`` float32.
    """
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {flow.shape}")
    H, W = flow.shape[:2]
    h, w = int(hw[0]), int(hw[1])
    if (h, w) == (H, W):
        return np.ascontiguousarray(flow, dtype=np.float32)
    # Interpolation is linear, so the values are scaled on the smaller side of the resize
    # (when upsampling: before it, on 1/9 of the pixels at 128x416 → 375x1242). The
    # result equals scale-after up to cv2's float32 interpolation rounding (a few 1e-6 relative).
    scale = (w / W, h / H)
    if h * w > H * W:
        return resize_image(scale_flow(flow, *scale), (h, w))
    return scale_flow(resize_image(flow, (h, w)), *scale)


def scale_flow(flow: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``flow · (sx, sy)`` per channel as float32 ``(H, W, 2)``: the same bytes as numpy's
    ``flow * np.float32([sx, sy])``, through ``cv2.multiply``, which is about 30× faster on
    these shapes (numpy broadcasts a trailing axis of 2 one element at a time: 3.7 against
    0.1 ms at 375×1242, 1.1 against 0.04 ms at 192×624, measured 2026-12-24; the pipeline's
    resize stage went from 8.9 to 6.8 ms at 256×832 with it). The factors are rounded to
    float32 first, so the product is numpy's.
    """
    import cv2

    f = np.ascontiguousarray(flow, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {f.shape}")
    return cv2.multiply(f, (float(np.float32(sx)), float(np.float32(sy)), 0.0, 0.0))


def resize_disp(disp: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a disparity map ``(H, W)`` to ``hw`` and scale its values by ``W'/W``.

    Invalid pixels (``<= 0`` or non-finite) do not bleed into valid ones: the
    map is resized as a normalised convolution, ``resize(d·v) / resize(v)``,
    and output pixels with less than half valid support are 0 (invalid).
    Returns ``(H', W')`` float32.
    """
    disp = np.asarray(disp)
    if disp.ndim != 2:
        raise ValueError(f"disparity must have shape (H, W), got {disp.shape}")
    H, W = disp.shape
    h, w = int(hw[0]), int(hw[1])
    if (h, w) == (H, W):
        return np.ascontiguousarray(disp, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(disp) & (disp > 0)
    if valid.all():
        # the usual case for a network's disparity: resize(v) is 1 (to a float32 rounding),
        # so the normalised convolution is the plain resize, at half the cost
        out = resize_image(disp, (h, w))
        return np.multiply(out, np.float32(w / W), out=out)
    v = valid.astype(np.float32)
    d = np.where(valid, disp, 0).astype(np.float32)
    num = resize_image(d, (h, w))
    den = resize_image(v, (h, w))
    ok = den > 0.5
    out = np.zeros((h, w), dtype=np.float32)
    # = out[ok] = num[ok] / den[ok] * float32(w / W), without the gathers and scatters
    np.divide(num, den, out=out, where=ok)
    np.multiply(out, np.float32(w / W), out=out, where=ok)
    return out


def resize_scalar(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a scalar map ``(H, W)`` (e.g. the rigid map) bilinearly; values unchanged."""
    x = np.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"map must have shape (H, W), got {x.shape}")
    return resize_image(x, hw)


def zero_invalid_flow(flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Set ``flow[~valid] = 0`` in place and return ``flow`` (same bytes as that indexing).

    A float32 ``(H, W, 2)`` flow is masked as one 8-byte word a pixel (``np.putmask`` on a
    uint64 view), 3–4× faster than the boolean row assignment at 375×1242; other
    layouts fall back to the plain assignment.
    """
    valid = np.asarray(valid, dtype=bool)
    if (flow.dtype == np.float32 and flow.ndim == 3 and flow.shape[2] == 2 and flow.flags.c_contiguous
            and valid.shape == flow.shape[:2]):
        np.putmask(flow.view(np.uint64).reshape(valid.shape), ~valid, 0)
    else:
        flow[~valid] = 0.0
    return flow


def pad_to_multiple(img: np.ndarray, divisor: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Pad ``(H, W, C)`` at the bottom/right to sides that are multiples of ``divisor``.

    Edge replication, so the padded border looks like image content to a
    network; crop its output back with the returned ``(H, W)``, the size before
    padding. Returns ``img`` itself when no padding is needed.
    """
    divisor = max(1, int(divisor))
    H, W = img.shape[:2]
    ph = (-H) % divisor
    pw = (-W) % divisor
    if ph == 0 and pw == 0:
        return img, (H, W)
    return np.pad(img, ((0, ph), (0, pw), (0, 0)), mode="edge"), (H, W)


def to_nchw(img: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` image → contiguous float32 ``(1, 3, H, W)``, the networks' input layout."""
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None])


# ----------------------------------------------------------------------------- base class


class Backend:
    """Base class: defaults shared by every backend (see the module docstring for the API)."""

    name = "backend"
    size_divisor = 1
    has_pose = False
    #: What the pipeline does to this backend's flow by default (``Pipeline(flow_refine=None)``):
    #: a learned flow is refined by the variational energy, a classical or given one is not.
    flow_refine = "none"
    #: The same for the disparity (``Pipeline(depth_refine=None)``): a learned one's depth edges
    #: are sharpened by candidate selection (:mod:`effiscene.geometry.select`), SGBM's or a given
    #: one is left alone.
    depth_refine = "none"
    #: Whether the pipeline undoes an exposure change between the two frames before the flow's
    #: photometric stages (``Pipeline(exposure_match=None)``): on for a learned flow.
    exposure_match = False
    #: Whether the pipeline brings a very dark or bright pair's brightness into the range a
    #: learned flow was measured to hold in before the flow (``Pipeline.optical_flow``).
    brightness_guard = False
    #: Whether the pipeline may run :meth:`disparity` in a worker thread while :meth:`flow` and the
    #: flow's refinements run (it does with two threads or more, ``threads``): the two read
    #: different frames and share no state. Off for a backend whose stages are not thread-safe.
    depth_beside_flow = True
    #: Whether the pipeline fuses this backend's disparity with its pass at half the size where the
    #: scene is close (``Pipeline._disparities``): on for a learned disparity, whose reach is short.
    wide_disparity = False

    def __init__(self) -> None:
        self.providers: list[str] = []
        self.models: dict[str, dict[str, Any]] = {}
        self.rfm_alpha = ALPHA
        self.rfm_q = RESIDUAL_Q
        self.rfm_floor_px = FLOOR_PX
        #: (tau, delta) of the motion-evidence rule (effiscene.rfm.evidence), None = off
        self.rfm_evidence: tuple[float, float] | None = None
        self.fixed_g = FIXED_G
        self.rfm_model: LoadedModel | None = None
        self.threads = 0  # CPU threads the backend runs with (0: not applicable)

    def flow(self, img1: np.ndarray, img2: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def flow_fb(self, img1: np.ndarray, img2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward (img1 → img2) and backward (img2 → img1) flow, each ``(H, W, 2)``."""
        return self.flow(img1, img2), self.flow(img2, img1)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def pose(self, img_t: np.ndarray, img_t1: np.ndarray) -> np.ndarray:
        raise NotImplementedError(f"the {self.name} backend has no pose network (use variant='pnp')")

    def use_rfm_model(self, model: LoadedModel) -> None:
        """Take g and the RfM constants (α, q, floor, evidence rule) from a loaded ``rfm_boundary`` model."""
        info = model.info
        self.rfm_model = model
        self.rfm_alpha, self.rfm_q, self.rfm_floor_px = info.alpha, info.residual_q, info.floor_px
        self.rfm_evidence = info.evidence
        self.models["rfm_boundary"] = info.as_dict()

    def boundary(self, hist: np.ndarray) -> float:
        """The RfM boundary g for a ``(N_BINS,)`` histogram: the ``rfm_boundary`` model's output
        when the backend has one (:meth:`use_rfm_model`), else :meth:`default_boundary`."""
        if self.rfm_model is None:
            return self.default_boundary(hist)
        h = np.asarray(hist, dtype=np.float32).reshape(1, -1)
        if h.shape[1] != HIST_BINS:
            raise ValueError(f"hist must have {HIST_BINS} bins, got shape {np.asarray(hist).shape}")
        (g,) = self.rfm_model.run(h)
        return float(np.asarray(g).reshape(-1)[0])

    def default_boundary(self, hist: np.ndarray) -> float:
        """g without a learned boundary model: :data:`FIXED_G` (or the ``g`` a backend was given)."""
        return float(self.fixed_g)


# ----------------------------------------------------------------------------- ONNX


class OnnxBackend(Backend):
    """The exported networks run by onnxruntime.

    Args:
        flow, depth: loaded ``flow`` / ``depth`` models (:func:`~effiscene.runtime.models.load_model`).
        rfm_boundary: the loaded boundary model, or ``None`` for :data:`FIXED_G`.
        pose: the loaded PoseNet (−dnn variant) or ``None``.
    """

    name = "onnxruntime"
    #: the search down to the working size since 2026-12-25 (models/README.md, "The search down to
    #: the working size"): with the OpenCV objects kept per thread it costs 4–8 ms a frame more
    #: than the search to 1/2 ("dis", the default from the morning of that day)
    flow_refine = "dis-fine"
    #: the block matcher's candidates in the selection since 2026-12-25 (models/README.md,
    #: "Block-matcher candidates in the selection")
    depth_refine = "match+select"
    wide_disparity = True
    brightness_guard = True
    exposure_match = True

    def __init__(
        self,
        flow: LoadedModel,
        depth: LoadedModel,
        rfm_boundary: LoadedModel | None = None,
        pose: LoadedModel | None = None,
    ) -> None:
        super().__init__()
        self.flow_model = flow
        self.depth_model = depth
        self.pose_model = pose
        loaded = [m for m in (flow, depth, rfm_boundary, pose) if m is not None]
        self.size_divisor = lcm([m.info.size_divisor for m in loaded if m.info.kind != "rfm_boundary"])
        self.has_pose = pose is not None
        provs: list[str] = []
        for m in loaded:
            for p in m.providers:
                if p not in provs:
                    provs.append(p)
        self.providers = provs
        self.models = {m.info.kind: m.info.as_dict() for m in loaded}
        if rfm_boundary is not None:
            self.use_rfm_model(rfm_boundary)

    @classmethod
    def from_dir(
        cls,
        models_dir: str | os.PathLike[str],
        threads: int | None = None,
        need_pose: bool = False,
        int8: bool = False,
        providers: Sequence[str] | None = None,
        flow_net: str | None = None,
    ) -> "OnnxBackend":
        """Load ``flow``, ``depth``, ``rfm_boundary`` (and ``pose`` if ``need_pose``) from a folder.

        Every session runs on ``threads`` intra-op threads but DepthCNN's, on one fewer (it
        runs beside the flow stage). With ``int8`` the ``*.int8.onnx`` twin of each model is used
        where it exists.
        ``flow_net`` takes the folder's ``flow_NAME.onnx`` in place of ``flow.onnx``
        (:func:`~effiscene.runtime.models.flow_nets`).

        Raises:
            ModelError: the folder or a required model is missing or invalid, or the
                folder has no flow network ``flow_net``.
        """
        d = Path(models_dir)
        if not d.is_dir():
            raise ModelError(d, "no such models folder (pass --models DIR, set EFFISCENE_MODELS, or use --classical)")
        if flow_net is not None and (not FLOW_NET_RE.fullmatch(flow_net)
                                     or not model_path(d, "flow", flow_net=flow_net).is_file()):
            have = ", ".join(flow_nets(d)) or "none"
            raise ModelError(d, f"no flow network {flow_net!r} here (no flow_{flow_net}.onnx; "
                             f"the folder's other flow networks: {have})")

        def _load(kind: str) -> LoadedModel:
            p = model_path(d, kind, int8=True, flow_net=flow_net) if int8 else None
            if p is None or not p.is_file():
                p = model_path(d, kind, flow_net=flow_net)
            return load_model(p, kind, threads=depth_threads if kind == "depth" else threads, providers=providers)

        from effiscene.runtime.session import resolve_threads

        threads = resolve_threads(threads)
        # DepthCNN runs beside the flow stage (Backend.depth_beside_flow), whose OpenCV refinements
        # take the other threads: on all of them the two oversubscribe the cores (the stages alone
        # measured no faster beside than in turn; models/README.md, "Depth beside flow")
        depth_threads = threads - 1 if threads >= 2 else threads
        loaded = {k: _load(k) for k in REQUIRED_KINDS}
        pose = _load("pose") if need_pose else None
        backend = cls(loaded["flow"], loaded["depth"], loaded["rfm_boundary"], pose)
        backend.threads = threads
        return backend

    def _run_pair(self, model: LoadedModel, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        div = model.info.size_divisor
        pa, hw = pad_to_multiple(np.asarray(a, dtype=np.float32), div)
        pb, _ = pad_to_multiple(np.asarray(b, dtype=np.float32), div)
        (out,) = model.run(to_nchw(pa), to_nchw(pb))
        return np.asarray(out), hw

    def flow(self, img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
        out, (h, w) = self._run_pair(self.flow_model, img1, img2)
        if out.ndim != 4 or out.shape[:2] != (1, 2):
            raise ModelError(self.flow_model.info.path, f"flow output has shape {out.shape}, expected (1, 2, H, W)")
        return np.ascontiguousarray(out[0, :, :h, :w].transpose(1, 2, 0), dtype=np.float32)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        out, (h, w) = self._run_pair(self.depth_model, left, right)
        if out.ndim != 4 or out.shape[:2] != (1, 1):
            raise ModelError(self.depth_model.info.path, f"disp output has shape {out.shape}, expected (1, 1, H, W)")
        return np.ascontiguousarray(out[0, 0, :h, :w], dtype=np.float32)

    def pose(self, img_t: np.ndarray, img_t1: np.ndarray) -> np.ndarray:
        if self.pose_model is None:
            return super().pose(img_t, img_t1)
        out, _ = self._run_pair(self.pose_model, img_t, img_t1)
        if out.shape != (1, 4, 4):
            raise ModelError(self.pose_model.info.path, f"T_t1_t output has shape {out.shape}, expected (1, 4, 4)")
        return np.asarray(out[0], dtype=np.float64)


# ----------------------------------------------------------------------------- ground truth


class GroundTruthBackend(Backend):
    """Returns given arrays (defined at the *input* resolution), resized to the working size.

    For tests: feeding ground truth through the pipeline must reproduce it.

    Args:
        flow: ``(H, W, 2)`` forward flow t → t+1 at the input resolution.
        disp: ``(H, W)`` disparity of left t at the input resolution (pixels, 0 invalid).
        T_t1_t: optional ``(4, 4)`` pose returned by :meth:`pose` (enables the −dnn variant).
        g: the boundary value (default :data:`FIXED_G`).
        flow_bw: optional ``(H, W, 2)`` backward flow t+1 → t (for the forward-backward mask).
    """

    name = "ground-truth"

    def __init__(
        self,
        flow: np.ndarray,
        disp: np.ndarray,
        T_t1_t: np.ndarray | None = None,
        g: float | None = None,
        flow_bw: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        flow = np.asarray(flow, dtype=np.float32)
        disp = np.asarray(disp, dtype=np.float32)
        if flow.ndim != 3 or flow.shape[2] != 2:
            raise ValueError(f"flow must have shape (H, W, 2), got {flow.shape}")
        if disp.shape != flow.shape[:2]:
            raise ValueError(f"disp must have shape {flow.shape[:2]}, got {disp.shape}")
        self._flow = flow
        self._disp = disp
        self._flow_bw = None if flow_bw is None else np.asarray(flow_bw, dtype=np.float32)
        if self._flow_bw is not None and self._flow_bw.shape != flow.shape:
            raise ValueError(f"flow_bw must have shape {flow.shape}, got {self._flow_bw.shape}")
        self._T = None if T_t1_t is None else np.asarray(T_t1_t, dtype=np.float64)
        if self._T is not None and self._T.shape != (4, 4):
            raise ValueError(f"T_t1_t must have shape (4, 4), got {self._T.shape}")
        self.has_pose = self._T is not None
        if g is not None:
            self.fixed_g = float(g)

    def flow(self, img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
        return resize_flow(self._flow, np.asarray(img1).shape[:2])

    def flow_fb(self, img1: np.ndarray, img2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._flow_bw is None:
            raise ValueError("GroundTruthBackend needs flow_bw for the forward-backward mask")
        hw = np.asarray(img1).shape[:2]
        return resize_flow(self._flow, hw), resize_flow(self._flow_bw, hw)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return resize_disp(self._disp, np.asarray(left).shape[:2])

    def pose(self, img_t: np.ndarray, img_t1: np.ndarray) -> np.ndarray:
        if self._T is None:
            return super().pose(img_t, img_t1)
        return self._T.copy()

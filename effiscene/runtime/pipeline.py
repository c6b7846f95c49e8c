"""The per-frame-pair pipeline: networks → depth → PnP → rigid flow → RfM → fusion (no torch).

``Pipeline.from_dir("models/")(left_t, left_t1, right_t, K, baseline)`` returns a
:class:`~effiscene.runtime.result.SceneResult` at the input resolution.

Steps (docs/DESIGN.md §1), with the stage names of ``timings_ms``:

1. validate (same size for the three images, K ``(3, 3)``, baseline > 0);
2. ``resize``: choose the working size keeping the aspect ratio
   (``effiscene.data.transforms.fit_size`` towards the working size: by default the
   flow model's declared ``working_size`` (192×624 for the bundled FastFlowCNN), else its
   ``train_size`` (128×416 for the RAFT-small of ``flow_net="raft"``),
   else 256×832; sides multiples of
   the lcm of the models' ``size_divisor``), resize the images with cv2 and K
   with ``resize_intrinsics`` (cv2's half-pixel alignment);
3. ``flow``: F^o = FlowCNN(I_t, I_t+1), refined where the backend declares it (``flow_refine``;
   :meth:`Pipeline.optical_flow`): by DIS's patch search started from it where frame t has
   texture and the variational energy elsewhere (:mod:`effiscene.geometry.inverse_search`, the
   networks' default), or by the variational energy alone (:mod:`effiscene.geometry.variational`);
   the OpenCV peer's DIS flow is not refined. With two threads or more the depth stage (4) runs
   beside this one in a worker thread;
4. ``depth``: disparity = DepthCNN(I_t, I^R_t) (refined by the variational energy with the
   opt-in ``depth_refine="variational"``; PnP reads the network's own); depth = fx_work·B / disp. DepthCNN
   may run at its own working size (``depth_working_size``; by default, from
   ``from_dir``, the size it was trained at): the pair is resized to it from the input
   and the disparity brought to the working size with ``resize_disp`` (the resizes
   count as ``resize``). On the synthetic validation scenes the shipped DepthCNN
   (trained at 128×416) scores AbsRel 0.040 there and 0.064 at 256×832 (on real layered
   stereo pairs the larger size did better; docs/HISTORY.md);
5. ``pose``: PnP-RANSAC + LM on (depth, F^o) (``pnp_from_flow``), or PoseNet for
   variant ``"dnn"``, which runs on the pair resized to its own working size
   (``pose_working_size``; by default, from ``from_dir``, the size it was trained at;
   :meth:`Pipeline.pose_size_for`): it reads
   the motion in pixels, so at twice its training size it sees motions twice as large
   as any it learnt (on the synthetic validation scenes at a 256×832 working size:
   0.70° / 48 % at the working size against the figures of models/README.md at its
   own). The PnP points are restricted by ``pnp_mask``:

   - ``"photometric"`` (default): pixels whose flow target in I_t+1 matches
     I_t photometrically (mean |ΔRGB| < ``photo_thresh``), evaluated only on
     the PnP grid (``pnp_grid_step``: step 11 at 256×832, about 1,824 points);
   - ``"fb"``: the forward-backward check of docs/DESIGN.md §3; it needs the
     backward flow, a second pass of the most costly stage, so it is opt-in;
   - ``"none"``: every pixel with valid depth (RANSAC alone rejects outliers).

   With ``pnp_refine="stereo"`` (default) the flow and the disparity at those grid pixels
   are first refined by Lucas–Kanade started from F^o and from the network's disparity
   (:func:`effiscene.geometry.lk.refine_pnp_inputs`), and the tracks that fail, move more
   than 2 px, or (stereo) leave their row by more than 0.5 px are dropped; F^o and the dense
   disparity themselves are left as they are. A learned flow or disparity is right to about
   a pixel, PnP wants a tenth: on the synthetic tuning split the flow's refinement took the
   FastFlowCNN pipeline's pose error from 0.055° / 1.90 % to 0.011° / 0.49 %, and the
   disparity's then from 0.0115° / 0.53 % to 0.0078° / 0.35 % (layered tuning scenes:
   0.0325° / 3.72 % to 0.0130° / 2.28 %; docs/HISTORY.md). ``"lk"`` refines the flow
   alone, ``"none"`` reads both as they are;
6. ``rigid``: F^r from depth, pose and K (eq. 2);
7. ``evidence``: where the backend declares a motion-evidence rule (the boundary
   model's ``evidence_tau`` / ``evidence_delta``; always for the OpenCV peer),
   ``motion_evidence(I_t, I_t+1, F^o, F^r)`` (:mod:`effiscene.rfm.evidence`: F^o
   explains the pixel photometrically and better than F^r);
8. ``rfm``: RfM and fusion in one ``rfm_fuse`` call (:mod:`effiscene.rfm.numpy_ops`)
   with the boundary model's α, q and floor: C_F = r / (r + s) over the evidence
   pixels, h = soft_histogram(C_F), g = boundary(h), M_R = rigid_map(C_F, g, α),
   F = M_R·F^r + (1 − M_R)·F^o. Valid pixels without evidence are static (M_R = 1,
   F = F^r); where F^r is undefined (no depth, or the point would be behind camera
   t+1) F = F^o and M_R is reported as 1 (no evidence of motion);
9. ``resize`` back to the input size: flow values × (1/sx, 1/sy), disparity × 1/sx,
   depth recomputed as fx_in·B / disp_in (so depth and disparity agree exactly),
   M_R bilinearly; S = 1 − M_R. The independent resizes of steps 2 and 9 run
   on the pipeline's threads (``_resize_runner``; the same bytes as in turn).
"""

from __future__ import annotations

import math

import os
import time
from typing import Any

import numpy as np

from effiscene.errors import InputError
from effiscene.geometry.inverse_search import DIS_SEARCHES
from effiscene.geometry.lk import PNP_REFINES as _LK_PNP_REFINES
from effiscene.runtime.backends import (
    Backend,
    OnnxBackend,
    resize_disp,
    resize_flow,
    resize_image,
    resize_scalar,
    zero_invalid_flow,
)
from effiscene.runtime.result import TIMING_KEYS, SceneResult

__all__ = ["Pipeline", "DEFAULT_WORKING_SIZE", "VARIANTS", "PNP_MASKS", "PNP_REFINES", "FLOW_REFINES", "DEPTH_REFINES",
           "as_rgb_float"]

#: The working resolution (H, W) the networks were trained at (docs/DESIGN.md §2).
DEFAULT_WORKING_SIZE = (256, 832)
VARIANTS = ("pnp", "dnn")
PNP_MASKS = ("photometric", "fb", "none")
#: How the PnP correspondences are taken from F^o and the depth: its single definition.
PNP_REFINES = _LK_PNP_REFINES
#: What is done to the FlowCNN's output before it is F^o: nothing, the dense variational
#: refinement of :mod:`effiscene.geometry.variational`, or DIS's patch inverse search started
#: from it where the frame has texture (:mod:`effiscene.geometry.inverse_search`), down to half
#: the working size (``"dis"``) or to the working size itself (``"dis-fine"``, the networks'
#: default: more precise, and 4–8 ms more a frame on two cores): the names of ``DIS_SEARCHES``.
FLOW_REFINES = ("none", "variational", *DIS_SEARCHES)
#: The joint mean brightness (RGB in [0, 1]) a pair is brought into, by one offset added to both
#: frames, before a learned FlowCNN sees it (``Backend.brightness_guard``); pairs already inside are
#: untouched. On identical uniform frames the FastFlowCNN invents under 1 px from 0.25 to 0.75 grey
#: and up to 10 px at white (``benchmarks/probe_uniform.py``); every street and real-photograph
#: tuning image lies inside (one layered tuning scene, at 0.246, does not).
FLOW_BRIGHTNESS_RANGE = (0.25, 0.75)
#: What is done to DepthCNN's disparity before the depth, F^r and RfM read it: nothing, the
#: candidate selection of :mod:`effiscene.geometry.select` (sharper edges; the networks' default),
#: the same selection with OpenCV's block matcher offering one more candidate in its first pass
#: at DepthCNN's size (``"match+select"``, :mod:`effiscene.geometry.block_match`), the variational
#: energy (:func:`effiscene.geometry.variational.refine_disp_variational`; about 10 ms a frame),
#: or the selection and then the energy. ``"match+select+full"`` is ``"match+select"`` and the
#: selection once more at the input's own size where that is wider than the working size, with the
#: block matcher's disparity at that size among its candidates (the disparity and depth outputs
#: read it; F^r and RfM read the working size's); ``"match+select+tiles"`` the same at the input's
#: size, but only in the tiles where the resized disparity matches badly
#: (:func:`effiscene.geometry.tile_select.select_in_tiles`: there two passes, elsewhere the resize
#: as it is). PnP reads the network's own.
DEPTH_REFINES = ("none", "select", "match+select", "match+select+tiles", "match+select+full", "variational",
                 "select+variational")


def as_rgb_float(img: np.ndarray, name: str) -> np.ndarray:
    """Check an ``(H, W, 3)`` RGB image and return it as float32 in [0, 1] (uint8 is divided by 255)."""
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name} must be an (H, W, 3) RGB image, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(np.float32) / np.float32(255.0)
    if a.dtype == np.uint16:
        return a.astype(np.float32) / np.float32(65535.0)
    return np.ascontiguousarray(a, dtype=np.float32)


def _fit_size(h: int, w: int, target_hw: tuple[int, int], divisor: int) -> tuple[int, int]:
    from effiscene.data.transforms import fit_size

    out = fit_size(h, w, target_hw=tuple(target_hw), divisor=divisor)
    return int(out[0]), int(out[1])


def _own_size(name: str, size: tuple[int, int] | None) -> tuple[int, int] | None:
    """A network's own working size, checked: ``(H, W)`` with positive sides, or None."""
    if size is None:
        return None
    hw = tuple(int(v) for v in size)
    if len(hw) != 2 or min(hw) < 1:
        raise ValueError(f"{name} must be (H, W) with positive sides, got {size!r}")
    return hw


#: PnP correspondences per frame: enough for the same pose error as twice as many
#: with a network's flow at 256×832, at a fraction of the pose stage's time, and
#: still exact on exact flow (tests/test_runtime.py ground-truth path).
PNP_MAX_POINTS = 2000


def pnp_grid_step(hw: tuple[int, int], step: int = 4, max_points: int = 4000) -> int:
    """The PnP grid step for an image of ``hw``: at least ``step``, coarse enough
    that the grid alone holds at most ``max_points`` pixels (so
    ``pnp_from_flow`` never has to enlarge it, and a mask evaluated on this
    grid is the one it reads)."""
    h, w = hw
    return max(int(step), int(math.ceil(math.sqrt(h * w / max(1, int(max_points))))))


def _photometric_mask(
    img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray, thresh: float, step: int = 1
) -> np.ndarray:
    """``(H, W)`` bool: I_t+1 sampled at x + F (``remap_backward``, bilinear) is within
    ``thresh`` (mean absolute RGB difference) of I_t, and x + F is inside the image.

    Evaluated only on the grid ``[step//2::step, step//2::step]`` that
    ``pnp_from_flow(step=step)`` reads (False elsewhere), 1/step² of the full cost.
    """
    from effiscene.geometry.flow import remap_backward

    H, W = flow.shape[:2]
    o = step // 2
    warped, inside = remap_backward(img_t1, flow, step=step)
    err = np.mean(np.abs(warped - img_t[o::step, o::step]), axis=2)
    out = np.zeros((H, W), dtype=bool)
    out[o::step, o::step] = inside & (err < thresh)
    return out


#: Thread pools of the resize stage, by (process, size): cv2.resize releases the GIL and
#: runs one image on one core at these sizes, so the stage's independent resizes are
#: spread over the threads the pipeline was given (byte-identical to running them in turn).
_EXECUTORS: dict[tuple[int, str, int], Any] = {}


def _executor(name: str, workers: int):
    """The process's thread pool ``effiscene-NAME`` of ``workers`` threads (made on first use)."""
    key = (os.getpid(), name, int(workers))
    pool = _EXECUTORS.get(key)
    if pool is None:
        from concurrent.futures import ThreadPoolExecutor

        pool = _EXECUTORS[key] = ThreadPoolExecutor(max_workers=int(workers), thread_name_prefix=f"effiscene-{name}")
    return pool


def _depth_worker(threads: int):
    """The one-thread executor the depth stage runs in beside the flow stage, or None with fewer
    than two threads: one thread means one core, and the stages run in turn."""
    return _executor("depth", 1) if int(threads or 0) >= 2 else None


def _thread_pool(threads: int):
    """The executor of ``threads`` threads for the pipeline's side work (resizes, a refinement
    beside another), or None for ``threads`` ≤ 1."""
    n = max(1, int(threads or 0))
    return None if n == 1 else _executor("resize", n)


def _resize_runner(threads: int):
    """``run(*fns) -> [fn() for fn in fns]``, the calls spread over ``threads`` threads (in turn for ≤ 1)."""
    pool = _thread_pool(threads)
    if pool is None:
        return lambda *fns: [fn() for fn in fns]

    def run(*fns):
        return [f.result() for f in [pool.submit(fn) for fn in fns]]

    return run


class Pipeline:
    """Flow, depth, pose and motion segmentation of one stereo frame pair.

    Args:
        backend: provides the learned stages (:class:`~effiscene.runtime.backends.OnnxBackend`,
            ``ClassicalBackend``, ``GroundTruthBackend``).
        variant: ``"pnp"`` (pose by PnP from flow and depth) or ``"dnn"`` (the backend's PoseNet).
        working_size: ``(H, W)`` the working size aims at (aspect ratio kept); default 256×832.
        pnp_mask: which pixels feed PnP: ``"photometric"``, ``"fb"`` or ``"none"`` (module docstring).
        pnp_refine: ``"stereo"`` (Lucas–Kanade refinement of F^o and the disparity at the PnP
            points), ``"lk"`` (of F^o alone) or ``"none"``.
        flow_refine: one of :data:`FLOW_REFINES`: the FlowCNN's flow refined densely by
            :func:`effiscene.geometry.variational.refine_flow_variational` (``"variational"``)
            or :func:`effiscene.geometry.inverse_search.refine_flow_dis` (``"dis"``, or ``"dis-fine"``
            for its search down to the working size) before it is F^o
            (and the backward flow of ``pnp_mask="fb"`` likewise); None (default): as the
            backend declares (``Backend.flow_refine``: ``"dis-fine"`` for the networks,
            ``"none"`` for the OpenCV peer and a given flow).
        depth_refine: one of :data:`DEPTH_REFINES`: DepthCNN's disparity at its working size
            sharpened at depth edges (``"select"``, :func:`effiscene.geometry.select.select_disparity`;
            ``"match+select"`` with :func:`effiscene.geometry.block_match.block_match`'s disparity
            among the first pass's candidates at DepthCNN's size; ``"match+select+full"`` and once more
            at the input's size, the block matcher's disparity there among the candidates, for the
            disparity and depth outputs only; ``"match+select+tiles"`` that only in the tiles whose
            resized disparity matches badly, :func:`effiscene.geometry.tile_select.select_in_tiles`),
            refined by the variational energy (``"variational"``,
            :func:`effiscene.geometry.variational.refine_disp_variational`), both in that order, or
            left alone, for the depth, F^r and RfM; PnP reads the network's own. None (default): as
            the backend declares (``Backend.depth_refine``: ``"match+select"`` for the networks, ``"none"``
            for SGBM and a given disparity); models/README.md has the tuning figures of each.
        brightness_guard: shift a very dark or bright pair into :data:`FLOW_BRIGHTNESS_RANGE` before
            the flow network (:meth:`optical_flow`); None (default): as the backend declares
            (``Backend.brightness_guard``: on for the networks, off for the OpenCV peer and a given flow).
        exposure_match: measure frame t+1's exposure against frame t's through the flow
            (:func:`effiscene.geometry.lk.exposure_gain`) and, beyond
            :data:`~effiscene.geometry.lk.EXPOSURE_TOL`, divide frame t+1 by it and run the flow
            again, so that every later stage reads frames of one exposure; None (default): as the
            backend declares (``Backend.exposure_match``: on for the networks, off for the OpenCV
            peer, whose DIS is robust to it, and a given flow). The ratio applied is the result's
            ``exposure_gain`` (1.0 when none was).
        wide_depth: in a close scene (:func:`effiscene.geometry.select.needs_wide_pass`), run the depth
            backend again at half its size and fuse the two disparities by their matching cost
            (:func:`~effiscene.geometry.select.fuse_disparities`); PnP and the depth read the fusion.
            None (default): as the backend declares (``Backend.wide_disparity``: on for the
            networks, off for SGBM and a given disparity).
        photo_thresh: mean absolute RGB difference accepted by the photometric mask.
        pnp_kwargs: extra keyword arguments of ``effiscene.geometry.pnp.pnp_from_flow``
            (``step``, ``reproj_px``, ``iterations``, ``min_inliers``, ``max_depth``, ``seed``).
        evidence: the RfM motion-evidence rule (:mod:`effiscene.rfm.evidence`): None = as
            the backend declares (the boundary model's ``evidence_tau``; on for the OpenCV
            peer), False = off (the paper's layer, for ablations), True = on (the
            backend's tau / delta, else the defaults).
        depth_working_size: ``(H, W)`` DepthCNN's working size aims at (aspect kept, as
            ``working_size``), or None: the flow's working size.
        pose_working_size: the same for PoseNet (variant ``"dnn"``).
    """

    def __init__(
        self,
        backend: Backend,
        variant: str = "pnp",
        working_size: tuple[int, int] | None = None,
        pnp_mask: str = "photometric",
        photo_thresh: float = 0.1,
        pnp_kwargs: dict[str, Any] | None = None,
        evidence: bool | None = None,
        depth_working_size: tuple[int, int] | None = None,
        pose_working_size: tuple[int, int] | None = None,
        pnp_refine: str = "stereo",
        flow_refine: str | None = None,
        depth_refine: str | None = None,
        brightness_guard: bool | None = None,
        exposure_match: bool | None = None,
        wide_depth: bool | None = None,
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        if variant == "dnn" and not getattr(backend, "has_pose", False):
            raise ValueError(f"variant 'dnn' needs a pose network, and the {backend.name} backend has none")
        if pnp_mask not in PNP_MASKS:
            raise ValueError(f"pnp_mask must be one of {PNP_MASKS}, got {pnp_mask!r}")
        if pnp_refine not in PNP_REFINES:
            raise ValueError(f"pnp_refine must be one of {PNP_REFINES}, got {pnp_refine!r}")
        if flow_refine is None:
            flow_refine = getattr(backend, "flow_refine", "none")
        if flow_refine not in FLOW_REFINES:
            raise ValueError(f"flow_refine must be one of {FLOW_REFINES}, got {flow_refine!r}")
        if depth_refine is None:
            depth_refine = getattr(backend, "depth_refine", "none")
        if depth_refine not in DEPTH_REFINES:
            raise ValueError(f"depth_refine must be one of {DEPTH_REFINES}, got {depth_refine!r}")
        ws = DEFAULT_WORKING_SIZE if working_size is None else tuple(int(v) for v in working_size)
        if len(ws) != 2 or min(ws) < 1:
            raise ValueError(f"working_size must be (H, W) with positive sides, got {working_size!r}")
        self.backend = backend
        self.variant = variant
        self.working_size = ws
        self.pnp_mask = pnp_mask
        self.pnp_refine = pnp_refine
        self.flow_refine = flow_refine
        self.depth_refine = depth_refine
        self.brightness_guard = bool(getattr(backend, "brightness_guard", False) if brightness_guard is None
                                     else brightness_guard)
        self.exposure_match = bool(getattr(backend, "exposure_match", False) if exposure_match is None
                                   else exposure_match)
        self.wide_depth = bool(getattr(backend, "wide_disparity", False) if wide_depth is None else wide_depth)
        self.photo_thresh = float(photo_thresh)
        self.pnp_kwargs = dict(pnp_kwargs or {})
        self.evidence = evidence
        self.depth_working_size = _own_size("depth_working_size", depth_working_size)
        self.pose_working_size = _own_size("pose_working_size", pose_working_size)

    @property
    def evidence_rule(self) -> tuple[float, float] | None:
        """``(tau, delta)`` of the motion-evidence rule this pipeline applies, or None."""
        declared = getattr(self.backend, "rfm_evidence", None)
        if self.evidence is None:
            return declared
        if not self.evidence:
            return None
        from effiscene.rfm.constants import EVIDENCE_DELTA, EVIDENCE_TAU

        return declared or (EVIDENCE_TAU, EVIDENCE_DELTA)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_dir(
        cls,
        models_dir: str | os.PathLike[str],
        threads: int | None = None,
        variant: str = "pnp",
        working_size: tuple[int, int] | None = None,
        int8: bool = False,
        providers: list[str] | None = None,
        depth_working_size: tuple[int, int] | str | None = "model",
        flow_net: str | None = None,
        **kwargs: Any,
    ) -> "Pipeline":
        """Load the ONNX models of a folder (see :mod:`effiscene.runtime.models`).

        Args:
            models_dir: folder with ``flow.onnx``, ``depth.onnx``, ``rfm_boundary.onnx``
                (and ``pose.onnx`` for ``variant="dnn"``).
            threads: onnxruntime intra-op threads (``None``: ``$EFFISCENE_THREADS`` or 2).
            variant: ``"pnp"`` or ``"dnn"``.
            working_size: target working size (H, W). Default: the size the
                flow model declares it runs best at (``effiscene.working_size``,
                chosen by measurement at export), else the size it was trained at
                (``effiscene.train_size``), else 256×832.
            int8: use the ``*.int8.onnx`` twins where they exist.
            providers: onnxruntime providers (default CPU).
            depth_working_size: ``"model"`` (default): the size the depth model declares
                it was trained at (none declared: the flow's working size); ``"same"`` or
                None: the flow's working size; or an ``(H, W)``.
            flow_net: the folder's ``flow_NAME.onnx`` to use in place of ``flow.onnx``
                (None: ``flow.onnx``).
            **kwargs: passed to :class:`Pipeline` (``pnp_mask``, ``pnp_kwargs``, …).

        Raises:
            ModelError: a model is missing, not ONNX, of the wrong kind or format version.
        """
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        backend = OnnxBackend.from_dir(
            models_dir, threads=threads, need_pose=variant == "dnn", int8=int8, providers=providers,
            flow_net=flow_net,
        )
        if working_size is None:
            working_size = backend.flow_model.info.working_size
        if isinstance(depth_working_size, str):
            if depth_working_size not in ("model", "same"):
                raise ValueError(f"depth_working_size must be 'model', 'same' or (H, W), got {depth_working_size!r}")
            depth_working_size = backend.depth_model.info.train_size if depth_working_size == "model" else None
        if backend.pose_model is not None:  # PoseNet reads motion in pixels: run it at its training size
            kwargs.setdefault("pose_working_size", backend.pose_model.info.train_size)
        return cls(backend, variant=variant, working_size=working_size, depth_working_size=depth_working_size, **kwargs)

    # ------------------------------------------------------------------ properties

    @property
    def providers(self) -> list[str]:
        """Execution providers actually obtained (empty for non-ONNX backends)."""
        return list(self.backend.providers)

    @property
    def models(self) -> dict[str, dict[str, Any]]:
        """Metadata of each loaded model, by kind."""
        return dict(self.backend.models)

    def optical_flow(self, img_t: np.ndarray, img_t1: np.ndarray) -> np.ndarray:
        """F^o of two frames already at the working size: the backend's flow, refined as
        ``flow_refine`` says; ``(H, W, 2)`` float32. The pipeline's flow stage, callable alone
        (the real-photograph checks score it)."""
        return self._flows(img_t, img_t1)[0]

    def optical_flow_fb(self, img_t: np.ndarray, img_t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The forward and backward flows of :meth:`optical_flow` (for ``pnp_mask="fb"``)."""
        fw, _, bw, _ = self._flows(img_t, img_t1, backward=True)
        return fw, bw

    def _flows(self, img_t: np.ndarray, img_t1: np.ndarray, backward: bool = False) -> tuple:
        """``(F^o, PnP's flow)`` of two working-size frames, and with ``backward`` the same two of
        the backward flow after them. PnP's flow is F^o except with ``flow_refine="dis"`` or
        ``"dis-fine"``: there it is the variational refinement the search is blended with (PnP, its
        mask and the exposure match read it; started from the search's flow the pose was worse on
        both tuning splits, models/README.md)."""
        a, b = self._guard_brightness(img_t, img_t1)
        if backward:
            fw, bw = self.backend.flow_fb(a, b)
            return (*self._refine_flow(img_t, img_t1, np.asarray(fw, dtype=np.float32)),
                    *self._refine_flow(img_t1, img_t, np.asarray(bw, dtype=np.float32)))
        return self._refine_flow(img_t, img_t1, np.asarray(self.backend.flow(a, b), dtype=np.float32))

    def stereo_disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """The left view's disparity of an input-size rectified pair, as the pipeline's depth stage
        makes it (at DepthCNN's size, refined, brought to the working size and refined there),
        resized back to the input size; ``(H, W)`` float32. The real stereo checks score it."""
        H, W = np.asarray(left).shape[:2]
        hw = self.working_size_for(H, W)
        work_l, work_r = resize_image(left, hw), resize_image(right, hw)
        return self._disp_at_input(left, right, self._depth_stage(left, right, work_l, work_r,
                                                                   self.depth_size_for(H, W))[1])

    def _selects_at_input(self, input_w: int, working_w: int) -> bool:
        """Whether :meth:`_disp_at_input` selects at the input's size: ``+full`` or ``+tiles`` and a
        wider input."""
        steps = self.depth_refine.split("+")
        return ("full" in steps or "tiles" in steps) and input_w > working_w

    def _disp_at_input(self, left: np.ndarray, right: np.ndarray, disp_w: np.ndarray) -> np.ndarray:
        """The working size's disparity ``disp_w`` brought to the input size of ``left, right``; with
        ``depth_refine="match+select+full"`` and an input wider than the working size, selected once
        more there (:data:`~effiscene.geometry.select.SELECT_FULL_PASSES` passes, the step scaled by
        the widths' ratio, a candidate taken only where it matches better by
        :data:`~effiscene.geometry.select.SELECT_FULL_MARGIN`): the resize blends every depth edge
        over that many more pixels, which the input's own pixels can place. The block matcher's
        disparity at the input's size is offered too (its range bounded by the resized disparity,
        :func:`~effiscene.geometry.block_match.prior_num_disparities`): it resolves structure thinner
        than a cell of DepthCNN's output, which no neighbour's value can give; then
        :data:`~effiscene.geometry.select.SELECT_FULL_TILE_PASSES` more passes in the tiles that still
        mismatch (:func:`~effiscene.geometry.tile_select.select_then_tiles`). With
        ``"match+select+tiles"`` both run only in the tiles where the resized disparity matches badly
        (:func:`~effiscene.geometry.tile_select.select_in_tiles`)."""
        H, W = np.asarray(left).shape[:2]
        d = resize_disp(disp_w, (H, W))
        if not self._selects_at_input(W, disp_w.shape[1]):
            return d
        from effiscene.geometry import select as sel
        from effiscene.geometry.block_match import block_match, prior_num_disparities
        from effiscene.geometry.tile_select import select_in_tiles, select_then_tiles

        step = max(1, round(sel.SELECT_STEP * W / disp_w.shape[1]))
        if "tiles" in self.depth_refine.split("+"):
            return select_in_tiles(left, right, d, step=step)
        offered = block_match(left, right, prior_num_disparities(d))
        return select_then_tiles(left, right, d, step=step, whole_passes=sel.SELECT_FULL_PASSES,
                                 whole_margin=sel.SELECT_FULL_MARGIN, offered=offered, passes=sel.SELECT_FULL_TILE_PASSES,
                                 cost=sel.SELECT_FULL_TILE_COST, share=sel.SELECT_FULL_TILE_SHARE)

    def _depth_stage(self, left: np.ndarray, right: np.ndarray, work_l: np.ndarray, work_r: np.ndarray,
                     depth_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, float, float, bool]:
        """``(PnP's disparity, the dense one, resize ms, depth ms, whether the wide pass ran)`` of the
        pair ``left, right`` (input size) whose working-size copies are ``work_l, work_r``, DepthCNN
        run at ``depth_hw``; both disparities at the working size. Where DepthCNN's size is smaller and ``depth_refine``
        selects, the selection runs again at the working size, its step scaled with the size
        (:func:`effiscene.geometry.select.select_disparity`: the blend the resize adds at each depth
        edge is that much wider; models/README.md, "Selection at the working size")."""
        t_a = time.perf_counter()
        wh, ww = work_l.shape[:2]
        dh, dw = depth_hw
        if (dh, dw) == (wh, ww):
            disp_net, disp_w, wide = self._disparities(work_l, work_r)
            return disp_net, disp_w, 0.0, (time.perf_counter() - t_a) * 1000.0, wide
        ld, rd = (resize_image(img, (dh, dw)) for img in (left, right))
        t_b = time.perf_counter()
        disp_net, disp_d, wide = self._disparities(ld, rd)
        t_c = time.perf_counter()
        disp_w = resize_disp(disp_d, (wh, ww))
        disp_net = disp_w if disp_net is disp_d else resize_disp(disp_net, (wh, ww))
        t_d = time.perf_counter()
        if "select" in self.depth_refine.split("+") and ww > dw:
            from effiscene.geometry.select import SELECT_STEP, SELECT_WORKING_PASSES, select_disparity

            disp_w = select_disparity(work_l, work_r, disp_w, step=max(1, round(SELECT_STEP * ww / dw)),
                                      passes=SELECT_WORKING_PASSES)
        depth_ms = (t_c - t_b + time.perf_counter() - t_d) * 1000.0
        return disp_net, disp_w, ((t_b - t_a) + (t_d - t_c)) * 1000.0, depth_ms, wide

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """The left view's disparity of a pair already at DepthCNN's working size: the backend's
        (with the wide-range pass where it applies), refined as ``depth_refine`` says; ``(H, W)``
        float32. The depth stage up to DepthCNN's size; :meth:`stereo_disparity` is the whole of it."""
        return self._disparities(left, right)[1]

    def _disparities(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(the backend's disparity, the dense one, whether the wide-range pass ran)``: the first two
        the same array unless ``depth_refine`` is on.
        With ``wide_depth`` (by default as ``Backend.wide_disparity`` says) and a close scene
        (:func:`effiscene.geometry.select.needs_wide_pass`), the backend's disparity is first fused
        with its pass at half the size (:func:`~effiscene.geometry.select.fuse_disparities`): its
        nearest layers lie beyond what it reaches at full size (models/README.md, "A wide-range
        pass").
        PnP reads the first (its own Lucas–Kanade pass refines it at its points; started from the
        refined one the pose was worse on the tuning splits, models/README.md), the rest the second."""
        d = np.asarray(self.backend.disparity(left, right), dtype=np.float32)
        wide = False
        if self.wide_depth:
            from effiscene.geometry.select import fuse_disparities, needs_wide_pass

            wide = needs_wide_pass(d)
            if wide:  # a close scene: DepthCNN at half the size reaches its nearest layers
                h, w = d.shape
                half = (max(1, h // 2), max(1, w // 2))
                far = self.backend.disparity(resize_image(left, half), resize_image(right, half))
                d = fuse_disparities(left, right, [d, resize_disp(far, (h, w))])
        out = d
        steps = self.depth_refine.split("+")
        if "select" in steps:
            from effiscene.geometry.select import select_disparity

            offered = None
            if "match" in steps:  # the block matcher's answers, one more candidate of the first pass
                from effiscene.geometry.block_match import block_match

                offered = block_match(left, right)
            out = select_disparity(left, right, out, offered=offered)
        if "variational" in steps:
            from effiscene.geometry.variational import refine_disp_variational

            out = refine_disp_variational(left, right, out)
        return d, out, wide

    def _guard_brightness(self, img_t: np.ndarray, img_t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pair the flow network sees: shifted by one offset so that its joint mean lies in
        :data:`FLOW_BRIGHTNESS_RANGE` where the backend asks for it (a global offset of both
        frames changes no motion), else as given. The refinement and every other stage read
        the frames as given."""
        if not self.brightness_guard:
            return img_t, img_t1
        m = 0.5 * (float(np.mean(img_t)) + float(np.mean(img_t1)))
        lo, hi = FLOW_BRIGHTNESS_RANGE
        shift = np.float32(min(max(m, lo), hi) - m)
        if shift == 0:
            return img_t, img_t1
        return img_t + shift, img_t1 + shift

    def _refine_flow(self, img_t: np.ndarray, img_t1: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(F^o, PnP's flow)`` from the backend's flow (:meth:`_flows`)."""
        if self.flow_refine == "none":
            return flow, flow
        from effiscene.geometry.variational import refine_flow_variational

        if self.flow_refine == "variational":
            smooth = refine_flow_variational(img_t, img_t1, flow)
            return smooth, smooth
        from effiscene.geometry.inverse_search import refine_flow_dis
        from effiscene.io.images import gray_u8

        g0, g1 = gray_u8(img_t), gray_u8(img_t1)  # both refinements read grey: converted once
        pool = _thread_pool(getattr(self.backend, "threads", 0))
        if pool is None:
            smooth = refine_flow_variational(g0, g1, flow)
            return refine_flow_dis(g0, g1, flow, smooth=smooth, search=self.flow_refine), smooth
        # the variational refinement (PnP's flow) runs in another thread while the search runs
        pending = pool.submit(refine_flow_variational, g0, g1, flow)
        return refine_flow_dis(g0, g1, flow, smooth=pending.result, search=self.flow_refine), pending.result()

    def working_size_for(self, h: int, w: int) -> tuple[int, int]:
        """Working size for an ``h × w`` input: aspect kept, sides multiples of the backend's divisor."""
        return _fit_size(int(h), int(w), self.working_size, max(1, int(self.backend.size_divisor)))

    def depth_size_for(self, h: int, w: int) -> tuple[int, int]:
        """DepthCNN's working size for an ``h × w`` input (:meth:`working_size_for` without ``depth_working_size``)."""
        return self._size_for(h, w, self.depth_working_size)

    def pose_size_for(self, h: int, w: int) -> tuple[int, int]:
        """PoseNet's input size for an ``h × w`` input (:meth:`working_size_for` without ``pose_working_size``)."""
        return self._size_for(h, w, self.pose_working_size)

    def _size_for(self, h: int, w: int, own: tuple[int, int] | None) -> tuple[int, int]:
        if own is None:
            return self.working_size_for(h, w)
        return _fit_size(int(h), int(w), own, max(1, int(self.backend.size_divisor)))

    # ------------------------------------------------------------------ the call

    def __call__(
        self,
        left_t: np.ndarray,
        left_t1: np.ndarray,
        right_t: np.ndarray,
        K: np.ndarray,
        baseline: float,
    ) -> SceneResult:
        """Run the pipeline on one stereo frame pair.

        Args:
            left_t, left_t1, right_t: ``(H, W, 3)`` RGB images (float32 in [0, 1], or uint8),
                all the same size; ``right_t`` is the rectified right image of time t.
            K: ``(3, 3)`` intrinsics of the left camera at the *input* resolution.
            baseline: stereo baseline in metres (> 0).

        Returns:
            :class:`SceneResult` at the input resolution.

        Raises:
            InputError: the images differ in size, or K / baseline are invalid.
        """
        from effiscene.geometry.camera import check_K, disp_to_depth, resize_intrinsics
        from effiscene.geometry.flow import fb_consistency, rigid_flow
        from effiscene.geometry.lk import refine_pnp_inputs
        from effiscene.geometry.pnp import pnp_from_flow
        from effiscene.rfm.evidence import motion_evidence
        from effiscene.rfm.numpy_ops import rfm_fuse

        t_start = time.perf_counter()
        tm = {k: 0.0 for k in TIMING_KEYS}

        def lap(key: str, t0: float) -> float:
            t1 = time.perf_counter()
            tm[key] += (t1 - t0) * 1000.0
            return t1

        # 1. validate
        imgs = {
            "left_t": as_rgb_float(left_t, "left_t"),
            "left_t1": as_rgb_float(left_t1, "left_t1"),
            "right_t": as_rgb_float(right_t, "right_t"),
        }
        H, W = imgs["left_t"].shape[:2]
        for name in ("left_t1", "right_t"):
            h, w = imgs[name].shape[:2]
            if (h, w) != (H, W):
                raise InputError(None, f"{name} is {w}x{h} (WxH) but left_t is {W}x{H}: the three images must have one size")
        try:
            K = check_K(K)
        except ValueError as exc:
            raise InputError(None, str(exc)) from None
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
            raise InputError(None, f"K must be finite with fx, fy > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
        baseline = float(baseline)
        if not (np.isfinite(baseline) and baseline > 0):
            raise InputError(None, f"baseline must be a positive number of metres, got {baseline}")

        # 2. working size and resizing
        t0 = time.perf_counter()
        wh, ww = self.working_size_for(H, W)
        Kw = resize_intrinsics(K, (H, W), (wh, ww))
        run = _resize_runner(getattr(self.backend, "threads", 0))
        I_t, I_t1, I_r = run(
            *(lambda name=name: resize_image(imgs[name], (wh, ww)) for name in ("left_t", "left_t1", "right_t"))
        )
        t0 = lap("resize", t0)

        # 4, beside 3. depth, at DepthCNN's own working size where it has one. It reads only frames
        # t and right, so with two threads or more it runs in a worker while the flow stage runs
        # (the OpenCV refinements of F^o leave a core free that DepthCNN uses; models/README.md)
        dh, dw = self.depth_size_for(H, W)

        full = self._selects_at_input(W, ww)

        def depth_stage() -> tuple[np.ndarray, np.ndarray, float, float, bool]:
            return self._depth_stage(imgs["left_t"], imgs["right_t"], I_t, I_r, (dh, dw))

        beside = getattr(self.backend, "depth_beside_flow", False)
        worker = _depth_worker(getattr(self.backend, "threads", 0)) if beside else None
        depth_future = None if worker is None else worker.submit(depth_stage)

        def full_stage() -> tuple[np.ndarray, float]:
            """With ``+full`` or ``+tiles``, the input size's disparity and its time: it reads only frames t and
            right and the working size's disparity, so in the worker it runs after the depth stage,
            beside the pose and the fusion."""
            t_f = time.perf_counter()
            disp_in = self._disp_at_input(imgs["left_t"], imgs["right_t"], depth_future.result()[1])
            return disp_in, (time.perf_counter() - t_f) * 1000.0

        full_future = worker.submit(full_stage) if (full and worker is not None) else None

        # 3. flow (again on frame t+1 brought to frame t's exposure where it changed)
        def flows(img_t1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
            """(F^o, PnP's flow, PnP's backward flow or None)"""
            if self.variant == "pnp" and self.pnp_mask == "fb":
                fw, fw_pnp, _, bw_pnp = self._flows(I_t, img_t1, backward=True)
                return fw, fw_pnp, bw_pnp
            return (*self._flows(I_t, img_t1), None)

        flow_o, flow_pnp, flow_bw = flows(I_t1)
        I_t1_given = I_t1  # PoseNet reads the frames as given, at any size
        exposure = 1.0
        if self.exposure_match:
            from effiscene.geometry.lk import EXPOSURE_TOL, exposure_gain

            gain = exposure_gain(I_t, I_t1, flow_pnp)
            if abs(gain - 1.0) > EXPOSURE_TOL and gain > 0.0:
                exposure = gain
                I_t1 = np.clip(I_t1 * np.float32(1.0 / gain), 0.0, 1.0).astype(np.float32)
                flow_o, flow_pnp, flow_bw = flows(I_t1)
        t0 = lap("flow", t0)

        if depth_future is None:
            disp_net, disp_w, rs_ms, depth_ms, wide = depth_stage()
        else:
            t_wait = time.perf_counter()
            disp_net, disp_w, rs_ms, depth_ms, wide = depth_future.result()
            # what the depth stage ran beside the flow stage: its own time less the wait for it
            tm["overlap"] = max(0.0, rs_ms + depth_ms - (time.perf_counter() - t_wait) * 1000.0)
        tm["resize"] += rs_ms
        tm["depth"] += depth_ms
        t0 = time.perf_counter()
        depth_w = disp_to_depth(disp_w, Kw[0, 0], baseline).astype(np.float32)
        # PnP's depth: the network's own (the same array unless depth_refine is on)
        depth_pnp = depth_w if disp_net is disp_w else disp_to_depth(disp_net, Kw[0, 0], baseline).astype(np.float32)
        t0 = lap("depth", t0)

        # 5. pose
        if self.variant == "dnn":
            ph, pw = self.pose_size_for(H, W)
            P_t, P_t1 = I_t, I_t1_given
            if (ph, pw) != (wh, ww):
                P_t, P_t1 = run(*(lambda name=name: resize_image(imgs[name], (ph, pw)) for name in ("left_t", "left_t1")))
                t0 = lap("resize", t0)
            T = np.asarray(self.backend.pose(P_t, P_t1), dtype=np.float64)
            pose_valid, inliers = bool(np.all(np.isfinite(T))), 0
            if not pose_valid:
                T = np.eye(4)
        else:
            kw = dict(self.pnp_kwargs)
            kw.setdefault("max_points", PNP_MAX_POINTS)
            kw["step"] = pnp_grid_step((wh, ww), kw.get("step", 4), kw["max_points"])
            if self.pnp_mask == "fb":
                mask = fb_consistency(flow_pnp, flow_bw)
            elif self.pnp_mask == "photometric":
                mask = _photometric_mask(I_t, I_t1, flow_pnp, self.photo_thresh, kw["step"])
            else:
                mask = None
            flow_p, depth_p, mask = refine_pnp_inputs(
                self.pnp_refine, I_t, I_t1, I_r, flow_pnp, depth_pnp, Kw[0, 0], baseline, kw["step"], mask
            )
            res = pnp_from_flow(flow_p, depth_p, Kw, mask=mask, **kw)
            T = np.asarray(res.T_t1_t, dtype=np.float64)
            pose_valid, inliers = bool(res.valid), int(res.inliers)
        t0 = lap("pose", t0)

        # 6. rigid flow
        flow_r, valid_r = rigid_flow(depth_w, T, Kw)
        flow_r = np.asarray(flow_r, dtype=np.float32)
        valid_r = np.asarray(valid_r, dtype=bool)
        t0 = lap("rigid", t0)

        # 7. where F^o is evidence of motion; 8. RfM and fusion in one call
        b = self.backend
        evidence, rule = None, self.evidence_rule
        if rule is not None:
            evidence = motion_evidence(I_t, I_t1, flow_o, flow_r, *rule)
        t0 = lap("evidence", t0)
        res = rfm_fuse(
            flow_o, flow_r, valid_r, b.boundary, alpha=b.rfm_alpha, q=b.rfm_q, floor_px=b.rfm_floor_px,
            evidence=evidence,
        )
        g, M_R, fused = res.g, res.M_R, res.fused
        t0 = lap("rfm", t0)

        # 9. back to the input size
        hw = (H, W)

        def rigid_in() -> tuple[np.ndarray, np.ndarray]:
            f = resize_flow(flow_r, hw)
            if valid_r.all():  # F^r defined everywhere (the usual case): nothing to resize or zero
                return f, np.ones(hw, dtype=bool)
            v = valid_r.copy() if (wh, ww) == (H, W) else resize_scalar(valid_r.astype(np.float32), hw) > 0.5
            return zero_invalid_flow(f, v), v

        disp_in_full = None
        if full:  # the input size's pass: done beside the pose where a worker ran it, else now
            t_f = time.perf_counter()
            if full_future is None:
                disp_in_full = self._disp_at_input(imgs["left_t"], imgs["right_t"], disp_w)
                tm["depth"] += (time.perf_counter() - t_f) * 1000.0
            else:
                disp_in_full, full_ms = full_future.result()
                tm["depth"] += full_ms
                # what it ran beside the pose and the fusion: its own time less the wait for it
                tm["overlap"] += max(0.0, full_ms - (time.perf_counter() - t_f) * 1000.0)
            t0 = time.perf_counter()

        def disp_depth_in() -> tuple[np.ndarray, np.ndarray]:
            d = resize_disp(disp_w, hw) if disp_in_full is None else disp_in_full
            return d, disp_to_depth(d, K[0, 0], baseline).astype(np.float32)

        flow_in, flow_o_in, (flow_r_in, valid_r_in), (disp_in, depth_in), rig_in = run(
            lambda: resize_flow(fused, hw),
            lambda: resize_flow(flow_o, hw),
            rigid_in,
            disp_depth_in,
            lambda: np.clip(resize_scalar(M_R, hw), 0.0, 1.0).astype(np.float32),
        )
        lap("resize", t0)
        tm["total"] = (time.perf_counter() - t_start) * 1000.0

        return SceneResult(
            flow=flow_in,
            flow_optical=flow_o_in,
            flow_rigid=flow_r_in,
            rigid_valid=valid_r_in,
            disp=disp_in,
            depth=depth_in,
            T_t1_t=T,
            pose_valid=pose_valid,
            pnp_inliers=inliers,
            rigidity=rig_in,
            motion=(1.0 - rig_in).astype(np.float32),
            g=g,
            rfm_evidence=rule,
            evidence_fraction=1.0 if evidence is None else float(np.count_nonzero(evidence)) / evidence.size,
            timings_ms=tm,
            providers=self.providers,
            models=self.models,
            input_size=(H, W),
            working_size=(wh, ww),
            depth_working_size=(dh, dw),
            K=K,
            K_work=Kw,
            baseline=baseline,
            variant=self.variant,
            backend=b.name,
            options={"pnp_mask": self.pnp_mask, "pnp_refine": self.pnp_refine, "flow_refine": self.flow_refine,
                     "depth_refine": self.depth_refine, "brightness_guard": self.brightness_guard,
                     "exposure_match": self.exposure_match, "wide_depth": self.wide_depth},
            depth_wide_pass=bool(wide),
            exposure_gain=float(exposure),
            threads=int(getattr(b, "threads", 0) or 0),
        )

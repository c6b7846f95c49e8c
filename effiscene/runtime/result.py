"""The typed result of one frame pair (no torch)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SceneResult", "TIMING_KEYS"]

#: Keys of :attr:`SceneResult.timings_ms`, in pipeline order ("rfm" is RfM and fusion, one
#: call; "total" is the wall time of the call). "overlap" is the part of the depth stage (its
#: network, refinement and resizes) that ran beside the flow stage, in a worker thread: the
#: stages before it sum to about ``total + overlap``.
TIMING_KEYS = ("flow", "depth", "pose", "rigid", "evidence", "rfm", "resize", "overlap", "total")


@dataclass
class SceneResult:
    """Everything the pipeline infers from (left t, left t+1, right t), at the *input* resolution.

    Attributes:
        flow: ``(H, W, 2)`` float32 fused flow ``F = M_R·F^r + (1 − M_R)·F^o``, pixels, t → t+1.
        flow_optical: ``(H, W, 2)`` float32 optical flow ``F^o`` of the flow network.
        flow_rigid: ``(H, W, 2)`` float32 rigid flow ``F^r`` (eq. 2 from depth and pose;
            0 where :attr:`rigid_valid` is False).
        rigid_valid: ``(H, W)`` bool: depth known and the point stays in front of camera t+1.
        disp: ``(H, W)`` float32 disparity of left t, pixels of the input image (0 = invalid).
        depth: ``(H, W)`` float32 depth of left t, metres (0 = invalid), ``fx·B / disp``
            with the input-resolution fx.
        T_t1_t: ``(4, 4)`` float64 pose mapping camera-t points into camera t+1, metres.
        pose_valid: False when PnP found too few inliers (then ``T_t1_t`` is the identity).
        pnp_inliers: PnP RANSAC inlier count (0 for the −dnn variant).
        rigidity: ``(H, W)`` float32 rigid map ``M_R`` in [0, 1] (1 = static).
        motion: ``(H, W)`` float32 motion map ``S = 1 − M_R`` (1 = moving).
        g: the RfM boundary value used for this pair.
        rfm_evidence: ``(tau, delta)`` of the motion-evidence rule applied, or None (the
            paper's layer); ``evidence_fraction``: share of working-size pixels with
            evidence of motion (1.0 without the rule).
        timings_ms: milliseconds per stage, keys :data:`TIMING_KEYS`.
        providers: onnxruntime execution providers actually used (empty for non-ONNX backends).
        exposure_gain: frame t+1's exposure over frame t's that the pipeline undid before the
            flow's second run (``Pipeline(exposure_match=...)``), 1.0 when it undid none.
        depth_wide_pass: whether the depth stage ran its wide-range pass on this pair (a close
            scene, ``Pipeline(wide_depth=...)``).
        models: per model kind, its metadata (name, version, …) for the report.
        input_size: ``(H, W)`` of the input images.
        working_size: ``(H, W)`` the networks ran at; depth_working_size: DepthCNN's, where it differs
            (``(0, 0)``: not recorded).
        K: ``(3, 3)`` intrinsics at the input resolution; ``K_work`` at the working one.
        baseline: stereo baseline, metres.
        variant: ``"pnp"`` or ``"dnn"``; backend: the backend's name; threads: its CPU threads.
        options: what else shaped the outputs: the PnP mask and refinement, the flow's and the
            disparity's refinements, and the brightness guard (``pnp_mask``, ``pnp_refine``,
            ``flow_refine``, ``depth_refine``, ``brightness_guard``).
    """

    flow: np.ndarray
    flow_optical: np.ndarray
    flow_rigid: np.ndarray
    rigid_valid: np.ndarray
    disp: np.ndarray
    depth: np.ndarray
    T_t1_t: np.ndarray
    pose_valid: bool
    pnp_inliers: int
    rigidity: np.ndarray
    motion: np.ndarray
    g: float
    rfm_evidence: tuple[float, float] | None = None
    evidence_fraction: float = 1.0
    timings_ms: dict[str, float] = field(default_factory=dict)
    providers: list[str] = field(default_factory=list)
    models: dict[str, dict[str, Any]] = field(default_factory=dict)
    input_size: tuple[int, int] = (0, 0)
    working_size: tuple[int, int] = (0, 0)
    depth_working_size: tuple[int, int] = (0, 0)
    K: np.ndarray | None = None
    K_work: np.ndarray | None = None
    baseline: float = 0.0
    variant: str = "pnp"
    backend: str = ""
    threads: int = 0
    options: dict[str, Any] = field(default_factory=dict)
    exposure_gain: float = 1.0
    depth_wide_pass: bool = False

    @property
    def moving(self) -> np.ndarray:
        """``(H, W)`` bool: pixels segmented as moving (``S > 0.5``, docs/DESIGN.md §4)."""
        return self.motion > 0.5

    def report(self) -> dict[str, Any]:
        """JSON-ready summary (what ``report.json`` holds, without the effiscene version)."""
        return {
            "pose": {
                "T_t1_t": np.asarray(self.T_t1_t, dtype=float).tolist(),
                "valid": bool(self.pose_valid),
                "pnp_inliers": int(self.pnp_inliers),
            },
            "pose_valid": bool(self.pose_valid),
            "pnp_inliers": int(self.pnp_inliers),
            "g": float(self.g),
            "rfm_evidence": None if self.rfm_evidence is None else {
                "tau": float(self.rfm_evidence[0]), "delta": float(self.rfm_evidence[1]),
                "fraction": round(float(self.evidence_fraction), 4)},
            "moving_fraction": float(np.mean(self.moving)) if self.motion.size else 0.0,
            "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
            "providers": list(self.providers),
            "models": self.models,
            "variant": self.variant,
            "backend": self.backend,
            "threads": int(self.threads),
            "options": dict(self.options),
            "exposure_gain": round(float(self.exposure_gain), 4),
            "depth_wide_pass": bool(self.depth_wide_pass),
            "input_size": [int(v) for v in self.input_size],
            "working_size": [int(v) for v in self.working_size],
            "depth_working_size": [int(v) for v in (self.depth_working_size if any(self.depth_working_size) else self.working_size)],
            "K": None if self.K is None else np.asarray(self.K, dtype=float).tolist(),
            "K_work": None if self.K_work is None else np.asarray(self.K_work, dtype=float).tolist(),
            "baseline": float(self.baseline),
        }

"""Writing one :class:`SceneResult` as the files of docs/DESIGN.md §6 (no torch).

``write_result(out_dir, result, inputs)`` writes into ``out_dir``:

============================  ================================================
``flow.png``                  fused flow F, KITTI flow PNG
``flow_optical.png``          F^o, KITTI flow PNG
``flow_rigid.png``            F^r, KITTI flow PNG (invalid where F^r is undefined)
``disp.png``                  disparity, KITTI disparity PNG (0 = invalid)
``depth.npy``                 float32 metres (0 = invalid), input resolution
``pose.txt``                  3×4 ``T_t1_t``, row-major, one line
``motion.png``                uint8, 255 = moving (S > 0.5)
``rigidity.png``              uint8, round(M_R · 255)
``flow_vis.png``              colour wheels of F, F^o, F^r (one shared
``flow_optical_vis.png``      normalisation: the largest |F^o|, so the three
``flow_rigid_vis.png``        pictures compare directly)
``depth_vis.png``             inverse-depth colour map
``motion_vis.png``            motion map S blended over left t
``report.json``               pose, PnP inliers, per-stage ms, providers, models, sizes, version
============================  ================================================
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from effiscene.runtime.result import SceneResult

__all__ = ["RESULT_FILES", "write_result", "build_report"]

#: Every file :func:`write_result` writes.
RESULT_FILES = (
    "flow.png",
    "flow_optical.png",
    "flow_rigid.png",
    "disp.png",
    "depth.npy",
    "pose.txt",
    "motion.png",
    "rigidity.png",
    "flow_vis.png",
    "flow_optical_vis.png",
    "flow_rigid_vis.png",
    "depth_vis.png",
    "motion_vis.png",
    "report.json",
)


def build_report(result: SceneResult, inputs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``report.json`` object: :meth:`SceneResult.report` plus the effiscene version and input names."""
    import effiscene

    rep: dict[str, Any] = {"effiscene_version": effiscene.__version__}
    rep.update(result.report())
    if inputs:
        files = {k: str(v) for k, v in inputs.items() if isinstance(v, (str, os.PathLike))}
        if files:
            rep["inputs"] = files
    return rep


def _save_npy(path: Path, arr: np.ndarray) -> None:
    import io as _io

    from effiscene.io import atomic_write_bytes

    buf = _io.BytesIO()
    np.save(buf, arr)
    atomic_write_bytes(path, buf.getvalue())


def write_result(
    out_dir: str | os.PathLike[str],
    result: SceneResult,
    inputs: Mapping[str, Any] | np.ndarray | None = None,
) -> dict[str, Path]:
    """Write ``result`` as the files of :data:`RESULT_FILES` into ``out_dir`` (created if needed).

    Args:
        out_dir: destination folder.
        result: the pipeline's output (input resolution).
        inputs: the left-t image ``(H, W, 3)`` for the motion overlay, or a mapping
            that may hold ``"left_t_image"`` (the array) and file paths
            (``"left_t"``, ``"left_t1"``, ``"right_t"``, recorded in the report).
            ``None``: the overlay is drawn on grey.

    Returns:
        ``{file name: path}`` of everything written.
    """
    from effiscene import vis
    from effiscene.io import atomic_write_text, write_disp_png, write_flow_png, write_image, write_pose_3x4

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    image = None
    meta: Mapping[str, Any] | None = None
    if isinstance(inputs, np.ndarray):
        image = inputs
    elif inputs is not None:
        meta = inputs
        image = inputs.get("left_t_image")
    H, W = result.flow.shape[:2]
    if image is not None and np.asarray(image).shape[:2] != (H, W):
        raise ValueError(f"the overlay image must be {(H, W)} like the result, got {np.asarray(image).shape}")

    p = {name: out / name for name in RESULT_FILES}
    write_flow_png(p["flow.png"], result.flow)
    write_flow_png(p["flow_optical.png"], result.flow_optical)
    write_flow_png(p["flow_rigid.png"], result.flow_rigid, valid=result.rigid_valid)
    write_disp_png(p["disp.png"], result.disp)
    _save_npy(p["depth.npy"], np.asarray(result.depth, dtype=np.float32))
    write_pose_3x4(p["pose.txt"], result.T_t1_t)
    write_image(p["motion.png"], (result.moving.astype(np.uint8) * 255))
    write_image(p["rigidity.png"], np.round(np.clip(result.rigidity, 0, 1) * 255).astype(np.uint8))

    fo = result.flow_optical
    ok = np.all(np.isfinite(fo), axis=2)
    max_flow = float(np.sqrt((fo[ok] ** 2).sum(axis=1)).max()) if ok.any() else 1.0
    write_image(p["flow_vis.png"], vis.flow_to_color(result.flow, max_flow=max_flow))
    write_image(p["flow_optical_vis.png"], vis.flow_to_color(fo, max_flow=max_flow))
    write_image(
        p["flow_rigid_vis.png"], vis.flow_to_color(result.flow_rigid, valid=result.rigid_valid, max_flow=max_flow)
    )
    write_image(p["depth_vis.png"], vis.depth_to_color(result.depth))
    write_image(p["motion_vis.png"], vis.mask_overlay(image, result.motion))
    atomic_write_text(p["report.json"], json.dumps(build_report(result, meta), indent=2) + "\n")
    return p

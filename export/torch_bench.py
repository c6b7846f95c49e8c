"""Torch-eager twin of the runtime's ONNX backend, for the benchmark's torch rows.

:class:`TorchBackend` implements the runtime's ``Backend`` interface
(``effiscene.runtime.backends``) with the torch networks, so the torch rows of
``effiscene bench`` run *the same* :class:`~effiscene.runtime.pipeline.Pipeline`
(resize, PnP, rigid flow, RfM, fusion in numpy/OpenCV) and differ from the
onnxruntime rows only in what runs the networks.

The weights come from a checkpoint or from the ``weights.pt`` that
``effiscene export`` writes beside the ONNX files
(:func:`effiscene.train.checkpoint.load_nets_and_config`), so both backends
run identical parameters.

Padding, layout and the RfM defaults are the runtime's own
(:func:`~effiscene.runtime.backends.pad_to_multiple`,
:func:`~effiscene.runtime.backends.to_nchw`, :mod:`effiscene.rfm.constants`),
so the two backends feed the networks the same tensors.

Torch threads: ``torch.set_num_threads(threads)``. The benchmark sets
``OMP_WAIT_POLICY=PASSIVE`` before torch is imported (it only takes effect
then): OpenMP workers that spin while they wait steal time from the other
rows' onnxruntime and OpenCV threads on a machine with few cores.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from os import PathLike
from typing import Any

import numpy as np

from effiscene.rfm.constants import ALPHA, EVIDENCE_DELTA, FLOOR_PX, RESIDUAL_Q
from effiscene.runtime.backends import Backend, lcm, pad_to_multiple, to_nchw

__all__ = ["TorchBackend", "torch_backend_from_checkpoint", "count_params_m"]


class TorchBackend(Backend):
    """The torch networks behind the runtime's backend interface (eager mode, CPU).

    Args:
        nets: ``{"flow", "depth", "rfm"[, "pose"]}`` torch modules (see
            :func:`effiscene.train.checkpoint.load_nets_and_config`).
        threads: torch intra-op threads (``None`` leaves torch's setting).

    Images in/out follow the runtime: ``(H, W, 3)`` float32 RGB in [0, 1];
    flow ``(H, W, 2)``; disparity ``(H, W)``; pose ``(4, 4)`` ``T_t1_t``.
    """

    name = "torch"
    #: the same pipeline as the ONNX backend's: a learned flow is refined (effiscene.geometry.inverse_search),
    #: a learned disparity sharpened (effiscene.geometry.select)
    flow_refine = "dis-fine"
    depth_refine = "match+select"
    wide_disparity = True
    brightness_guard = True
    exposure_match = True

    def __init__(self, nets: Mapping[str, Any], threads: int | None = 2) -> None:
        import torch

        from .onnx_export import count_params, size_divisor_of, wrap_network

        super().__init__()
        if threads is not None:
            torch.set_num_threads(int(threads))
        self._torch = torch
        self.flow_net = wrap_network("flow", nets["flow"]).eval()
        self.depth_net = wrap_network("depth", nets["depth"]).eval()
        self.boundary_net = wrap_network("rfm_boundary", nets["rfm"]).eval()
        pose = nets.get("pose")
        self.pose_net = wrap_network("pose", pose).eval() if pose is not None else None
        self.has_pose = self.pose_net is not None
        self._div = {
            "flow": size_divisor_of("flow", nets["flow"]),
            "depth": size_divisor_of("depth", nets["depth"]),
        }
        if pose is not None:
            self._div["pose"] = size_divisor_of("pose", pose)
        self.size_divisor = lcm(list(self._div.values()))
        rfm = nets["rfm"]
        self.rfm_alpha = float(getattr(rfm, "alpha", ALPHA))
        self.rfm_q = float(getattr(rfm, "q", getattr(rfm, "residual_q", RESIDUAL_Q)))
        self.rfm_floor_px = float(getattr(rfm, "floor_px", FLOOR_PX))
        tau = float(getattr(rfm, "evidence_tau", 0.0))  # the same RfM as the exported model's metadata
        self.rfm_evidence = (tau, float(getattr(rfm, "evidence_delta", EVIDENCE_DELTA))) if tau > 0 else None
        self.providers = [f"torch {torch.__version__} CPU ({torch.get_num_threads()} threads)"]
        self.params = {
            "flow": count_params(nets["flow"]),
            "depth": count_params(nets["depth"]),
            "rfm_boundary": count_params(self.boundary_net),
        }
        if pose is not None:
            self.params["pose"] = count_params(pose)
        self.models = {k: {"name": type(nets[{"rfm_boundary": "rfm"}.get(k, k)]).__name__, "params": v}
                       for k, v in self.params.items()}

    def _pair(self, net: Any, kind: str, a: np.ndarray, b: np.ndarray) -> tuple[Any, tuple[int, int]]:
        torch = self._torch
        pa, hw = pad_to_multiple(np.asarray(a, np.float32), self._div[kind])
        pb, _ = pad_to_multiple(np.asarray(b, np.float32), self._div[kind])
        ta, tb = torch.from_numpy(to_nchw(pa)), torch.from_numpy(to_nchw(pb))
        with torch.inference_mode():
            out = net(ta, tb)
        return out, hw

    def flow(self, img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
        """FlowCNN ``(H, W, 2)`` float32, img1 → img2, pixels."""
        out, (h, w) = self._pair(self.flow_net, "flow", img1, img2)
        return np.ascontiguousarray(out[0, :, :h, :w].permute(1, 2, 0).numpy(), dtype=np.float32)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """DepthCNN disparity of ``left`` ``(H, W)`` float32, pixels."""
        out, (h, w) = self._pair(self.depth_net, "depth", left, right)
        return np.ascontiguousarray(out[0, 0, :h, :w].numpy(), dtype=np.float32)

    def pose(self, img_t: np.ndarray, img_t1: np.ndarray) -> np.ndarray:
        """PoseNet ``T_t1_t`` ``(4, 4)`` float64."""
        if self.pose_net is None:
            return super().pose(img_t, img_t1)
        out, _ = self._pair(self.pose_net, "pose", img_t, img_t1)
        return np.asarray(out[0].numpy(), dtype=np.float64)

    def boundary(self, hist: np.ndarray) -> float:
        """The RfM boundary g for a ``(N_BINS,)`` histogram."""
        torch = self._torch
        h = torch.from_numpy(np.asarray(hist, np.float32).reshape(1, -1))
        with torch.inference_mode():
            return float(self.boundary_net(h).reshape(-1)[0])


def torch_backend_from_checkpoint(path: str | PathLike[str], threads: int | None = 2) -> TorchBackend:
    """:class:`TorchBackend` from a trainer checkpoint or an exported ``weights.pt``."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from effiscene.train.checkpoint import load_nets_and_config

    _cfg, nets = load_nets_and_config(path)
    return TorchBackend(nets, threads=threads)


def count_params_m(backend: TorchBackend, variant: str) -> tuple[float, float]:
    """(#Params, #SegParams) in millions for the pnp / dnn variant of a torch backend."""
    p = backend.params
    kinds = ["flow", "depth", "rfm_boundary"] + (["pose"] if variant == "dnn" else [])
    return sum(p[k] for k in kinds if k in p) / 1e6, p["rfm_boundary"] / 1e6

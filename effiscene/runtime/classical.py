"""The OpenCV classical peer: DIS optical flow + SGBM stereo with the same PnP / RfM / fusion (no torch).

It needs no trained weights, so ``effiscene infer --classical`` works before
any model exists, and it is the peer row of ``effiscene bench``.

- Flow: ``cv2.DISOpticalFlow`` (preset MEDIUM by default) on the grayscale images.
- Stereo: ``cv2.StereoSGBM`` in 3-way mode, ``numDisparities`` = the multiple of
  16 nearest to 15 % of the working width (128 at 832 px; KITTI's disparities
  reach ~0.19·W for the nearest cars), block size 5, P1 = 8·3·5², P2 = 32·3·5²,
  uniqueness 10, speckle filter 100 px / 2 disparities. Invalid pixels
  (no match, the left band without a full disparity range) are 0.
- RfM motion evidence (:mod:`effiscene.rfm.evidence`): on, with the default tau and
  delta (or the ones a given ``rfm_boundary`` model declares).
- RfM boundary: the ``rfm_boundary`` ONNX model when one is given (``models_dir``
  containing ``rfm_boundary.onnx``), else Otsu's threshold of the soft
  histogram h_F (:func:`effiscene.rfm.otsu_boundary`), parameter-free.

  Otsu rather than the fixed g = 0.5 of
  :data:`~effiscene.runtime.backends.FIXED_G`: DIS + SGBM + PnP leave large
  residuals on many static pixels, so a boundary fitted to each image's
  histogram separates moving from static pixels better than a constant one
  (the measurements are in models/README.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from effiscene.geometry.block_match import num_disparities as sgbm_num_disparities  # SGBM's range: the one rule
from effiscene.io.images import gray_u8
from effiscene.rfm.constants import EVIDENCE_DELTA, EVIDENCE_TAU
from effiscene.runtime.backends import Backend
from effiscene.runtime.models import LoadedModel, load_model, model_path
from effiscene.runtime.pipeline import Pipeline

__all__ = ["ClassicalBackend", "ClassicalPipeline", "DIS_PRESETS", "sgbm_num_disparities"]

DIS_PRESETS = ("ultrafast", "fast", "medium")


class ClassicalBackend(Backend):
    """OpenCV DIS flow + SGBM disparity (see the module docstring for the settings).

    Args:
        dis_preset: ``"ultrafast"``, ``"fast"`` or ``"medium"``.
        threads: OpenCV threads (``cv2.setNumThreads``); ``None`` leaves OpenCV's default.
        rfm_boundary: optional loaded ``rfm_boundary`` model for g (else Otsu's threshold of h_F).
    """

    name = "opencv-classical"
    size_divisor = 1

    def __init__(
        self, dis_preset: str = "medium", threads: int | None = None, rfm_boundary: LoadedModel | None = None
    ) -> None:
        import cv2

        super().__init__()
        if dis_preset not in DIS_PRESETS:
            raise ValueError(f"dis_preset must be one of {DIS_PRESETS}, got {dis_preset!r}")
        if threads is not None:
            cv2.setNumThreads(int(threads))
            self.threads = int(threads)
        preset = {
            "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
            "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
        }[dis_preset]
        self.dis_preset = dis_preset
        self._dis = cv2.DISOpticalFlow_create(preset)
        self._sgbm: dict[int, Any] = {}
        self.models = {
            "flow": {"name": f"OpenCV DIS ({dis_preset})", "version": cv2.__version__},
            "depth": {"name": "OpenCV StereoSGBM (3-way)", "version": cv2.__version__},
        }
        if rfm_boundary is not None:
            self.use_rfm_model(rfm_boundary)
            self.providers = rfm_boundary.providers
        else:
            self.rfm_evidence = (EVIDENCE_TAU, EVIDENCE_DELTA)
            self.models["rfm_boundary"] = {"name": "Otsu threshold of h_F (no learned boundary)"}

    def flow(self, img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
        """DIS flow ``(H, W, 2)`` float32 from ``img1`` to ``img2`` (``(H, W, 3)`` RGB in [0, 1])."""
        f = self._dis.calc(gray_u8(img1), gray_u8(img2), None)
        return np.ascontiguousarray(f, dtype=np.float32)

    def _matcher(self, width: int) -> Any:
        import cv2

        nd = sgbm_num_disparities(width)
        if nd not in self._sgbm:
            bs = 5
            self._sgbm[nd] = cv2.StereoSGBM_create(
                minDisparity=0,
                numDisparities=nd,
                blockSize=bs,
                P1=8 * 3 * bs * bs,
                P2=32 * 3 * bs * bs,
                disp12MaxDiff=1,
                uniquenessRatio=10,
                speckleWindowSize=100,
                speckleRange=2,
                mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
            )
        return self._sgbm[nd]

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """SGBM disparity ``(H, W)`` float32 of ``left`` in pixels; 0 where SGBM found none."""
        import cv2

        L = np.round(np.clip(np.asarray(left, dtype=np.float32), 0, 1) * 255).astype(np.uint8)
        R = np.round(np.clip(np.asarray(right, dtype=np.float32), 0, 1) * 255).astype(np.uint8)
        L = cv2.cvtColor(L, cv2.COLOR_RGB2BGR)
        R = cv2.cvtColor(R, cv2.COLOR_RGB2BGR)
        d = self._matcher(L.shape[1]).compute(L, R).astype(np.float32) / np.float32(16.0)
        d[d <= 0] = 0.0
        return d

    def default_boundary(self, hist: np.ndarray) -> float:
        """Without an ``rfm_boundary`` model: :func:`effiscene.rfm.otsu_boundary` of ``hist``."""
        from effiscene.rfm import otsu_boundary

        return otsu_boundary(hist)


class ClassicalPipeline(Pipeline):
    """:class:`~effiscene.runtime.pipeline.Pipeline` over :class:`ClassicalBackend`.

    Args:
        threads: OpenCV threads (default 2, or ``$EFFISCENE_THREADS``).
        dis_preset: DIS preset.
        models_dir: optional folder; its ``rfm_boundary.onnx`` is used for g when present.
        working_size: target working size (H, W), default 256×832.
        pnp_refine: ``"none"`` (default): PnP reads DIS's flow as it is, the OpenCV peer
            as defined. DIS is itself a patch-wise inverse-compositional (LK-like) search,
            and on the synthetic tuning split a Lucas–Kanade pass on it was mixed (rotation
            0.0115 → 0.0107°, translation 0.495 → 0.547 %; docs/HISTORY.md); with the disparity's
            pass as well (``"stereo"``) the street scenes gained and the layered validation
            scenes lost (5.9 → 7.4 %; models/README.md).
        **kwargs: passed to :class:`Pipeline` (``pnp_mask``, ``pnp_kwargs``, …).
    """

    def __init__(
        self,
        threads: int | None = None,
        dis_preset: str = "medium",
        models_dir: str | os.PathLike[str] | None = None,
        working_size: tuple[int, int] | None = None,
        pnp_refine: str = "none",
        **kwargs: Any,
    ) -> None:
        from effiscene.runtime.session import resolve_threads

        threads = resolve_threads(threads)
        rfm = None
        if models_dir is not None:
            p = model_path(Path(models_dir), "rfm_boundary")
            if p.is_file():
                rfm = load_model(p, "rfm_boundary", threads=threads)
        backend = ClassicalBackend(dis_preset=dis_preset, threads=threads, rfm_boundary=rfm)
        super().__init__(backend, variant="pnp", working_size=working_size, pnp_refine=pnp_refine, **kwargs)

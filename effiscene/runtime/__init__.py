"""effiscene.runtime: the torch-free CPU runtime (onnxruntime + OpenCV + numpy).

``Pipeline.from_dir("models/")(left_t, left_t1, right_t, K, baseline)`` chains
FlowCNN → DepthCNN → disparity to depth → PnP-RANSAC + LM → rigid flow → RfM →
fusion and returns a :class:`SceneResult` at the input resolution.
``ClassicalPipeline`` is the same chain on OpenCV DIS + SGBM (no models).
Nothing here imports torch; onnxruntime is imported only when a session opens.
"""

from effiscene.runtime.backends import Backend, GroundTruthBackend, OnnxBackend
from effiscene.runtime.batch import chain_poses, predict_kitti, predict_odometry
from effiscene.runtime.classical import ClassicalBackend, ClassicalPipeline
from effiscene.runtime.models import FORMAT_VERSION, ModelInfo, load_model
from effiscene.runtime.pipeline import Pipeline
from effiscene.runtime.result import SceneResult
from effiscene.runtime.session import make_session
from effiscene.runtime.writer import RESULT_FILES, write_result

__all__ = [
    "Pipeline",
    "ClassicalPipeline",
    "SceneResult",
    "Backend",
    "OnnxBackend",
    "ClassicalBackend",
    "GroundTruthBackend",
    "write_result",
    "RESULT_FILES",
    "predict_kitti",
    "predict_odometry",
    "chain_poses",
    "make_session",
    "load_model",
    "ModelInfo",
    "FORMAT_VERSION",
]

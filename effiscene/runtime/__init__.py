"""effiscene.runtime: the torch-free CPU runtime (onnxruntime + OpenCV + numpy).

``Pipeline.from_dir("models/")(left_t, left_t1, right_t, K, baseline)`` chains
FlowCNN → DepthCNN → disparity to depth → PnP-RANSAC + LM → rigid flow → RfM →
fusion and returns a :class:`SceneResult` at the input resolution.
``ClassicalPipeline`` is the same chain on OpenCV DIS + SGBM (no models).
:mod:`effiscene.runtime.runner` runs a pipeline over a dataset resumably (frame
by frame into the final layout, in one or several processes);
:mod:`effiscene.runtime.checks` refuses implausible inputs (tiny images, a
calibration that cannot belong to the images) before they are used.
:mod:`effiscene.runtime.bench` times these pipelines (``effiscene bench``).
Nothing here imports torch (the bench's torch rows import it when asked for);
onnxruntime is imported only when a session opens.
"""

from effiscene.runtime.backends import Backend, GroundTruthBackend, OnnxBackend
from effiscene.runtime.batch import chain_poses, predict_kitti, predict_odometry
from effiscene.runtime.classical import ClassicalBackend, ClassicalPipeline
from effiscene.runtime.models import FORMAT_VERSION, ModelInfo, load_model
from effiscene.runtime.pipeline import Pipeline
from effiscene.runtime.result import SceneResult
from effiscene.runtime.runner import KittiTask, OdometryTask, RunSummary, run_dataset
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
    "run_dataset",
    "KittiTask",
    "OdometryTask",
    "RunSummary",
    "make_session",
    "load_model",
    "ModelInfo",
    "FORMAT_VERSION",
]

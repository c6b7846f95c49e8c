"""effiscene: EffiScene (CVPR 2021) scene flow from stereo video.

Optical flow, stereo depth, camera pose and motion segmentation, learned
without ground truth. The runtime (``effiscene.runtime``) needs only numpy,
OpenCV and onnxruntime; training (``effiscene.nn``, ``effiscene.train``) needs
torch.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

"""Dataset readers (KITTI 2015 / 2012 / synthetic scene flow, KITTI odometry, KITTI raw)
and resizing of samples with K and ground truth kept consistent. numpy + OpenCV, no torch.
"""

from effiscene.data.kitti import Kitti2015
from effiscene.data.odometry import KittiOdometry, relative_pose
from effiscene.data.raw import KittiRaw
from effiscene.data.sample import FrameSample
from effiscene.data.transforms import fit_size, resize_image, resize_labels, resize_sample, resize_sparse

__all__ = [
    "FrameSample",
    "Kitti2015",
    "KittiOdometry",
    "KittiRaw",
    "relative_pose",
    "resize_sample",
    "resize_image",
    "resize_sparse",
    "resize_labels",
    "fit_size",
]

"""File formats: images, KITTI flow / disparity PNGs, KITTI calibration and poses,
Middlebury ``.flo`` and PFM.

Conventions: images ``(H, W, 3)`` float32 RGB in [0, 1]; flow ``(H, W, 2)``
float32 (u, v) pixels; disparity ``(H, W)`` float32 pixels; masks ``(H, W)``
bool; poses ``(4, 4)`` float64. Every writer is atomic (temporary file in the
same folder, then ``os.replace``) and creates parent folders. A missing file
raises ``InputError(path, "no such file")``; a malformed one
``FormatError(path, problem)``. No torch here.
"""

from effiscene.io.atomic import atomic_write_bytes, atomic_write_text, check_file
from effiscene.io.calib import (
    StereoCalib,
    calib_from_projections,
    read_calib,
    write_calib_cam_to_cam,
    write_calib_txt,
)
from effiscene.io.flo import read_flo, write_flo
from effiscene.io.images import read_image, write_image
from effiscene.io.kitti_png import read_disp_png, read_flow_png, write_disp_png, write_flow_png
from effiscene.io.pfm import read_pfm, write_pfm
from effiscene.io.poses import read_pose_3x4, read_poses, write_pose_3x4, write_poses

__all__ = [
    "read_image",
    "write_image",
    "read_flow_png",
    "write_flow_png",
    "read_disp_png",
    "write_disp_png",
    "StereoCalib",
    "read_calib",
    "calib_from_projections",
    "write_calib_cam_to_cam",
    "write_calib_txt",
    "read_poses",
    "write_poses",
    "read_pose_3x4",
    "write_pose_3x4",
    "read_flo",
    "write_flo",
    "read_pfm",
    "write_pfm",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_file",
]

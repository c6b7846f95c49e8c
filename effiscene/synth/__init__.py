"""Synthetic street scenes with exact ground truth, in the KITTI layouts.

A stereo rig with KITTI's intrinsics (scaled to the requested size) and a
0.54 m baseline drives through a street of textured planes and boxes
(buildings, parked and moving cars) that is ray cast per pixel in numpy.
Textures are the photographs shipped inside scikit-image. Ground truth is
exact: flow (occ / noc), disparity (occ / noc), moving-object map, camera
pose ``T_t1_t``; see :func:`render_pair`. A second scene family,
:func:`render_layers` (:mod:`effiscene.synth.layers`), puts photographs on
planes, boxes and curved sheets from close range to far, seen by a rig moving
in 6-DoF, some layers moving on their own; same renderer, same ground truth. A third,
:func:`render_photo_stereo` (:mod:`effiscene.synth.photo_stereo`), draws still stereo pairs of real
photographs on slanted planes and thin bars in the image, for DepthCNN's stereo loss.

- :func:`render_pair` ``(index, seed, size=(375, 1242)) -> SynthPair``
- :func:`render_layers` ``(index, seed, size=(375, 1242)) -> SynthPair``
- :func:`render_photo_stereo` ``(index, seed, size=(375, 1242)) -> SynthPair``
- :func:`write_kitti2015` ``(root, n, seed, size, workers, progress, start, family)``
- :func:`write_odometry` ``(root, frames, seed, size)``
"""

from effiscene.synth.layers import render_layers
from effiscene.synth.photo_stereo import render_photo_stereo
from effiscene.synth.odometry import odometry_trajectory, render_odometry_frame, write_odometry
from effiscene.synth.render import SynthPair, render_pair
from effiscene.synth.scene import BASELINE, kitti_intrinsics
from effiscene.synth.writer import parse_size, write_kitti2015, write_pair

__all__ = [
    "SynthPair",
    "render_pair",
    "render_layers",
    "render_photo_stereo",
    "write_kitti2015",
    "write_pair",
    "write_odometry",
    "odometry_trajectory",
    "render_odometry_frame",
    "kitti_intrinsics",
    "parse_size",
    "BASELINE",
]

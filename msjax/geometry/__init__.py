"""Geometry layer: quaternions, SO(3)/SE(3), cameras, triangulation, epipolar, PnP, RANSAC.

Imports nothing else of msjax (STYLE.md "Layout").
"""

from msjax.geometry import camera, quaternion, se3, so3
from msjax.geometry.camera import PinholeCamera, StereoRig, project, project_stereo, unproject
from msjax.geometry.se3 import Pose

__all__ = [
    "PinholeCamera",
    "Pose",
    "StereoRig",
    "camera",
    "project",
    "project_stereo",
    "quaternion",
    "se3",
    "so3",
    "unproject",
]

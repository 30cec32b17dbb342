"""Geometry layer: quaternions, SO(3)/SE(3), cameras, triangulation, epipolar, PnP, RANSAC.

Imports nothing else of msjax (STYLE.md "Layout"). Conventions: DESIGN.md §2 and each module's
docstring (Hamilton `[w, x, y, z]` quaternions, right perturbations, `Pose` = rotation matrix
and translation with `x_a = R x_b + t`, OpenCV camera frames).
"""

from msjax.geometry import (
    alignment,
    camera,
    epipolar,
    pnp,
    problems,
    quaternion,
    ransac,
    se3,
    so3,
    triangulation,
)
from msjax.geometry.alignment import Similarity, umeyama
from msjax.geometry.camera import PinholeCamera, StereoRig, project, project_stereo, unproject
from msjax.geometry.epipolar import (
    decompose_essential,
    eight_point,
    essential_from_pose,
    fundamental_from_essential,
    recover_pose,
)
from msjax.geometry.pnp import P3PSolutions, dlt_pnp, p3p, refine_gauss_newton
from msjax.geometry.ransac import (
    RansacResult,
    RansacStatus,
    achieved_confidence,
    pnp_ransac,
    required_iterations,
)
from msjax.geometry.se3 import Pose
from msjax.geometry.triangulation import stereo_depth, triangulate_dlt, triangulate_stereo

__all__ = [
    "P3PSolutions",
    "PinholeCamera",
    "Pose",
    "RansacResult",
    "RansacStatus",
    "Similarity",
    "StereoRig",
    "achieved_confidence",
    "alignment",
    "camera",
    "decompose_essential",
    "dlt_pnp",
    "eight_point",
    "epipolar",
    "essential_from_pose",
    "fundamental_from_essential",
    "p3p",
    "pnp",
    "pnp_ransac",
    "problems",
    "project",
    "project_stereo",
    "quaternion",
    "ransac",
    "recover_pose",
    "refine_gauss_newton",
    "required_iterations",
    "se3",
    "so3",
    "stereo_depth",
    "triangulate_dlt",
    "triangulate_stereo",
    "triangulation",
    "umeyama",
    "unproject",
]

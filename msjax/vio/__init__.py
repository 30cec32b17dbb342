"""VIO layer: the frame-to-frame stereo VO back-end and the pipeline that feeds the ESKF.

Imports geometry, ba, filters, vision and data (STYLE.md "Layout"); DESIGN.md §7.
"""

from msjax.vio import (
    body_motion,
    configs,
    estimator,
    graph,
    gyro_check,
    params,
    pipeline,
    selfinit,
    stereo_vo,
    visual,
    vo_runner,
)
from msjax.vio.configs import CameraConfig
from msjax.vio.estimator import Estimator, FrameEstimate
from msjax.vio.params import VioParams
from msjax.vio.pipeline import CONFIGS, run_sequence
from msjax.vio.stereo_vo import MotionEstimate, VoOptions, VOStatus, estimate_motion

__all__ = [
    "CONFIGS",
    "CameraConfig",
    "Estimator",
    "FrameEstimate",
    "MotionEstimate",
    "VOStatus",
    "VoOptions",
    "body_motion",
    "VioParams",
    "estimate_motion",
    "gyro_check",
    "configs",
    "estimator",
    "graph",
    "params",
    "pipeline",
    "run_sequence",
    "selfinit",
    "stereo_vo",
    "visual",
    "vo_runner",
]

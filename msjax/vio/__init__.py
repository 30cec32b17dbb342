"""VIO layer: the frame-to-frame stereo VO back-end and the pipeline that feeds the ESKF.

Imports geometry, ba, filters, vision and data (STYLE.md "Layout"); DESIGN.md §7.
"""

from msjax.vio import params, pipeline, report, stereo_vo, visual
from msjax.vio.params import VioParams
from msjax.vio.pipeline import CONFIGS, run_sequence
from msjax.vio.stereo_vo import MotionEstimate, VOStatus, estimate_motion

__all__ = [
    "CONFIGS",
    "MotionEstimate",
    "VOStatus",
    "VioParams",
    "estimate_motion",
    "params",
    "pipeline",
    "report",
    "run_sequence",
    "stereo_vo",
    "visual",
]

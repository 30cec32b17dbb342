"""VIO layer: frame-to-frame stereo VO back-end (and the pipeline that feeds the ESKF).

Imports geometry, ba and filters (STYLE.md "Layout"); DESIGN.md §7.
"""

from msjax.vio import stereo_vo
from msjax.vio.stereo_vo import MotionEstimate, VOStatus, adjoint, estimate_motion

__all__ = ["MotionEstimate", "VOStatus", "adjoint", "estimate_motion", "stereo_vo"]

# The VIO pipeline (helper "pipeline"): front-end + batched VO + INS + ESKF + evaluation.
from msjax.vio import pipeline  # noqa: E402
from msjax.vio.pipeline import CONFIGS, run_sequence  # noqa: E402

__all__ += ["CONFIGS", "pipeline", "run_sequence"]

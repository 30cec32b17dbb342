"""msjax: multi-spectral visual-inertial odometry as pure, differentiable JAX functions."""

from msjax import ba, data, errors, eval, filters, geometry, kinematics, nets, vio, vision
from msjax.version import __version__

__all__ = [
    "__version__", "ba", "data", "errors", "eval", "filters", "geometry", "kinematics", "nets",
    "vio", "vision",
]

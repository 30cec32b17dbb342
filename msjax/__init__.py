"""msjax: multi-spectral visual-inertial odometry as pure, differentiable JAX functions."""

from msjax import ba, data, errors, eval, filters, geometry, kinematics, nets, vio, vision

__version__ = "0.1.0"
__all__ = [
    "__version__", "ba", "data", "errors", "eval", "filters", "geometry", "kinematics", "nets",
    "vio", "vision",
]

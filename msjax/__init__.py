"""msjax: multi-spectral visual-inertial odometry as pure, differentiable JAX functions."""

from msjax import data, eval, filters, geometry

__version__ = "0.1.0"
__all__ = ["__version__", "data", "eval", "filters", "geometry"]

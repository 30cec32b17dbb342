"""Bundle-adjustment layer: robust kernels, least-squares covariance, motion-only BA.

Imports only `msjax.geometry` (STYLE.md "Layout"). Conventions: DESIGN.md §2 and §6
(world-to-camera poses `x_c = R x_w + t`, right perturbations `T = T̂ · Exp(δ)`, `δ = [rho, phi]`).
"""

from msjax.ba import covariance, motion_only, robust
from msjax.ba.covariance import CovarianceStatus, from_hessian, from_information, gauss_newton
from msjax.ba.motion_only import BAResult, BAStatus, solve
from msjax.ba.robust import Kernel, cauchy, huber

__all__ = [
    "BAResult",
    "BAStatus",
    "CovarianceStatus",
    "Kernel",
    "cauchy",
    "covariance",
    "from_hessian",
    "from_information",
    "gauss_newton",
    "huber",
    "motion_only",
    "robust",
    "solve",
]

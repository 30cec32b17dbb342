"""Covariance of a least-squares estimate: Gauss-Newton `(JᵀWJ)⁻¹` and the full Hessian.

For residuals `e(x)` whitened to unit variance (divided by their standard deviation) and
robust weights `W = diag(w)`, the Gauss-Newton information at the optimum is `A = JᵀWJ`,
`J = ∂e/∂x` (thesis §3.2; Hartley & Zisserman 2004 §5.2.3; Triggs et al. 2000 §10). The
covariance is `A⁻¹`, computed by a Cholesky solve (never an explicit inverse) and symmetrised,
optionally scaled by the residual variance `s² = SSE / (m - n)` (a posteriori variance factor;
`SSE = Σ w e²` over the m valid residual rows, n parameters) when the noise level is unknown.

Validity (`CovarianceStatus`): `A` is symmetric, finite, has a positive diagonal, and the
eigenvalues of its Jacobi scaling `D^-1/2 A D^-1/2` (`D = diag(A)`) satisfy
`λ_min > eps · λ_max` (eps = sqrt(machine epsilon) by default, so the inverse is accurate to
about sqrt(eps) relative, whatever the units of the parameters); otherwise the covariance
returned is `invalid_variance · I` (finite, very uncertain) with the status saying why.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.status import Code, Status

INVALID_VARIANCE = 1e6
"""Variance (in the parameters' units²) on the diagonal of an invalid covariance."""


class CovarianceStatus(Status):
    """Validity of a covariance; compare with `==`: `status == CovarianceStatus.ok`."""

    ok = Code(0, "")
    not_symmetric = Code(1, "The information matrix is not symmetric (or not finite).")
    singular = Code(2, "The information matrix has an eigenvalue <= eps * largest (or negative).")


def _default_eps(dtype) -> float:
    return float(np.sqrt(np.finfo(dtype).eps))


def from_information(
    information: Float[ArrayLike, "n n"],
    *,
    eps: float | None = None,
    invalid_variance: float = INVALID_VARIANCE,
) -> tuple[Float[Array, "n n"], Int[Array, ""]]:
    """Covariance `A⁻¹` of an information matrix `A` by Cholesky, with the eigenvalue check.

    Args:
        information: (n, n) symmetric positive definite information (inverse covariance).
        eps: relative eigenvalue floor; default sqrt(machine epsilon) of the dtype.
        invalid_variance: diagonal of the covariance returned when `A` is not valid.

    Returns:
        `(cov, status)`: the symmetrised inverse, or `invalid_variance · I` with status
        `not_symmetric` / `singular` (see the module note). Never NaN.
    """
    a = jnp.asarray(information)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"information must be a square (n, n) matrix, got {a.shape}")
    dtype = a.dtype if jnp.issubdtype(a.dtype, jnp.floating) else jnp.result_type(float)
    a = a.astype(dtype)
    eps = _default_eps(dtype) if eps is None else eps
    n = a.shape[0]
    eye = jnp.eye(n, dtype=dtype)
    finite = jnp.all(jnp.isfinite(a))
    a = jnp.where(finite, a, eye)
    amax = jnp.max(jnp.abs(a))
    symmetric = jnp.all(jnp.abs(a - a.T) <= 1e2 * jnp.finfo(dtype).eps * amax) & finite
    sym = 0.5 * (a + a.T)
    # Conditioning of the Jacobi-scaled matrix D^-1/2 A D^-1/2 (unit diagonal): Cholesky's
    # relative accuracy is invariant to that scaling (van der Sluis 1969), so a parameter
    # vector of mixed units (metres and radians, BA's far points) is judged by its correlations,
    # not by its units. Unscaled, a well-posed float32 stereo VO problem at 40 m had
    # λ_min / λ_max = 1.6e-4 < sqrt(eps32) = 3.5e-4 and was refused.
    diag = jnp.diagonal(sym)
    positive = jnp.all(diag > 0)
    root = jnp.sqrt(jnp.where(positive, diag, 1.0))
    lam = jnp.linalg.eigvalsh(sym / (root[:, None] * root[None, :]))
    regular = positive & (lam[0] > eps * lam[-1]) & (lam[-1] > 0)
    good = symmetric & regular
    # The unused branch still runs under jit; factor the identity there so it stays finite.
    chol = jax.scipy.linalg.cho_factor(jnp.where(good, sym, eye), lower=True)
    cov = jax.scipy.linalg.cho_solve(chol, eye)
    cov = 0.5 * (cov + cov.T)
    good = good & jnp.all(jnp.isfinite(cov))
    cov = jnp.where(good, cov, invalid_variance * eye)
    status = jnp.where(
        symmetric,
        jnp.where(good, CovarianceStatus.ok, CovarianceStatus.singular),
        CovarianceStatus.not_symmetric,
    )
    return cov, status


def gauss_newton(
    jacobian: Float[ArrayLike, "m n"],
    residuals: Float[ArrayLike, " m"],
    *,
    weights: Float[ArrayLike, " m"] | None = None,
    mask: Bool[ArrayLike, " m"] | None = None,
    scale_by_residuals: bool = False,
    eps: float | None = None,
    invalid_variance: float = INVALID_VARIANCE,
) -> tuple[Float[Array, "n n"], Int[Array, ""]]:
    """Gauss-Newton covariance `s² (JᵀWJ)⁻¹` of a least-squares estimate.

    Args:
        jacobian: (m, n) `J = ∂e/∂x` of the whitened residuals at the optimum.
        residuals: (m,) whitened residuals `e` at the optimum (used for `s²`).
        weights: (m,) robust (IRLS) weights `w >= 0`; None means all 1.
        mask: (m,) which rows are real observations; None means all. Masked rows are dropped.
        scale_by_residuals: multiply by `s² = Σ w e² / (m_valid - n)` (the a posteriori
            variance factor; 1 when `m_valid <= n`). Off: the whitening is trusted.
        eps, invalid_variance: as in `from_information`.

    Returns:
        `(cov, status)` of `from_information(JᵀWJ)`, times `s²` when asked. Never NaN.
    """
    j = jnp.asarray(jacobian)
    if j.ndim != 2:
        raise ValueError(f"jacobian must be (m, n), got {j.shape}")
    m, n = j.shape
    e = jnp.asarray(residuals, dtype=j.dtype)
    if e.shape != (m,):
        raise ValueError(f"residuals must be ({m},) like the jacobian's rows, got {e.shape}")
    w = jnp.ones((m,), j.dtype) if weights is None else jnp.asarray(weights, j.dtype)
    valid = jnp.ones((m,), bool) if mask is None else jnp.asarray(mask, bool)
    if w.shape != (m,) or valid.shape != (m,):
        raise ValueError(f"weights and mask must be ({m},), got {w.shape} and {valid.shape}")
    valid = valid & jnp.isfinite(e) & jnp.all(jnp.isfinite(j), axis=1) & jnp.isfinite(w)
    w = jnp.where(valid, w, 0.0)
    j = jnp.where(valid[:, None], j, 0.0)
    e = jnp.where(valid, e, 0.0)
    info = (j * w[:, None]).T @ j
    cov, status = from_information(info, eps=eps, invalid_variance=invalid_variance)
    if scale_by_residuals:
        dof = jnp.sum(valid) - n
        s2 = jnp.where(dof > 0, jnp.sum(w * e * e) / jnp.maximum(dof, 1).astype(j.dtype), 1.0)
        cov = jnp.where(status == CovarianceStatus.ok, s2 * cov, cov)
    return cov, status


def from_hessian(
    cost: Callable[..., Float[Array, ""]],
    x: Float[ArrayLike, " n"],
    *args,
    eps: float | None = None,
    invalid_variance: float = INVALID_VARIANCE,
) -> tuple[Float[Array, "n n"], Int[Array, ""]]:
    """Covariance from the full Hessian of a cost `½ Σ rho(e²)` at its minimum `x`.

    Args:
        cost: scalar function `cost(x, *args)` equal to half the sum of (robust) squared
            whitened residuals, so that its Hessian is the information (Fisher) matrix.
        x: (n,) the minimiser.
        *args: passed to `cost`.

    Returns:
        `(cov, status)` of `from_information(jax.hessian(cost)(x, *args))`. It includes the
        second-order terms that Gauss-Newton drops (residual curvature and, for robust kernels,
        `rho''`), so the two agree when the residuals at the optimum are small.
    """
    h = jax.hessian(cost)(jnp.asarray(x), *args)
    return from_information(h, eps=eps, invalid_variance=invalid_variance)

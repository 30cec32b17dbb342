"""Filter consistency: NEES, its average over Monte-Carlo runs, and the chi-square band.

Bar-Shalom 2001 §5.4: `nees` by a Cholesky solve, `anees` over runs, and `chi2_band` for the
ANEES of N consistent runs (the quantile is `msjax.filters.gate.chi2_ppf`, which
`msjax.eval.metrics` re-exports with these names).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.filters.gate import chi2_ppf


class NeesResult(NamedTuple):
    """Normalised estimation error squared per sample.

    Attributes:
        values: (...,) `eᵀ P⁻¹ e`; 0 where `valid` is False.
        valid: (...,) the covariance was symmetric positive definite and everything finite.
    """

    values: Float[Array, "*b"]
    valid: Bool[Array, "*b"]


# --------------------------------------------------------------------------- NEES


def nees(
    errors: Float[ArrayLike, "*b d"], covariances: Float[ArrayLike, "*b d d"]
) -> NeesResult:
    """Normalised estimation error squared `eᵀ P⁻¹ e` by a Cholesky solve (Bar-Shalom 2001 §5.4).

    Args:
        errors: (..., d) estimation errors `x̂ - x` (any consistent units).
        covariances: (..., d, d) the estimator's covariances of those errors.

    Returns:
        A `NeesResult`; where P is not symmetric positive definite (or anything is non-finite)
        the value is 0 and `valid` False, with finite gradients everywhere.
    """
    e = jnp.asarray(errors)
    p = jnp.asarray(covariances)
    if e.ndim < 1 or p.shape[-2:] != (e.shape[-1], e.shape[-1]) or p.shape[:-2] != e.shape[:-1]:
        raise ValueError(
            f"errors (..., d) and covariances (..., d, d) disagree: {e.shape}, {p.shape}"
        )
    d = e.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(d, dtype=p.dtype), p.shape)
    sym = jnp.max(jnp.abs(p - jnp.swapaxes(p, -1, -2)), axis=(-1, -2)) <= 1e3 * jnp.finfo(
        p.dtype
    ).eps * jnp.max(jnp.abs(p), axis=(-1, -2))
    chol0 = jnp.linalg.cholesky(jax.lax.stop_gradient(jnp.where(jnp.isfinite(p), p, 0.0)))
    valid = sym & jnp.all(jnp.isfinite(chol0), axis=(-1, -2)) & jnp.all(jnp.isfinite(e), -1)
    valid = valid & jnp.all(jnp.isfinite(p), axis=(-1, -2))
    p_safe = jnp.where(valid[..., None, None], p, eye)
    e_safe = jnp.where(valid[..., None], e, 0.0)
    chol = jnp.linalg.cholesky(p_safe)
    z = jax.scipy.linalg.solve_triangular(chol, e_safe[..., None], lower=True)[..., 0]
    return NeesResult(jnp.where(valid, jnp.sum(z * z, axis=-1), 0.0), valid)


def anees(
    nees_values: Float[ArrayLike, "*runs n"], *, mask: Bool[ArrayLike, "*runs n"] | None = None
) -> Float[Array, " n"]:
    """Average NEES over Monte-Carlo runs at each time step (Bar-Shalom 2001 eq. 5.4.2-5).

    Args:
        nees_values: (runs, n) NEES per run and time step, or (n,) for a single run.
        mask: which values count (e.g. `NeesResult.valid`); default all.

    Returns:
        (n,) the mean over runs (0 where no run counts). Compare with `chi2_band(d, runs)`.
    """
    v = jnp.asarray(nees_values)
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2:
        raise ValueError(f"nees_values must have shape (runs, n) or (n,), got {v.shape}")
    m = jnp.ones(v.shape, bool) if mask is None else jnp.asarray(mask, bool).reshape(v.shape)
    count = jnp.sum(m, axis=0)
    return jnp.sum(jnp.where(m, v, 0.0), axis=0) / jnp.maximum(count, 1).astype(v.dtype)


def chi2_band(
    dof: int, num_runs: int, *, confidence: float = 0.95
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Two-sided band of the ANEES of `num_runs` consistent runs (Bar-Shalom 2001 §5.4.2).

    `N · ANEES ~ chi²(dof · N)`, so the band is `[F⁻¹(a/2), F⁻¹(1 - a/2)] / N` with
    `a = 1 - confidence` and F the chi-square CDF with `dof · N` degrees of freedom.

    Args:
        dof: dimension d of the error state compared.
        num_runs: number N of Monte-Carlo runs averaged.
        confidence: probability mass inside the band.

    Returns:
        `(lower, upper)` as 0-d arrays.
    """
    if dof < 1 or num_runs < 1 or not 0.0 < confidence < 1.0:
        raise ValueError(f"need dof >= 1, num_runs >= 1, 0 < confidence < 1: {dof}, "
                         f"{num_runs}, {confidence}")
    a = 1.0 - confidence
    q = chi2_ppf(jnp.asarray([0.5 * a, 1.0 - 0.5 * a]), jnp.asarray(float(dof * num_runs)))
    return q[0] / num_runs, q[1] / num_runs

"""The chi-square gate of filter measurements: `chi2_ppf`, the quantile that sets it.

A measurement of dimension m whose normalised innovation squared exceeds `chi2_ppf(p, m)` is
refused with probability `1 - p` when the filter is consistent (`eskf.update(gate=)`, the
pipeline's VO gate, `faults`). `msjax.eval.metrics` uses the same quantile for its consistency
bands.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Real


@jax.jit
def chi2_ppf(p: Float[ArrayLike, "*#b"], dof: Real[ArrayLike, "*#b"]) -> Float[Array, "..."]:
    """Chi-square quantile `F⁻¹(p; dof)` by bisection on `F(x) = P(dof/2, x/2)` (`gammainc`).

    Bisection on `[0, dof + 40 sqrt(2 dof) + 100]` (beyond any quantile with `p <= 1 - 1e-16`)
    for a fixed 160 halvings, i.e. to the last bit in float64 and float32; jit- and vmap-able.

    Args:
        p: probabilities in (0, 1); 0 maps to 0, 1 to the bracket's upper end.
        dof: degrees of freedom, > 0.

    Returns:
        The quantiles x with `F(x) = p`.
    """
    p = jnp.asarray(p)
    p = p if jnp.issubdtype(p.dtype, jnp.floating) else p.astype(jnp.result_type(float))
    k = jnp.asarray(dof, p.dtype)
    p, k = jnp.broadcast_arrays(p, k)
    k = jnp.maximum(k, jnp.finfo(p.dtype).tiny)
    lo = jnp.zeros_like(p)
    hi = k + 40.0 * jnp.sqrt(2.0 * k) + 100.0

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        below = jax.scipy.special.gammainc(0.5 * k, 0.5 * mid) < p
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 160, body, (lo, hi))
    return 0.5 * (lo + hi)

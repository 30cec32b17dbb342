"""Robust kernels for least squares, as functions of the squared residual norm.

A kernel maps the squared norm `s = ||e||²` of one observation's residual (pixels², or any unit)
to a robust cost `rho(s)` and its IRLS weight `w(s) = rho'(s)`; the robust problem minimises
`sum_i rho(s_i)` (Triggs et al. 2000, "Bundle adjustment — a modern synthesis", §3.3; the
convention of Ceres' `LossFunction`). Both kernels equal `s` near zero (`rho(s) ~ s`, `w ~ 1`),
so a problem without outliers gives the least-squares solution; `scale` (same unit as `e`) is
where the kernel starts to down-weight.

For a solver of plain sums of squares, `sqrt_weight(s) = sqrt(rho(s) / s)` scales a residual
vector `e` into `ẽ = sqrt_weight(s) e` with `||ẽ||² = rho(s)` exactly ("square-rooted" robust
residuals), finite and smooth at `s = 0` (also in gradients).
"""

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

_SMALL = 1e-6
"""Below this `s / scale²` the Cauchy ratios use their Taylor series (error ~ 1e-18)."""


class Kernel(NamedTuple):
    """Value and IRLS weight of a robust kernel at squared norms `s` (same shape as `s`)."""

    rho: Float[Array, "*b"]
    weight: Float[Array, "*b"]


def _checked(sq: ArrayLike, scale: ArrayLike) -> tuple[Array, Array]:
    s = jnp.asarray(sq)
    if not jnp.issubdtype(s.dtype, jnp.floating):
        s = s.astype(jnp.result_type(float))
    c = jnp.asarray(scale, dtype=s.dtype)
    if c.ndim != 0:
        raise ValueError(f"scale must be a scalar, got shape {c.shape}")
    return jnp.where(s < 0, 0.0, s), c  # not maximum: its gradient at s = 0 is 1/2


def huber(sq: Float[ArrayLike, "*b"], scale: Float[ArrayLike, ""] = 1.0) -> Kernel:
    """Huber kernel on the squared norm: quadratic up to `scale`, then linear in the norm.

    Args:
        sq: squared residual norms `s >= 0` (negative values are clamped to 0).
        scale: `c > 0`, the norm at which the kernel turns linear (unit of the residuals).

    Returns:
        `rho(s) = s` for `s <= c²`, else `2 c sqrt(s) - c²`; `weight = 1` resp. `c / sqrt(s)`
        (Huber 1964; continuous with a continuous first derivative at `s = c²`).
    """
    s, c = _checked(sq, scale)
    inside = s <= c * c
    root = jnp.sqrt(jnp.where(inside, c * c, s))  # double-where: no sqrt(0) gradient
    rho = jnp.where(inside, s, 2.0 * c * root - c * c)
    return Kernel(rho, jnp.where(inside, jnp.ones_like(s), c / root))


def cauchy(sq: Float[ArrayLike, "*b"], scale: Float[ArrayLike, ""] = 1.0) -> Kernel:
    """Cauchy (Lorentzian) kernel on the squared norm.

    Args:
        sq: squared residual norms `s >= 0`.
        scale: `c > 0` (unit of the residuals).

    Returns:
        `rho(s) = c² ln(1 + s / c²)`, `weight = 1 / (1 + s / c²)` (Triggs et al. 2000 §3.3).
    """
    s, c = _checked(sq, scale)
    c2 = c * c
    return Kernel(c2 * jnp.log1p(s / c2), 1.0 / (1.0 + s / c2))


def squared(sq: Float[ArrayLike, "*b"], scale: Float[ArrayLike, ""] = 1.0) -> Kernel:
    """The non-robust kernel `rho(s) = s`, `weight = 1` (`scale` unused; same signature)."""
    s, _ = _checked(sq, scale)
    return Kernel(s, jnp.ones_like(s))


KERNELS = {"huber": huber, "cauchy": cauchy, None: squared}
"""Kernel by the name the solvers take as `robust=` (`None`: plain least squares)."""


def get(name: str | None):
    """The kernel function named `name` ("huber", "cauchy" or None); ValueError otherwise."""
    if name not in KERNELS:
        raise ValueError(f"robust must be one of 'huber', 'cauchy', None; got {name!r}")
    return KERNELS[name]


def sqrt_weight(
    name: str | None, sq: Float[ArrayLike, "*b"], scale: Float[ArrayLike, ""] = 1.0
) -> Float[Array, "*b"]:
    """`sqrt(rho(s) / s)`: the factor that turns a residual into a square-rooted robust one.

    Finite and smooth at `s = 0`, where it is 1 (both kernels are `s` to first order): Huber's
    ratio is exactly 1 inside `c²`; Cauchy's `ln(1 + x) / x` uses `1 - x/2 + x²/3` below
    `x = 1e-6` (double-where, so gradients stay finite).
    """
    s, c = _checked(sq, scale)
    if name is None:
        return jnp.ones_like(s)
    if name == "huber":
        inside = s <= c * c
        safe = jnp.where(inside, c * c, s)
        return jnp.where(inside, 1.0, jnp.sqrt(2.0 * c / jnp.sqrt(safe) - c * c / safe))
    if name == "cauchy":
        x = s / (c * c)
        small = x < _SMALL
        xs = jnp.where(small, 1.0, x)
        ratio = jnp.where(small, 1.0 - x / 2.0 + x * x / 3.0, jnp.log1p(xs) / xs)
        return jnp.sqrt(ratio)
    raise ValueError(f"robust must be one of 'huber', 'cauchy', None; got {name!r}")


NAMES = (None, "huber", "cauchy")
"""Kernel names in the order of `index` / `select` (0: plain least squares)."""


def index(name: str | None) -> int:
    """Position of kernel `name` in `NAMES`; ValueError naming `robust` otherwise."""
    if name not in NAMES:
        raise ValueError(f"robust must be one of 'huber', 'cauchy', None; got {name!r}")
    return NAMES.index(name)


def select(
    kernel: Int[ArrayLike, ""], sq: Float[ArrayLike, "*b"], scale: Float[ArrayLike, ""] = 1.0
) -> tuple[Kernel, Float[Array, "*b"]]:
    """Kernel `NAMES[kernel]` and its `sqrt_weight` at `sq`, for a traced kernel index.

    Args:
        kernel: scalar int, an `index` (0 squared, 1 Huber, 2 Cauchy); other values give Cauchy.
        sq: squared residual norms `s >= 0`.
        scale: `c > 0`, as in `huber` / `cauchy`.

    Returns:
        `(Kernel(rho, weight), sqrt_weight)`, each shaped like `sq`. Every branch is finite for
        finite `s >= 0` (and has finite gradients), so the `jnp.where` picks stay NaN-free.
    """
    s, c = _checked(sq, scale)
    k = jnp.asarray(kernel)
    if k.ndim != 0:
        raise ValueError(f"kernel must be a scalar index, got shape {k.shape}")
    kernels = [KERNELS[name](s, c) for name in NAMES]
    roots = [sqrt_weight(name, s, c) for name in NAMES]

    def pick(xs):
        return jnp.where(k == 0, xs[0], jnp.where(k == 1, xs[1], xs[2]))

    rho = pick([q.rho for q in kernels])
    return Kernel(rho, pick([q.weight for q in kernels])), pick(roots)

"""Array helpers shared by the geometry modules and the filters (float conversion, shape checks)."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike

from msjax.errors import InputError


def small_angle_threshold(dtype) -> float:
    """Squared-angle threshold below which Taylor branches are used.

    Chosen so that both the Taylor series (truncated after the theta^4 term, error ~ theta^6)
    and the closed forms (cancellation error ~ eps / theta^2 in the worst coefficient) stay at
    the dtype's precision: theta < 1e-3 in float64, theta < 3e-2 in float32.
    """
    return 1e-6 if jnp.dtype(dtype) == jnp.float64 else 1e-3


def as_float(x: ArrayLike) -> Array:
    """`x` as a floating-point array (integers promoted to the default float dtype)."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def check_last_dims(name: str, x: Array, dims: tuple[int, ...]) -> None:
    """Raise `InputError` (a `ValueError`) naming `name` unless `x.shape` ends with `dims`
    (at trace time)."""
    k = len(dims)
    if x.ndim < k or tuple(x.shape[x.ndim - k :]) != dims:
        want = "(..., " + ", ".join(str(d) for d in dims) + ")"
        raise InputError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis, written out (faster than `jnp.cross` for 3-vectors)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def matvec(m: Array, v: Array) -> Array:
    """`m @ v` for (..., 3, 3) by (..., 3) with equal batch shapes, written out."""
    return jnp.stack(
        [
            m[..., 0, 0] * v[..., 0] + m[..., 0, 1] * v[..., 1] + m[..., 0, 2] * v[..., 2],
            m[..., 1, 0] * v[..., 0] + m[..., 1, 1] * v[..., 1] + m[..., 1, 2] * v[..., 2],
            m[..., 2, 0] * v[..., 0] + m[..., 2, 1] * v[..., 1] + m[..., 2, 2] * v[..., 2],
        ],
        axis=-1,
    )


def lead(a: Array, ndim: int) -> Array:
    """`a` with leading singleton axes added until it has `ndim` axes (explicit broadcasting)."""
    return a.reshape((1,) * (ndim - a.ndim) + a.shape) if a.ndim < ndim else a

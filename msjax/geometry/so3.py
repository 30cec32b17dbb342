"""The rotation group SO(3) on 3x3 matrices, with rotation vectors as the tangent space.

Conventions (DESIGN.md §2): `R_wb` maps body vectors into the world; tangent vectors are
rotation vectors `w = theta u` in radians; perturbations are local (right),
`R = R̂ Exp(δθ)`. The right Jacobian satisfies `Exp(w + δ) ≈ Exp(w) Exp(J_r(w) δ)` and the left
Jacobian `Exp(w + δ) ≈ Exp(J_l(w) δ) Exp(w)` (Solà, Deray, Atchuthan 2018, eq. 143-146;
Barfoot 2017 §7.1.5). Every function broadcasts over leading axes, and the small-angle branches
are Taylor series selected with the double-`where` trick, so values *and gradients* are finite
and exact at zero rotation.
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry import quaternion
from msjax.geometry.arrays import as_float, check_last_dims, small_angle_threshold


def hat(w: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Skew-symmetric matrix `[w]x` with `[w]x v = w x v`."""
    w = as_float(w)
    check_last_dims("w", w, (3,))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def vee(m: Float[ArrayLike, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Inverse of `hat`: the vector of the antisymmetric part of `m`."""
    m = as_float(m)
    check_last_dims("m", m, (3, 3))
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def _combine(a: Array, b: Array, c: Array, w: Array) -> Array:
    """`a I + b [w]x + c w wᵀ` for (...,) coefficients and (..., 3) vectors."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    bx, by, bz = b * x, b * y, b * z
    cx, cy, cz = c * x, c * y, c * z
    rows = [
        [a + cx * x, cx * y - bz, cx * z + by],
        [cy * x + bz, a + cy * y, cy * z - bx],
        [cz * x - by, cz * y + bx, a + cz * z],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _coefficients(w: Array):
    """theta², and the safe theta with its small-angle mask, for the Taylor branches."""
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < small_angle_threshold(w.dtype)
    theta = jnp.sqrt(jnp.where(small, 1.0, t2))
    return t2, theta, small


def _sin_cos_terms(w: Array):
    """A = sin t / t, B = (1 - cos t) / t², C = (t - sin t) / t³ and cos t, NaN-safe."""
    t2, theta, small = _coefficients(w)
    safe_t2 = jnp.where(small, 1.0, t2)
    s, c = jnp.sin(theta), jnp.cos(theta)
    sh = jnp.sin(0.5 * theta)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, s / theta)
    # 1 - cos t = 2 sin²(t/2) avoids cancellation at small t.
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * sh * sh / safe_t2)
    cc = jnp.where(
        small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (theta - s) / (safe_t2 * theta)
    )
    cos_t = jnp.where(small, 1.0 - t2 / 2.0 + t2 * t2 / 24.0, c)
    return t2, a, b, cc, cos_t


def exp(w: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """Rotation matrix `Exp(w) = cos t I + (sin t / t) [w]x + ((1 - cos t) / t²) w wᵀ`.

    Rodrigues' formula (Solà 2017 eq. 77), with `t = |w|`.
    """
    w = as_float(w)
    check_last_dims("w", w, (3,))
    _, a, b, _, cos_t = _sin_cos_terms(w)
    return _combine(cos_t, a, b, w)


def is_rotation(r: Float[ArrayLike, "*b 3 3"], tol: float = 1e-6) -> Bool[Array, "*b"]:
    """Whether `r` is a finite rotation matrix: `max |RᵀR - I| <= tol` and `det R > 0`.

    `tol` bounds the drift accepted (1e-6: float64 products of thousands of rotations, or a
    float32 matrix; a calibration file printed to 7 digits needs ~1e-4). Use it where a matrix
    enters from outside (files, arguments), or to give a status inside jit: `log` and
    `quaternion.from_matrix` assume a rotation and do not check.
    """
    r = as_float(r)
    check_last_dims("r", r, (3, 3))
    gram = jnp.einsum("...ji,...jk->...ik", r, r)
    gram = gram - jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), gram.shape)
    err = jnp.max(jnp.abs(gram), axis=(-2, -1))
    det = jnp.linalg.det(r)
    finite = jnp.all(jnp.isfinite(r), axis=(-2, -1))
    return finite & (err <= tol) & (det > 0)


def log(r: Float[ArrayLike, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Rotation vector `Log(R)` with angle in [0, pi].

    Goes through Shepperd's quaternion and an `atan2`, which stays accurate near pi where the
    textbook `arccos((tr R - 1) / 2)` loses half its digits. A matrix that is no rotation
    (non-finite, a reflection, or `|RᵀR - I|` above `quaternion.FROM_MATRIX_TOL` = 1e-3, e.g.
    `diag(2, 1, 1)` or `2 I`) gives NaN, not a plausible rotation vector; `is_rotation` checks
    a tighter tolerance where a matrix enters from outside.
    """
    r = as_float(r)
    check_last_dims("r", r, (3, 3))
    return quaternion.log(quaternion.from_matrix(r))


def right_jacobian(w: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """`J_r(w) = I - ((1 - cos t) / t²) [w]x + ((t - sin t) / t³) [w]x²`."""
    w = as_float(w)
    check_last_dims("w", w, (3,))
    t2, _, b, c, _ = _sin_cos_terms(w)
    # [w]x² = w wᵀ - t² I.
    return _combine(1.0 - c * t2, -b, c, w)


def left_jacobian(w: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """`J_l(w) = J_r(-w) = I + ((1 - cos t) / t²) [w]x + ((t - sin t) / t³) [w]x²`."""
    w = as_float(w)
    check_last_dims("w", w, (3,))
    t2, _, b, c, _ = _sin_cos_terms(w)
    return _combine(1.0 - c * t2, b, c, w)


def _inverse_coefficient(w: Array):
    """theta² and D = 1/t² - (1 + cos t) / (2 t sin t), valid for |w| < 2 pi."""
    t2, theta, small = _coefficients(w)
    safe_t2 = jnp.where(small, 1.0, t2)
    half = 0.5 * theta
    # (1 + cos t) / sin t = cot(t / 2), finite at t = pi.
    d = jnp.where(
        small,
        1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0,
        1.0 / safe_t2 - jnp.cos(half) / (2.0 * theta * jnp.sin(half)),
    )
    return t2, d


def right_jacobian_inv(w: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """`J_r(w)⁻¹ = I + ½ [w]x + (1/t² - (1 + cos t) / (2 t sin t)) [w]x²`, for |w| < 2 pi."""
    w = as_float(w)
    check_last_dims("w", w, (3,))
    t2, d = _inverse_coefficient(w)
    return _combine(1.0 - d * t2, jnp.full_like(t2, 0.5), d, w)


def left_jacobian_inv(w: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3 3"]:
    """`J_l(w)⁻¹ = J_r(-w)⁻¹ = I - ½ [w]x + (1/t² - (1 + cos t) / (2 t sin t)) [w]x²`."""
    w = as_float(w)
    check_last_dims("w", w, (3,))
    t2, d = _inverse_coefficient(w)
    return _combine(1.0 - d * t2, jnp.full_like(t2, -0.5), d, w)

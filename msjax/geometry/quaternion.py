"""Unit quaternions: Hamilton convention, scalar first `[w, x, y, z]` (DESIGN.md §2).

`q_wb` maps body vectors into the world, `v_w = q_wb ⊗ v_b ⊗ q_wb*`, and composition is
`q_ac = q_ab ⊗ q_bc`. `exp` / `log` are the capitalised maps of Solà 2017 (eq. 101, 105): they go
between a rotation vector `theta * u` (radians) and the unit quaternion
`[cos(theta / 2), sin(theta / 2) u]`. Every function broadcasts over leading axes and is safe, in
value and gradient, at zero rotation.

Bad input is never hidden: a zero or non-finite quaternion is no rotation, and `normalize`,
`log`, `from_matrix` (of a non-finite matrix), `integrate` and `slerp` return NaN for it, so a
caller's finiteness or status check sees it (`normalize_checked` also returns the mask).
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry.arrays import as_float, check_last_dims, cross, small_angle_threshold


def multiply(p: Float[ArrayLike, "*#b 4"], q: Float[ArrayLike, "*#b 4"]) -> Float[Array, "*#b 4"]:
    """Hamilton product `p ⊗ q` (Solà 2017 eq. 12); leading axes broadcast."""
    p, q = as_float(p), as_float(q)
    check_last_dims("p", p, (4,))
    check_last_dims("q", q, (4,))
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: Float[ArrayLike, "*b 4"]) -> Float[Array, "*b 4"]:
    """Conjugate `q*` = `[w, -x, -y, -z]`, the inverse of a unit quaternion."""
    q = as_float(q)
    check_last_dims("q", q, (4,))
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def normalize(q: Float[ArrayLike, "*b 4"]) -> Float[Array, "*b 4"]:
    """`q / |q|`; a zero or non-finite `q` gives NaN in all four components.

    A zero or NaN quaternion is no rotation, so it is not replaced by one (the identity): the
    NaN propagates into whatever uses it, where a finiteness or status check sees it. Callers
    with padded slots mask them first (`jnp.where(mask[..., None], q, identity)`) or use
    `normalize_checked`. `q` is scaled by its largest component before squaring, so any finite
    nonzero `q` (1e-300 or 1e300 alike) normalises; gradients are finite at every such `q`
    (double-`where`: the invalid branch never divides by zero) and zero at invalid ones.
    """
    return normalize_checked(q)[0]


def normalize_checked(
    q: Float[ArrayLike, "*b 4"],
) -> tuple[Float[Array, "*b 4"], Bool[Array, "*b"]]:
    """`(q / |q|, ok)`: `ok` is False (and the quaternion NaN) where `q` is zero or non-finite."""
    q = as_float(q)
    check_last_dims("q", q, (4,))
    big = jnp.max(jnp.abs(q), axis=-1, keepdims=True)
    ok = jnp.isfinite(big) & (big > 0)
    scaled = q / jnp.where(ok, big, 1.0)
    n = jnp.sqrt(jnp.where(ok, jnp.sum(scaled * scaled, axis=-1, keepdims=True), 1.0))
    unit = scaled / n
    return jnp.where(ok, unit, jnp.nan), ok[..., 0]


def is_unit(q: Float[ArrayLike, "*b 4"], tol: float = 1e-6) -> Bool[Array, "*b"]:
    """Whether `q` is finite with `| |q| - 1 | <= tol` (a unit quaternion up to drift `tol`)."""
    q = as_float(q)
    check_last_dims("q", q, (4,))
    n = jnp.sqrt(jnp.sum(q * q, axis=-1))
    return jnp.isfinite(n) & (jnp.abs(n - 1.0) <= tol)


def to_matrix(q: Float[ArrayLike, "*b 4"]) -> Float[Array, "*b 3 3"]:
    """Rotation matrix `R(q)` of a unit quaternion (Solà 2017 eq. 115)."""
    q = as_float(q)
    check_last_dims("q", q, (4,))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = [
        [ww + xx - yy - zz, 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), ww - xx + yy - zz, 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), ww - xx - yy + zz],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def from_matrix(matrix: Float[ArrayLike, "*b 3 3"]) -> Float[Array, "*b 4"]:
    """Unit quaternion of a rotation matrix, by Shepperd's method, with `w >= 0`.

    Of the four algebraically equal formulas (one per largest of `4w², 4x², 4y², 4z²`) the one
    with the largest square root is used, so the result is accurate everywhere, including at
    rotations of pi; the unused branches see a safe argument so gradients stay finite. A matrix
    that is no rotation (`|RᵀR - I|` above `FROM_MATRIX_TOL`, a reflection, or non-finite)
    gives NaN.
    """
    m = as_float(matrix)
    check_last_dims("matrix", m, (3, 3))
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4w², 4x², 4y², 4z² in exact arithmetic.
    squares = jnp.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        axis=-1,
    )
    best = jnp.argmax(squares, axis=-1)
    candidates = []
    for k, (a, b, c) in enumerate(
        [
            (m21 - m12, m02 - m20, m10 - m01),  # w largest: x, y, z numerators
            (m21 - m12, m01 + m10, m02 + m20),  # x largest: w, y, z numerators
            (m02 - m20, m01 + m10, m12 + m21),  # y largest: w, x, z numerators
            (m10 - m01, m02 + m20, m12 + m21),  # z largest: w, x, y numerators
        ]
    ):
        chosen = best == k
        s = 2.0 * jnp.sqrt(jnp.where(chosen, squares[..., k], 1.0))  # s = 4 * |component|
        big, u, v, w = 0.25 * s, a / s, b / s, c / s
        if k == 0:
            cand = (big, u, v, w)
        elif k == 1:
            cand = (u, big, v, w)
        elif k == 2:
            cand = (u, v, big, w)
        else:
            cand = (u, v, w, big)
        candidates.append(jnp.stack(cand, axis=-1))
    q = candidates[3]
    for k in (2, 1, 0):
        q = jnp.where((best == k)[..., None], candidates[k], q)
    q = jnp.where(q[..., :1] < 0, -q, q)
    # A matrix that is no rotation (not orthonormal to FROM_MATRIX_TOL, or a reflection) has no
    # quaternion: NaN, not the quaternion of some nearby rotation (which hid `diag(2, 1, 1)` as
    # the identity). The test is boolean: it carries no gradient.
    ok = _is_rotation_matrix(m)
    return jnp.where(ok[..., None], normalize(q), jnp.nan)


FROM_MATRIX_TOL = 1e-3
"""Largest `|RᵀR - I|` entry `from_matrix` (and so `so3.log`) accepts as a rotation's drift:
far above the ~1e-6 a float32 rotation gathers over thousands of products, far below any matrix
that is something else."""


def _is_rotation_matrix(m: Array) -> Array:
    gram = jnp.einsum("...ji,...jk->...ik", m, m)
    gram = gram - jnp.broadcast_to(jnp.eye(3, dtype=m.dtype), gram.shape)
    det = jnp.sum(m[..., 0, :] * jnp.cross(m[..., 1, :], m[..., 2, :]), axis=-1)
    return (jnp.max(jnp.abs(gram), axis=(-2, -1)) <= FROM_MATRIX_TOL) & (det > 0)


def exp(rotvec: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 4"]:
    """Unit quaternion `Exp(theta u) = [cos(theta/2), sin(theta/2) u]` (Solà 2017 eq. 101)."""
    v = as_float(rotvec)
    check_last_dims("rotvec", v, (3,))
    t2 = jnp.sum(v * v, axis=-1)
    small = t2 < small_angle_threshold(v.dtype)
    theta = jnp.sqrt(jnp.where(small, 1.0, t2))
    half = 0.5 * theta
    # sin(theta/2)/theta and cos(theta/2), with their Taylor series near zero.
    sinc_half = jnp.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, jnp.sin(half) / theta)
    cos_half = jnp.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, jnp.cos(half))
    return jnp.concatenate([cos_half[..., None], sinc_half[..., None] * v], axis=-1)


def log(q: Float[ArrayLike, "*b 4"]) -> Float[Array, "*b 3"]:
    """Rotation vector `Log(q)` with angle in [0, pi] (Solà 2017 eq. 105).

    `q` and `-q` give the same result (the sign is canonicalised to `w >= 0` first), and the
    angle comes from `atan2`, so it is accurate at zero and at pi. A zero (or non-finite)
    quaternion gives NaN, not the zero rotation.
    """
    q = as_float(q)
    check_last_dims("q", q, (4,))
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(v * v, axis=-1)
    small = n2 < small_angle_threshold(q.dtype)
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    safe_w = jnp.where(small & (w > 0), w, 1.0)
    r2 = n2 / (safe_w * safe_w)
    # 2 atan(n / w) / n for small n (then w ~ 1 for a unit quaternion).
    taylor = 2.0 / safe_w * (1.0 - r2 / 3.0 + r2 * r2 / 5.0)
    factor = jnp.where(small, taylor, 2.0 * jnp.arctan2(n, w) / n)
    # Zero vector part and w = 0: the zero quaternion (w >= 0 after the sign flip), no rotation.
    factor = jnp.where(small & ~(w > 0), jnp.nan, factor)
    return factor[..., None] * v


def rotate(q: Float[ArrayLike, "*#b 4"], v: Float[ArrayLike, "*#b 3"]) -> Float[Array, "*#b 3"]:
    """`R(q) v` for a unit quaternion, as `v + 2 w (u x v) + 2 u x (u x v)`."""
    q, v = as_float(q), as_float(v)
    check_last_dims("q", q, (4,))
    check_last_dims("v", v, (3,))
    w, u = q[..., :1], q[..., 1:]
    uv = cross(u, v)
    return v + 2.0 * (w * uv + cross(u, uv))


def integrate(
    q: Float[ArrayLike, "*#b 4"], omega: Float[ArrayLike, "*#b 3"], dt: Float[ArrayLike, "*#b"]
) -> Float[Array, "*#b 4"]:
    """`q ⊗ Exp(omega dt)`, renormalised: body-frame angular rate `omega` (rad/s) over `dt` (s).

    This is the corrected quaternion update of thesis eq. 27/33 (DESIGN.md §16).
    """
    q, omega, dt = as_float(q), as_float(omega), as_float(dt)
    return normalize(multiply(q, exp(omega * dt[..., None])))


def slerp(
    q0: Float[ArrayLike, "*#b 4"], q1: Float[ArrayLike, "*#b 4"], t: Float[ArrayLike, "*#b"]
) -> Float[Array, "*#b 4"]:
    """Spherical linear interpolation `q0 ⊗ Exp(t Log(q0* ⊗ q1))` along the shorter arc.

    `t = 0` gives `q0`, `t = 1` gives `q1` (up to sign).
    """
    q0, q1, t = as_float(q0), as_float(q1), as_float(t)
    delta = log(multiply(conjugate(q0), q1))
    return normalize(multiply(q0, exp(t[..., None] * delta)))

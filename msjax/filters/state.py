"""The nominal navigation state of the INS / ESKF / BA and its retraction `⊕` / `⊖`.

This is the one retraction of STYLE.md ("One retraction everywhere"), used by `ins`, `eskf` and
`ba` alike. The nominal state has 19 numbers (DESIGN.md §5, thesis eq. 40):
`p, v, q, a_b, w_b, g`; its error (tangent) vector has 18 (thesis eq. 43), in the order

    δx = [δp (0:3), δv (3:6), δθ (6:9), δa_b (9:12), δw_b (12:15), δg (15:18)]

All components are additive except the rotation, which is perturbed locally (on the right),
`q = q̂ ⊗ Exp(δθ)` (Solà 2017, "Quaternion kinematics for the error-state Kalman filter", §5.3,
Table 3). Every function broadcasts over leading (batch) axes.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.errors import InputError
from msjax.geometry import quaternion
from msjax.geometry.arrays import as_float, check_last_dims
from msjax.geometry.se3 import Pose

ERROR_DIM = 18
"""Size of the error-state (tangent) vector `δx`."""

STATE_DIM = 19
"""Number of scalars in a `NominalState` (3 + 3 + 4 + 3 + 3 + 3)."""

GRAVITY = (0.0, 0.0, -9.81)
"""Default gravity vector in the z-up world frame (m/s², DESIGN.md §2)."""

UNIT_TOL = 1e-6
"""Largest `| |q| - 1 |` `check_nominal` accepts in a state's quaternion (float32 rounding of a
unit quaternion is ~1e-7; a hand-typed `[0.7071, 0.7071, 0, 0]` is off by ~1e-5 and is refused:
build it with `make_state`, which renormalises)."""

_SIZES = (3, 3, 4, 3, 3, 3)
_NAMES = ("position", "velocity", "quaternion", "accel_bias", "gyro_bias", "gravity")


class NominalState(NamedTuple):
    """Nominal navigation state (19 numbers), batched over leading axes.

    Attributes:
        position: (..., 3) `p_wb`, body (IMU) origin in the world frame (m).
        velocity: (..., 3) `v_wb`, body velocity in the world frame (m/s).
        quaternion: (..., 4) `q_wb`, Hamilton `[w, x, y, z]`, body-to-world rotation.
        accel_bias: (..., 3) accelerometer bias `a_b`, body frame (m/s²).
        gyro_bias: (..., 3) gyroscope bias `w_b`, body frame (rad/s).
        gravity: (..., 3) gravity `g` in the world frame (m/s²).
    """

    position: Float[Array, "*b 3"]
    velocity: Float[Array, "*b 3"]
    quaternion: Float[Array, "*b 4"]
    accel_bias: Float[Array, "*b 3"]
    gyro_bias: Float[Array, "*b 3"]
    gravity: Float[Array, "*b 3"]


def constant_like(value: ArrayLike | tuple[float, ...], dtype) -> Array:
    """`value` as an array; Python numbers and sequences take `dtype` (so float32 stays float32)."""
    if isinstance(value, int | float | tuple | list):
        return jnp.asarray(value, dtype=dtype)
    return as_float(value)


def _checked(x: NominalState, name: str = "x") -> NominalState:
    """`x` with float fields of the right trailing sizes, broadcast to one batch shape."""
    fields = [as_float(f) for f in x]
    for field, fname, size in zip(fields, _NAMES, _SIZES, strict=True):
        check_last_dims(f"{name}.{fname}", field, (size,))
    batch = jnp.broadcast_shapes(*(f.shape[:-1] for f in fields))
    dtype = jnp.result_type(*fields)
    return NominalState(
        *(
            jnp.broadcast_to(f, (*batch, s)).astype(dtype)
            for f, s in zip(fields, _SIZES, strict=True)
        )
    )


def is_traced(*trees) -> bool:
    """Whether any leaf of `trees` is a JAX tracer (inside `jit`, `vmap`, `grad`)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


def _check_quaternion_rows(name: str, q: np.ndarray) -> None:
    """Raise `InputError` at the first zero or non-finite row of a concrete (..., 4) `q`."""
    flat = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    with np.errstate(over="ignore", invalid="ignore"):
        bad = ~np.all(np.isfinite(flat), axis=-1) | ~np.any(flat != 0, axis=-1)
    if bad.any():
        i = int(np.argmax(bad))
        where = f" (row {i})" if flat.shape[0] > 1 else ""
        raise InputError(
            f"{name}{where} is {flat[i].tolist()}: a zero or non-finite quaternion is no rotation"
        )


def check_nominal(x: NominalState, name: str = "nominal") -> NominalState:
    """`x` validated where it enters a filter (`eskf.initial_state`, DESIGN.md §15).

    Concrete `x` (not traced): raises `InputError` naming the field when a field is not finite
    or the quaternion is zero or not unit to `UNIT_TOL`. Traced `x` (under `jit` / `vmap`,
    where nothing can be raised): returned with the quaternion set to NaN wherever it is not
    a finite unit quaternion, so the filter's steps are not finite and are skipped and flagged
    (`eskf.IMU_SKIPPED` on every step), instead of running on a made-up attitude.
    """
    if not is_traced(x):
        for fname, field in zip(_NAMES, x, strict=True):
            f = np.asarray(field, dtype=np.float64)
            if not np.all(np.isfinite(f)):
                raise InputError(f"{name}.{fname} is not finite: {f.tolist()}")
        _check_quaternion_rows(f"{name}.quaternion", np.asarray(x.quaternion))
        n = np.linalg.norm(np.asarray(x.quaternion, dtype=np.float64), axis=-1)
        if np.any(np.abs(n - 1.0) > UNIT_TOL):
            raise InputError(
                f"{name}.quaternion has norm {float(np.max(np.abs(n - 1.0))) + 1.0!r}, not 1 "
                f"(to {UNIT_TOL}); renormalise it (state.make_state does)"
            )
        return x
    q = as_float(x.quaternion)
    ok = quaternion.is_unit(q, UNIT_TOL)
    return x._replace(quaternion=jnp.where(ok[..., None], q, jnp.nan))


def boxplus(x: NominalState, dx: Float[ArrayLike, "*b 18"]) -> NominalState:
    """Retraction `x ⊕ δx`: additive on p, v, a_b, w_b, g; `q ⊗ Exp(δθ)` on the rotation.

    Args:
        x: nominal state, batch shape `B1`.
        dx: (..., 18) error vector `[δp, δv, δθ, δa_b, δw_b, δg]` (m, m/s, rad, m/s², rad/s,
            m/s²), `δθ` a body-frame (local) rotation vector; batch shape `B2`.

    Returns:
        The perturbed state, batch shape `broadcast(B1, B2)`; the quaternion is renormalised.

    Solà 2017 §5.3 (eq. 282-283, local perturbation).
    """
    d = as_float(dx)
    check_last_dims("dx", d, (ERROR_DIM,))
    x = _checked(x)
    batch = jnp.broadcast_shapes(x.position.shape[:-1], d.shape[:-1])
    dtype = jnp.result_type(x.position, d)
    d = jnp.broadcast_to(d, (*batch, ERROR_DIM)).astype(dtype)
    x = NominalState(*(jnp.broadcast_to(f, (*batch, f.shape[-1])).astype(dtype) for f in x))
    q = quaternion.normalize(quaternion.multiply(x.quaternion, quaternion.exp(d[..., 6:9])))
    return NominalState(
        position=x.position + d[..., 0:3],
        velocity=x.velocity + d[..., 3:6],
        quaternion=q,
        accel_bias=x.accel_bias + d[..., 9:12],
        gyro_bias=x.gyro_bias + d[..., 12:15],
        gravity=x.gravity + d[..., 15:18],
    )


def boxminus(x: NominalState, y: NominalState) -> Float[Array, "*b 18"]:
    """Inverse retraction `x ⊖ y`, the error vector with `y ⊕ (x ⊖ y) = x`.

    Args:
        x, y: nominal states with broadcastable batch shapes.

    Returns:
        (..., 18) `[p_x - p_y, v_x - v_y, Log(q_y* ⊗ q_x), ...]`; the rotation part has angle in
        [0, pi] (`q` and `-q` are the same rotation), so the round trip
        `(y ⊕ δ) ⊖ y = δ` holds for `|δθ| < pi`.

    Solà 2017 §5.3 (the local `⊖` of eq. 283).
    """
    x, y = _checked(x, "x"), _checked(y, "y")
    batch = jnp.broadcast_shapes(x.position.shape[:-1], y.position.shape[:-1])
    dtype = jnp.result_type(x.position, y.position)
    x = NominalState(*(jnp.broadcast_to(f, (*batch, f.shape[-1])).astype(dtype) for f in x))
    y = NominalState(*(jnp.broadcast_to(f, (*batch, f.shape[-1])).astype(dtype) for f in y))
    dtheta = quaternion.log(quaternion.multiply(quaternion.conjugate(y.quaternion), x.quaternion))
    return jnp.concatenate(
        [
            x.position - y.position,
            x.velocity - y.velocity,
            dtheta,
            x.accel_bias - y.accel_bias,
            x.gyro_bias - y.gyro_bias,
            x.gravity - y.gravity,
        ],
        axis=-1,
    )


def make_state(
    position: Float[ArrayLike, "*b 3"],
    quaternion_wb: Float[ArrayLike, "*b 4"],
    *,
    velocity: Float[ArrayLike, "*b 3"] | None = None,
    accel_bias: Float[ArrayLike, "*b 3"] | None = None,
    gyro_bias: Float[ArrayLike, "*b 3"] | None = None,
    gravity: Float[ArrayLike, "*b 3"] | tuple[float, float, float] = GRAVITY,
) -> NominalState:
    """A `NominalState` from a position and attitude; velocity and biases default to zero.

    Args:
        position: (..., 3) `p_wb` (m).
        quaternion_wb: (..., 4) `q_wb` `[w, x, y, z]` (renormalised). A zero or non-finite
            quaternion is no rotation: concrete, it raises `InputError`; traced, it becomes
            NaN (`quaternion.normalize`), never the identity.
        velocity: (..., 3) world-frame velocity (m/s), default zero.
        accel_bias: (..., 3) m/s², default zero.
        gyro_bias: (..., 3) rad/s, default zero.
        gravity: (..., 3) world gravity (m/s²), default `[0, 0, -9.81]`.

    Returns:
        The state, all fields broadcast to one batch shape and one float dtype.
    """
    if not is_traced(quaternion_wb):
        _check_quaternion_rows("make_state: quaternion_wb", np.asarray(quaternion_wb))
    p = as_float(position)
    q = quaternion.normalize(quaternion_wb)
    zeros = jnp.zeros_like(p)
    v = zeros if velocity is None else as_float(velocity)
    ab = zeros if accel_bias is None else as_float(accel_bias)
    wb = zeros if gyro_bias is None else as_float(gyro_bias)
    g = constant_like(gravity, jnp.result_type(p, q))
    return _checked(NominalState(p, v, q, ab, wb, g))


def from_pose(
    pose: Pose,
    *,
    velocity: Float[ArrayLike, "*b 3"] | None = None,
    gravity: Float[ArrayLike, "*b 3"] | tuple[float, float, float] = GRAVITY,
) -> NominalState:
    """A `NominalState` at a body-to-world `Pose` (`x_w = R x_b + t`), with zero biases.

    Args:
        pose: `Pose(R_wb (..., 3, 3), p_wb (..., 3))`.
        velocity: (..., 3) world-frame velocity (m/s), default zero.
        gravity: (..., 3) world gravity (m/s²), default `[0, 0, -9.81]`.
    """
    q = quaternion.from_matrix(pose.rotation)
    return make_state(pose.translation, q, velocity=velocity, gravity=gravity)


def to_vector(x: NominalState) -> Float[Array, "*b 19"]:
    """The 19 numbers of `x` as one vector `[p, v, q, a_b, w_b, g]` (thesis eq. 40)."""
    return jnp.concatenate(list(_checked(x)), axis=-1)


def from_vector(vector: Float[ArrayLike, "*b 19"]) -> NominalState:
    """Inverse of `to_vector` (the quaternion is taken as given, not renormalised)."""
    v = as_float(vector)
    check_last_dims("vector", v, (STATE_DIM,))
    bounds = [0, 3, 6, 10, 13, 16, 19]
    return NominalState(*(v[..., a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)))

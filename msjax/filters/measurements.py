"""ESKF measurement models (DESIGN.md §5) and static IMU initialisation.

Each model is a frozen `equinox.Module` with a static `dim`, `predict(fs) -> h(x̂)` in the
format of its measurement z, and `residual(z, prediction) -> z ⊖ h` of shape (dim,): vector
parts subtract, rotation parts are the right error `Log(R̂ᵀ R_z)`. So the noise covariance R
of a rotation part is that of `n` in `R_z = R_true Exp(n)`. `eskf.update` differentiates
`residual(z, predict(fs ⊕ δx))` for H; models hold no branches of the update.

Rotation parts of z are rotation vectors (`so3.log` of the rotation matrix, angle in [0, pi]).
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from msjax.filters.eskf import FilterState
from msjax.geometry import quaternion, se3


class MeasurementModel(eqx.Module):
    """Abstract measurement model: `dim`, `predict(fs)`, `residual(z, prediction)`."""

    dim: eqx.AbstractClassVar[int]

    def predict(self, fs: FilterState) -> Array:
        """The predicted measurement h(x̂), in the format of z."""
        raise NotImplementedError

    def residual(self, z: Array, prediction: Array) -> Array:
        """(dim,) `z ⊖ prediction`, the innovation."""
        raise NotImplementedError


class _VectorModel(MeasurementModel):
    """Models whose measurement is a plain 3-vector: `residual = z - h`."""

    def residual(self, z: Array, prediction: Array) -> Array:
        return jnp.asarray(z) - prediction


class AbsolutePose(MeasurementModel):
    """Absolute body pose, z = `[p_wb (3), Log(R_wb) (3)]` (thesis-faithful VO chaining, §3.2).

    R: (6, 6) covariance of `[δp (m), δθ (rad, right perturbation)]`.
    """

    dim: ClassVar[int] = 6

    def predict(self, fs: FilterState) -> Array:
        x = fs.nominal
        return jnp.concatenate([x.position, quaternion.log(x.quaternion)])

    def residual(self, z: Array, prediction: Array) -> Array:
        return se3.vector_boxminus(z, prediction)


class RelativePose(MeasurementModel):
    """Body pose relative to the clone (stochastic cloning, Roumeliotis & Burdick 2002).

    z = `[R_cᵀ (p - p_c) (3), Log(R_cᵀ R) (3)]`: the pose of the body now in the body frame at
    the last `eskf.clone` (e.g. a VO frame-to-frame motion). R: (6, 6) covariance of its
    `[translation (m), right rotation error (rad)]`.
    """

    dim: ClassVar[int] = 6

    def predict(self, fs: FilterState) -> Array:
        x = fs.nominal
        qc_inv = quaternion.conjugate(fs.clone_quaternion)
        t = quaternion.rotate(qc_inv, x.position - fs.clone_position)
        rot = quaternion.log(quaternion.multiply(qc_inv, x.quaternion))
        return jnp.concatenate([t, rot])

    def residual(self, z: Array, prediction: Array) -> Array:
        return se3.vector_boxminus(z, prediction)


class Velocity(_VectorModel):
    """World-frame velocity, z = `v_wb` (3) (m/s), e.g. from consecutive VO poses."""

    dim: ClassVar[int] = 3

    def predict(self, fs: FilterState) -> Array:
        return fs.nominal.velocity


class ZeroVelocity(_VectorModel):
    """Zero-velocity update (ZUPT): z = 0 (3), the world velocity of a vehicle at rest."""

    dim: ClassVar[int] = 3

    def predict(self, fs: FilterState) -> Array:
        return fs.nominal.velocity


class Position(_VectorModel):
    """World position of a point rigidly attached to the body (e.g. a GPS antenna).

    `h = p_wb + R_wb l` with `l = lever_arm` (3,) in the body frame (m). R: (3, 3) (m²).
    """

    lever_arm: Float[Array, "3"] = eqx.field(converter=jnp.asarray, default=(0.0, 0.0, 0.0))

    dim: ClassVar[int] = 3

    def predict(self, fs: FilterState) -> Array:
        x = fs.nominal
        lever = jnp.asarray(self.lever_arm, x.position.dtype)
        return x.position + quaternion.rotate(x.quaternion, lever)


def static_initialization(
    gyro: Float[ArrayLike, "n 3"], accel: Float[ArrayLike, "n 3"], *, gravity_norm: float = 9.81
) -> tuple[Float[Array, "4"], Float[Array, "3"]]:
    """Attitude (roll, pitch; yaw 0) and gyro bias from IMU samples at rest.

    At rest `a_m = R_wbᵀ (-g) + a_b + a_n`, so the mean specific force `f` points along the
    world's up axis seen in the body frame: `roll = atan2(f_y, f_z)`,
    `pitch = atan2(-f_x, sqrt(f_y² + f_z²))`, `R_wb = Ry(pitch) Rx(roll)` (z-up world,
    `g = [0, 0, -|g|]`). The gyro bias is the mean gyro (the true rate is zero). Samples with
    a non-finite value are ignored.

    Args:
        gyro: (n, 3) body rates at rest (rad/s).
        accel: (n, 3) specific forces at rest (m/s²).
        gravity_norm: expected |g| (m/s²); if |f| is below 10% of it (free fall, no valid
            sample), the attitude is the identity.

    Returns:
        `(q_wb (4,), gyro_bias (3,))`; the accelerometer bias is not observable here (it
        shifts roll and pitch by about |a_b| / |g| rad).
    """
    gyro = jnp.asarray(gyro)
    accel = jnp.asarray(accel)
    if gyro.ndim != 2 or gyro.shape[1] != 3 or accel.shape != gyro.shape:
        raise ValueError(
            f"gyro and accel must both have shape (n, 3), got {gyro.shape} and {accel.shape}"
        )
    dtype = jnp.result_type(gyro, accel, float)
    gyro, accel = gyro.astype(dtype), accel.astype(dtype)
    valid = jnp.all(jnp.isfinite(gyro), axis=1) & jnp.all(jnp.isfinite(accel), axis=1)
    count = jnp.maximum(jnp.sum(valid), 1).astype(dtype)
    f = jnp.sum(jnp.where(valid[:, None], accel, 0.0), axis=0) / count
    bias = jnp.sum(jnp.where(valid[:, None], gyro, 0.0), axis=0) / count
    roll = jnp.arctan2(f[1], f[2])
    pitch = jnp.arctan2(-f[0], jnp.sqrt(f[1] ** 2 + f[2] ** 2))
    zero = jnp.zeros_like(roll)
    q_pitch = quaternion.exp(jnp.stack([zero, pitch, zero]))
    q = quaternion.multiply(q_pitch, quaternion.exp(jnp.stack([roll, zero, zero])))
    ok = jnp.sqrt(jnp.sum(f * f)) > 0.1 * gravity_norm
    identity = jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype)
    return jnp.where(ok, q, identity), bias

"""IMU measurement model, noise parameters from datasheets, and IMU simulation.

Model (thesis eq. 15-18, DESIGN.md §4), body frame b, world frame w (z-up):

    a_m = R_wbᵀ (a_t - g) + a_b + a_n        w_m = w_t + w_b + w_n
    ȧ_b = a_w                                 ẇ_b = w_w

with white noises `a_n, w_n` of continuous-time densities `σ_an, σ_wn` and bias random walks
driven by white noises `a_w, w_w` of densities `σ_aw, σ_ww` (`ImuNoise`).

Discretisation (Solà 2017 §5.4.3 / the Kalibr "IMU Noise Model" wiki), for a sample whose
interval is `Δt`: the white noise of that sample has standard deviation `σ_n / sqrt(Δt)` (the
average of continuous white noise over `Δt`), and the bias takes one random-walk step of
standard deviation `σ_w sqrt(Δt)`: `b_{k+1} = b_k + σ_w sqrt(Δt_k) ξ_k`, `ξ_k ~ N(0, I)`.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from msjax.filters.state import GRAVITY, constant_like
from msjax.geometry import quaternion
from msjax.geometry.arrays import as_float, check_last_dims
from msjax.kinematics import Kinematics

STANDARD_GRAVITY = 9.80665
"""Standard gravity (m/s²) used to convert datasheet `g` / `µg` figures (ISO 80000-3)."""

DEFAULT_AVERAGING_TIME = 100.0
"""Averaging time (s) at which `from_datasheet` matches a bias random walk to bias instability."""


class ImuNoise(NamedTuple):
    """Continuous-time IMU noise densities, SI units.

    Attributes:
        accel_noise_density: `σ_an`, accelerometer white noise, m/s²/√Hz (= m/s/√s).
        gyro_noise_density: `σ_wn`, gyroscope white noise, rad/s/√Hz (= rad/√s).
        accel_bias_random_walk: `σ_aw`, accelerometer bias diffusion, m/s³/√Hz.
        gyro_bias_random_walk: `σ_ww`, gyroscope bias diffusion, rad/s²/√Hz.

    Conversions from datasheet units (used by `from_datasheet`, with `g0 = 9.80665 m/s²`):
        - accelerometer noise density in µg/√Hz: `× 1e-6 g0` -> m/s²/√Hz;
        - gyro noise density in °/s/√Hz: `× pi/180` -> rad/s/√Hz;
        - gyro angle random walk (ARW) in °/√h: `× (pi/180) / 60` -> rad/s/√Hz
          (`1 √h = 60 √s`; e.g. 0.6 °/√h = 0.01 °/s/√Hz);
        - bias instability `B` (the flicker floor of the Allan deviation, °/h or µg): datasheets
          give no random-walk density, so we use the random walk whose Allan deviation
          `σ_w sqrt(τ / 3)` (IEEE Std 952, rate random walk) equals `B` at the averaging time
          `τ`: `σ_w = B sqrt(3 / τ)`, `τ = 100 s` by default. This is a modelling choice: it
          matches the bias wander over ~τ and overstates it beyond (a random walk is unbounded).
    """

    accel_noise_density: Float[ArrayLike, ""]
    gyro_noise_density: Float[ArrayLike, ""]
    accel_bias_random_walk: Float[ArrayLike, ""]
    gyro_bias_random_walk: Float[ArrayLike, ""]


def from_datasheet(
    *,
    accel_noise_density_ug: float,
    accel_bias_instability_ug: float,
    gyro_bias_instability_dph: float,
    gyro_noise_density_dps: float | None = None,
    gyro_angle_random_walk_dpsh: float | None = None,
    averaging_time: float = DEFAULT_AVERAGING_TIME,
) -> ImuNoise:
    """`ImuNoise` in SI units from datasheet figures (conversions in `ImuNoise`'s docstring).

    Args:
        accel_noise_density_ug: accelerometer noise density, µg/√Hz.
        accel_bias_instability_ug: accelerometer in-run bias stability, µg.
        gyro_bias_instability_dph: gyroscope in-run bias stability, °/h.
        gyro_noise_density_dps: gyroscope noise density, °/s/√Hz; give this or
        gyro_angle_random_walk_dpsh: gyroscope angle random walk, °/√h.
        averaging_time: `τ` (s) at which the bias random walk's Allan deviation equals the bias
            instability, `σ_w = B sqrt(3 / τ)`.

    Returns:
        Python-float `ImuNoise` (m/s²/√Hz, rad/s/√Hz, m/s³/√Hz, rad/s²/√Hz).

    Raises:
        ValueError: if not exactly one gyro white-noise figure is given, or any figure is
            negative or not finite, or `averaging_time <= 0`.
    """
    if (gyro_noise_density_dps is None) == (gyro_angle_random_walk_dpsh is None):
        raise ValueError(
            "give exactly one of gyro_noise_density_dps (°/s/√Hz) and "
            "gyro_angle_random_walk_dpsh (°/√h)"
        )
    figures = {
        "accel_noise_density_ug": accel_noise_density_ug,
        "accel_bias_instability_ug": accel_bias_instability_ug,
        "gyro_bias_instability_dph": gyro_bias_instability_dph,
        "gyro_noise_density_dps": gyro_noise_density_dps,
        "gyro_angle_random_walk_dpsh": gyro_angle_random_walk_dpsh,
    }
    for name, value in figures.items():
        if value is not None and not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    if not (math.isfinite(averaging_time) and averaging_time > 0.0):
        raise ValueError(f"averaging_time must be finite and > 0 s, got {averaging_time!r}")
    deg = math.pi / 180.0
    if gyro_noise_density_dps is not None:
        gyro_white = gyro_noise_density_dps * deg
    else:
        assert gyro_angle_random_walk_dpsh is not None
        gyro_white = gyro_angle_random_walk_dpsh * deg / 60.0
    allan_to_rw = math.sqrt(3.0 / averaging_time)
    return ImuNoise(
        accel_noise_density=accel_noise_density_ug * 1e-6 * STANDARD_GRAVITY,
        gyro_noise_density=gyro_white,
        accel_bias_random_walk=accel_bias_instability_ug * 1e-6 * STANDARD_GRAVITY * allan_to_rw,
        gyro_bias_random_walk=gyro_bias_instability_dph * deg / 3600.0 * allan_to_rw,
    )


MTI_G_710 = from_datasheet(
    accel_noise_density_ug=60.0,
    accel_bias_instability_ug=15.0,
    gyro_bias_instability_dph=10.0,
    gyro_noise_density_dps=0.01,
)
"""Xsens MTi-G-710 (the thesis's IMU), from its datasheet: gyro noise density 0.01 °/s/√Hz,
accelerometer noise density 60 µg/√Hz, gyro in-run bias stability 10 °/h, accelerometer in-run
bias stability 15 µg; bias random walks by `σ_w = B sqrt(3 / 100 s)`. In SI:
`σ_an = 5.884e-4 m/s²/√Hz`, `σ_wn = 1.745e-4 rad/s/√Hz`, `σ_aw = 2.548e-5 m/s³/√Hz`,
`σ_ww = 8.397e-6 rad/s²/√Hz`."""

ADIS16448 = ImuNoise(
    accel_noise_density=2.0000e-3,
    gyro_noise_density=1.6968e-04,
    accel_bias_random_walk=3.0000e-3,
    gyro_bias_random_walk=1.9393e-05,
)
"""Analog Devices ADIS16448 as calibrated for EuRoC MAV (`imu0/sensor.yaml`:
accelerometer_noise_density, gyroscope_noise_density, accelerometer_random_walk,
gyroscope_random_walk)."""


class ImuMeasurements(NamedTuple):
    """Simulated IMU samples and the true biases that went into them.

    Attributes:
        gyro: (n, 3) `w_m`, body frame (rad/s).
        accel: (n, 3) `a_m`, specific force, body frame (m/s²).
        gyro_bias: (n, 3) true `w_b` at each sample (rad/s).
        accel_bias: (n, 3) true `a_b` at each sample (m/s²).
    """

    gyro: Float[Array, "n 3"]
    accel: Float[Array, "n 3"]
    gyro_bias: Float[Array, "n 3"]
    accel_bias: Float[Array, "n 3"]


def _checked_kinematics(k: Kinematics) -> Kinematics:
    fields = [as_float(f) for f in k]
    t = fields[0]
    if t.ndim != 1:
        raise ValueError(f"kinematics.timestamps must have shape (n,), got {tuple(t.shape)}")
    n = t.shape[0]
    for name, f, size in zip(Kinematics._fields[1:], fields[1:], (4, 3, 3, 3, 3), strict=True):
        if f.shape != (n, size):
            raise ValueError(f"kinematics.{name} must have shape {(n, size)}, got {f.shape}")
    dtype = jnp.result_type(*fields)
    return Kinematics(*(f.astype(dtype) for f in fields))


def ideal_measurements(
    kinematics: Kinematics, *, gravity: Float[ArrayLike, "3"] | tuple[float, float, float] = GRAVITY
) -> ImuMeasurements:
    """Noise-free, bias-free IMU samples `a_m = Rᵀ (a_t - g)`, `w_m = w_t` (thesis eq. 15-18).

    Args:
        kinematics: the true trajectory samples (n samples).
        gravity: (3,) world gravity (m/s²), default `[0, 0, -9.81]`.

    Returns:
        `ImuMeasurements` with zero biases.
    """
    k = _checked_kinematics(kinematics)
    g = constant_like(gravity, k.positions.dtype)
    check_last_dims("gravity", g, (3,))
    specific_force = k.accelerations - g.astype(k.positions.dtype)[None, :]
    accel = quaternion.rotate(quaternion.conjugate(k.quaternions), specific_force)
    zeros = jnp.zeros_like(accel)
    return ImuMeasurements(k.angular_velocities, accel, zeros, zeros)


def simulate_measurements(
    key: Array,
    kinematics: Kinematics,
    noise: ImuNoise,
    *,
    gravity: Float[ArrayLike, "3"] | tuple[float, float, float] = GRAVITY,
    initial_accel_bias: Float[ArrayLike, "3"] | Float[ArrayLike, ""] = 0.0,
    initial_gyro_bias: Float[ArrayLike, "3"] | Float[ArrayLike, ""] = 0.0,
) -> ImuMeasurements:
    """Noisy IMU samples `a_m = Rᵀ(a_t - g) + a_b + a_n`, `w_m = w_t + w_b + w_n`.

    Discretisation (module docstring): sample k's interval is `Δt_k = t_{k+1} - t_k`, the last
    sample reusing `Δt_{n-2}`; its white noise has std `σ_n / sqrt(Δt_k)`, and the bias steps
    `b_{k+1} = b_k + σ_w sqrt(Δt_k) ξ_k` from `b_0 = initial_*_bias` (a cumulative sum, so the
    function is pure JAX, jit-able and `vmap`-able over `key`). A sample with `Δt_k <= 0` or
    not finite (bad timestamps: loaders reject those) gets no white noise and its bias does not
    move, instead of an infinite or NaN standard deviation.

    Args:
        key: a JAX PRNG key.
        kinematics: the true trajectory at n >= 2 samples.
        noise: `ImuNoise` densities (SI, continuous time); may be traced (for tuning studies).
        gravity: (3,) world gravity (m/s²).
        initial_accel_bias: (3,) or scalar, `a_b` at the first sample (m/s²).
        initial_gyro_bias: (3,) or scalar, `w_b` at the first sample (rad/s).

    Returns:
        `ImuMeasurements` with the noisy samples and the true bias at each sample.

    Solà 2017 §5.4.3; Kalibr wiki "IMU Noise Model"; thesis eq. 15-18.
    """
    ideal = ideal_measurements(kinematics, gravity=gravity)
    t = as_float(kinematics.timestamps).astype(ideal.accel.dtype)
    n = t.shape[0]
    if n < 2:
        raise ValueError(f"kinematics needs at least 2 samples to define dt, got {n}")
    dtype = ideal.accel.dtype
    intervals = jnp.diff(t)
    dt = jnp.concatenate([intervals, intervals[-1:]])
    ok = jnp.isfinite(dt) & (dt > 0)
    safe_dt = jnp.where(ok, dt, 1.0)
    white_scale = jnp.where(ok, 1.0 / jnp.sqrt(safe_dt), 0.0)[:, None]
    walk_scale = jnp.where(ok, jnp.sqrt(safe_dt), 0.0)[:, None]
    k_an, k_wn, k_aw, k_ww = jax.random.split(key, 4)

    def normal(k):
        return jax.random.normal(k, (n, 3), dtype=dtype)

    def bias(initial, density, k):
        b0 = jnp.broadcast_to(constant_like(initial, dtype), (3,)).astype(dtype)
        steps = jnp.asarray(density, dtype) * walk_scale * normal(k)
        # b_k = b_0 + sum_{j<k} steps_j: the last sample's step is never used.
        walk = jnp.cumsum(steps[:-1], axis=0)
        return b0[None, :] + jnp.concatenate([jnp.zeros_like(steps[:1]), walk], axis=0)

    accel_bias = bias(initial_accel_bias, noise.accel_bias_random_walk, k_aw)
    gyro_bias = bias(initial_gyro_bias, noise.gyro_bias_random_walk, k_ww)
    accel_white = jnp.asarray(noise.accel_noise_density, dtype) * white_scale * normal(k_an)
    gyro_white = jnp.asarray(noise.gyro_noise_density, dtype) * white_scale * normal(k_wn)
    return ImuMeasurements(
        gyro=ideal.gyro + gyro_bias + gyro_white,
        accel=ideal.accel + accel_bias + accel_white,
        gyro_bias=gyro_bias,
        accel_bias=accel_bias,
    )

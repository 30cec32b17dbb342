"""The fault model of `msjax.studies.faults`: fault classes, options, the draw and the injection.

`FaultOptions` validates the sizes and builds the per-class `FaultParams`; `draw` samples one
run's `FaultDraw`; `simulate_run` injects it into the run's filter inputs (the fault classes and
their handling by the filter are described in `msjax.studies.faults`).
"""

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.errors import InputError
from msjax.filters import eskf, gate, imu, state
from msjax.filters.inputs import scatter
from msjax.geometry import quaternion, so3

CLASSES = (
    "none", "blackout", "drop", "duplicate", "imu_spike", "imu_nan", "vo_outlier", "jitter",
    "all",
)  # fmt: skip
"""Fault classes of a study: one fault each, `"none"` (fault free) and `"all"` at once."""

POSE_DOF = 6


class FaultParams(NamedTuple):
    """One fault class, as traced scalars (a probability or size of 0 disables that fault).

    Attributes (probabilities per frame or per IMU sample, sizes in SI units):
        blackout_seconds, drop_probability, duplicate_probability, spike_probability,
        spike_accel (m/s²), spike_gyro (rad/s), nan_probability, outlier_probability,
        outlier_translation (m), outlier_rotation (rad), imu_jitter (s), vo_jitter (s).
    """

    blackout_seconds: Float[ArrayLike, ""]
    drop_probability: Float[ArrayLike, ""]
    duplicate_probability: Float[ArrayLike, ""]
    spike_probability: Float[ArrayLike, ""]
    spike_accel: Float[ArrayLike, ""]
    spike_gyro: Float[ArrayLike, ""]
    nan_probability: Float[ArrayLike, ""]
    outlier_probability: Float[ArrayLike, ""]
    outlier_translation: Float[ArrayLike, ""]
    outlier_rotation: Float[ArrayLike, ""]
    imu_jitter: Float[ArrayLike, ""]
    vo_jitter: Float[ArrayLike, ""]


_CLASS_FIELDS = {
    "none": (),
    "blackout": ("blackout_seconds",),
    "drop": ("drop_probability",),
    "duplicate": ("duplicate_probability",),
    "imu_spike": ("spike_probability", "spike_accel", "spike_gyro"),
    "imu_nan": ("nan_probability",),
    "vo_outlier": ("outlier_probability", "outlier_translation", "outlier_rotation"),
    "jitter": ("imu_jitter", "vo_jitter"),
    "all": FaultParams._fields,
}


@dataclasses.dataclass(frozen=True)
class FaultOptions:
    """Sizes of the injected faults, the classes to study and the filter's guards (validated).

    The fault fields are those of `FaultParams` (module docstring). Guards: `accel_limit`
    (m/s²) and `gyro_limit` (rad/s) are the `imu_limits` of `eskf.run` (a drone's IMU sees
    under 5 g and 10 rad/s; the MTi-G-710 saturates at 16 g and 35 rad/s); `gate_probability`
    sets the chi-square gate `chi2_ppf(p, 6)` on the VO measurements.

    Raises:
        InputError: a class name not in `CLASSES`, no class, a probability outside [0, 1], a
            negative or non-finite size, or limits / gate that are not positive.
    """

    classes: tuple[str, ...] = CLASSES
    blackout_seconds: float = 1.0
    drop_probability: float = 0.2
    duplicate_probability: float = 0.2
    spike_probability: float = 0.01
    spike_accel: float = 100.0
    spike_gyro: float = 20.0
    nan_probability: float = 0.01
    outlier_probability: float = 0.1
    outlier_translation: float = 0.2
    outlier_rotation: float = math.radians(5.0)
    imu_jitter: float = 1e-3
    vo_jitter: float = 2e-3
    accel_limit: float = 50.0
    gyro_limit: float = 10.0
    gate_probability: float = 0.999

    def __post_init__(self) -> None:
        classes = tuple(self.classes)
        object.__setattr__(self, "classes", classes)
        if not classes:
            raise InputError("faults: no fault class given")
        for name in classes:
            if name not in CLASSES:
                raise InputError(
                    f"faults: unknown fault class {name!r} (one of {', '.join(CLASSES)})"
                )
        if len(set(classes)) != len(classes):
            raise InputError(f"faults: a fault class is repeated in {','.join(classes)}")
        for field in FaultParams._fields + ("accel_limit", "gyro_limit"):
            value = getattr(self, field)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise InputError(f"faults: {field} must be a finite number >= 0, got {value!r}")
            if field.endswith("probability") and value > 1:
                raise InputError(f"faults: {field} must be in [0, 1], got {value!r}")
        if self.accel_limit <= 0 or self.gyro_limit <= 0:
            raise InputError("faults: accel_limit and gyro_limit must be > 0")
        if not 0 < self.gate_probability < 1:
            raise InputError(
                f"faults: gate_probability must be in (0, 1), got {self.gate_probability!r}"
            )

    def params(self, name: str) -> FaultParams:
        """The `FaultParams` of class `name`: its own fields as set here, all others 0."""
        on = _CLASS_FIELDS[name]
        return FaultParams(
            *(float(getattr(self, f)) if f in on else 0.0 for f in FaultParams._fields)
        )

    def table(self, dtype=None) -> FaultParams:
        """`FaultParams` of (len(classes),) arrays, row c the class `classes[c]`."""
        rows = [self.params(c) for c in self.classes]
        return FaultParams(
            *(jnp.asarray([getattr(r, f) for r in rows], dtype) for f in FaultParams._fields)
        )

    def gate(self) -> float:
        """The chi-square NIS gate of a 6-dof VO measurement, `chi2_ppf(gate_probability, 6)`."""
        return float(gate.chi2_ppf(self.gate_probability, float(POSE_DOF)))


class FaultDraw(NamedTuple):
    """The faults of one run (m VO frames, n IMU steps).

    Attributes:
        blackout, dropped: (m,) frames lost to the blackout window / dropped one by one.
        delivered: (m,) frames that reach the front end (cloned).
        reinit: (m,) the first delivered frame after a blackout (cloned, no measurement).
        duplicate: (m,) measurements delivered a second time, one IMU step later.
        outlier: (m,) measurements replaced by a wrong pose; outlier_error (m, 6) the error.
        spike: (n,) IMU samples with a spike; spike_value (n, 6) `[gyro, accel]` added.
        nan: (n, 6) IMU values set to NaN.
        imu_jitter: (n,) sample time offsets (s); vo_jitter: (m,) frame time offsets (s).
    """

    blackout: Bool[Array, " m"]
    dropped: Bool[Array, " m"]
    delivered: Bool[Array, " m"]
    reinit: Bool[Array, " m"]
    duplicate: Bool[Array, " m"]
    outlier: Bool[Array, " m"]
    outlier_error: Float[Array, "m 6"]
    spike: Bool[Array, " n"]
    spike_value: Float[Array, "n 6"]
    nan: Bool[Array, "n 6"]
    imu_jitter: Float[Array, " n"]
    vo_jitter: Float[Array, " m"]


def _directions(key: Array, shape: tuple[int, ...], dtype) -> Array:
    """Unit vectors, uniform on the sphere, (*shape, 3) (a zero draw is measure zero)."""
    v = jax.random.normal(key, (*shape, 3), dtype)
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1, keepdims=True), 1e-300))


def draw(
    key: Array,
    params: FaultParams,
    *,
    frame_times: Float[Array, " m"],
    frame_steps: Array,
    num_steps: int,
    duration: float | Array,
    imu_dt: float | Array,
) -> FaultDraw:
    """The faults of one run, drawn from its key (jit- and vmap-able; module docstring).

    Args:
        key: the run's PRNG key (e.g. a `fold_in` of the study's key).
        params: the run's fault class (traced scalars).
        frame_times: (m,) nominal VO frame times (s); frame_steps: (m,) their filter steps.
        num_steps: n, IMU steps; duration: flight time (s); imu_dt: nominal IMU step (s).

    Returns:
        `FaultDraw`.
    """
    dtype = frame_times.dtype
    m, n = frame_times.shape[0], num_steps
    ks = jax.random.split(key, 15)
    p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)
    start = jax.random.uniform(ks[0], (), dtype) * jnp.maximum(duration - p.blackout_seconds, 0.0)
    blackout = (p.blackout_seconds > 0) & (frame_times >= start)
    blackout = blackout & (frame_times < start + p.blackout_seconds)
    dropped = jax.random.bernoulli(ks[1], p.drop_probability, (m,)) & ~blackout
    delivered = ~blackout & ~dropped
    reinit = delivered & jnp.concatenate([jnp.zeros((1,), bool), blackout[:-1]])
    measured = delivered & ~reinit
    room = frame_steps + 1 < n  # the copy goes one step later
    duplicate = jax.random.bernoulli(ks[2], p.duplicate_probability, (m,)) & measured & room
    outlier = jax.random.bernoulli(ks[3], p.outlier_probability, (m,)) & measured
    size_t = p.outlier_translation * jax.random.uniform(ks[4], (m, 1), dtype, 1.0, 2.0)
    size_r = p.outlier_rotation * jax.random.uniform(ks[5], (m, 1), dtype, 1.0, 2.0)
    outlier_error = jnp.concatenate(
        [size_t * _directions(ks[6], (m,), dtype), size_r * _directions(ks[7], (m,), dtype)], -1
    )
    spike = jax.random.bernoulli(ks[8], p.spike_probability, (n,))
    kind = jax.random.randint(ks[9], (n, 1), 0, 3)  # 0 accel, 1 gyro, 2 both
    size = jax.random.uniform(ks[10], (n, 2), dtype, 1.0, 2.0)
    dirs = _directions(ks[11], (n, 2), dtype)
    gyro_spike = jnp.where(kind != 0, p.spike_gyro * size[:, :1] * dirs[:, 0], 0.0)
    accel_spike = jnp.where(kind != 1, p.spike_accel * size[:, 1:] * dirs[:, 1], 0.0)
    spike_value = jnp.where(spike[:, None], jnp.concatenate([gyro_spike, accel_spike], -1), 0.0)
    nan_at = jax.random.bernoulli(ks[12], p.nan_probability, (n,))
    component = jax.random.randint(ks[14], (n,), 0, 6)
    nan = nan_at[:, None] & (jnp.arange(6)[None, :] == component[:, None])
    limit = 0.4 * imu_dt
    jit_k = jax.random.normal(ks[13], (n + m,), dtype)
    imu_jitter = jnp.clip(p.imu_jitter * jit_k[:n], -limit, limit)
    vo_jitter = jnp.clip(p.vo_jitter * jit_k[n:], -limit, limit)
    return FaultDraw(blackout, dropped, delivered, reinit, duplicate, outlier, outlier_error,
                     spike, spike_value, nan, imu_jitter, vo_jitter)  # fmt: skip


def deduplicate(frame_time: Float[Array, " n"], has: Bool[Array, " n"]) -> Bool[Array, " n"]:
    """Which delivered measurements to keep: those whose frame time is newer than all before.

    Args:
        frame_time: (n,) frame timestamp of the measurement in each slot (s; ignored where
            `has` is off).
        has: (n,) bool, slots holding a delivered measurement.

    Returns:
        (n,) bool, `has[k] & (frame_time[k] > max(frame_time[i] for i < k if has[i]))`: a
        duplicated (or out-of-order) frame is rejected before it reaches the filter.
    """
    t = jnp.where(has, frame_time, -jnp.inf)
    before = jnp.concatenate([jnp.full((1,), -jnp.inf, t.dtype), jax.lax.cummax(t)[:-1]])
    return has & (frame_time > before)


def _jittered_imu(ideal: imu.ImuMeasurements, jitter: Array, dt: float | Array):
    """(gyro, accel) offsets `ideal(t_k + δ_k) - ideal(t_k)` for the first n samples."""
    samples = jnp.concatenate([ideal.gyro, ideal.accel], axis=-1)  # (n + 1, 6)
    fwd = samples[1:] - samples[:-1]  # (n, 6), slope over [t_k, t_{k+1}]
    bwd = jnp.concatenate([fwd[:1], fwd[:-1]])  # slope over [t_{k-1}, t_k]
    frac = (jitter / dt)[:, None]
    delta = jnp.where(frac >= 0, fwd, bwd) * frac
    return delta[:, :3], delta[:, 3:]


def simulate_run(
    key: Array,
    params: FaultParams,
    *,
    kinematics: imu.Kinematics,
    vo_index: Array,
    noise: imu.ImuNoise,
    vo_sigma: Float[Array, "2"],
    initial_sigma: Float[Array, "18"],
):
    """One run's filter inputs with faults injected (relative-pose VO; pure, jit/vmap-able).

    Args:
        key: the run's PRNG key.
        params: its fault class.
        kinematics: truth at the n + 1 IMU sample times `k / rate`.
        vo_index: (m,) state index (1..n) of each VO frame (frame 0 is `t_0`, the first clone).
        noise: simulated IMU noise; vo_sigma: (translation m, rotation rad) VO noise;
        initial_sigma: (18,) standard deviations of the initial error (drawn).

    Returns:
        `(inputs, initial, draw, delivered)`: `eskf.RunInputs` after `deduplicate`, the initial
        `FilterState`, the `FaultDraw`, and the (n,) bool slots delivered before deduplication.
    """
    k_imu, k_init, k_vo, k_fault = jax.random.split(key, 4)
    kin = kinematics
    dtype = kin.positions.dtype
    n = kin.timestamps.shape[0] - 1
    m = vo_index.shape[0]
    t = kin.timestamps
    dt = jnp.diff(t)
    duration = t[-1] - t[0]
    nominal_dt = duration / n
    frame_steps = vo_index - 1
    faults = draw(k_fault, params, frame_times=t[vo_index], frame_steps=frame_steps,
                  num_steps=n, duration=duration, imu_dt=nominal_dt)  # fmt: skip

    delta = initial_sigma * jax.random.normal(k_init, (state.ERROR_DIM,), dtype)
    meas = imu.simulate_measurements(
        k_imu, kin, noise, initial_accel_bias=delta[9:12], initial_gyro_bias=delta[12:15]
    )
    truth0 = state.make_state(kin.positions[0], kin.quaternions[0], velocity=kin.velocities[0])
    nominal0 = state.boxplus(truth0, jnp.concatenate([-delta[:9], jnp.zeros((9,), dtype)]))
    initial = eskf.initial_state(nominal0, initial_sigma)

    dg, da = _jittered_imu(imu.ideal_measurements(kin), faults.imu_jitter, nominal_dt)
    gyro = meas.gyro[:n] + dg + faults.spike_value[:, :3]
    accel = meas.accel[:n] + da + faults.spike_value[:, 3:]
    gyro = jnp.where(faults.nan[:, :3], jnp.nan, gyro)
    accel = jnp.where(faults.nan[:, 3:], jnp.nan, accel)

    # True poses at the (jittered) frame times; frame "-1" is t_0 (the initial clone).
    eps = faults.vo_jitter[:, None]
    r_all = quaternion.to_matrix(kin.quaternions)
    p_f = kin.positions[vo_index] + kin.velocities[vo_index] * eps
    p_f = p_f + 0.5 * kin.accelerations[vo_index] * eps * eps
    r_f = r_all[vo_index] @ so3.exp(kin.angular_velocities[vo_index] * eps)
    p_f = jnp.concatenate([kin.positions[:1], p_f])
    r_f = jnp.concatenate([r_all[:1], r_f])
    # Reference of frame j: the last delivered frame before it (-1: t_0), stored shifted by 1.
    last = jax.lax.cummax(jnp.where(faults.delivered, jnp.arange(1, m + 1), 0))
    ref = jnp.concatenate([jnp.zeros((1,), last.dtype), last[:-1]])
    cur = jnp.arange(1, m + 1)
    r_a, r_b = r_f[ref], r_f[cur]
    dp_true = jnp.einsum("mji,mj->mi", r_a, p_f[cur] - p_f[ref])
    dr_true = jnp.einsum("mji,mjk->mik", r_a, r_b)
    noise_vo = jax.random.normal(k_vo, (m, 6), dtype) * jnp.repeat(vo_sigma, 3)[None, :]
    err = noise_vo + jnp.where(faults.outlier[:, None], faults.outlier_error, 0.0)
    z = jnp.concatenate([dp_true + err[:, :3], so3.log(dr_true @ so3.exp(err[:, 3:]))], -1)

    measured = faults.delivered & ~faults.reinit
    has = jnp.zeros((n,), bool).at[frame_steps].set(measured)
    frame_time = jnp.zeros((n,), dtype).at[frame_steps].set(t[vo_index])
    # The copy of a duplicated frame, one step later (an empty slot: the VO stride is >= 2).
    dup_steps = jnp.where(faults.duplicate, frame_steps + 1, n)  # n: dropped by `.at`
    has = has.at[dup_steps].set(True, mode="drop")
    frame_time = frame_time.at[dup_steps].set(t[vo_index], mode="drop")
    keep = deduplicate(frame_time, has)
    # Measurement rows: the frames, then their duplicates (rows at step n are dropped).
    steps = jnp.concatenate([frame_steps, dup_steps])
    kept = jnp.where(steps < n, keep[jnp.minimum(steps, n - 1)], False)
    cov = jnp.broadcast_to(jnp.diag(jnp.repeat(vo_sigma**2, 3)), (2 * m, 6, 6))
    clone = jnp.concatenate([faults.delivered, jnp.zeros((m,), bool)])
    inputs = scatter(dt, gyro, accel, steps, jnp.concatenate([z, z]), cov, kept, clone)
    return inputs, initial, faults, has

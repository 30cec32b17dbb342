"""Random fault injection for Monte-Carlo studies of the ESKF (DESIGN.md §12, §15; issue 13).

A fault class is a `FaultParams` (traced scalars, so every class runs through one compiled
function), drawn per run from the run's key inside the jitted, vmapped run (`draw`). Shapes are
static: faults are masks over the n IMU steps and the m VO frames of the fault-free run.

- blackout: every frame in one window of `blackout_seconds` (uniform start) is lost (no
  measurement, no clone). VO tracking is lost too: the first frame after the window is only
  cloned (a new reference frame), without a measurement.
- drop: each frame is lost with `drop_probability`; the next delivered frame's relative pose is
  measured from the last delivered frame (as a front end matching against its last image), so
  the clone (taken at delivered frames only) is the right reference.
- duplicate: with `duplicate_probability` a frame's measurement is delivered a second time, one
  IMU step later, with the same frame timestamp. The clone has moved to that frame, so applying it
  again would measure the same motion twice from the wrong reference (a 0.1 s motion against a
  one-step prediction; at a few cm/s that passes the chi-square gate). `deduplicate` rejects a
  measurement whose frame timestamp is not newer than the last delivered one before it reaches
  the filter (DESIGN.md §15, duplicated timestamps); the clone is not touched by the copy.
- imu_spike: with `spike_probability` per sample, `spike_accel` (m/s²) and/or `spike_gyro`
  (rad/s) times U(1, 2) in a random direction is added. The filter's handling is
  `eskf.run(imu_limits=(accel_limit, gyro_limit), hold_skipped=True)`: a sample beyond the
  platform's limits is skipped and counted like a NaN sample (status `IMU_SKIPPED`), the step
  propagated with the last usable sample (so the estimate keeps up with time); a spike inside
  the limits would be absorbed (propagated) and count as not detected.
- imu_nan: with `nan_probability` per sample one of its six values is NaN (skipped as a spike).
- vo_outlier: with `outlier_probability` a measurement is replaced by a wrong relative pose
  (`outlier_translation` m and `outlier_rotation` rad, times U(1, 2), random directions) with the
  nominal, confident covariance; the filter's chi-square gate should reject it.
- jitter: IMU sample k is taken at `t_k + δ_k`, frame j at `t_j + ε_j` (Gaussian,
  `imu_jitter`, `vo_jitter` s, clipped to 0.4 IMU steps), the filter uses the nominal times.
  The true values at the jittered times are first/second order expansions of the truth
  (`a(t+δ)` by linear interpolation of the ideal samples; `p + v ε + ½ a ε²`, `R Exp(ω ε)`).

Only the relative-pose (stochastic cloning) VO model is supported.
"""

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.errors import InputError
from msjax.eval import metrics
from msjax.filters import eskf, gate, imu, state
from msjax.geometry import quaternion, so3

CLASSES = (
    "none", "blackout", "drop", "duplicate", "imu_spike", "imu_nan", "vo_outlier", "jitter",
    "all",
)  # fmt: skip
"""Fault classes of a study: one fault each, `"none"` (fault free) and `"all"` at once."""

POSE_DOF = 6
DIVERGENCE_SIGMAS = 30.0
"""A run diverged when a position error component exceeds 10 x its own 3-sigma (or non-finite)."""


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
    z_full = jnp.zeros((n, 6), dtype).at[frame_steps].set(z)
    # The copy of a duplicated frame, one step later (an empty slot: the VO stride is >= 2).
    dup_steps = jnp.where(faults.duplicate, frame_steps + 1, n)  # n: dropped by `.at`
    has = has.at[dup_steps].set(True, mode="drop")
    frame_time = frame_time.at[dup_steps].set(t[vo_index], mode="drop")
    z_full = z_full.at[dup_steps].set(z, mode="drop")
    keep = deduplicate(frame_time, has)
    cov = jnp.diag(jnp.repeat(vo_sigma**2, 3))
    inputs = eskf.RunInputs(
        dt=dt, gyro=gyro, accel=accel, z=z_full,
        z_cov=jnp.broadcast_to(cov, (n, 6, 6)),
        has_measurement=keep,
        clone_after=jnp.zeros((n,), bool).at[frame_steps].set(faults.delivered),
    )  # fmt: skip
    return inputs, initial, faults, has


def summarize_run(
    out: eskf.RunOutputs,
    pose_error: Float[Array, "n 6"],
    faults: FaultDraw,
    delivered: Bool[Array, " n"],
    inputs: eskf.RunInputs,
    frame_steps: Array,
) -> dict:
    """Per-run counts and NEES of a faulty run (jit/vmap-able).

    Args:
        out: `eskf.run`'s outputs; pose_error: (n, 6) `[p - p̂, Log(R̂ᵀ R)]` per step.
        faults, delivered, inputs: from `simulate_run`; frame_steps: (m,) filter step of
            each frame.

    Returns:
        Dict of arrays: `nees`, `nees_valid` (n,); scalars `non_finite`, `diverged`,
        `max_sigma_ratio` (largest |position error| / its σ, per axis), `final_position_error`,
        injected / handled counts per fault (`outliers`, `outliers_gated`, `inliers_gated`,
        `spikes`, `spikes_skipped`, `nans`, `nans_skipped`, `duplicates`,
        `duplicates_rejected`, `frames_lost`, `imu_skipped`).
    """
    status = out.status
    finite = jnp.all(jnp.isfinite(out.covariance_diag)) & jnp.all(jnp.isfinite(pose_error))
    finite = finite & jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in out.states]))
    sigma = jnp.sqrt(jnp.maximum(out.covariance_diag[:, :3], 1e-300))
    ratio = jnp.max(jnp.where(jnp.isfinite(pose_error[:, :3]), jnp.abs(pose_error[:, :3]), jnp.inf)
                    / sigma)  # fmt: skip
    nees = metrics.nees(pose_error, out.pose_covariance)
    gated = (status & eskf.GATED) != 0
    skipped = (status & eskf.IMU_SKIPPED) != 0
    frame_gated = gated[frame_steps]
    measured = faults.delivered & ~faults.reinit
    dup_steps = jnp.minimum(frame_steps + 1, status.shape[0] - 1)
    nan_any = jnp.any(faults.nan, axis=-1)

    def count(mask):
        return jnp.sum(mask).astype(jnp.int32)

    return {
        "nees": nees.values,
        "nees_valid": nees.valid,
        "non_finite": ~finite,
        "diverged": ~finite | (ratio > DIVERGENCE_SIGMAS),
        "max_sigma_ratio": ratio,
        "final_position_error": jnp.linalg.norm(pose_error[-1, :3]),
        "outliers": count(faults.outlier),
        "outliers_gated": count(faults.outlier & frame_gated),
        "inliers_gated": count(measured & ~faults.outlier & frame_gated),
        "spikes": count(faults.spike),
        "spikes_skipped": count(faults.spike & skipped),
        "nans": count(nan_any),
        "nans_skipped": count(nan_any & skipped),
        "duplicates": count(faults.duplicate),
        "duplicates_rejected": count(
            faults.duplicate & delivered[dup_steps] & ~inputs.has_measurement[dup_steps]
        ),  # fmt: skip
        "frames_lost": count(~faults.delivered),
        "imu_skipped": count(skipped),
    }


class ClassReport(NamedTuple):
    """Statistics of the runs of one fault class.

    Attributes:
        name: the class; runs: its run count; diverged, non_finite: runs.
        anees: time average of the per-step ANEES of the 6-dof pose error; anees_band: its 95%
            chi-square band for `runs` (`metrics.chi2_band(6, runs)`).
        gated: fraction of the class's injected gross faults that the filter rejected (VO
            outliers by the chi-square gate, IMU spikes and NaN samples skipped, duplicates
            rejected by timestamp); None where the class injects none of them.
        counts: totals of `summarize_run`'s counts; max_sigma_ratio: worst position error in σ.
        final_position_error: mean over runs (m).
    """

    name: str
    runs: int
    diverged: int
    non_finite: int
    anees: float
    anees_band: tuple[float, float]
    gated: float | None
    counts: dict
    max_sigma_ratio: float
    final_position_error: float

    def to_json(self) -> dict:
        """JSON-serialisable values."""
        return {**self._asdict(), "anees_band": list(self.anees_band)}


_GROSS = (("outliers", "outliers_gated"), ("spikes", "spikes_skipped"),
          ("nans", "nans_skipped"), ("duplicates", "duplicates_rejected"))  # fmt: skip
_COUNTS = ("outliers", "outliers_gated", "inliers_gated", "spikes", "spikes_skipped", "nans",
           "nans_skipped", "duplicates", "duplicates_rejected", "frames_lost",
           "imu_skipped")  # fmt: skip


def class_reports(per_run: dict, class_of_run: np.ndarray, classes: tuple[str, ...]) -> list:
    """One `ClassReport` per class from the per-run outputs of `summarize_run` (numpy).

    Bar-Shalom et al. 2001 §5.4 (ANEES and its band).
    """
    reports = []
    for c, name in enumerate(classes):
        sel = class_of_run == c
        runs = int(sel.sum())
        if runs == 0:
            continue
        series = np.asarray(metrics.anees(per_run["nees"][sel], mask=per_run["nees_valid"][sel]))
        lo, hi = (float(b) for b in metrics.chi2_band(POSE_DOF, runs))
        counts = {k: int(per_run[k][sel].sum()) for k in _COUNTS}
        injected = sum(counts[a] for a, _ in _GROSS)
        handled = sum(counts[b] for _, b in _GROSS)
        reports.append(ClassReport(
            name=name, runs=runs, diverged=int(per_run["diverged"][sel].sum()),
            non_finite=int(per_run["non_finite"][sel].sum()), anees=float(series.mean()),
            anees_band=(lo, hi), gated=handled / injected if injected else None, counts=counts,
            max_sigma_ratio=float(per_run["max_sigma_ratio"][sel].max()),
            final_position_error=float(per_run["final_position_error"][sel].mean()),
        ))  # fmt: skip
    return reports


def format_table(reports: list, *, seconds: dict | None = None) -> str:
    """A text table, one row per class: runs, divergences, non-finite, ANEES [band], gated %."""
    head = f"{'class':<11} {'runs':>6} {'diverged':>8} {'non-fin':>7} {'ANEES':>7} " \
           f"{'95% band':>15} {'gated':>7} {'wall s':>7}"  # fmt: skip
    lines = [head]
    for r in reports:
        gated = "-" if r.gated is None else f"{100 * r.gated:.1f}%"
        wall = "" if seconds is None else f"{seconds[r.name]:.1f}"
        band = f"[{r.anees_band[0]:.3f}, {r.anees_band[1]:.3f}]"
        lines.append(f"{r.name:<11} {r.runs:>6} {r.diverged:>8} {r.non_finite:>7} "
                     f"{r.anees:>7.3f} {band:>15} {gated:>7} {wall:>7}")  # fmt: skip
    return "\n".join(lines)


class FaultStudyResult(NamedTuple):
    """A fault study (`montecarlo.study(..., faults=...)`).

    Attributes:
        config: the study's settings (dict of JSON scalars, including the fault options).
        reports: one `ClassReport` per class, in the order of `FaultOptions.classes`.
        wall_seconds: per class, the wall time of its runs after compilation (s).
        total_seconds: wall time of all runs after compilation (s).
        compile_seconds: time to compile the one chunk function shared by all classes.
    """

    config: dict
    reports: list
    wall_seconds: dict
    total_seconds: float
    compile_seconds: float

    def to_json(self) -> dict:
        """JSON-serialisable summary (one entry per class)."""
        import platform

        return {
            **self.config,
            "classes": {
                r.name: {**r.to_json(), "wall_seconds": self.wall_seconds[r.name]}
                for r in self.reports
            },  # fmt: skip
            "total_seconds": self.total_seconds,
            "compile_seconds": self.compile_seconds,
            "devices": len(jax.devices()),
            "machine": f"{platform.machine()} {platform.system()} {platform.python_version()}",
        }

    def table(self) -> str:
        """`format_table` of the reports with their wall times."""
        return format_table(self.reports, seconds=self.wall_seconds)


__all__ = ["CLASSES", "ClassReport", "FaultDraw", "FaultOptions", "FaultParams",
           "FaultStudyResult", "class_reports", "deduplicate", "draw", "format_table",
           "simulate_run", "summarize_run"]  # fmt: skip

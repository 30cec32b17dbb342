"""Simulated IMU + VO runs for the Monte-Carlo studies of the ESKF (DESIGN.md §5, §12).

Each run flies the analytic trajectory of a synthetic grid sequence
(`msjax.data.trajectories`, the `trajN` part of the name; nothing is rendered) with its own
seeded IMU noise (`imu.simulate_measurements`), its own initial estimation error drawn from the
initial covariance, and simulated visual-odometry measurements at `vo_rate`:

- `mode="relative"`: the relative pose between consecutive camera frames,
  `[R_aᵀ(p_b - p_a) + n_p, Log(R_aᵀ R_b Exp(n_θ))]`, used by stochastic cloning
  (`measurements.RelativePose`, `clone_after` at every frame; Roumeliotis & Burdick 2002);
- `mode="absolute"`: the thesis's chained VO pose (thesis eq. 38-39, corrected in DESIGN §16),
  `p_k = p_{k-1} + R_{k-1} Δp_k`, `R_k = R_{k-1} ΔR_k` from the same noisy relative poses, its
  covariance grown by first-order composition
  `P_k = J P_{k-1} Jᵀ + J_n R_rel J_nᵀ`, `J = [[I, -R_{k-1}[Δp]x], [0, ΔRᵀ]]`,
  `J_n = blockdiag(R_{k-1}, I)`, fed to `measurements.AbsolutePose` as if independent — which
  it is not (consecutive chained poses share all earlier noise), so the filter is overconfident.

Sample convention (as `eskf.run`): IMU sample k at `t_k = k / imu_rate` is integrated over
`dt_k = t_{k+1} - t_k`; output k of the filter is the state at `t_{k+1}`, compared with the
ground truth there. The pose error is `[p - p̂, Log(R̂ᵀ R)]` (right perturbation, the filter's
error convention), its NEES `eᵀ P⁻¹ e` with the filter's `[δp, δθ]` covariance.

`simulate_runs` is the batched entry point (filter tuning, benchmarks); `make_config`,
`make_scenario` and `simulate_one` are the parts that `msjax.studies.montecarlo.study` runs inside
its sharded chunks.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from msjax.data import synthetic, trajectories
from msjax.filters import eskf, imu, measurements, state
from msjax.filters.inputs import scatter
from msjax.geometry import quaternion, se3, so3
from msjax.kinematics import Kinematics

MODES = ("relative", "absolute")

DEFAULT_VO_SIGMA = (0.01, math.radians(0.2))
"""Per-measurement VO noise: translation (m) and rotation (rad) standard deviations."""

DEFAULT_INITIAL_SIGMA = (0.01, 0.01, math.radians(0.2), 0.005, 5e-4, 0.0)
"""Initial standard deviations of `[δp (m), δv (m/s), δθ (rad), δa_b (m/s²), δw_b (rad/s), δg]`;
gravity is known (0)."""


class Truth(NamedTuple):
    """Ground truth of a batch of runs (the trajectory is shared, the biases are per run).

    Attributes:
        timestamps: (n,) time of filter output k, `t_{k+1}` (s).
        positions: (n, 3) `p_wb` (m).
        quaternions: (n, 4) `q_wb`.
        velocities: (n, 3) world velocity (m/s).
        distance: (n,) path length travelled since `t_0` (m).
        accel_bias: (runs, n, 3) true accelerometer bias (m/s²).
        gyro_bias: (runs, n, 3) true gyro bias (rad/s).
    """

    timestamps: Float[Array, " n"]
    positions: Float[Array, "n 3"]
    quaternions: Float[Array, "n 4"]
    velocities: Float[Array, "n 3"]
    distance: Float[Array, " n"]
    accel_bias: Float[Array, "runs n 3"]
    gyro_bias: Float[Array, "runs n 3"]


class Scenario(NamedTuple):
    """Arrays shared by every run (passed to the jitted chunk, replicated over devices)."""

    kinematics: Kinematics  # n + 1 samples
    vo_index: Array  # (m,) int, state index (1..n) of each VO frame
    noise: imu.ImuNoise
    vo_sigma: Array  # (2,)
    initial_sigma: Array  # (18,)


class SimulationConfig(NamedTuple):
    """Validated settings of a simulation (`make_config`): rates in Hz, `num_steps` IMU steps,
    a VO frame every `stride` steps."""

    sequence: str
    preset: str
    seconds: float
    imu_rate: float
    vo_rate: float
    mode: str
    num_steps: int
    stride: int


def trajectory_preset_of(name: str) -> str:
    """The trajectory preset ("traj1".."traj4") of a grid sequence name (ValueError if unknown)."""
    traj, _, _ = synthetic.parse_name(name)
    return traj


def make_config(
    *, sequence: str, seconds: float, imu_rate: float, vo_rate: float, mode: str
) -> SimulationConfig:
    """Check the settings of `simulate_runs` and derive the step counts (ValueError if bad)."""
    preset = trajectory_preset_of(sequence)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    for name, value in (("seconds", seconds), ("imu_rate", imu_rate), ("vo_rate", vo_rate)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    ratio = imu_rate / vo_rate
    stride = round(ratio)
    if stride < 1 or abs(ratio - stride) > 1e-9 * ratio:
        raise ValueError(
            f"imu_rate / vo_rate must be a whole number >= 1, got {imu_rate} / {vo_rate}"
        )
    num_steps = round(seconds * imu_rate)
    if num_steps < stride:
        raise ValueError(
            f"seconds * imu_rate = {num_steps} IMU steps is shorter than one VO interval "
            f"({stride} steps)"
        )
    return SimulationConfig(sequence, preset, float(seconds), float(imu_rate), float(vo_rate),
                            mode, num_steps, stride)  # fmt: skip


def make_scenario(
    config: SimulationConfig, noise: imu.ImuNoise, vo_sigma, initial_sigma
) -> tuple[Scenario, Array]:
    """The `Scenario` of a config and the (n + 1,) IMU sample times (s); ValueError on bad sigmas.

    `vo_sigma` (translation m, rotation rad) and `initial_sigma` (six blocks p, v, θ, a_b, w_b, g)
    are as in `simulate_runs`.
    """
    vo = np.asarray(vo_sigma, np.float64)
    init = np.asarray(initial_sigma, np.float64)
    if vo.shape != (2,) or not np.all(np.isfinite(vo)) or np.any(vo <= 0):
        raise ValueError(f"vo_sigma must be (translation m, rotation rad) > 0, got {vo_sigma!r}")
    if init.shape != (6,) or not np.all(np.isfinite(init)) or np.any(init < 0):
        raise ValueError(f"initial_sigma must be 6 finite values >= 0, got {initial_sigma!r}")
    dens = np.asarray(list(noise), np.float64)
    if dens.shape != (4,) or not np.all(np.isfinite(dens)) or np.any(dens < 0):
        raise ValueError(f"noise densities must be finite and >= 0, got {noise!r}")
    t = np.arange(config.num_steps + 1, dtype=np.float64) / config.imu_rate
    kin = trajectories.kinematics(config.preset, t)
    vo_index = jnp.arange(config.stride, config.num_steps + 1, config.stride)
    dtype = kin.positions.dtype
    scen = Scenario(
        kinematics=kin,
        vo_index=vo_index,
        noise=imu.ImuNoise(*(jnp.asarray(d, dtype) for d in dens)),
        vo_sigma=jnp.asarray(vo, dtype),
        initial_sigma=jnp.repeat(jnp.asarray(init, dtype), 3),
    )
    return scen, jnp.asarray(t, dtype)


def simulate_one(key: Array, scen: Scenario, mode: str):
    """Inputs, initial filter state and true biases of one run (pure, vmapped by the callers)."""
    k_imu, k_init, k_vo = jax.random.split(key, 3)
    kin = scen.kinematics
    dtype = kin.positions.dtype
    n = kin.timestamps.shape[0] - 1
    m = scen.vo_index.shape[0]
    # Initial error drawn from the initial covariance: truth = estimate ⊕ δ for p, v, θ; the
    # estimate's biases are zero and the true biases are δ_ab, δ_wb.
    delta = scen.initial_sigma * jax.random.normal(k_init, (state.ERROR_DIM,), dtype)
    meas = imu.simulate_measurements(
        k_imu, kin, scen.noise, initial_accel_bias=delta[9:12], initial_gyro_bias=delta[12:15]
    )
    truth0 = state.make_state(kin.positions[0], kin.quaternions[0], velocity=kin.velocities[0])
    inverse = jnp.concatenate([-delta[:9], jnp.zeros((9,), dtype)])
    nominal0 = state.boxplus(truth0, inverse)
    initial = eskf.initial_state(nominal0, scen.initial_sigma)

    # VO: noisy relative poses between consecutive frames (frame 0 at t_0).
    prev = jnp.concatenate([jnp.zeros((1,), scen.vo_index.dtype), scen.vo_index[:-1]])
    r_all = quaternion.to_matrix(kin.quaternions)
    r_a, r_b = r_all[prev], r_all[scen.vo_index]
    p_a, p_b = kin.positions[prev], kin.positions[scen.vo_index]
    dp_true = jnp.einsum("mji,mj->mi", r_a, p_b - p_a)
    dr_true = jnp.einsum("mji,mjk->mik", r_a, r_b)
    noise_vo = jax.random.normal(k_vo, (m, 6), dtype) * jnp.repeat(scen.vo_sigma, 3)[None, :]
    dp = dp_true + noise_vo[:, :3]
    dr = dr_true @ so3.exp(noise_vo[:, 3:])
    rel_cov = jnp.diag(jnp.repeat(scen.vo_sigma**2, 3))
    if mode == "relative":
        z = jnp.concatenate([dp, so3.log(dr)], axis=-1)
        z_cov = jnp.broadcast_to(rel_cov, (m, 6, 6))
    else:

        def chain(carry, x):
            r, p, cov = carry
            dp_k, dr_k = x
            cov = se3.compose_covariance(cov, r, dp_k, dr_k, rel_cov)
            p = p + r @ dp_k
            r = r @ dr_k
            return (r, p, cov), (p, so3.log(r), cov)

        carry0 = (r_all[0], kin.positions[0], jnp.zeros((6, 6), dtype))
        _, (p_abs, rv_abs, covs) = jax.lax.scan(chain, carry0, (dp, dr))
        z = jnp.concatenate([p_abs, rv_abs], axis=-1)
        z_cov = covs
    step = scen.vo_index - 1  # filter step k ends at state index k + 1
    dt = jnp.diff(kin.timestamps)
    inputs = scatter(
        dt, meas.gyro[:n], meas.accel[:n], step, z, z_cov, clone=mode == "relative"
    )
    return inputs, initial, meas.accel_bias[1:], meas.gyro_bias[1:]


def model_of(mode: str) -> Any:
    """The measurement model of a mode: `RelativePose()` or `AbsolutePose()`."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return measurements.RelativePose() if mode == "relative" else measurements.AbsolutePose()


def truth_arrays(kin: Kinematics):
    """`(timestamps, positions, quaternions, velocities, distance)` at the filter outputs
    (samples 1..n of `kin`; shapes as `Truth`)."""
    p = kin.positions
    steps = jnp.linalg.norm(jnp.diff(p, axis=0), axis=-1)
    return kin.timestamps[1:], p[1:], kin.quaternions[1:], kin.velocities[1:], jnp.cumsum(steps)


def simulate_runs(
    key: Array,
    *,
    num_runs: int,
    sequence: str = "traj1-none-empty",
    seconds: float = 30.0,
    imu_rate: float = 200.0,
    vo_rate: float = 10.0,
    mode: str = "relative",
    noise: imu.ImuNoise = imu.MTI_G_710,
    vo_sigma: tuple[float, float] = DEFAULT_VO_SIGMA,
    initial_sigma: tuple[float, ...] = DEFAULT_INITIAL_SIGMA,
) -> tuple[eskf.RunInputs, eskf.FilterState, Truth]:
    """Simulated inputs of `num_runs` seeded runs on a grid sequence's analytic trajectory.

    Args:
        key: PRNG key; run r uses `fold_in(key, r)`.
        num_runs: number of runs (>= 1).
        sequence: a `synthetic.GRID` name; only its trajectory preset is used.
        seconds: duration (s); `round(seconds * imu_rate)` IMU steps.
        imu_rate: IMU sample rate (Hz).
        vo_rate: VO frame rate (Hz); `imu_rate / vo_rate` must be a whole number.
        mode: `"relative"` (cloning) or `"absolute"` (chained VO pose), module docstring.
        noise: the simulator's `ImuNoise` (the filter's `NoiseParams` are the caller's choice).
        vo_sigma: per-measurement VO noise (translation m, rotation rad).
        initial_sigma: six standard deviations of the initial error blocks (p, v, θ, a_b, w_b, g),
            each applied to its 3 axes; the initial estimate is drawn from them.

    Returns:
        `(inputs, initial, truth)`: `eskf.RunInputs` and `eskf.FilterState` with a leading
        (num_runs,) axis, and `Truth`.

    Raises:
        ValueError: unknown sequence or mode, non-positive sizes, rates whose ratio is not whole.
    """
    if not isinstance(num_runs, int) or num_runs < 1:
        raise ValueError(f"num_runs must be an int >= 1, got {num_runs!r}")
    config = make_config(
        sequence=sequence, seconds=seconds, imu_rate=imu_rate, vo_rate=vo_rate, mode=mode
    )
    scen, _ = make_scenario(config, noise, vo_sigma, initial_sigma)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(num_runs))
    sim = jax.jit(jax.vmap(simulate_one, in_axes=(0, None, None)), static_argnums=(2,))
    inputs, initial, ab, wb = sim(keys, scen, mode)
    t, p, q, v, dist = truth_arrays(scen.kinematics)
    return inputs, initial, Truth(t, p, q, v, dist, ab, wb)


def pose_and_heading_errors(states: state.NominalState, positions: Array, quaternions: Array):
    """Pose error `truth ⊖ estimate = [p - p̂, Log(R̂ᵀ R)]` (..., 6) (`se3.boxminus`) and the
    heading (yaw) error magnitude (..., ) rad."""
    r_est = quaternion.to_matrix(states.quaternion)
    r_true = quaternion.to_matrix(quaternions)
    e = se3.boxminus(se3.Pose(r_true, positions), se3.Pose(r_est, states.position))
    yaw_est = jnp.arctan2(r_est[..., 1, 0], r_est[..., 0, 0])
    yaw_true = jnp.arctan2(r_true[..., 1, 0], r_true[..., 0, 0])
    d = yaw_est - yaw_true
    heading = jnp.abs(jnp.arctan2(jnp.sin(d), jnp.cos(d)))
    return e, heading

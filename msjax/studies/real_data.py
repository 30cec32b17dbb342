"""Shared parts of the real-data ESKF experiments (DESIGN.md §5): timelines, inputs, runs, poses.

The experiments are `msjax.studies.euroc_bias` (EuRoC V1_02 gyro-bias estimation and INS drift)
and `msjax.studies.kitti_gps` (KITTI 00 IMU + GPS); `benchmarks/real_data.py` runs both, prints
the table and writes `benchmarks/results/real_data.json`, and `tests/filters/test_eskf_real.py`
runs the same functions on the shared data. This module holds what both use: IMU/measurement
timelines merged for `eskf.run`, its inputs and its shared jitted entry point, pure INS positions
and pose-matrix/trajectory conversions (numpy side).

The experiments run in float64: enable `jax_enable_x64` before calling them (the tests' conftest
and `benchmarks/real_data.py` do).
"""

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data.kitti import matrix_to_quaternion, quaternion_to_matrix
from msjax.data.sequence import Trajectory
from msjax.filters import eskf
from msjax.filters.inputs import scatter
from msjax.filters.ins import integrate
from msjax.filters.state import NominalState


def pose_matrices(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """(n, 4, 4) pose matrices from (n, 3) positions and (n, 4) quaternions `[w, x, y, z]`."""
    m = np.tile(np.eye(4), (len(positions), 1, 1))
    m[:, :3, :3] = quaternion_to_matrix(np.asarray(quaternions))
    m[:, :3, 3] = positions
    return m


def trajectory_from_matrices(timestamps: np.ndarray, matrices: np.ndarray) -> Trajectory:
    """`Trajectory` of (n,) timestamps (s) and (n, 4, 4) pose matrices."""
    return Trajectory(
        np.asarray(timestamps, np.float64),
        matrices[:, :3, 3].copy(),
        matrix_to_quaternion(matrices[:, :3, :3]),
    )


def merged_timeline(
    imu_t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, meas_t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Insert measurement times into the IMU timeline so that a step ends at each measurement.

    Each inserted knot repeats the IMU sample in force (zero-order hold, the Euler model of
    DESIGN.md §4), so the propagation is unchanged and each measurement is applied at its exact
    time instead of at the nearest IMU sample. Measurement times outside
    `(imu_t[0], imu_t[-1]]` are dropped; a time within 1 µs of an IMU sample uses that sample.

    Returns:
        `(t (N,), gyro (N, 3), accel (N, 3), meas_step (M,))`: the merged knots and samples, and
        for each kept measurement the step `k` whose end `t[k + 1]` is its time (so the run's
        `has_measurement[k]` holds it, with `dt[k] = t[k + 1] - t[k]`).
    """
    keep = (meas_t > imu_t[0] + 1e-6) & (meas_t <= imu_t[-1])
    m = meas_t[keep]
    near = np.abs(imu_t[np.clip(np.searchsorted(imu_t, m), 0, len(imu_t) - 1)] - m) < 1e-6
    extra = m[~near]
    t = np.concatenate([imu_t, extra])
    order = np.argsort(t, kind="stable")
    t = t[order]
    src = np.searchsorted(imu_t, t, side="right") - 1  # the IMU sample in force at each knot
    step = np.searchsorted(t, m - 1e-6, side="left") - 1
    step = np.where(np.abs(t[step + 1] - m) < 1e-6, step, step + 1)
    return t, gyro[src], accel[src], step


def make_inputs(
    t: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    meas_step: np.ndarray,
    z: np.ndarray,
    z_cov: np.ndarray,
) -> "eskf.RunInputs":
    """`RunInputs` for one run: step k propagates sample k over `t[k+1] - t[k]`, then updates.

    The last sample has `dt = 0` (a no-op step), so `states[k]` lies at `t[k + 1]` for
    `k < N - 1`. `z` (M, m) and `z_cov` (M, m, m) go to the steps `meas_step` (M,).
    """
    dt = np.append(np.diff(t), 0.0)
    return scatter(dt, gyro, accel, meas_step, z, z_cov, clone=False)


def run_filter(params, inputs, initial, model, *, gate: float | None = None) -> "eskf.RunOutputs":
    """`eskf.run` through its shared jitted entry point, `eskf.run_jit`."""
    return eskf.run_jit(params, inputs, initial, model=model, gate=gate)


_ins = jax.jit(integrate)


def ins_positions(state0: NominalState, gyro, accel, dt) -> np.ndarray:
    """(n, 3) positions (m) of the pure INS (`ins.integrate`, jitted) from `state0` over the
    (n, 3) gyro (rad/s) and accel (m/s²) samples with (n,) steps `dt` (s)."""
    return np.asarray(_ins(state0, jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt)).position)


"""The ESKF on real data: EuRoC V1_02 gyro-bias estimation and KITTI 00 IMU + GPS (DESIGN.md §5).

Run as `python benchmarks/real_data.py [--quick] [--data DIR]`. It prints a table and writes
`benchmarks/results/real_data.json`. `tests/filters/test_eskf_real.py` imports the experiment
functions below (`euroc_*`, `kitti_*`), so the test and this script measure the same thing.

1. EuRoC V1_02_medium (`euroc_v102_imu_gt`, 200 Hz ADIS16448 IMU, Vicon ground truth at 40 Hz):
   ESKF initialised at the ground-truth pose and velocity with zero biases, IMU noise preset
   `ADIS16448`, `AbsolutePose` updates from the ground truth at 2 Hz (every 20th gt0 row, sigma
   1 cm / 0.5 deg). Its gyro bias after 20 s is compared with gt0's `b_w` columns. Pure INS drift
   over 10 s from the ground-truth state is reported with the ground-truth biases subtracted and
   without.
2. KITTI 00 (`kitti00_imu_gps`, 469.6 s, 3.7 km): ESKF with every 1 Hz GPS fix as a `Position`
   measurement, chi-square gating at 99.9 %, IMU noise from gtsam's IMUKittiExampleGPS metadata
   (conversion in `KITTI_IMU_NOISE`) with the accelerometer density inflated 30x
   (`KITTI_ACCEL_INFLATION`: with the sigmas as given the gated filter loses lock).
   Initialised from the first GPS fixes only: position and
   velocity from the first two fixes, roll/pitch from the mean specific force of the first
   0.2 s, yaw from the direction of the GPS velocity. Scored with the folder README's protocol:
   ground-truth time `46534.998 + t`, nearest-timestamp association within 0.05 s, SE(3)
   Umeyama alignment, position ATE RMSE. The filter estimates the IMU (OXTS) pose; the primary
   score moves each estimated IMU pose to cam0 with the README's calibration
   (`T_w_cam0 = T_w_imu T_imu_cam0`) and compares with the cam0 ground truth; the secondary one
   compares the IMU positions with the ground truth moved to the IMU (`T_w_imu = T_w_cam0
   T_cam0_imu`). The raw GPS fixes are scored the same way as the reference (0.878 m against
   cam0, 0.638 m against the IMU-frame ground truth).
"""

import argparse
import math
import os
import pathlib
import time
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from msjax.data import euroc, kitti  # noqa: E402
from msjax.data.kitti import matrix_to_quaternion, quaternion_to_matrix  # noqa: E402
from msjax.data.sequence import Trajectory  # noqa: E402
from msjax.eval.association import associate  # noqa: E402
from msjax.eval.metrics import ate, chi2_ppf  # noqa: E402
from msjax.filters import eskf, measurements  # noqa: E402
from msjax.filters.imu import ADIS16448, ImuNoise  # noqa: E402
from msjax.filters.inputs import scatter  # noqa: E402
from msjax.filters.ins import integrate  # noqa: E402
from msjax.filters.state import NominalState, make_state  # noqa: E402
from msjax.geometry import quaternion  # noqa: E402

EUROC = "euroc_v102_imu_gt"
KITTI = "kitti00_imu_gps"

# ----------------------------------------------------------------------------- constants

KITTI_TIME_OFFSET = 46534.998
"""IMU time (s of day) of KITTI ground-truth time 0 (README: correlation of omegaZ and yaw rate)."""

ASSOCIATION_MAX_DIFF = 0.05
"""Nearest-timestamp association tolerance of the README's protocol (s)."""

GTSAM_DT = 0.0100395199348279
"""`AverageDeltaT` of KittiEquivBiasedImu_metadata.txt (s)."""

KITTI_IMU_NOISE = ImuNoise(
    accel_noise_density=0.01,
    gyro_noise_density=1.75e-4,
    accel_bias_random_walk=1.67e-4 / math.sqrt(GTSAM_DT),
    gyro_bias_random_walk=2.91e-6 / math.sqrt(GTSAM_DT),
)
"""gtsam IMUKittiExampleGPS sigmas as continuous densities. gtsam's `accelerometerCovariance`
and `gyroscopeCovariance` are continuous-time (`PreintegrationParams`: its integration divides
them by `dt`), so `AccelerometerSigma` 0.01 and `GyroscopeSigma` 1.75e-4 are already densities
(m/s²/√Hz, rad/s/√Hz). The bias sigmas are per IMU sample: the example's bias between-factor
over `N` samples has sigma `sqrt(N) * sigma_b`, a random walk of step `sigma_b` per sample,
i.e. a density `sigma_b / sqrt(dt)` with `dt = AverageDeltaT`: 1.667e-3 m/s³/√Hz and
2.904e-5 rad/s²/√Hz."""

KITTI_ACCEL_INFLATION = 30.0
"""Factor on gtsam's accelerometer density used by the ESKF (`KITTI_FILTER_NOISE`). With gtsam's
sigmas as given, the gated filter is inconsistent on this data (ungated mean NIS 25 instead of 3)
and loses lock for good at 35 s, where the specific force shows a 1 s, 0.7 m/s² vertical
excursion that the GPS height does not follow; every later fix is then gated out. Of the factors
1, 10, 30 (x gyro 1 or 10), 30 is the smallest with which the gated filter keeps every fix; the
choice uses only the filter's own gate decisions and NIS, never the ground truth."""

KITTI_FILTER_NOISE = KITTI_IMU_NOISE._replace(
    accel_noise_density=KITTI_IMU_NOISE.accel_noise_density * KITTI_ACCEL_INFLATION
)
"""IMU noise of the KITTI ESKF: gtsam's densities with the accelerometer's inflated 30x."""

KITTI_GPS_SIGMA = 0.265
"""GPS position sigma (m) per axis: gtsam's example uses precision 1 / 0.07 m⁻² (sigma
sqrt(0.07) = 0.265 m). `kitti_gps_sigma_scan` checks it against the filter's own NIS."""

KITTI_GRAVITY = (0.0, 0.0, -9.8)
"""The gtsam example's gravity (`MakeSharedU(9.8)`) in the local z-up GPS frame (m/s²)."""

# KITTI raw 2011_10_03 calibration (README): X_velo = R X_imu + T, X_cam0 = Tr X_velo.
_R_VELO_IMU = np.array(
    [
        [9.999976e-01, 7.553071e-04, -2.035826e-03],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02],
        [2.024406e-03, 1.482454e-02, 9.998881e-01],
    ]
)
_T_VELO_IMU = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])
_TR_CAM_VELO = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    ]
)


def kitti_cam0_from_imu() -> np.ndarray:
    """(4, 4) `T_cam0_imu` (`x_cam0 = T x_imu`) from the README's imu->velo->cam0 calibration."""
    t_velo_imu = np.eye(4)
    t_velo_imu[:3, :3], t_velo_imu[:3, 3] = _R_VELO_IMU, _T_VELO_IMU
    t_cam_velo = np.eye(4)
    t_cam_velo[:3] = _TR_CAM_VELO
    return t_cam_velo @ t_velo_imu


def kitti_cam0_lever_arm() -> np.ndarray:
    """(3,) position of cam0 in the IMU frame (m), about (1.10, -0.32, 0.75)."""
    return np.linalg.inv(kitti_cam0_from_imu())[:3, 3]


# ----------------------------------------------------------------------------- helpers


def _matrices(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    m = np.tile(np.eye(4), (len(positions), 1, 1))
    m[:, :3, :3] = quaternion_to_matrix(np.asarray(quaternions))
    m[:, :3, 3] = positions
    return m


def _trajectory(timestamps: np.ndarray, matrices: np.ndarray) -> Trajectory:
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


def _ins_positions(state0: NominalState, gyro, accel, dt) -> np.ndarray:
    return np.asarray(_ins(state0, jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt)).position)


# ----------------------------------------------------------------------------- EuRoC


class Euroc(NamedTuple):
    """EuRoC V1_02 arrays on the IMU timeline from the first ground-truth stamp (numpy)."""

    t: np.ndarray  # (n,) IMU stamps, s, t[0] = first gt0 stamp inside the IMU record
    gyro: np.ndarray  # (n, 3) rad/s
    accel: np.ndarray  # (n, 3) m/s²
    gt_index: np.ndarray  # (n,) row of gt0 at each IMU stamp, -1 where none
    gt_p: np.ndarray  # (m, 3) gt0 positions, m (40 Hz)
    gt_q: np.ndarray  # (m, 4) gt0 q_wb [w, x, y, z]
    gt_v: np.ndarray  # (m, 3) gt0 velocities, m/s
    gt_bw: np.ndarray  # (m, 3) gt0 gyro bias b_w, rad/s
    gt_ba: np.ndarray  # (m, 3) gt0 accel bias b_a, m/s²


def euroc_load(root: pathlib.Path) -> Euroc:
    """Load V1_02's IMU and gt0, cut the IMU to start at the first gt0 stamp inside it.

    gt0 stamps are on the IMU's 5 ms grid (both rounded to 10 µs), so every gt0 row inside the
    record matches one IMU stamp exactly (checked to 1 µs).
    """
    imu = euroc.read_imu(root / "imu0_data.csv")
    gt = euroc.read_groundtruth(root / "gt0_data.csv")
    t_imu, t_gt = np.asarray(imu.timestamps), np.asarray(gt.trajectory.timestamps)
    j = np.clip(np.searchsorted(t_gt, t_imu), 0, len(t_gt) - 1)
    gt_index = np.where(np.abs(t_gt[j] - t_imu) < 1e-6, j, -1)
    first = int(np.argmax(gt_index >= 0))
    return Euroc(
        t_imu[first:],
        np.asarray(imu.gyro)[first:],
        np.asarray(imu.accel)[first:],
        gt_index[first:],
        *(np.asarray(a) for a in (gt.trajectory.positions, gt.trajectory.quaternions)),
        *(np.asarray(a) for a in (gt.velocities, gt.gyro_bias, gt.accel_bias)),
    )


def _euroc_state(data: Euroc, k: int, *, with_biases: bool) -> NominalState:
    j = int(data.gt_index[k])
    return make_state(
        jnp.asarray(data.gt_p[j]),
        jnp.asarray(data.gt_q[j]),
        velocity=jnp.asarray(data.gt_v[j]),
        accel_bias=jnp.asarray(data.gt_ba[j]) if with_biases else None,
        gyro_bias=jnp.asarray(data.gt_bw[j]) if with_biases else None,
    )


EUROC_INITIAL_SIGMAS = np.array(
    [0.01] * 3 + [0.05] * 3 + [math.radians(1.0)] * 3 + [0.2] * 3 + [0.05] * 3 + [1e-3] * 3
)
"""Initial standard deviations (δp m, δv m/s, δθ rad, δa_b m/s², δw_b rad/s, δg m/s²): the
state starts at the ground truth (Vicon: mm, about 1 cm/s), biases at zero with sigmas several
times the ADIS16448's typical turn-on bias (gt0: |b_w| 0.08 rad/s, |b_a| 0.14 m/s²)."""


def euroc_bias_run(
    data: Euroc, *, seconds: float = 20.0, rate: float = 2.0, sigma_p: float = 0.01,
    sigma_deg: float = 0.5,
) -> dict:
    """ESKF with gt0 `AbsolutePose` updates at `rate`; gyro bias error after `seconds`.

    Returns a dict: `gyro_bias` (3,) estimate, `gyro_bias_gt` (3,), `gyro_bias_error` (3,)
    estimate minus gt0 `b_w` at the end (rad/s), same for the accel bias, `accepted`, `status`
    counts, the final 3-sigma of the gyro bias.
    """
    n = int(round(seconds * 200.0)) + 1
    t, gyro, accel, gidx = data.t[:n], data.gyro[:n], data.accel[:n], data.gt_index[:n]
    # gt0 rows every 1/rate s (40 Hz / rate), at steps k with t[k + 1] = gt time.
    every = int(round(40.0 / rate))
    rows = np.nonzero(gidx >= 0)[0]
    rows = rows[(gidx[rows] - gidx[0]) % every == 0]
    rows = rows[rows > 0]
    j = gidx[rows]
    rotvec = np.asarray(quaternion.log(jnp.asarray(data.gt_q[j])))
    z = np.concatenate([data.gt_p[j], rotvec], axis=1)
    cov = np.diag([sigma_p**2] * 3 + [math.radians(sigma_deg) ** 2] * 3)
    inputs = make_inputs(t, gyro, accel, rows - 1, z, np.tile(cov, (len(rows), 1, 1)))
    x0 = _euroc_state(data, 0, with_biases=False)
    initial = eskf.initial_state(x0, jnp.asarray(EUROC_INITIAL_SIGMAS))
    params = eskf.NoiseParams.from_imu_noise(ADIS16448)
    out = run_filter(params, inputs, initial, measurements.AbsolutePose())
    k_end = n - 2  # states[n - 2] lies at t[n - 1]; the last step (dt = 0) is a no-op
    bw = np.asarray(out.states.gyro_bias[k_end])
    ba = np.asarray(out.states.accel_bias[k_end])
    j_end = int(gidx[n - 1]) if gidx[n - 1] >= 0 else int(gidx[rows[-1]])
    bw_gt, ba_gt = data.gt_bw[j_end], data.gt_ba[j_end]
    sig = np.sqrt(np.asarray(out.covariance_diag[k_end]))
    status = np.asarray(out.status)
    return {
        "seconds": float(t[n - 1] - t[0]),
        "updates": int(len(rows)),
        "accepted": int(np.asarray(out.accepted).sum()),
        "status_nonzero": int((status != 0).sum()),
        "gyro_bias": bw.tolist(),
        "gyro_bias_gt": np.asarray(bw_gt).tolist(),
        "gyro_bias_error": (bw - bw_gt).tolist(),
        "gyro_bias_error_max": float(np.abs(bw - bw_gt).max()),
        "gyro_bias_3sigma": (3 * sig[eskf.WB]).tolist(),
        "accel_bias_error": (ba - ba_gt).tolist(),
        "accel_bias_3sigma": (3 * sig[eskf.AB]).tolist(),
        "finite": bool(np.all(np.isfinite(np.asarray(out.covariance_diag)))),
    }


def euroc_ins_drift(data: Euroc, *, seconds: float = 10.0) -> dict:
    """Pure INS (Euler, 200 Hz) from the gt0 state at the first stamp, position error vs gt0.

    Two runs: biases at gt0's `b_w`, `b_a` of the first stamp ("gt biases"), and biases zero.
    Returns the position error norm (m) after `seconds` for each.
    """
    n = int(round(seconds * 200.0)) + 1
    t = data.t[:n]
    dt = np.append(np.diff(t), 0.0)
    j_end = int(data.gt_index[n - 1])
    p_gt = data.gt_p[j_end]
    res = {"seconds": float(t[n - 1] - t[0])}
    for name, wb in (("with_gt_biases", True), ("zero_biases", False)):
        x0 = _euroc_state(data, 0, with_biases=wb)
        p = _ins_positions(x0, data.gyro[:n], data.accel[:n], dt)
        res[name] = float(np.linalg.norm(p[n - 1] - p_gt))
    return res


# ----------------------------------------------------------------------------- KITTI


class Kitti(NamedTuple):
    """KITTI 00 raw arrays (numpy) and the ground truth in both frames."""

    imu_t: np.ndarray  # (n,) s of day
    gyro: np.ndarray  # (n, 3) rad/s, OXTS frame (x fwd, y left, z up)
    accel: np.ndarray  # (n, 3) m/s²
    gps_t: np.ndarray  # (m,) s of day
    gps_p: np.ndarray  # (m, 3) local metric positions, m
    gt_cam0: Trajectory  # cam0-to-world, stamps shifted to IMU time
    gt_imu: Trajectory  # IMU-to-world (T_w_cam0 T_cam0_imu), same stamps


def kitti_load(root: pathlib.Path) -> Kitti:
    """Load the OXTS IMU (seed row dropped), GPS fixes and cam0 ground truth (IMU time)."""
    imu = kitti.read_oxts_imu(root / "KittiEquivBiasedImu.txt.gz")
    gps_t, gps_p = kitti.read_gps(root / "KittiGps_converted.txt")
    gt = kitti.read_poses(root / "KITTI_00_gt.txt", root / "KITTI_00_gt_times.txt")
    stamps = np.asarray(gt.timestamps) + KITTI_TIME_OFFSET
    m_cam = _matrices(np.asarray(gt.positions), np.asarray(gt.quaternions))
    m_imu = m_cam @ kitti_cam0_from_imu()
    return Kitti(
        np.asarray(imu.timestamps),
        np.asarray(imu.gyro),
        np.asarray(imu.accel),
        gps_t,
        gps_p,
        _trajectory(stamps, m_cam),
        _trajectory(stamps, m_imu),
    )


def score(ref: Trajectory, est: Trajectory) -> dict:
    """README protocol: nearest stamps within 0.05 s, SE(3) Umeyama, position ATE (m)."""
    ri, ei = associate(ref, est, max_diff=ASSOCIATION_MAX_DIFF)
    r = ate(np.asarray(ref.positions)[ri], np.asarray(est.positions)[ei], align="se3")
    return {"rmse": float(r.stats["rmse"]), "max": float(r.stats["max"]), "pairs": int(len(ri))}


def kitti_gps_scores(data: Kitti) -> dict:
    """The raw GPS fixes scored against cam0 and against the IMU-frame ground truth."""
    gps = Trajectory(data.gps_t, data.gps_p, np.tile([1.0, 0.0, 0.0, 0.0], (len(data.gps_t), 1)))
    return {"vs_cam0": score(data.gt_cam0, gps), "vs_imu": score(data.gt_imu, gps)}


KITTI_INITIAL_SIGMAS = np.array(
    [1.0] * 3 + [1.0, 1.0, 0.3] + [math.radians(2.0)] * 2 + [math.radians(10.0)]
    + [0.1] * 3 + [1e-3] * 3 + [1e-3] * 3
)
"""Initial standard deviations for the GPS initialisation (δp m, δv m/s, δθ rad (roll, pitch,
yaw about the body axes), δa_b m/s², δw_b rad/s, δg m/s²): position and velocity from two fixes
2.9 s apart (car speeding up or turning: ~1 m/s), yaw from that velocity direction (10 deg), the
accel bias prior of gtsam's example (0.1)."""


def kitti_initial_state(data: Kitti) -> NominalState:
    """Nominal state at the first IMU stamp from the first two GPS fixes and the first 0.2 s of IMU.

    Position: linear interpolation of GPS fixes 0 and 1 (which bracket the first IMU stamp);
    velocity: their difference quotient; roll/pitch: `measurements.static_initialization` of the
    first 20 IMU samples (the car is moving but nearly unaccelerated); yaw: the heading of the
    GPS velocity, the body x axis (forward) pointing along it. Biases zero. No ground truth used.
    """
    t0 = data.imu_t[0]
    i1 = int(np.searchsorted(data.gps_t, t0))
    ta, tb = data.gps_t[i1 - 1], data.gps_t[i1]
    pa, pb = data.gps_p[i1 - 1], data.gps_p[i1]
    vel = (pb - pa) / (tb - ta)
    pos = pa + vel * (t0 - ta)
    q_tilt, _ = measurements.static_initialization(
        jnp.asarray(data.gyro[:20]), jnp.asarray(data.accel[:20]), gravity_norm=9.8
    )
    heading_tilted = np.asarray(quaternion.rotate(q_tilt, jnp.array([1.0, 0.0, 0.0])))
    yaw = math.atan2(vel[1], vel[0]) - math.atan2(heading_tilted[1], heading_tilted[0])
    q_yaw = quaternion.exp(jnp.array([0.0, 0.0, yaw]))
    q0 = quaternion.multiply(q_yaw, q_tilt)
    return make_state(jnp.asarray(pos), q0, velocity=jnp.asarray(vel), gravity=KITTI_GRAVITY)


def kitti_inputs(data: Kitti, *, sigma: float, seconds: float | None = None):
    """Merged timeline, `RunInputs` with the GPS fixes as `Position` measurements."""
    imu_t, gyro, accel = data.imu_t, data.gyro, data.accel
    if seconds is not None:
        n = int(np.searchsorted(imu_t, imu_t[0] + seconds, side="right"))
        imu_t, gyro, accel = imu_t[:n], gyro[:n], accel[:n]
    keep = (data.gps_t > imu_t[0] + 1e-6) & (data.gps_t <= imu_t[-1])
    t, g, a, step = merged_timeline(imu_t, gyro, accel, data.gps_t)
    z = data.gps_p[keep]
    cov = np.tile(np.eye(3) * sigma**2, (len(z), 1, 1))
    return t, make_inputs(t, g, a, step, z, cov)


def _estimate(t: np.ndarray, out) -> tuple[np.ndarray, np.ndarray]:
    """IMU pose matrices (N-1, 4, 4) at t[1:], from `run` outputs (last no-op step dropped)."""
    p = np.asarray(out.states.position)[:-1]
    q = np.asarray(out.states.quaternion)[:-1]
    return t[1:], _matrices(p, q)


def kitti_eskf(
    data: Kitti,
    *,
    sigma: float = KITTI_GPS_SIGMA,
    lever_arm=(0.0, 0.0, 0.0),
    noise: ImuNoise = KITTI_FILTER_NOISE,
    gate_p: float | None = 0.999,
    seconds: float | None = None,
) -> dict:
    """ESKF with every GPS fix as a `Position(lever_arm)` measurement, scored by `score`.

    Returns a dict with `vs_cam0` (estimated IMU poses moved to cam0 by the calibration, against
    the cam0 ground truth), `vs_imu` (IMU positions against the IMU-frame ground truth), the
    accepted / gated counts, the mean NIS (expected 3 for a consistent filter) and
    `final_gyro_bias`, `final_accel_bias`.
    """
    t, inputs = kitti_inputs(data, sigma=sigma, seconds=seconds)
    initial = eskf.initial_state(kitti_initial_state(data), jnp.asarray(KITTI_INITIAL_SIGMAS))
    gate = None if gate_p is None else float(chi2_ppf(gate_p, 3))
    model = measurements.Position(lever_arm=jnp.asarray(lever_arm, dtype=jnp.float64))
    out = run_filter(eskf.NoiseParams.from_imu_noise(noise), inputs, initial, model, gate=gate)
    ts, m_imu = _estimate(t, out)
    m_cam = m_imu @ np.linalg.inv(kitti_cam0_from_imu())
    has = np.asarray(inputs.has_measurement)
    acc = np.asarray(out.accepted)
    nis = np.asarray(out.nis)[has & acc]
    status = np.asarray(out.status)
    return {
        "vs_cam0": score(data.gt_cam0, _trajectory(ts, m_cam)),
        "vs_imu": score(data.gt_imu, _trajectory(ts, m_imu)),
        "fixes": int(has.sum()),
        "accepted": int((has & acc).sum()),
        "gated": int(((status & 2) != 0).sum()),
        "mean_nis": float(nis.mean()) if nis.size else float("nan"),
        "final_gyro_bias": np.asarray(out.final.nominal.gyro_bias).tolist(),
        "final_accel_bias": np.asarray(out.final.nominal.accel_bias).tolist(),
        "finite": bool(np.all(np.isfinite(np.asarray(out.covariance_diag)))),
    }


def kitti_gt_frame_alignment(data: Kitti):
    """SE(3) that maps IMU-frame ground-truth positions into the GPS frame (fit on raw GPS).

    Used only to express INS errors in the GPS frame; it is fitted between the GPS fixes and the
    ground truth, not between any estimate and the ground truth.
    """
    gps = Trajectory(data.gps_t, data.gps_p, np.tile([1.0, 0.0, 0.0, 0.0], (len(data.gps_t), 1)))
    ri, ei = associate(data.gt_imu, gps, max_diff=ASSOCIATION_MAX_DIFF)
    r = ate(data.gps_p[ei], np.asarray(data.gt_imu.positions)[ri], align="se3")
    return np.asarray(r.alignment.rotation), np.asarray(r.alignment.translation)


def kitti_ins(data: Kitti, *, horizons=(30.0, 60.0)) -> dict:
    """INS alone (no GPS after the start) from the GPS initial state: position error (m).

    The error at each horizon is the distance between the INS position and the IMU-frame
    ground truth mapped into the GPS frame by `kitti_gt_frame_alignment`. Also the same INS
    started from the ground-truth IMU pose and velocity (central difference of the 10 Hz ground
    truth) in that frame, with zero biases, to separate initialisation error from IMU drift.
    """
    rot, trans = kitti_gt_frame_alignment(data)
    gt_t = np.asarray(data.gt_imu.timestamps)
    gt_p = np.asarray(data.gt_imu.positions) @ rot.T + trans
    gt_r = np.einsum("ij,njk->nik", rot, quaternion_to_matrix(np.asarray(data.gt_imu.quaternions)))
    t = data.imu_t[: int(np.searchsorted(data.imu_t, data.imu_t[0] + max(horizons) + 0.5))]
    dt = np.append(np.diff(t), 0.0)
    g, a = data.gyro[: len(t)], data.accel[: len(t)]
    k = int(np.argmin(np.abs(gt_t - t[0])))
    vel = (gt_p[k + 1] - gt_p[k - 1]) / (gt_t[k + 1] - gt_t[k - 1])
    starts = {
        "from_gps_init": kitti_initial_state(data),
        "from_gt_init": make_state(
            jnp.asarray(gt_p[k] + vel * (t[0] - gt_t[k])),
            jnp.asarray(matrix_to_quaternion(gt_r[k][None])[0]),
            velocity=jnp.asarray(vel),
            gravity=KITTI_GRAVITY,
        ),
    }
    res: dict = {}
    for name, x0 in starts.items():
        p = _ins_positions(x0, g, a, dt)
        errs = {}
        for h in horizons:
            i = int(np.searchsorted(t, t[0] + h))
            ref = np.array([np.interp(t[i], gt_t, gt_p[:, c]) for c in range(3)])
            errs[f"{h:g}s"] = float(np.linalg.norm(p[i] - ref))
        res[name] = errs
    return res


# ----------------------------------------------------------------------------- script


def main(argv=None) -> None:
    """Run both experiments, print a table, write benchmarks/results/real_data.json."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="EuRoC + KITTI first 120 s only")
    parser.add_argument("--data", default=None, help="shared data folder (default ../shared/data)")
    args = parser.parse_args(argv)
    here = pathlib.Path(__file__).resolve().parents[1]
    default = here.parent / "shared" / "data"
    root = pathlib.Path(args.data or os.environ.get("MSJAX_DATA") or default)
    from _common import machine, write_results  # on sys.path when run as a script

    results: dict = {"machine": machine(), "quick": args.quick}
    t0 = time.perf_counter()

    ev = euroc_load(root / EUROC)
    results["euroc"] = {"bias_20s": euroc_bias_run(ev), "ins_10s": euroc_ins_drift(ev)}
    kd = kitti_load(root / KITTI)
    seconds = 120.0 if args.quick else None
    results["kitti"] = {
        "gps_raw": kitti_gps_scores(kd),
        "eskf": kitti_eskf(kd, seconds=seconds),
        "eskf_cam0_lever_arm": kitti_eskf(
            kd, seconds=seconds, lever_arm=tuple(kitti_cam0_lever_arm())
        ),
        "eskf_no_gate": kitti_eskf(kd, seconds=seconds, gate_p=None),
        "eskf_gtsam_sigmas": kitti_eskf(kd, seconds=seconds, noise=KITTI_IMU_NOISE),
        "eskf_gtsam_sigmas_no_gate": kitti_eskf(
            kd, seconds=seconds, noise=KITTI_IMU_NOISE, gate_p=None
        ),
        "ins": kitti_ins(kd),
    }
    if not args.quick:
        results["kitti"]["gps_sigma_scan"] = {
            f"{s:g}": kitti_eskf(kd, sigma=s) for s in (0.15, 0.5, 1.0)
        }
    results["seconds"] = time.perf_counter() - t0

    e, k = results["euroc"], results["kitti"]
    b = e["bias_20s"]
    print("EuRoC V1_02 (ADIS16448, AbsolutePose from gt0 at 2 Hz, 1 cm / 0.5 deg)")
    print(f"  gyro bias error after {b['seconds']:.1f} s: {np.round(b['gyro_bias_error'], 5)} "
          f"rad/s (max {b['gyro_bias_error_max']:.2e}, target < 2e-3)")
    print(f"  INS 10 s position error: with gt biases {e['ins_10s']['with_gt_biases']:.3f} m, "
          f"zero biases {e['ins_10s']['zero_biases']:.3f} m")
    print(f"KITTI 00 ({'first 120 s' if args.quick else 'full 469.6 s'}), position ATE RMSE (m)")
    print(f"  {'method':34s} {'vs cam0 GT':>10s} {'vs IMU GT':>10s} {'acc/fixes':>10s} {'NIS':>6s}")
    g = k["gps_raw"]
    label = "raw GPS fixes (whole drive)"
    print(f"  {label:34s} {g['vs_cam0']['rmse']:10.3f} {g['vs_imu']['rmse']:10.3f}")
    rows = [("eskf", "ESKF + GPS (lever arm 0)"),
            ("eskf_cam0_lever_arm", "ESKF + GPS (lever arm = cam0)"),
            ("eskf_no_gate", "ESKF + GPS (no gating)"),
            ("eskf_gtsam_sigmas", "ESKF, gtsam sigmas as given"),
            ("eskf_gtsam_sigmas_no_gate", "ESKF, gtsam sigmas, no gating")]
    scan = k.get("gps_sigma_scan", {})
    rows += [(f"gps_sigma_scan/{s}", f"ESKF + GPS sigma {s} m") for s in scan]
    for key, label in rows:
        r = k["gps_sigma_scan"][key.split("/")[1]] if "/" in key else k[key]
        print(f"  {label:34s} {r['vs_cam0']['rmse']:10.3f} {r['vs_imu']['rmse']:10.3f} "
              f"{r['accepted']:4d}/{r['fixes']:<5d} {r['mean_nis']:6.2f}")
    for name, errs in k["ins"].items():
        print(f"  INS alone {name}: " + ", ".join(f"{h} {v:.2f} m" for h, v in errs.items()))
    print(f"total {results['seconds']:.1f} s")
    out = write_results("real_data", results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

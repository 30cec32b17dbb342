"""The ESKF on KITTI 00 with IMU + GPS, scored by the folder README's protocol (DESIGN.md §5).

KITTI 00 (`kitti00_imu_gps`, 469.6 s, 3.7 km): ESKF with every 1 Hz GPS fix as a `Position`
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

Run by `benchmarks/real_data.py` and `tests/filters/test_eskf_real.py`; the helpers it shares
with the other experiment are in `msjax.studies.real_data`.
The experiments run in float64: enable `jax_enable_x64` before calling them (the tests' conftest
and `benchmarks/real_data.py` do).
"""

import math
import pathlib
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from msjax.data import kitti
from msjax.data.kitti import matrix_to_quaternion, quaternion_to_matrix
from msjax.data.sequence import Trajectory
from msjax.eval.association import associate
from msjax.eval.metrics import ate, chi2_ppf
from msjax.filters import eskf, measurements
from msjax.filters.imu import ImuNoise
from msjax.filters.state import NominalState, make_state
from msjax.geometry import quaternion
from msjax.studies.real_data import (
    ins_positions,
    make_inputs,
    merged_timeline,
    pose_matrices,
    run_filter,
    trajectory_from_matrices,
)

KITTI = "kitti00_imu_gps"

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
    m_cam = pose_matrices(np.asarray(gt.positions), np.asarray(gt.quaternions))
    m_imu = m_cam @ kitti_cam0_from_imu()
    return Kitti(
        np.asarray(imu.timestamps),
        np.asarray(imu.gyro),
        np.asarray(imu.accel),
        gps_t,
        gps_p,
        trajectory_from_matrices(stamps, m_cam),
        trajectory_from_matrices(stamps, m_imu),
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
    return t[1:], pose_matrices(p, q)


def kitti_eskf(
    data: Kitti,
    *,
    sigma: float = KITTI_GPS_SIGMA,
    lever_arm=(0.0, 0.0, 0.0),
    noise: ImuNoise = KITTI_FILTER_NOISE,
    gate_p: float | None = 0.999,
    seconds: float | None = None,
    score_after: float | None = None,
) -> dict:
    """ESKF with every GPS fix as a `Position(lever_arm)` measurement, scored by `score`.

    Returns a dict with `vs_cam0` (estimated IMU poses moved to cam0 by the calibration, against
    the cam0 ground truth), `vs_imu` (IMU positions against the IMU-frame ground truth), the
    accepted / gated counts, the mean NIS (expected 3 for a consistent filter) and
    `final_gyro_bias`, `final_accel_bias`. `score_after` (s from the first IMU sample) scores
    only the poses from then on (their own SE(3) alignment), e.g. a hold-out second half.
    """
    t, inputs = kitti_inputs(data, sigma=sigma, seconds=seconds)
    initial = eskf.initial_state(kitti_initial_state(data), jnp.asarray(KITTI_INITIAL_SIGMAS))
    gate = None if gate_p is None else float(chi2_ppf(gate_p, 3))
    model = measurements.Position(lever_arm=jnp.asarray(lever_arm, dtype=jnp.float64))
    out = run_filter(eskf.NoiseParams.from_imu_noise(noise), inputs, initial, model, gate=gate)
    ts, m_imu = _estimate(t, out)
    if score_after is not None:
        keep = ts >= data.imu_t[0] + score_after
        ts, m_imu = ts[keep], m_imu[keep]
    m_cam = m_imu @ np.linalg.inv(kitti_cam0_from_imu())
    has = np.asarray(inputs.has_measurement)
    acc = np.asarray(out.accepted)
    nis = np.asarray(out.nis)[has & acc]
    status = np.asarray(out.status)
    return {
        "vs_cam0": score(data.gt_cam0, trajectory_from_matrices(ts, m_cam)),
        "vs_imu": score(data.gt_imu, trajectory_from_matrices(ts, m_imu)),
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
        p = ins_positions(x0, g, a, dt)
        errs = {}
        for h in horizons:
            i = int(np.searchsorted(t, t[0] + h))
            ref = np.array([np.interp(t[i], gt_t, gt_p[:, c]) for c in range(3)])
            errs[f"{h:g}s"] = float(np.linalg.norm(p[i] - ref))
        res[name] = errs
    return res



def kitti_noise_fit(
    data: Kitti,
    *,
    fraction: float = 0.5,
    start: ImuNoise = KITTI_IMU_NOISE,
    steps: int = 40,
    sigma: float = KITTI_GPS_SIGMA,
) -> dict:
    """Fit the four IMU noise densities by the innovation likelihood on the first `fraction`
    of KITTI 00 and score the filter on the rest (issue 16's real-data check).

    `msjax.filters.tuning.fit(loss="nll", optimizer="lbfgs")` through the ungated ESKF with the
    GPS fixes as `Position` measurements from `start` (gtsam's sigmas as given, with which the
    gated filter loses lock); no ground truth is used. The fitted densities and the hand-tuned
    ones (`KITTI_FILTER_NOISE`: the accelerometer's inflated 30x) then run the gated filter over
    the whole sequence, each scored on the poses after the split (`kitti_eskf(score_after=)`).

    Returns:
        `{"split_s", "fitted": densities, "nll": {"start", "fitted", "hand_tuned"} on the
        training half, "heldout": {"fitted", "hand_tuned", "start"}: `kitti_eskf` results on
        the second half, "seconds"}`.
    """
    import time

    from msjax.filters import tuning

    t0 = time.perf_counter()
    split = fraction * float(data.imu_t[-1] - data.imu_t[0])
    _, inputs = kitti_inputs(data, sigma=sigma, seconds=split)
    initial = eskf.initial_state(kitti_initial_state(data), jnp.asarray(KITTI_INITIAL_SIGMAS))
    model = measurements.Position(lever_arm=jnp.zeros(3, jnp.float64))
    # The NLL needs no ground truth: the batch's positions are placeholders.
    train = (inputs, initial, jnp.zeros((inputs.dt.shape[0], 3)))
    p0 = eskf.NoiseParams.from_imu_noise(start)
    fitted, _ = tuning.fit(p0, train, loss="nll", steps=steps, optimizer="lbfgs", model=model)
    batch = tuning.as_batch(train)
    nll = {
        name: float(tuning.nll_loss(p, batch, model=model))
        for name, p in (("start", p0), ("fitted", fitted),
                        ("hand_tuned", eskf.NoiseParams.from_imu_noise(KITTI_FILTER_NOISE)))
    }  # fmt: skip
    noise = fitted.to_imu_noise()
    heldout = {
        name: kitti_eskf(data, noise=n, sigma=sigma, score_after=split)
        for name, n in (("fitted", noise), ("hand_tuned", KITTI_FILTER_NOISE), ("start", start))
    }
    return {
        "split_s": split,
        "fitted": {k: float(v) for k, v in noise._asdict().items()},
        "nll": nll,
        "heldout": heldout,
        "seconds": time.perf_counter() - t0,
    }

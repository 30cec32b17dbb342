"""The VIO pipeline: front-end, batched VO back-end, INS, ESKF and evaluation (DESIGN.md §7, §13).

For a `msjax.data.Sequence` and a camera configuration ("visible", "thermal", "multispectral",
"fourway", "union"), `run_sequence` computes three trajectories at the frame times and scores
them against the ground truth:

- **VO** (`msjax.vio.visual`): the front-end over every frame pair (k, k+1) (one thread per
  core), the VO back-end batched over the pairs, each camera motion and its BA covariance
  converted to a body-frame `RelativePose` measurement. The VO trajectory chains these from
  the ground-truth pose of frame 0, `p_t = p_{t-1} + R_{t-1} T_vo`, `R_t = R_{t-1} R_vo`
  (thesis eq. 38-39 as corrected in DESIGN.md §16); an unmeasured pair repeats the last
  measured body motion (constant velocity; the identity before the first one).
- **INS**: `msjax.filters.ins.integrate` (Euler, DESIGN.md §4) from the ground-truth position,
  attitude and velocity at frame 0 with zero biases (the biases are unknown to a user; the EKF
  estimates them), sampled at the frames' IMU indices.
- **EKF**: `msjax.filters.eskf.run` on the IMU samples from frame 0 to the last frame, started
  from the same state as the INS, with the parameters `params` (`msjax.vio.params.VioParams`:
  the initial standard deviations, the IMU noise, each modality's VO covariance scale and the
  chi-square gate on each measurement, probability 0.999 by default, 6 degrees of freedom;
  by default the preset of the data source, `imu.MTI_G_710` for `msjax.data.synthetic` and
  `imu.ADIS16448` for EuRoC). `model="relative"` (default):
  `measurements.RelativePose` by stochastic cloning, a clone at every frame and the VO motion of
  pair (k, k+1) applied at frame k+1. `model="absolute"` (the thesis's option): the chained VO
  pose as `measurements.AbsolutePose`, its covariance grown by the exact first-order
  composition (`jax.jacfwd`); an unmeasured pair grows it by the last measured motion's
  covariance (the substituted motion is assumed as uncertain as that one) and gives no
  measurement.
- **union**: the visible and the thermal VO each give a measurement of the same interval, fed to
  the EKF as two measurement slots of the same step, each gated on its own (so a modality in
  interference is gated out). Its VO trajectory uses, per pair, the information-weighted mean of
  the two body motions when both are measured and agree (chi-square test of their difference at
  the gate probability), else the one with the smaller covariance trace.

Frame timestamps must coincide with IMU timestamps (within `TIME_TOLERANCE`), as in the synthetic
sequences (integer nanoseconds) and EuRoC; otherwise `prepare` raises a `ValueError` naming the
frame. The ground truth is taken at the frame times (linear / slerp interpolation between its
samples, exact where they coincide).

IMU and ground truth are optional (DESIGN.md §9), and what is absent says why in its entry:
- no IMU (a KITTI odometry folder): the frames are the reference camera's timestamps; only the
  VO runs; the INS and EKF entries are `{"status": ABSENT_NO_IMU, "ate": None, ...}` and they
  have no trajectory.
- no ground truth: the VO starts at the identity (the world is the body at frame 0); the INS and
  EKF, which need a start state (velocity, attitude to gravity) that msjax cannot yet find by
  itself, are `ABSENT_NO_START`; the VO trajectory is computed and its entry has the status
  `UNSCORED` with every metric None. `UNSCORED` is an estimate, not a failure
  (`msjax.vio.report.any_measured` counts it).
With both present the run is exactly the one described above.

Metrics (`msjax.eval.metrics`): ATE after SE(3) Umeyama alignment (evo's `evo_ape -a`, metres),
RPE between consecutive frames (translation, m, and rotation, deg), and drift % = the final
position error (unaligned: every method starts at the ground truth) / the distance travelled.

Failures (DESIGN.md §15): image content never raises (statuses, skipped measurements, counted in
the results); a configuration that raises anyway (e.g. missing cameras) is recorded as
`"status": "failed: <message>"` and the others still run.
"""

import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data.sequence import Sequence, Trajectory
from msjax.errors import InputError
from msjax.eval import metrics
from msjax.filters import eskf, ins, measurements, state
from msjax.filters.gate import chi2_ppf
from msjax.geometry import quaternion, se3
from msjax.vio import params as vio_params
from msjax.vio.params import VioParams
from msjax.vio.visual import (
    MIN_INLIERS,
    VisualMeasurements,
    chain_with_covariance,
    compose_trajectory,
    fill_constant_velocity,
    fuse_vo,
    reference_camera,
    visual_measurements,
)

CONFIGS = ("visible", "thermal", "multispectral", "fourway", "union")
"""Camera configurations (DESIGN.md §7); "union" fuses the visible and thermal VO in the EKF."""
METHODS = ("ins", "vo", "ekf")
MODELS = ("relative", "absolute")

TIME_TOLERANCE = 1e-6
"""Seconds: a frame timestamp must equal an IMU timestamp to within this."""

FRONTEND_OPTIONS: dict[str, dict[str, Any]] = {
    # Real driving at 1226x370 (README, "Real images"): five times the corners of a 640x480
    # image, bucketed over a wide grid; row correlation for stereo; a fourth pyramid level and
    # a 2 px forward-backward check for the large image motion of near points at the borders
    # (at 1 px the check dropped 40 % of the tracks, mostly the near ones that fix the scale);
    # points to 80 m (far points fix the rotation).
    "kitti": dict(capacity=1500, grid=(16, 5), stereo_matcher="ncc", levels=4,
                  fb_threshold=2.0, max_depth=80.0),
}  # fmt: skip
"""`vision.Frontend` options by `sequence.metadata["source"]` when `run_sequence` gets none
(other sources: the Frontend's defaults, tuned on the synthetic world)."""

VO_OPTIONS: dict[str, dict[str, Any]] = {
    # RANSAC at 1.5 px (the OpenCV references' threshold); BA with each point's depth
    # uncertainty from a 0.5 px disparity noise (`stereo_vo.estimate_motion`).
    "kitti": dict(threshold_px=1.5, disparity_sigma=0.5),
}
"""`stereo_vo.estimate_motion` options by data source when `run_sequence` gets none."""

SLOTS = 2
"""Measurement slots of the EKF per frame step (two: "union" = visible + thermal)."""

ABSENT_NO_IMU = "absent: no IMU"
"""Status of the INS and EKF entries of a sequence without IMU (a VO-only run)."""
ABSENT_NO_START = "absent: no ground truth to start the INS from"
"""Status of the INS and EKF entries of a sequence with IMU but no ground truth: their start
state (velocity, attitude to gravity) would come from it; msjax has no initialiser yet."""
UNSCORED = "unscored: no ground truth"
"""Status of an estimate (VO) of a sequence without ground truth: computed, metrics None."""


# --------------------------------------------------------------------------- frames, IMU, GT


class Frames(NamedTuple):
    """The frames of a run and the IMU samples between the first and the last.

    Attributes:
        times: (N,) frame timestamps (s).
        imu_index: (N,) index of each frame's IMU sample in `sequence.imu`.
        groundtruth: body ground truth at the frame times (N poses).
        velocity0: (3,) ground-truth world velocity at frame 0 (m/s; zeros if unknown).
        imu_times: (n + 1,) IMU timestamps from frame 0 to the last frame.
        gyro: (n + 1, 3) rad/s; accel: (n + 1, 3) m/s² (the last sample is not integrated).
        source: `sequence.metadata["source"]`.
    """

    times: np.ndarray
    imu_index: np.ndarray
    groundtruth: Trajectory
    velocity0: np.ndarray
    imu_times: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    source: str


def _interpolate_groundtruth(seq: Sequence, times: np.ndarray):
    """Ground-truth poses (and velocity at times[0]) at `times`, slerp / linear in between."""
    if seq.groundtruth is None:
        raise ValueError(f"sequence {seq.name!r} has no ground truth")
    gt = seq.groundtruth.trajectory
    t = np.asarray(gt.timestamps, np.float64)
    gt_p = np.asarray(gt.positions, np.float64)
    gt_q = np.asarray(gt.quaternions, np.float64)
    if times[0] < t[0] - TIME_TOLERANCE or times[-1] > t[-1] + TIME_TOLERANCE:
        raise ValueError(
            f"sequence {seq.name!r}: ground truth covers {t[0]:.6f}..{t[-1]:.6f} s, frames "
            f"{times[0]:.6f}..{times[-1]:.6f} s"
        )
    hi = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    lo = hi - 1
    frac = np.clip((times - t[lo]) / np.maximum(t[hi] - t[lo], 1e-12), 0.0, 1.0)
    # Frames on ground-truth samples (synthetic: the IMU grid) take them exactly.
    frac = np.where(np.abs(times - t[lo]) <= TIME_TOLERANCE, 0.0, frac)
    frac = np.where(np.abs(times - t[hi]) <= TIME_TOLERANCE, 1.0, frac)
    pos = gt_p[lo] + frac[:, None] * (gt_p[hi] - gt_p[lo])
    if np.all((frac == 0.0) | (frac == 1.0)):
        quat = np.where((frac == 0.0)[:, None], gt_q[lo], gt_q[hi])
    else:
        quat = np.asarray(quaternion.slerp(gt_q[lo], gt_q[hi], frac))
    vel = seq.groundtruth.velocities
    if vel is None:
        v0 = np.zeros(3)
    else:
        v = np.asarray(vel, np.float64)
        v0 = v[lo[0]] + frac[0] * (v[hi[0]] - v[lo[0]])
    return Trajectory(np.asarray(times, np.float64), pos, quat), v0


def prepare(seq: Sequence, config_camera: str, frames: int | None = None) -> Frames:
    """The frame times of camera `config_camera`, their IMU indices, the IMU slice and the GT.

    Args:
        seq: a sequence with IMU and ground truth (`run_sequence` runs without them through
            `frame_times`).
        config_camera: the camera whose timestamps are the frames (the reference camera).
        frames: use the first `frames` frames (>= 2); None: all.

    Raises:
        ValueError: no IMU / ground truth, too few frames, or a frame whose timestamp is no IMU
            timestamp (naming the frame).
    """
    if seq.imu is None:
        raise ValueError(f"sequence {seq.name!r} has no IMU")
    times = frame_times(seq, config_camera, frames)
    t_imu = np.asarray(seq.imu.timestamps, np.float64)
    idx = np.clip(np.searchsorted(t_imu, times), 0, len(t_imu) - 1)
    prev = np.clip(idx - 1, 0, len(t_imu) - 1)
    idx = np.where(np.abs(t_imu[prev] - times) < np.abs(t_imu[idx] - times), prev, idx)
    bad = np.flatnonzero(np.abs(t_imu[idx] - times) > TIME_TOLERANCE)
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f"sequence {seq.name!r}: frame {k} at {times[k]:.9f} s has no IMU sample within "
            f"{TIME_TOLERANCE} s (nearest {t_imu[idx[k]]:.9f} s); frames must lie on IMU samples"
        )
    if np.any(np.diff(idx) <= 0):
        raise ValueError(f"sequence {seq.name!r}: two frames map to the same IMU sample")
    gt, v0 = _interpolate_groundtruth(seq, times)
    i0, i1 = int(idx[0]), int(idx[-1])
    return Frames(
        times, idx, gt, v0, t_imu[i0 : i1 + 1], np.asarray(seq.imu.gyro, np.float64)[i0 : i1 + 1],
        np.asarray(seq.imu.accel, np.float64)[i0 : i1 + 1],
        str(seq.metadata.get("source", "")),
    )  # fmt: skip


def frame_times(seq: Sequence, config_camera: str, frames: int | None = None) -> np.ndarray:
    """(N,) float64 timestamps of the reference camera `config_camera`, the first `frames`.

    Raises:
        ValueError: `frames` < 2 or fewer than 2 frames.
    """
    times = np.asarray(seq.cameras[config_camera].timestamps, np.float64)
    if frames is not None:
        if frames < 2:
            raise ValueError(f"frames must be >= 2, got {frames}")
        times = times[:frames]
    if times.shape[0] < 2:
        raise ValueError(f"sequence {seq.name!r}: need at least 2 frames, got {times.shape[0]}")
    return times


def _initial_nominal(fr: Frames) -> state.NominalState:
    return state.make_state(
        np.asarray(fr.groundtruth.positions)[0],
        np.asarray(fr.groundtruth.quaternions)[0],
        velocity=fr.velocity0,
    )


def _start_pose(fr: Frames) -> se3.Pose:
    """The ground-truth body-to-world pose of frame 0."""
    return _start_pose_of(fr.groundtruth)


def _start_pose_of(groundtruth: Trajectory) -> se3.Pose:
    q0 = np.asarray(groundtruth.quaternions)[0]
    return se3.Pose(
        quaternion.to_matrix(jnp.asarray(q0)), jnp.asarray(np.asarray(groundtruth.positions)[0])
    )


_INS = jax.jit(lambda x0, g, a, dt: ins.integrate(x0, g, a, dt, method="euler"))
_INITIAL_STATE = jax.jit(eskf.initial_state)  # one compilation instead of ~40 eager kernels


IMU_BUCKET = 1000
"""IMU steps of the INS and EKF runs are padded to a multiple of this (steps with dt = 0, which
both skip), so sequences of similar length share one compilation."""


def _padding(n: int) -> int:
    return (-n) % IMU_BUCKET


def _pad_inputs(inputs: eskf.RunInputs) -> eskf.RunInputs:
    """Append `_padding` empty steps (dt = 0: skipped by the filter, no measurement, no clone)."""
    pad = _padding(inputs.dt.shape[0])

    # numpy on the host: eager jnp here compiled a kernel per operation on the first call.
    def ext(x):
        x = np.asarray(x)
        return np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)])

    cov = np.asarray(inputs.z_cov)
    eye = np.broadcast_to(np.eye(cov.shape[-1]), (pad, *cov.shape[1:]))
    return eskf.RunInputs(
        ext(inputs.dt),
        ext(inputs.gyro),
        ext(inputs.accel),
        ext(inputs.z),
        jnp.asarray(np.concatenate([cov, eye])),  # a transfer, not a compiled operation
        ext(inputs.has_measurement),
        ext(inputs.clone_after),
    )


def integrate_ins(fr: Frames) -> Trajectory:
    """INS alone from the ground-truth state of frame 0 with zero biases, at the frame times."""
    dt = np.diff(fr.imu_times)
    pad = _padding(dt.shape[0])
    # Padded steps have dt = 0, which `ins` skips: one compilation per IMU_BUCKET of length.
    states = _INS(
        _initial_nominal(fr), np.pad(fr.gyro[:-1], ((0, pad), (0, 0))),
        np.pad(fr.accel[:-1], ((0, pad), (0, 0))), np.pad(dt, (0, pad)),
    )  # fmt: skip
    local = fr.imu_index - fr.imu_index[0]
    return Trajectory(
        fr.times, np.asarray(states.position)[local], np.asarray(states.quaternion)[local]
    )


def available_configs(seq: Sequence) -> tuple[str, ...]:
    """The configurations a sequence's cameras support (e.g. only "visible" for EuRoC)."""
    pairs = set(seq.stereo_pairs)
    out: list[str] = [c for c in ("visible", "thermal", "multispectral") if c in pairs]
    if {"visible", "thermal"} <= pairs:
        out += ["fourway", "union"]
    return tuple(c for c in CONFIGS if c in out)


# --------------------------------------------------------------------------- EKF


_EKF: dict[str, Callable] = {}


def _ekf(model: str):
    if model not in _EKF:
        m = measurements.RelativePose() if model == "relative" else measurements.AbsolutePose()
        _EKF[model] = jax.jit(
            lambda p, i, f, g: eskf.run(p, i, f, model=m, gate=g)  # type: ignore[arg-type]
        )
    return _EKF[model]


class FilterResult(NamedTuple):
    """EKF trajectory at the frames and what happened to the measurements.

    Attributes:
        trajectory: N poses at the frame times.
        counts: measurement counts (given, used, gated, unusable, skipped per slot; IMU steps
            skipped).
        outputs: the raw `eskf.RunOutputs` (two slots; padded with skipped steps at the end).
    """

    trajectory: Trajectory
    counts: dict[str, Any]
    outputs: eskf.RunOutputs


def run_filter(
    fr: Frames,
    slots: list[VisualMeasurements],
    *,
    model: str = "relative",
    params: VioParams | None = None,
) -> FilterResult:
    """The ESKF on the IMU with one measurement slot per VO source (module docstring).

    Args:
        fr: `prepare`d frames.
        slots: one `VisualMeasurements` per slot (two for "union"), their covariances as the
            EKF is to take them (`scale_measurements` applies `params.vo_variance_scale`).
        model: "relative" (cloning, default) or "absolute" (chained VO pose).
        params: IMU noise, initial standard deviations and gate (`msjax.vio.params`; None:
            the defaults of the frames' data source, `params.for_source`).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    params = vio_params.for_source(fr.source) if params is None else params
    sig = np.asarray(params.initial_sigma(), np.float64)
    local = fr.imu_index - fr.imu_index[0]
    steps = local[1:] - 1  # step after which frame j + 1 is reached
    if not 1 <= len(slots) <= SLOTS:
        raise ValueError(f"need 1 to {SLOTS} measurement slots, got {len(slots)}")
    # Always SLOTS slots (unused ones empty): every configuration shares one compilation.
    s = SLOTS
    entries: list[list[Any]] = [[None] * s for _ in steps]
    start = _start_pose(fr)
    for j, vm in enumerate(slots):
        if vm.z.shape[0] != steps.shape[0]:
            raise ValueError(f"slot {j}: {vm.z.shape[0]} pairs for {len(fr.times)} frames")
        if model == "relative":
            zs, covs = vm.z, vm.z_cov
        else:
            filled = fill_constant_velocity(vm.z, vm.ok)
            grown = np.array(vm.z_cov)
            last = np.eye(6) * 1e-6
            for k in range(grown.shape[0]):
                if vm.ok[k]:
                    last = grown[k]
                else:
                    grown[k] = last
            za, ca = chain_with_covariance(start, jnp.asarray(filled), jnp.asarray(grown))
            zs, covs = np.asarray(za), np.asarray(ca)
        for k in np.flatnonzero(vm.ok).tolist():
            entries[k][j] = (zs[k], covs[k])
    clone = np.zeros(local[-1], bool)
    if model == "relative":
        clone[steps] = True
    inputs = eskf.make_inputs(
        fr.imu_times, fr.gyro, fr.accel, measurement_dim=6,
        measurements={int(steps[k]): entries[k] for k in range(len(steps))},
        clone_after=clone, slots=s,
    )  # fmt: skip
    initial = _INITIAL_STATE(_initial_nominal(fr), np.repeat(sig, 3))
    gate = np.asarray(chi2_ppf(params.gate_probability, 6.0))
    out = _ekf(model)(params.imu_noise, _pad_inputs(inputs), initial, gate)
    pos = np.concatenate([np.asarray(initial.nominal.position)[None],
                          np.asarray(out.states.position)[steps]])  # fmt: skip
    quat = np.concatenate([np.asarray(initial.nominal.quaternion)[None],
                           np.asarray(out.states.quaternion)[steps]])  # fmt: skip
    has = np.asarray(inputs.has_measurement)[steps]
    acc = np.asarray(out.accepted)[steps]
    nis = np.asarray(out.nis)[steps]
    status = np.asarray(out.status)[: local[-1]]
    used = slice(0, len(slots))
    has, acc, nis = has[:, used], acc[:, used], nis[:, used]
    gated = has & ~acc & (nis > gate)
    counts: dict[str, Any] = {
        "pairs": int(len(steps)),
        "given": has.sum(axis=0).tolist(),
        "used": acc.sum(axis=0).tolist(),
        "gated": gated.sum(axis=0).tolist(),
        "unusable": (has & ~acc & ~gated).sum(axis=0).tolist(),
        "skipped": (~has).sum(axis=0).tolist(),
        "imu_steps_skipped": int(np.sum((status & eskf.IMU_SKIPPED) > 0)),
    }
    return FilterResult(Trajectory(fr.times, pos, quat), counts, out)


def scale_measurements(vm: VisualMeasurements, params: VioParams, modality: str):
    """`vm` with its covariances times the modality's `params.vo_variance_scale` factor."""
    factor = float(np.asarray(params.vo_scale(modality)))
    return vm if factor == 1.0 else vm._replace(z_cov=np.asarray(vm.z_cov) * factor)


# --------------------------------------------------------------------------- evaluation


def _stats(result) -> dict[str, float]:
    return {k: float(v) for k, v in result.stats.items() if k != "sse"}


@jax.jit
def _metrics(ref_p, ref_q, est_p, est_q, pairs):
    """ATE (SE(3)), RPE translation and rotation in one compiled call (one per length)."""
    t = jnp.zeros(ref_p.shape[:1], ref_p.dtype)
    ref, est = Trajectory(t, ref_p, ref_q), Trajectory(t, est_p, est_q)
    return (
        metrics.ate(ref, est, align="se3"),
        metrics.rpe(ref, est, pairs=pairs, relation="translation"),
        metrics.rpe(ref, est, pairs=pairs, relation="rotation_angle_deg"),
    )


def evaluate(reference: Trajectory, estimate: Trajectory) -> dict[str, Any]:
    """ATE (SE(3)-aligned), RPE (consecutive frames) and drift % of one estimate (JSON-able).

    Returns:
        `{"ate": {rmse, mean, median, std, min, max} (m), "rpe": {"translation": {...} (m),
        "rotation_deg": {...}}, "drift_percent": float or None (when the reference travels
        less than 1 mm), "final_error_m", "final_rotation_error_deg" (the angle of
        `R_ref⁻¹ R_est` at the last frame), "distance_m", "status": "ok"}`; a non-finite
        estimate gives `"status": "non-finite estimate"` and None metrics.
    """
    p = np.asarray(estimate.positions, np.float64)
    q = np.asarray(estimate.quaternions, np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return {"ate": None, "rpe": None, "drift_percent": None, "final_error_m": None,
                "final_rotation_error_deg": None, "distance_m": None,
                "status": "non-finite estimate"}  # fmt: skip
    ref_p = np.asarray(reference.positions, np.float64)
    ref_q = np.asarray(reference.quaternions, np.float64)
    pairs = metrics.rpe_pairs(ref_p, delta=1)
    ate, rpe_t, rpe_r = _metrics(ref_p, ref_q, p, q, pairs)
    distance = float(np.sum(np.linalg.norm(np.diff(ref_p, axis=0), axis=1)))
    final = float(np.linalg.norm(p[-1] - ref_p[-1]))
    qa, qb = ref_q[-1] / np.linalg.norm(ref_q[-1]), q[-1] / np.linalg.norm(q[-1])
    final_rotation = float(np.degrees(2.0 * np.arccos(min(1.0, abs(float(qa @ qb))))))
    return {
        "ate": _stats(ate),
        "rpe": {"translation": _stats(rpe_t), "rotation_deg": _stats(rpe_r)},
        "drift_percent": 100.0 * final / distance if distance >= 1e-3 else None,
        "final_error_m": final,
        "final_rotation_error_deg": final_rotation,
        "distance_m": distance,
        "status": "ok",
    }


def _failed(message: str) -> dict[str, Any]:
    return {"ate": None, "rpe": None, "drift_percent": None, "status": f"failed: {message}"}


def _absent(reason: str) -> dict[str, Any]:
    """The entry of a method that cannot run on this sequence (`ABSENT_NO_IMU`, ...)."""
    return {"ate": None, "rpe": None, "drift_percent": None, "status": reason}


def _score(reference: Trajectory | None, estimate: Trajectory) -> dict[str, Any]:
    """`evaluate`, or without a reference the `UNSCORED` entry (metrics None)."""
    if reference is not None:
        return evaluate(reference, estimate)
    finite = all(np.all(np.isfinite(np.asarray(x))) for x in estimate[1:])
    status = UNSCORED if finite else "non-finite estimate"
    return {"ate": None, "rpe": None, "drift_percent": None, "final_error_m": None,
            "final_rotation_error_deg": None, "distance_m": None, "status": status}  # fmt: skip


def _frames_per_second(pairs: int, slots: list[VisualMeasurements]) -> float | None:
    """Frame pairs per second of front-end + back-end time (None when nothing was timed)."""
    seconds = sum(s.timing.get("frontend_s", 0.0) + s.timing.get("backend_s", 0.0) for s in slots)
    return pairs / seconds if seconds > 0 else None


def _vo_counts(slots: list[VisualMeasurements]) -> dict[str, Any]:
    out = []
    for vm in slots:
        fe_names, vo_names = vm.status_names
        fe = {
            fe_names.get(int(v), str(int(v))): int(c)
            for v, c in zip(*np.unique(vm.frontend_status, return_counts=True), strict=True)
        }
        vo = {
            vo_names.get(int(v), str(int(v))): int(c)
            for v, c in zip(*np.unique(vm.vo_status, return_counts=True), strict=True)
        }
        out.append(
            {
                "pairs": int(vm.ok.shape[0]),
                "measured": int(vm.ok.sum()),
                "frontend_status": fe,
                "vo_status": vo,
                "few_inliers": int(
                    np.sum((vm.vo_status == 0) & (vm.frontend_status == 0) & ~vm.ok)
                ),
                "median_inliers": float(np.median(vm.num_inliers)) if vm.ok.size else 0.0,
            }
        )
    return {"slots": out}  # fmt: skip


def run_sequence(
    seq: Sequence,
    configs: Iterable[str] = CONFIGS,
    *,
    frames: int | None = None,
    seed: int = 0,
    progress: bool = True,
    model: str = "relative",
    params: VioParams | None = None,
    frontend_options: Mapping[str, Any] | None = None,
    vo_options: Mapping[str, Any] | None = None,
    min_inliers: int = MIN_INLIERS,
    measure: Callable[[str], VisualMeasurements] | None = None,
    workers: int | None = None,
) -> dict[str, Any]:
    """INS, VO and EKF for each configuration, scored against the ground truth.

    Args:
        seq: a sequence with cameras, and optionally IMU and ground truth (module note: what
            is absent gives `ABSENT_NO_IMU` / `ABSENT_NO_START` / `UNSCORED` entries).
        configs: configuration names (`CONFIGS`).
        frames: the first N frames (None: all).
        seed: RANSAC seed (the sequence's own seed is part of `seq`).
        progress: tqdm bars over frames.
        model: "relative" (default) or "absolute" EKF measurements.
        params: the filter's parameters (`msjax.vio.params.VioParams`: IMU noise, initial
            standard deviations, VO covariance scale per modality, gate; None: the defaults of
            the sequence's data source, `params.for_sequence`, needed only with an IMU).
        frontend_options, vo_options, min_inliers: passed to `visual_measurements`
            (None: `FRONTEND_OPTIONS` / `VO_OPTIONS` of the data source, if any).
        measure: replaces the front-end + VO back-end: `measure(base_config)` ->
            `VisualMeasurements` (e.g. simulated VO in tests).
        workers: front-end threads (`visual_measurements`; None: one per core, at most 4).

    Returns:
        `{"sequence", "seed", "frames", "results": {config: {"ins"|"vo"|"ekf": {"ate",
        "rpe", "drift_percent", "status", ...}}}, "trajectories": {config: {method:
        Trajectory}} (only the methods that ran), "groundtruth": Trajectory or None, "timing":
        {config: {"frontend_s", "backend_s", "measure_wall_s", "vo_chain_s", "ekf_s",
        "frames_per_second"}}, "input_errors": {config: message}}`; the first four keys are
        JSON-able. `frames_per_second` is the VO's frame pairs per second of front-end +
        back-end time (both modalities' for "union"; None with `measure`); it includes the
        back-end's compilation on its first call in a process (the msjax compile cache makes a
        second `msjax run` compile little). A configuration that raises is
        recorded as `"status": "failed: <message>"` for VO and EKF (INS does not depend on it)
        and the others go on; when what it raised is an `InputError` (bad input, e.g. an image
        that cannot be decoded) its one-line message is also in `input_errors`.
    """
    configs = tuple(configs)
    for c in configs:
        if c not in CONFIGS:
            raise ValueError(f"unknown configuration {c!r}; valid: {', '.join(CONFIGS)}")
    reference = reference_camera(seq, "visible" if "visible" in seq.stereo_pairs else configs[0])
    source = str(seq.metadata.get("source", ""))
    fe_options = FRONTEND_OPTIONS.get(source) if frontend_options is None else frontend_options
    be_options = VO_OPTIONS.get(source) if vo_options is None else vo_options
    absent = (
        ABSENT_NO_IMU if seq.imu is None
        else ABSENT_NO_START if seq.groundtruth is None else None
    )  # fmt: skip
    fr: Frames | None = None
    ins_traj: Trajectory | None = None
    groundtruth: Trajectory | None
    if absent is None:
        fr = prepare(seq, reference, frames)
        times, groundtruth = fr.times, fr.groundtruth
        ins_traj = integrate_ins(fr)
        ins_entry = evaluate(fr.groundtruth, ins_traj)
        start = _start_pose(fr)
    else:  # VO only: the frames are the reference camera's times; no GT: start at identity
        times = frame_times(seq, reference, frames)
        groundtruth = (
            None if seq.groundtruth is None else _interpolate_groundtruth(seq, times)[0]
        )  # fmt: skip
        ins_entry = _absent(absent)
        start = se3.identity() if groundtruth is None else _start_pose_of(groundtruth)
    n = len(times)
    if params is not None and not isinstance(params, VioParams):
        raise TypeError(f"params must be a msjax.vio.params.VioParams, got {type(params).__name__}")
    if params is None and seq.imu is not None:
        # The defaults, needed where the filter runs (an IMU); a source without a preset stops
        # here with what to pass, before any work (not per configuration, deep inside).
        params = vio_params.for_sequence(seq)
    gate_p = vio_params.GATE_PROBABILITY if params is None else params.gate_probability
    gate = float(chi2_ppf(gate_p, 6.0))
    cache: dict[str, VisualMeasurements] = {}

    def base(name: str) -> VisualMeasurements:
        if name not in cache:
            if measure is not None:
                cache[name] = measure(name)
            else:
                cache[name] = visual_measurements(
                    seq, name, n, seed=seed, progress=progress,
                    frontend_options=fe_options, vo_options=be_options,
                    min_inliers=min_inliers, workers=workers,
                )  # fmt: skip
        return cache[name]

    results: dict[str, Any] = {}
    trajectories: dict[str, dict[str, Trajectory]] = {}
    timing: dict[str, dict[str, float | None]] = {}
    input_errors: dict[str, str] = {}
    for config in configs:
        trajectories[config] = {} if ins_traj is None else {"ins": ins_traj}
        try:
            t0 = time.perf_counter()
            if config not in available_configs(seq):
                raise ValueError(f"sequence {seq.name!r} has no cameras for {config!r}")
            names = ["visible", "thermal"] if config == "union" else [config]
            slots = [base(m) if params is None else scale_measurements(base(m), params, m)
                     for m in names]  # fmt: skip
            t1 = time.perf_counter()
            z_vo, ok_vo = fuse_vo(slots, gate)
            vo_poses = compose_trajectory(start, fill_constant_velocity(z_vo, ok_vo))
            vo_traj = Trajectory(
                times,
                np.asarray(vo_poses.translation),
                np.asarray(quaternion.from_matrix(vo_poses.rotation)),
            )
            t2 = time.perf_counter()
            if fr is not None:
                filt = run_filter(fr, slots, model=model, params=params)
                trajectories[config].update(vo=vo_traj, ekf=filt.trajectory)
                ekf_entry = {**evaluate(fr.groundtruth, filt.trajectory), "counts": filt.counts}
            else:
                assert absent is not None
                trajectories[config].update(vo=vo_traj)
                ekf_entry = _absent(absent)
            t3 = time.perf_counter()
            results[config] = {
                "ins": ins_entry,
                "vo": {**_score(groundtruth, vo_traj), "counts": _vo_counts(slots)},
                "ekf": ekf_entry,
            }
            timing[config] = {
                "frontend_s": sum(s.timing.get("frontend_s", 0.0) for s in slots),
                "backend_s": sum(s.timing.get("backend_s", 0.0) for s in slots),
                "measure_wall_s": t1 - t0, "vo_chain_s": t2 - t1, "ekf_s": t3 - t2,
                "frames_per_second": _frames_per_second(n - 1, slots),
            }  # fmt: skip
        except Exception as e:  # one configuration failing must not stop the others (§15)
            message = f"{type(e).__name__}: {e}"
            if isinstance(e, InputError):  # bad input (an undecodable image): the CLI's exit 2
                input_errors[config] = " ".join(str(e).split())
            results[config] = {"ins": ins_entry, "vo": _failed(message), "ekf": _failed(message)}
    return {
        "sequence": seq.name,
        "seed": int(seed),
        "frames": int(n),
        "results": results,
        "trajectories": trajectories,
        "groundtruth": groundtruth,
        "params": params,
        "timing": timing,
        "input_errors": input_errors,
    }

"""The VIO pipeline: front-end, batched VO back-end, INS, ESKF and evaluation (DESIGN.md §7, §13).

For a `msjax.data.Sequence` and a camera configuration ("visible", "thermal", "multispectral",
"fourway", "union"), `run_sequence` computes three trajectories at the frame times and scores
them against the ground truth:

- **VO**: `msjax.vision.Frontend(seq, config).process(k)` for every frame pair (k, k+1) (a Python
  loop with a tqdm bar), then `stereo_vo.estimate_motion` `vmap`ped over the pairs. Each
  camera motion `T_c = T_{c_k c_{k+1}}` and its covariance (of δ in `T_c = T̂_c Exp(δ)`) is
  converted to the body motion `T_b = T_bc T_c T_bc⁻¹` in the `RelativePose` measurement
  space `z = [R_cᵀ(p - p_c), Log(R_cᵀ R)]`, its covariance `J C Jᵀ` with J the `jax.jacfwd`
  of the exact map (`body_measurement`). The VO trajectory chains these from the ground-truth
  pose of frame 0, `p_t = p_{t-1} + R_{t-1} T_vo`, `R_t = R_{t-1} R_vo` (thesis eq. 38-39 as
  corrected in DESIGN.md §16). A pair whose front-end or VO status is not ok, whose result
  is not finite or which has fewer than `MIN_INLIERS` BA inliers is not measured; the VO
  chain then repeats the last measured body motion (constant velocity; the identity before the
  first one).
- **INS**: `msjax.filters.ins.integrate` (Euler, DESIGN.md §4) from the ground-truth position,
  attitude and velocity at frame 0 with zero biases (the biases are unknown to a user; the EKF
  estimates them), sampled at the frames' IMU indices.
- **EKF**: `msjax.filters.eskf.run` on the IMU samples from frame 0 to the last frame, started
  from the same state as the INS with the initial standard deviations `INITIAL_SIGMA` (by data
  source), the IMU noise of the data source (`imu.MTI_G_710` for `msjax.data.synthetic`,
  `imu.ADIS16448` for EuRoC), and a chi-square gate on each measurement (probability
  `gate_probability`, default 0.999, 6 degrees of freedom). `model="relative"` (default):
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
  `gate_probability`), else the one with the smaller covariance trace.

Frame timestamps must coincide with IMU timestamps (within `TIME_TOLERANCE`), as in the synthetic
sequences (integer nanoseconds) and EuRoC; otherwise `prepare` raises a `ValueError` naming the
frame. The ground truth is taken at the frame times (linear / slerp interpolation between its
samples, exact where they coincide).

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
from jaxtyping import Array, ArrayLike, Float

from msjax.data.sequence import Sequence, Trajectory
from msjax.eval import metrics
from msjax.filters import eskf, imu, ins, measurements, state
from msjax.geometry import quaternion, se3, so3

CONFIGS = ("visible", "thermal", "multispectral", "fourway", "union")
"""Camera configurations (DESIGN.md §7); "union" fuses the visible and thermal VO in the EKF."""
METHODS = ("ins", "vo", "ekf")
MODELS = ("relative", "absolute")

TIME_TOLERANCE = 1e-6
"""Seconds: a frame timestamp must equal an IMU timestamp to within this."""

INITIAL_SIGMA = {
    # p (m), v (m/s), θ (rad), a_b (m/s²), w_b (rad/s), g (m/s²), each for its three axes.
    # Synthetic: the start is the ground truth; biases are drawn N(0, 0.02) and N(0, 1e-3)
    # (`synthetic.sequence`): two standard deviations of those.
    "msjax.data.synthetic": (1e-3, 0.05, 1e-3, 0.04, 2e-3, 0.0),
    # EuRoC: ADIS16448 gyro biases of up to ~0.08 rad/s (V1_02 ground truth).
    "euroc": (1e-3, 0.05, 1e-3, 0.1, 0.1, 0.0),
}
"""Initial error standard deviations of the EKF by `sequence.metadata["source"]`."""

IMU_NOISE = {"msjax.data.synthetic": imu.MTI_G_710, "euroc": imu.ADIS16448}
"""IMU noise densities by `sequence.metadata["source"]`."""

BATCH = 32
"""Frame pairs per back-end call (and per chunk of the other per-pair computations): the pairs
are padded to a multiple of it, so one compilation serves every sequence length."""

MIN_INLIERS = 20
"""A VO motion from fewer BA inliers is not used (counted as `few_inliers`): with ~10 inliers the
synthetic thermal VO is several standard deviations off while its covariance looks confident."""

SLOTS = 2
"""Measurement slots of the EKF per frame step (two: "union" = visible + thermal)."""

_BIG = 1e6  # covariance (m², rad²) of a pair without measurement, never used by the EKF


# --------------------------------------------------------------------------- conversion


def body_measurement(
    motion: se3.Pose, covariance: Float[ArrayLike, "6 6"], body_from_camera: se3.Pose
) -> tuple[Float[Array, "6"], Float[Array, "6 6"]]:
    """A camera motion and its covariance as the body's `RelativePose` measurement.

    `T_b = T_bc T_c T_bc⁻¹` (the body at k+1 in the body frame at k), z = `[t_b, Log(R_b)]`.
    The covariance is pushed through the exact map `δ -> z(T̂_c Exp(δ)) ⊖ z(T̂_c)` (the
    `RelativePose` residual: translation difference, right rotation error) by `jax.jacfwd`:
    `R = J C Jᵀ`.

    Args:
        motion: `T_{c_k c_{k+1}}` (x_k = R x_{k+1} + t), camera frame, metres.
        covariance: (6, 6) covariance of δ = [rho, phi] in `motion = motion_hat · Exp(δ)`.
        body_from_camera: `T_bc`, camera to body.

    Returns:
        `(z (6,), R (6, 6))` (m and rad). Pure; jit- and vmap-able.
    """
    model = measurements.RelativePose()
    cov = jnp.asarray(covariance)
    inv_bc = se3.inverse(body_from_camera)

    def z_of(delta):
        t_c = se3.compose(motion, se3.exp(delta))
        t_b = se3.compose(se3.compose(body_from_camera, t_c), inv_bc)
        return jnp.concatenate([t_b.translation, so3.log(t_b.rotation)])

    zero = jnp.zeros((6,), cov.dtype)
    z0 = z_of(zero)
    jac = jax.jacfwd(lambda d: model.residual(z_of(d), z0))(zero)
    r = jac @ cov @ jac.T
    return z0, 0.5 * (r + r.T)


_BODY_MEASUREMENTS = jax.jit(jax.vmap(body_measurement, in_axes=(0, 0, None)))


def _compose_z(pose: se3.Pose, z: Array) -> se3.Pose:
    """`pose · T(z)` with `T(z) = (Exp(z[3:]), z[:3])`: p + R t, R R_z (eq. 38-39 corrected)."""
    return se3.Pose(pose.rotation @ so3.exp(z[3:]), pose.translation + pose.rotation @ z[:3])


@jax.jit
def _chain(start: se3.Pose, zs: Array) -> se3.Pose:
    def step(pose, z):
        new = _compose_z(pose, z)
        return new, new

    _, poses = jax.lax.scan(step, start, zs)
    return se3.Pose(
        jnp.concatenate([start.rotation[None], poses.rotation]),
        jnp.concatenate([start.translation[None], poses.translation]),
    )


def compose_trajectory(start: se3.Pose, zs: Float[ArrayLike, "m 6"]) -> se3.Pose:
    """Chain body motions from a start pose: `p_t = p_{t-1} + R_{t-1} t`, `R_t = R_{t-1} R`.

    Args:
        start: body-to-world pose of frame 0.
        zs: (m, 6) body motions `[t_b, Log(R_b)]` of the pairs (k, k+1).

    Returns:
        (m + 1) body-to-world poses (thesis eq. 38-39 corrected, DESIGN.md §16).
    """
    z = np.asarray(zs, np.float64)
    if z.ndim != 2 or z.shape[-1] != 6:
        raise ValueError(f"zs must have shape (m, 6), got {z.shape}")
    m = z.shape[0]
    # Identity motions pad the chain to a multiple of BATCH: one compilation per BATCH.
    z = np.concatenate([z, np.zeros(((-m) % BATCH, 6))])
    poses = _chain(se3.Pose(jnp.asarray(start.rotation), jnp.asarray(start.translation)), z)
    return se3.Pose(poses.rotation[: m + 1], poses.translation[: m + 1])


def fill_constant_velocity(zs: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Body motions with each unmeasured pair replaced by the last measured one (identity first).

    Args:
        zs: (m, 6) body motions; ok: (m,) bool, which are measured.

    Returns:
        (m, 6) motions for the VO chain.
    """
    out = np.array(zs, dtype=np.float64)
    last = np.zeros(6)
    for k in range(out.shape[0]):
        if ok[k]:
            last = out[k]
        else:
            out[k] = last
    return out


@jax.jit
def _chain_covariance(start: se3.Pose, zs: Array, covs: Array):
    """Chained absolute poses and their `[δp world, δθ right]` covariance (first order, exact J)."""
    model = measurements.AbsolutePose()

    def as_z(pose):
        return jnp.concatenate([pose.translation, so3.log(pose.rotation)])

    def perturbed(pose, d):
        return se3.Pose(pose.rotation @ so3.exp(d[3:]), pose.translation + d[:3])

    def step(carry, x):
        pose, cov = carry
        z, c = x
        new = _compose_z(pose, z)
        z_new = as_z(new)
        zero = jnp.zeros((6,), cov.dtype)
        # Error of the previous pose (AbsolutePose convention) and of the motion (RelativePose).
        a = jax.jacfwd(lambda d: model.residual(as_z(_compose_z(perturbed(pose, d), z)), z_new))
        b = jax.jacfwd(
            lambda d: model.residual(as_z(_compose_z(pose, _boxplus_z(z, d))), z_new)
        )
        ja, jb = a(zero), b(zero)
        cov = ja @ cov @ ja.T + jb @ c @ jb.T
        cov = 0.5 * (cov + cov.T)
        return (new, cov), (z_new, cov)

    cov0 = jnp.zeros((6, 6), zs.dtype)
    _, (z_abs, cov_abs) = jax.lax.scan(step, (start, cov0), (zs, covs))
    return z_abs, cov_abs


def _boxplus_z(z: Array, d: Array) -> Array:
    """`z ⊕ d` in the RelativePose convention: translation + d, rotation `R_z Exp(d_θ)`."""
    return jnp.concatenate([z[:3] + d[:3], so3.log(so3.exp(z[3:]) @ so3.exp(d[3:]))])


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
        seq: a sequence with IMU and ground truth.
        config_camera: the camera whose timestamps are the frames (the reference camera).
        frames: use the first `frames` frames (>= 2); None: all.

    Raises:
        ValueError: no IMU / ground truth, too few frames, or a frame whose timestamp is no IMU
            timestamp (naming the frame).
    """
    if seq.imu is None:
        raise ValueError(f"sequence {seq.name!r} has no IMU")
    times = np.asarray(seq.cameras[config_camera].timestamps, np.float64)
    if frames is not None:
        if frames < 2:
            raise ValueError(f"frames must be >= 2, got {frames}")
        times = times[:frames]
    if times.shape[0] < 2:
        raise ValueError(f"sequence {seq.name!r}: need at least 2 frames, got {times.shape[0]}")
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


def _initial_nominal(fr: Frames) -> state.NominalState:
    return state.make_state(
        np.asarray(fr.groundtruth.positions)[0], np.asarray(fr.groundtruth.quaternions)[0],
        velocity=fr.velocity0,
    )


def _start_pose(fr: Frames) -> se3.Pose:
    """The ground-truth body-to-world pose of frame 0."""
    q0 = np.asarray(fr.groundtruth.quaternions)[0]
    return se3.Pose(quaternion.to_matrix(jnp.asarray(q0)),
                    jnp.asarray(np.asarray(fr.groundtruth.positions)[0]))


_INS = jax.jit(lambda x0, g, a, dt: ins.integrate(x0, g, a, dt, method="euler"))


IMU_BUCKET = 1000
"""IMU steps of the INS and EKF runs are padded to a multiple of this (steps with dt = 0, which
both skip), so sequences of similar length share one compilation."""


def _padding(n: int) -> int:
    return (-n) % IMU_BUCKET


def _pad_inputs(inputs: eskf.RunInputs) -> eskf.RunInputs:
    """Append `_padding` empty steps (dt = 0: skipped by the filter, no measurement, no clone)."""
    pad = _padding(inputs.dt.shape[0])

    def ext(x):
        x = jnp.asarray(x)
        return jnp.concatenate([x, jnp.zeros((pad, *x.shape[1:]), x.dtype)])

    z_cov = jnp.concatenate(
        [inputs.z_cov, jnp.broadcast_to(jnp.eye(inputs.z_cov.shape[-1]),
                                        (pad, *inputs.z_cov.shape[1:]))]
    )  # fmt: skip
    return eskf.RunInputs(ext(inputs.dt), ext(inputs.gyro), ext(inputs.accel), ext(inputs.z),
                          z_cov, ext(inputs.has_measurement), ext(inputs.clone_after))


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


# --------------------------------------------------------------------------- VO measurements


class VisualMeasurements(NamedTuple):
    """VO of one stereo configuration over the N - 1 frame pairs (numpy).

    Attributes:
        z: (N-1, 6) body motions `[t_b (m), Log(R_b) (rad)]` (`RelativePose` format).
        z_cov: (N-1, 6, 6) their covariance.
        ok: (N-1,) bool, whether the pair gives a measurement (front-end and VO ok, finite,
            at least `min_inliers` BA inliers).
        frontend_status: (N-1,) int `FrontendStatus` values (0 ok).
        vo_status: (N-1,) int `VOStatus` values (0 ok; -1 where the back-end did not run).
        num_inliers: (N-1,) int.
        status_names: (frontend names by value, VO names by value) for the counts.
        timing: seconds of the front-end and the back-end.
    """

    z: np.ndarray
    z_cov: np.ndarray
    ok: np.ndarray
    frontend_status: np.ndarray
    vo_status: np.ndarray
    num_inliers: np.ndarray
    status_names: tuple[dict[int, str], dict[int, str]]
    timing: dict[str, float]


def from_body_motions(
    z: ArrayLike, z_cov: ArrayLike, ok: ArrayLike | None = None
) -> VisualMeasurements:
    """`VisualMeasurements` from body motions (e.g. simulated VO); statuses ok where `ok`."""
    z, z_cov = np.asarray(z, np.float64), np.asarray(z_cov, np.float64)
    m = z.shape[0]
    good = np.ones(m, bool) if ok is None else np.asarray(ok, bool)
    status = np.where(good, 0, 1)
    return VisualMeasurements(
        z, z_cov, good, status, status, np.zeros(m, int),
        ({0: "ok", 1: "failed"}, {0: "ok", 1: "failed"}), {},
    )  # fmt: skip


def _enum_names(enum) -> dict[int, str]:
    """`{value: name}` of an `equinox.Enumeration` or an `enum.IntEnum` class."""
    items = getattr(enum, "_name_to_item", None)  # equinox.Enumeration
    if items is not None:
        return {int(item._value): name for name, item in items.items()}
    return {int(m.value): name.lower() for name, m in getattr(enum, "__members__", {}).items()}


def _status_values(status) -> np.ndarray:
    """Integer values of a (batched) `eqx.Enumeration` item or an int array."""
    return np.asarray(getattr(status, "_value", status)).astype(int)


_BACKENDS: dict[tuple, Callable] = {}


def _backend(options: tuple):
    """The jitted, vmapped `estimate_motion` for one set of static options (compiled once)."""
    if options not in _BACKENDS:
        from msjax.vio import stereo_vo

        kwargs = dict(options)

        def one(key, points, pixels, mask, pixels_right, mask_right, camera, baseline):
            return stereo_vo.estimate_motion(
                key, points, pixels, mask, camera, pixels_right_k1=pixels_right,
                mask_right=mask_right, baseline=baseline, **kwargs,
            )  # fmt: skip

        _BACKENDS[options] = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, None, None)))
    return _BACKENDS[options]


def _run_backend(options: tuple, keys, arrays: dict[str, np.ndarray], camera, baseline,
                 body_from_camera: se3.Pose):
    """`estimate_motion` and `body_measurement` over all pairs in chunks of `BATCH`.

    The last chunk is padded with fully masked problems. Returns numpy `(z, z_cov,
    num_inliers, status values)`.
    """
    fn = _backend(options)
    m = keys.shape[0]
    pad = (-m) % BATCH
    if pad:
        keys = jnp.concatenate([keys, jax.random.split(jax.random.key(0), pad)])
        arrays = {k: np.concatenate([v, np.zeros((pad, *v.shape[1:]), v.dtype)])
                  for k, v in arrays.items()}  # fmt: skip
    outs = []
    for i in range(0, m + pad, BATCH):
        sl = slice(i, i + BATCH)
        est = fn(
            keys[sl], arrays["points"][sl], arrays["pixels"][sl], arrays["mask"][sl],
            arrays["pixels_right"][sl], arrays["mask_right"][sl], camera, baseline,
        )  # fmt: skip
        z, z_cov = _BODY_MEASUREMENTS(est.motion, est.covariance, body_from_camera)
        outs.append((np.asarray(z), np.asarray(z_cov), np.asarray(est.num_inliers),
                     _status_values(est.status)))  # fmt: skip
    return tuple(np.concatenate([o[i] for o in outs])[:m] for i in range(4))


def visual_measurements(
    seq: Sequence,
    config: str,
    num_frames: int,
    *,
    seed: int = 0,
    progress: bool = True,
    frontend_options: Mapping[str, Any] | None = None,
    vo_options: Mapping[str, Any] | None = None,
    min_inliers: int = MIN_INLIERS,
) -> VisualMeasurements:
    """Front-end over the frame pairs (tqdm), then the VO back-end `vmap`ped over the pairs.

    The back-end runs on chunks of `BATCH` pairs (one compilation for any length); a pair with
    a front-end status other than ok enters it fully masked (and comes out `too_few_points`).

    Args:
        seq: the sequence.
        config: "visible", "thermal", "multispectral" or "fourway".
        num_frames: N, the pairs (k, k+1) for k < N - 1.
        seed: RANSAC keys: `jax.random.key(seed)` split into one key per pair.
        progress: tqdm bar.
        frontend_options: keyword arguments of `vision.Frontend`.
        vo_options: keyword arguments of `stereo_vo.estimate_motion` (threshold, priors, ...).
        min_inliers: fewer BA inliers than this and the pair is not measured (`MIN_INLIERS`).

    Returns:
        `VisualMeasurements` in the body frame.
    """
    from tqdm import tqdm

    from msjax import vision
    from msjax.vio import stereo_vo

    t0 = time.perf_counter()
    fe = vision.Frontend(seq, config, **dict(frontend_options or {}))
    outs = []
    for k in tqdm(range(num_frames - 1), desc=f"{seq.name} {config}", unit="frame",
                  disable=not progress, leave=False):  # fmt: skip
        outs.append(fe.process(k))
    t1 = time.perf_counter()
    stack = {f: np.stack([np.asarray(getattr(o, f)) for o in outs])
             for f in ("points", "pixels", "pixels_right", "mask", "mask_right")}  # fmt: skip
    fe_status = np.asarray([int(o.status) for o in outs])
    opts = dict(vo_options or {})
    if "dt" not in opts and ("max_speed" in opts or "max_rate" in opts):
        times = np.asarray(seq.cameras[reference_camera(seq, config)].timestamps)
        opts["dt"] = float(np.median(np.diff(times[:num_frames])))
    keys = jax.random.split(jax.random.key(seed), num_frames - 1)
    good = (fe_status == 0)[:, None]
    stack["mask"] = stack["mask"] & good
    stack["mask_right"] = stack["mask_right"] & stack["mask"]
    camera = type(fe.camera)(*(np.asarray(v, np.float64) for v in fe.camera))
    z, z_cov, inliers, vo_status = _run_backend(
        tuple(sorted(opts.items())), keys, stack, camera, np.asarray(float(fe.baseline)),
        fe.body_from_camera,
    )
    finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(z_cov), axis=(1, 2))
    ok = (fe_status == 0) & (vo_status == 0) & finite & (inliers >= min_inliers)
    z = np.where(ok[:, None], z, 0.0)
    z_cov = np.where(ok[:, None, None], z_cov, _BIG * np.eye(6))
    t2 = time.perf_counter()
    fe_names = _enum_names(vision.FrontendStatus)
    return VisualMeasurements(
        z, z_cov, ok, fe_status, vo_status, inliers,
        (fe_names, _enum_names(stereo_vo.VOStatus)),
        {"frontend_s": t1 - t0, "backend_s": t2 - t1},
    )  # fmt: skip


def reference_camera(seq: Sequence, config: str) -> str:
    """The reference (left) camera of a configuration: its timestamps are the frames."""
    pair = "visible" if config in ("fourway", "union") else config
    if pair not in seq.stereo_pairs:
        raise ValueError(
            f"sequence {seq.name!r} has no {pair!r} stereo pair (has {sorted(seq.stereo_pairs)})"
        )
    return seq.stereo_pairs[pair][0]


def available_configs(seq: Sequence) -> tuple[str, ...]:
    """The configurations a sequence's cameras support (e.g. only "visible" for EuRoC)."""
    pairs = set(seq.stereo_pairs)
    out: list[str] = [c for c in ("visible", "thermal", "multispectral") if c in pairs]
    if {"visible", "thermal"} <= pairs:
        out += ["fourway", "union"]
    return tuple(c for c in CONFIGS if c in out)


@jax.jit
def _fuse_pairs(za: Array, ca: Array, zb: Array, cb: Array, gate: Array):
    """Vmapped over pairs: information-weighted mean of a and b (linearised at a), its NIS."""
    model = measurements.RelativePose()

    def one(za, ca, zb, cb):
        r = model.residual(zb, za)
        s = ca + cb
        chol = jnp.linalg.cholesky(s)
        ok = jnp.all(jnp.isfinite(chol))
        chol = jnp.where(ok, chol, jnp.eye(6, dtype=s.dtype))
        white = jax.scipy.linalg.solve_triangular(chol, r, lower=True)
        nis = jnp.where(ok, jnp.sum(white * white), jnp.inf)
        gain = jax.scipy.linalg.cho_solve((chol, True), ca.T).T  # Ca S⁻¹ (S symmetric)
        fused = _boxplus_z(za, gain @ r)
        smaller_a = jnp.trace(ca) <= jnp.trace(cb)
        return jnp.where(nis <= gate, fused, jnp.where(smaller_a, za, zb))

    return jax.vmap(one)(za, ca, zb, cb)


def fuse_vo(slots: list[VisualMeasurements], gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pair, one body motion from one or two slots (module docstring, "union"), and `ok`.

    Both measured: their information-weighted mean `z_a ⊕ C_a (C_a + C_b)⁻¹ (z_b ⊖ z_a)` if the
    difference passes the chi-square `gate`, else the one with the smaller covariance trace;
    one measured: that one.
    """
    if len(slots) == 1:
        return slots[0].z, slots[0].ok
    if len(slots) != 2:
        raise ValueError(f"fuse_vo takes one or two slots, got {len(slots)}")
    a, b = slots
    m = a.z.shape[0]
    pad = (-m) % BATCH  # one compilation per BATCH of pairs

    def ext(x, fill):
        return np.concatenate([x, np.broadcast_to(fill, (pad, *x.shape[1:]))])

    eye = np.eye(6)
    fused = np.asarray(_fuse_pairs(ext(a.z, 0.0), ext(a.z_cov, eye), ext(b.z, 0.0),
                                   ext(b.z_cov, eye), np.asarray(gate)))[:m]  # fmt: skip
    both = (a.ok & b.ok)[:, None]
    z = np.where(both, fused, np.where(a.ok[:, None], a.z, b.z))
    return z, a.ok | b.ok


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
    gate_probability: float = 0.999,
    noise: imu.ImuNoise | None = None,
    initial_sigma: ArrayLike | None = None,
) -> FilterResult:
    """The ESKF on the IMU with one measurement slot per VO source (module docstring).

    Args:
        fr: `prepare`d frames.
        slots: one `VisualMeasurements` per slot (two for "union").
        model: "relative" (cloning, default) or "absolute" (chained VO pose).
        gate_probability: chi-square gate probability per measurement.
        noise: IMU noise densities (default by data source, `IMU_NOISE`).
        initial_sigma: six standard deviations (p, v, θ, a_b, w_b, g) (default `INITIAL_SIGMA`).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    noise = _imu_noise(fr.source) if noise is None else noise
    sig = np.asarray(
        INITIAL_SIGMA.get(fr.source, INITIAL_SIGMA["euroc"]) if initial_sigma is None
        else initial_sigma, np.float64,
    )  # fmt: skip
    if sig.shape != (6,):
        raise ValueError(f"initial_sigma must have 6 values, got {sig.shape}")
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
            za, ca = _chain_covariance(start, jnp.asarray(filled), jnp.asarray(grown))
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
    initial = eskf.initial_state(_initial_nominal(fr), jnp.repeat(jnp.asarray(sig), 3))
    gate = np.asarray(metrics.chi2_ppf(gate_probability, 6.0))
    params = eskf.NoiseParams.from_imu_noise(noise)
    out = _ekf(model)(params, _pad_inputs(inputs), initial, gate)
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


def _imu_noise(source: str) -> imu.ImuNoise:
    if source not in IMU_NOISE:
        raise ValueError(
            f"no IMU noise preset for data source {source!r} (known: {sorted(IMU_NOISE)}); "
            "pass noise="
        )
    return IMU_NOISE[source]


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
        less than 1 mm), "final_error_m", "distance_m", "status": "ok"}`; a non-finite
        estimate gives `"status": "non-finite estimate"` and None metrics.
    """
    p = np.asarray(estimate.positions, np.float64)
    q = np.asarray(estimate.quaternions, np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return {"ate": None, "rpe": None, "drift_percent": None, "final_error_m": None,
                "distance_m": None, "status": "non-finite estimate"}  # fmt: skip
    ref_p = np.asarray(reference.positions, np.float64)
    ref_q = np.asarray(reference.quaternions, np.float64)
    pairs = metrics.rpe_pairs(ref_p, delta=1)
    ate, rpe_t, rpe_r = _metrics(ref_p, ref_q, p, q, pairs)
    distance = float(np.sum(np.linalg.norm(np.diff(ref_p, axis=0), axis=1)))
    final = float(np.linalg.norm(p[-1] - ref_p[-1]))
    return {
        "ate": _stats(ate),
        "rpe": {"translation": _stats(rpe_t), "rotation_deg": _stats(rpe_r)},
        "drift_percent": 100.0 * final / distance if distance >= 1e-3 else None,
        "final_error_m": final,
        "distance_m": distance,
        "status": "ok",
    }


def _failed(message: str) -> dict[str, Any]:
    return {"ate": None, "rpe": None, "drift_percent": None, "status": f"failed: {message}"}


def _vo_counts(slots: list[VisualMeasurements]) -> dict[str, Any]:
    out = []
    for vm in slots:
        fe_names, vo_names = vm.status_names
        fe = {fe_names.get(int(v), str(int(v))): int(c)
              for v, c in zip(*np.unique(vm.frontend_status, return_counts=True), strict=True)}
        vo = {vo_names.get(int(v), str(int(v))): int(c)
              for v, c in zip(*np.unique(vm.vo_status, return_counts=True), strict=True)}
        out.append({"pairs": int(vm.ok.shape[0]), "measured": int(vm.ok.sum()),
                    "frontend_status": fe, "vo_status": vo,
                    "few_inliers": int(np.sum((vm.vo_status == 0) & (vm.frontend_status == 0)
                                              & ~vm.ok)),
                    "median_inliers": float(np.median(vm.num_inliers)) if vm.ok.size else 0.0})
    return {"slots": out}  # fmt: skip


def run_sequence(
    seq: Sequence,
    configs: Iterable[str] = CONFIGS,
    *,
    frames: int | None = None,
    seed: int = 0,
    progress: bool = True,
    model: str = "relative",
    gate_probability: float = 0.999,
    frontend_options: Mapping[str, Any] | None = None,
    vo_options: Mapping[str, Any] | None = None,
    min_inliers: int = MIN_INLIERS,
    measure: Callable[[str], VisualMeasurements] | None = None,
) -> dict[str, Any]:
    """INS, VO and EKF for each configuration, scored against the ground truth.

    Args:
        seq: a sequence with cameras, IMU and ground truth.
        configs: configuration names (`CONFIGS`).
        frames: the first N frames (None: all).
        seed: RANSAC seed (the sequence's own seed is part of `seq`).
        progress: tqdm bars over frames.
        model: "relative" (default) or "absolute" EKF measurements.
        gate_probability: chi-square gate of every EKF measurement.
        frontend_options, vo_options, min_inliers: passed to `visual_measurements`.
        measure: replaces the front-end + VO back-end: `measure(base_config)` ->
            `VisualMeasurements` (e.g. simulated VO in tests).

    Returns:
        `{"sequence", "seed", "frames", "results": {config: {"ins"|"vo"|"ekf": {"ate",
        "rpe", "drift_percent", "status", ...}}}, "trajectories": {config: {method:
        Trajectory}}, "groundtruth": Trajectory, "timing": {config: {...}}}`; the first four
        keys are JSON-able. A configuration that raises is recorded as `"status": "failed:
        <message>"` for VO and EKF (INS does not depend on it) and the others go on.
    """
    configs = tuple(configs)
    for c in configs:
        if c not in CONFIGS:
            raise ValueError(f"unknown configuration {c!r}; valid: {', '.join(CONFIGS)}")
    reference = reference_camera(seq, "visible" if "visible" in seq.stereo_pairs else configs[0])
    fr = prepare(seq, reference, frames)
    n = len(fr.times)
    ins_traj = integrate_ins(fr)
    ins_entry = evaluate(fr.groundtruth, ins_traj)
    gate = float(metrics.chi2_ppf(gate_probability, 6.0))
    cache: dict[str, VisualMeasurements] = {}

    def base(name: str) -> VisualMeasurements:
        if name not in cache:
            if measure is not None:
                cache[name] = measure(name)
            else:
                cache[name] = visual_measurements(
                    seq, name, n, seed=seed, progress=progress,
                    frontend_options=frontend_options, vo_options=vo_options,
                    min_inliers=min_inliers,
                )  # fmt: skip
        return cache[name]

    results: dict[str, Any] = {}
    trajectories: dict[str, dict[str, Trajectory]] = {}
    timing: dict[str, dict[str, float]] = {}
    for config in configs:
        trajectories[config] = {"ins": ins_traj}
        try:
            t0 = time.perf_counter()
            if config not in available_configs(seq):
                raise ValueError(f"sequence {seq.name!r} has no cameras for {config!r}")
            slots = [base("visible"), base("thermal")] if config == "union" else [base(config)]
            t1 = time.perf_counter()
            z_vo, ok_vo = fuse_vo(slots, gate)
            start = _start_pose(fr)
            vo_poses = compose_trajectory(start, fill_constant_velocity(z_vo, ok_vo))
            vo_traj = Trajectory(fr.times, np.asarray(vo_poses.translation),
                                 np.asarray(quaternion.from_matrix(vo_poses.rotation)))
            t2 = time.perf_counter()
            filt = run_filter(fr, slots, model=model, gate_probability=gate_probability)
            t3 = time.perf_counter()
            trajectories[config].update(vo=vo_traj, ekf=filt.trajectory)
            results[config] = {
                "ins": ins_entry,
                "vo": {**evaluate(fr.groundtruth, vo_traj), "counts": _vo_counts(slots)},
                "ekf": {**evaluate(fr.groundtruth, filt.trajectory), "counts": filt.counts},
            }
            timing[config] = {
                "frontend_s": sum(s.timing.get("frontend_s", 0.0) for s in slots),
                "backend_s": sum(s.timing.get("backend_s", 0.0) for s in slots),
                "measure_wall_s": t1 - t0, "vo_chain_s": t2 - t1, "ekf_s": t3 - t2,
            }  # fmt: skip
        except Exception as e:  # one configuration failing must not stop the others (§15)
            message = f"{type(e).__name__}: {e}"
            results[config] = {"ins": ins_entry, "vo": _failed(message), "ekf": _failed(message)}
    return {
        "sequence": seq.name,
        "seed": int(seed),
        "frames": int(n),
        "results": results,
        "trajectories": trajectories,
        "groundtruth": fr.groundtruth,
        "timing": timing,
    }

"""Visual measurements: stereo VO over a sequence as body-frame `RelativePose` measurements.

The VO half of the pipeline (`msjax.vio.pipeline`, DESIGN.md §7): `visual_measurements` runs
`msjax.vision.Frontend(seq, config).process(k)` for every frame pair (k, k+1) (a Python loop
with a tqdm bar, on one thread per core), then `stereo_vo.estimate_motion` over the pairs in
chunks of `BATCH` (`vmap`ped on accelerators, a sequential `lax.map` on CPU). Each camera
motion `T_c = T_{c_k c_{k+1}}` and its covariance (of δ in `T_c = T̂_c Exp(δ)`) becomes the
body motion `T_b = T_bc T_c T_bc⁻¹` in the `RelativePose` measurement space
`z = [R_cᵀ(p - p_c), Log(R_cᵀ R)]`, its covariance `J C Jᵀ` with J the closed-form Jacobian of
the exact map (`body_measurement`). A pair whose front-end or VO status is not ok, whose result
is not finite or which has fewer than `MIN_INLIERS` BA inliers is not measured.

Also here: chaining body motions into a trajectory (`compose_trajectory`, thesis eq. 38-39 as
corrected in DESIGN.md §16) with the constant-velocity fill of unmeasured pairs, the chained
covariance of the absolute-pose model, and `fuse_vo`, the per-pair fusion of two
configurations' motions ("union").

A configuration whose VO rotations disagree with the gyroscope far beyond their covariance
(`GYRO_CONSISTENCY`, `gyro_nis`) gives no measurement at all: its pairs say
`inconsistent_with_gyro` and the EKF runs on the IMU alone.

Public names: `BATCH`, `GYRO_BIAS_SIGMA`, `GYRO_CONSISTENCY`, `GYRO_MIN_PAIRS`,
`GYRO_NOISE_DENSITY`, `INCONSISTENT_WITH_GYRO`, `MIN_INLIERS`, `VisualMeasurements`,
`body_measurement`, `compose_trajectory`, `fill_constant_velocity`, `from_body_motions`,
`fuse_vo`, `gyro_consistency`, `gyro_gate`, `gyro_nis`, `gyro_rotations`, `reference_camera`,
`visual_measurements`.
"""

import os
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.data.sequence import Sequence
from msjax.geometry import se3, so3
from msjax.vio.stereo_vo import VOStatus

BATCH = 32
"""Frame pairs per back-end call (and per chunk of the other per-pair computations): the pairs
are padded to a multiple of it, so one compilation serves every sequence length."""

MIN_INLIERS = 20
"""A VO motion from fewer BA inliers is not used (counted as `few_inliers`): with ~10 inliers the
synthetic thermal VO is several standard deviations off while its covariance looks confident."""

GYRO_CONSISTENCY = 2.0
"""A configuration whose VO rotations disagree with the gyroscope by more than this is not used.

The statistic is the median over the measured pairs of the rotation NIS
`r_kᵀ (C_k + Q_k)⁻¹ r_k`, `r_k = Log(R_gyro,kᵀ R_vo,k)`, divided by the median of a chi-square
with 3 degrees of freedom (2.366): about 1 for a VO whose covariance describes its errors, below 1
for a conservative one. The gyroscope integrated over one frame interval is a reference ten times
more accurate than the VO (0.07 mrad against 1-3 mrad per pair on the synthetic world), so the
ratio measures the VO's own overconfidence without ground truth. Above 2 (the median pair's
rotation error 1.4 times its stated standard deviation; a consistent VO's median exceeds it with
probability 1 % from 10 pairs, 7e-4 from 20, simulated) the configuration's covariances cannot
be trusted and every pair is reported `inconsistent_with_gyro`: the EKF then runs on the IMU
alone instead of following a confidently wrong VO. Measured on world seed 2
(traj1/traj3-none-empty, every configuration): 0.13-0.34, except the multispectral VO of
traj3-none-empty at 4.6, which is 31 % short in translation and whose EKF ended 2.4 times the
INS error."""

GYRO_MIN_PAIRS = 10
"""Fewer measured pairs than this and the gyro check does not decide (the median is too noisy)."""

GYRO_BIAS_SIGMA = 0.005
"""Gyroscope bias (rad/s) allowed for in the check: the VO runs before the EKF estimates the
bias, so an uncalibrated MEMS bias (a few hundred deg/h) must not look like a VO error."""

GYRO_NOISE_DENSITY = 2e-4
"""Gyroscope white noise (rad/√s) assumed by the check: above both IMUs msjax models (MTi-G-710
1.75e-4, ADIS16448 1.70e-4); over a 50 ms frame interval it is 0.05 mrad, small beside the VO."""

INCONSISTENT_WITH_GYRO = VOStatus.inconsistent_with_gyro
"""`VisualMeasurements.vo_status` of the pairs of a configuration failing the gyro check."""

_BIG = 1e6  # covariance (m², rad²) of a pair without measurement, never used by the EKF


# --------------------------------------------------------------------------- conversion


def body_measurement(
    motion: se3.Pose, covariance: Float[ArrayLike, "6 6"], body_from_camera: se3.Pose
) -> tuple[Float[Array, "6"], Float[Array, "6 6"]]:
    """A camera motion and its covariance as the body's `RelativePose` measurement.

    `T_b = T_bc T_c T_bc⁻¹` (the body at k+1 in the body frame at k), z = `[t_b, Log(R_b)]`.
    The covariance is pushed through the map `δ -> z(T̂_c Exp(δ)) ⊖ z(T̂_c)` (the `RelativePose`
    residual: translation difference, right rotation error), whose Jacobian at 0 is closed
    form: `T_bc T̂_c Exp(δ) T_bc⁻¹ = T̂_b Exp(Ad_{T_bc} δ)`, and for `T̂_b Exp(ε)` the translation
    moves by `R̂_b ε_ρ` and the right rotation error is `ε_φ`, so `J = diag(R̂_b, I) Ad_{T_bc}`
    and `R = J C Jᵀ` (equal to `jax.jacfwd` of the exact map, tested; the closed form compiles
    in a tenth of the time).

    Args:
        motion: `T_{c_k c_{k+1}}` (x_k = R x_{k+1} + t), camera frame, metres.
        covariance: (6, 6) covariance of δ = [rho, phi] in `motion = motion_hat · Exp(δ)`.
        body_from_camera: `T_bc`, camera to body.

    Returns:
        `(z (6,), R (6, 6))` (m and rad). Pure; jit- and vmap-able.
    """
    cov = jnp.asarray(covariance)
    t_b = se3.compose(se3.compose(body_from_camera, motion), se3.inverse(body_from_camera))
    z0 = jnp.concatenate([t_b.translation, so3.log(t_b.rotation)])
    ad = se3.adjoint(body_from_camera)
    jac = jnp.concatenate([t_b.rotation @ ad[:3], ad[3:]], 0)  # diag(R̂_b, I) Ad_{T_bc}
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
def chain_with_covariance(start: se3.Pose, zs: Array, covs: Array):
    """Chained absolute poses `[p, Log R]` and their `[δp world, δθ right]` covariance (first
    order, closed form: `se3.compose_covariance`), from the exact start (zero covariance)."""

    def step(carry, x):
        pose, cov = carry
        z, c = x
        new = _compose_z(pose, z)
        cov = se3.compose_covariance(cov, pose.rotation, z[:3], so3.exp(z[3:]), c)
        return (new, cov), (jnp.concatenate([new.translation, so3.log(new.rotation)]), cov)

    cov0 = jnp.zeros((6, 6), zs.dtype)
    _, (z_abs, cov_abs) = jax.lax.scan(step, (start, cov0), (zs, covs))
    return z_abs, cov_abs


# --------------------------------------------------------------------------- gyro check


def gyro_rotations(
    imu_times: ArrayLike, gyro: ArrayLike, frame_times: ArrayLike
) -> Float[np.ndarray, "m 3 3"]:
    """Body rotations `R_{b_k b_{k+1}}` between consecutive frames from the gyroscope alone.

    Zero-order hold: sample i turns the body by `Exp(w_i dt_i)` over `[t_i, t_{i+1})` clipped to
    the frame interval, so frames between IMU samples are handled (DESIGN.md §4's Euler step).
    No bias is removed (the check allows for it, `GYRO_BIAS_SIGMA`).

    Args:
        imu_times: (n,) seconds, increasing; gyro: (n, 3) rad/s in the body frame;
        frame_times: (N,) seconds.

    Returns:
        (N - 1, 3, 3) rotations (identity where the IMU does not cover the interval).
    """
    t = np.asarray(imu_times, np.float64)
    w = np.asarray(gyro, np.float64)
    f = np.asarray(frame_times, np.float64)
    if t.ndim != 1 or w.shape != (t.shape[0], 3):
        raise ValueError(f"gyro must be (n, 3) for n = {t.shape} imu_times, got {w.shape}")
    m = max(f.shape[0] - 1, 0)
    out = np.broadcast_to(np.eye(3), (m, 3, 3)).copy()
    if m == 0 or t.shape[0] < 2:
        return out
    # Pieces between consecutive breakpoints (IMU and frame times) inside the IMU's coverage
    # [t_0, t_{n-1}): each turns at its sample's rate; one `so3.exp` call for all of them.
    cuts = np.union1d(t, f)
    cuts = cuts[(cuts >= t[0]) & (cuts <= t[-1])]
    a, b = cuts[:-1], cuts[1:]
    sample = np.searchsorted(t, a, side="right") - 1
    frame = np.searchsorted(f, a, side="right") - 1
    keep = (frame >= 0) & (frame < m) & (b > a)
    if not keep.any():
        return out
    sample, frame, dt = sample[keep], frame[keep], (b - a)[keep]
    steps = np.asarray(so3.exp(jnp.asarray(w[sample] * dt[:, None])))
    starts = np.searchsorted(frame, np.arange(m), side="left")
    stops = np.searchsorted(frame, np.arange(m), side="right")
    for k in range(m):
        r = np.eye(3)
        for step in steps[starts[k] : stops[k]]:
            r = r @ step
        out[k] = r
    return out


def gyro_nis(
    z: ArrayLike,
    z_cov: ArrayLike,
    gyro_rotation: ArrayLike,
    dt: ArrayLike,
    *,
    gyro_noise_density: float,
    bias_sigma: float = GYRO_BIAS_SIGMA,
) -> Float[np.ndarray, " m"]:
    """Rotation NIS of each VO body motion against the gyroscope (`GYRO_CONSISTENCY`).

    `r = Log(R_gᵀ Exp(z_θ))` whitened by `C_θθ + (σ_g² dt + σ_b² dt²) I` (the VO's rotation
    covariance plus the gyroscope's white noise and an unknown constant bias over dt).

    Args:
        z: (m, 6) body motions, z_cov: (m, 6, 6) (`RelativePose` format);
        gyro_rotation: (m, 3, 3) `gyro_rotations`; dt: (m,) frame intervals (s);
        gyro_noise_density: rad/√s; bias_sigma: rad/s.

    Returns:
        (m,) NIS (3 degrees of freedom); inf where the covariance is not positive definite.
    """
    z, c = np.asarray(z, np.float64), np.asarray(z_cov, np.float64)
    rg, dt = np.asarray(gyro_rotation, np.float64), np.asarray(dt, np.float64)
    rel = np.einsum("kji,kjl->kil", rg, np.asarray(so3.exp(z[:, 3:])))
    r = np.asarray(so3.log(rel))
    q = gyro_noise_density**2 * dt + (bias_sigma * dt) ** 2
    s = c[:, 3:, 3:] + q[:, None, None] * np.eye(3)
    out = np.full(z.shape[0], np.inf)
    for k in range(z.shape[0]):
        try:
            chol = np.linalg.cholesky(s[k])
        except np.linalg.LinAlgError:
            continue
        white = np.linalg.solve(chol, r[k])
        out[k] = float(white @ white)
    return out


def gyro_consistency(nis: ArrayLike, ok: ArrayLike) -> float | None:
    """Median rotation NIS of the measured pairs over the chi-square(3) median (`GYRO_CONSISTENCY`);
    None with fewer than `GYRO_MIN_PAIRS` measured pairs."""
    n, good = np.asarray(nis, np.float64), np.asarray(ok, bool)
    if good.sum() < GYRO_MIN_PAIRS:
        return None
    return float(np.median(n[good]) / _CHI2_3_MEDIAN)


def gyro_gate(
    ok: ArrayLike, vo_status: ArrayLike, consistency: float | None, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """`(ok, vo_status)` after the gyro check: unchanged unless `consistency > threshold`, then no
    pair is measured and the measured ones say `INCONSISTENT_WITH_GYRO`."""
    good, status = np.asarray(ok, bool), np.asarray(vo_status, int)
    if consistency is None or not consistency > threshold:
        return good, status
    return np.zeros_like(good), np.where(good, INCONSISTENT_WITH_GYRO, status)


_CHI2_3_MEDIAN = 2.365973884375338  # scipy.stats.chi2.ppf(0.5, 3)


# --------------------------------------------------------------------------- VO measurements


class VisualMeasurements(NamedTuple):
    """VO of one stereo configuration over the N - 1 frame pairs (numpy).

    Attributes:
        z: (N-1, 6) body motions `[t_b (m), Log(R_b) (rad)]` (`RelativePose` format).
        z_cov: (N-1, 6, 6) their covariance.
        ok: (N-1,) bool, whether the pair gives a measurement (front-end and VO ok, finite,
            at least `min_inliers` BA inliers).
        frontend_status: (N-1,) int `vision.FrontendStatus` codes (0 ok).
        vo_status: (N-1,) int `stereo_vo.VOStatus` codes (0 ok; a pair whose front-end failed
            enters the back-end fully masked and comes out `too_few_points`).
        num_inliers: (N-1,) int.
        timing: seconds of the front-end and the back-end.
        gyro_consistency: `gyro_consistency` of the VO before the check (None: no IMU or too
            few measured pairs); above `GYRO_CONSISTENCY` no pair is measured.
    """

    z: np.ndarray
    z_cov: np.ndarray
    ok: np.ndarray
    frontend_status: np.ndarray
    vo_status: np.ndarray
    num_inliers: np.ndarray
    timing: dict[str, float]
    gyro_consistency: float | None = None


def from_body_motions(
    z: ArrayLike, z_cov: ArrayLike, ok: ArrayLike | None = None
) -> VisualMeasurements:
    """`VisualMeasurements` from body motions (e.g. simulated VO); statuses ok where `ok`."""
    z, z_cov = np.asarray(z, np.float64), np.asarray(z_cov, np.float64)
    m = z.shape[0]
    good = np.ones(m, bool) if ok is None else np.asarray(ok, bool)
    return VisualMeasurements(
        z, z_cov, good, np.zeros(m, int), np.where(good, VOStatus.ok, VOStatus.ba_failed),
        np.zeros(m, int), {},
    )  # fmt: skip


_BACKENDS: dict[tuple, Callable] = {}


def _backend(options: tuple):
    """The jitted `estimate_motion` over a batch for one set of static options (compiled once):
    `jax.vmap` on accelerators, `jax.lax.map` on CPU."""
    if options not in _BACKENDS:
        from msjax.vio import stereo_vo

        kwargs = dict(options)

        def one(key, points, pixels, mask, pixels_right, mask_right, camera, baseline):
            return stereo_vo.estimate_motion(
                key, points, pixels, mask, camera, pixels_right_k1=pixels_right,
                mask_right=mask_right, baseline=baseline, **kwargs,
            )  # fmt: skip

        def batch(keys, points, pixels, mask, pixels_right, mask_right, camera, baseline):
            if jax.default_backend() != "cpu":
                return jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, None, None))(
                    keys, points, pixels, mask, pixels_right, mask_right, camera, baseline
                )
            # On CPU a sequential map beats vmap both ways: vmapped while loops (RANSAC, IRLS,
            # LM) run every problem until the slowest converges and take longer to trace and
            # compile. On 32 stereo problems of 300 points: 82 vs 118 ms per batch, and
            # 8.9 vs 14.2 s to trace and compile.
            def single(x):
                return one(x[0], x[1], x[2], x[3], x[4], x[5], camera, baseline)

            return jax.lax.map(single, (keys, points, pixels, mask, pixels_right, mask_right))

        _BACKENDS[options] = jax.jit(batch)
    return _BACKENDS[options]


def _run_backend(
    options: tuple,
    keys,
    arrays: dict[str, np.ndarray],
    camera,
    baseline,
    body_from_camera: se3.Pose,
):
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
                     np.asarray(est.status).astype(int)))  # fmt: skip
    return tuple(np.concatenate([o[i] for o in outs])[:m] for i in range(4))


def _frontend_outputs(
    seq: Sequence, config: str, num_frames: int, options: dict, workers: int | None,
    progress: bool,
):
    """`Frontend.process(k)` for k < num_frames - 1, on `workers` threads.

    The pairs are split into one contiguous block per thread, each with its own `Frontend`
    (whose cache of the previous frame then works within the block; each block recomputes one
    frame). The work is OpenCV and large numpy operations, which release the GIL, so threads
    scale: on the 2-core CI machine two threads run the visible front-end 2.1x and the
    multispectral one 1.8x faster. `process(k)` depends only on frames k and k+1, so the
    outputs equal those of one sequential loop, bit for bit (tested). Returns the first
    block's `Frontend` and the outputs in pair order.
    """
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    from msjax import vision

    pairs = num_frames - 1
    if workers is None:
        workers = min(4, os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    fe = vision.Frontend(seq, config, **options)
    blocks = [b for b in np.array_split(np.arange(pairs), min(workers, max(pairs, 1))) if len(b)]
    bar = tqdm(total=pairs, desc=f"{seq.name} {config}", unit="frame", disable=not progress,
               leave=False)  # fmt: skip

    def run(i: int, block: np.ndarray):
        f = fe if i == 0 else vision.Frontend(seq, config, **options)
        out = []
        for k in block:
            out.append(f.process(int(k)))
            bar.update(1)
        return out

    try:
        if len(blocks) <= 1:
            outs = [run(0, b) for b in blocks]
        else:
            with ThreadPoolExecutor(len(blocks)) as pool:
                outs = list(pool.map(run, range(len(blocks)), blocks))
    finally:
        bar.close()
    return fe, [o for block in outs for o in block]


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
    workers: int | None = None,
    gyro_check: float | None = GYRO_CONSISTENCY,
) -> VisualMeasurements:
    """Front-end over the frame pairs (tqdm), then the VO back-end batched over the pairs.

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
        workers: front-end threads (`_frontend_outputs`); None: one per CPU core, at most 4.
        gyro_check: with an IMU in `seq`, the configuration is not measured at all (every pair
            `inconsistent_with_gyro`) when its `gyro_consistency` exceeds this
            (`GYRO_CONSISTENCY`); None: no check.

    Returns:
        `VisualMeasurements` in the body frame.
    """

    t0 = time.perf_counter()
    fe, outs = _frontend_outputs(seq, config, num_frames, dict(frontend_options or {}),
                                 workers, progress)  # fmt: skip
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
        tuple(sorted(opts.items())),
        keys,
        stack,
        camera,
        np.asarray(float(fe.baseline)),
        fe.body_from_camera,
    )
    finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(z_cov), axis=(1, 2))
    ok = (fe_status == 0) & (vo_status == 0) & finite & (inliers >= min_inliers)
    consistency = None
    if gyro_check is not None and seq.imu is not None:
        times = np.asarray(seq.cameras[reference_camera(seq, config)].timestamps)[:num_frames]
        rg = gyro_rotations(seq.imu.timestamps, seq.imu.gyro, times)
        nis = gyro_nis(np.where(ok[:, None], z, 0.0), np.where(ok[:, None, None], z_cov, np.eye(6)),
                       rg, np.diff(times), gyro_noise_density=GYRO_NOISE_DENSITY)  # fmt: skip
        consistency = gyro_consistency(nis, ok)
        ok, vo_status = gyro_gate(ok, vo_status, consistency, gyro_check)
    z = np.where(ok[:, None], z, 0.0)
    z_cov = np.where(ok[:, None, None], z_cov, _BIG * np.eye(6))
    t2 = time.perf_counter()
    return VisualMeasurements(
        z, z_cov, ok, fe_status, vo_status, inliers,
        {"frontend_s": t1 - t0, "backend_s": t2 - t1}, consistency,
    )  # fmt: skip


def reference_camera(seq: Sequence, config: str) -> str:
    """The reference (left) camera of a configuration: its timestamps are the frames."""
    pair = "visible" if config in ("fourway", "union") else config
    if pair not in seq.stereo_pairs:
        raise ValueError(
            f"sequence {seq.name!r} has no {pair!r} stereo pair (has {sorted(seq.stereo_pairs)})"
        )
    return seq.stereo_pairs[pair][0]


@jax.jit
def _fuse_pairs(za: Array, ca: Array, zb: Array, cb: Array, gate: Array):
    """Vmapped over pairs: information-weighted mean of a and b (linearised at a), its NIS."""

    def one(za, ca, zb, cb):
        r = se3.vector_boxminus(zb, za)
        s = ca + cb
        chol = jnp.linalg.cholesky(s)
        ok = jnp.all(jnp.isfinite(chol))
        chol = jnp.where(ok, chol, jnp.eye(6, dtype=s.dtype))
        white = jax.scipy.linalg.solve_triangular(chol, r, lower=True)
        nis = jnp.where(ok, jnp.sum(white * white), jnp.inf)
        gain = jax.scipy.linalg.cho_solve((chol, True), ca.T).T  # Ca S⁻¹ (S symmetric)
        fused = se3.vector_boxplus(za, gain @ r)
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

"""One differentiable graph: parameters → motion-only BA → body measurement and its noise → ESKF
→ trajectory and loss (DESIGN.md §12).

`prepare_batch(seq, config)` runs what is not differentiable once: the OpenCV front-end, RANSAC
(its pose and inlier set, then held fixed) and the decision of which frame pairs measure (as
`msjax run` decides them), and stores them with the IMU samples, the image statistics and the
ground truth as static-shape arrays, a `VioBatch`. `estimate(params, batch)` is pure and
jit-able: `measure` (per pair and modality, motion-only BA from the RANSAC pose,
`stereo_vo.refine_motion`, gradients by `ImplicitAdjoint`; the body `RelativePose` measurement
and the pair's features), then `fuse` (the noise model `noise_covariance`: `params.vo_noise`
and the modality's variance scale; `filters.inputs.scatter`; `eskf.run`; the poses at the frame
times; optionally the RTS smoother). `measure` does not depend on the parameters, so a fit
computes it once (`estimate(params, batch, measurements)`); `msjax run`'s EKF is `fuse` on the
batched back-end's measurements. `loss(params, batch, kind)`: "ate" (RMS position error after
the SE(3) alignment `geometry.alignment.umeyama`), "log_ate", "rpe" (frame-to-frame
translations), "nll" (innovation likelihood, no ground truth), "vo_nll" or a weighted sum
`{"ate": 1.0, "nll": 0.01}`; `gate_fraction` is the share of VO rows inside a chi-square gate.

Differentiable: the IMU noise, the initial standard deviations, the VO scales, the noise
network's weights, the gate's probability (the decision itself is a step), and the pixel and
point observations through BA. Batches of equal shapes `stack` for `jax.vmap(estimate,
in_axes=(None, 0))`.
"""

from collections.abc import Mapping
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from msjax.data.sequence import Sequence
from msjax.filters import error_state, eskf, smoother
from msjax.filters import inputs as inputs_module
from msjax.filters.error_state import initial_state
from msjax.filters.gate import chi2_ppf
from msjax.filters.measurements import RelativePose
from msjax.filters.state import NominalState
from msjax.geometry import quaternion, se3, so3
from msjax.geometry.alignment import umeyama
from msjax.geometry.camera import PinholeCamera
from msjax.geometry.ransac import pnp_ransac
from msjax.vio import configs, noise
from msjax.vio.body_motion import body_measurement
from msjax.vio.frames import initial_nominal, prepare
from msjax.vio.params import MODALITIES, VioParams
from msjax.vio.stereo_vo import refine_motion
from msjax.vio.vo_runner import (
    MIN_INLIERS,
    backend_measurements,
    frontend_arrays,
    image_statistics,
    pair_keys,
    resolved_vo_options,
)

LOSSES = ("ate", "log_ate", "rpe", "nll", "vo_nll")

UNMEASURED_VARIANCE = 1e6  # m², rad²: the covariance of a pair that does not measure (masked)


class PairArrays(eqx.Module):
    """One measuring configuration's correspondences over P frame pairs, capacity C.

    Attributes:
        points: (P, C, 3) points in the rectified reference camera at k, metres.
        pixels, pixels_right: (P, C, 2) their rectified left and right pixels at k + 1.
        mask, mask_right: (P, C) bool.
        inliers: (P, C) bool, the RANSAC inlier set (held fixed).
        pose0: the RANSAC pose `T_{k+1,k}` per pair (rotation (P, 3, 3), translation (P, 3)).
        measured: (P,) bool, whether the pair measures (as `msjax run` decides).
        image_stats: (P, 2) texture and contrast of the reference image at k + 1
            (`noise.image_statistics`, features of the noise model).
        camera: the rectified reference camera (scalars); baseline: metres.
        body_from_camera: `T_bc` of that camera.
        modality: the configuration's name, "visible", "thermal", "multispectral" or "fourway"
            (static: which VO variance scale of `VioParams` applies).
        robust, scale, disparity_sigma: BA's kernel, pixel scale and disparity noise
            (`stereo_vo.VoOptions`; static).
    """

    points: Float[Array, "p c 3"]
    pixels: Float[Array, "p c 2"]
    pixels_right: Float[Array, "p c 2"]
    mask: Bool[Array, "p c"]
    mask_right: Bool[Array, "p c"]
    inliers: Bool[Array, "p c"]
    pose0: se3.Pose
    measured: Bool[Array, " p"]
    image_stats: Float[Array, "p 2"]
    camera: PinholeCamera
    baseline: Float[Array, ""]
    body_from_camera: se3.Pose
    modality: str = eqx.field(static=True)
    robust: str | None = eqx.field(static=True)
    scale: float = eqx.field(static=True)
    disparity_sigma: float | None = eqx.field(static=True)


class VioBatch(eqx.Module):
    """One sequence as static-shape arrays (module note); `stack` makes a batch of them.

    Attributes:
        dt, gyro, accel: (n,) s, (n, 3) rad/s, (n, 3) m/s²: the IMU steps from frame 0.
        steps: (P,) int, the IMU step after which frame j + 1 is reached.
        slots: one `PairArrays` per measuring part of the configuration (two for "union").
        nominal0: the filter's start, the ground-truth state of frame 0 with zero biases.
        groundtruth_positions: (N, 3) and groundtruth_quaternions: (N, 4) at the frame times.
        times: (N,) frame timestamps, s.
    """

    dt: Float[Array, " n"]
    gyro: Float[Array, "n 3"]
    accel: Float[Array, "n 3"]
    steps: Int[Array, " p"]
    slots: tuple[PairArrays, ...]
    nominal0: NominalState
    groundtruth_positions: Float[Array, "N 3"]
    groundtruth_quaternions: Float[Array, "N 4"]
    times: Float[Array, " N"]


class Estimate(NamedTuple):
    """What `estimate` returns.

    Attributes:
        positions: (N, 3) and quaternions: (N, 4) the body poses at the frame times.
        pose_covariance: (N, 6, 6) covariance of `[δp, δθ]` at the frame times.
        measurements: (P, S, 6) the body measurements z per pair and slot, and
        measurement_covariance: (P, S, 6, 6) their covariance after the noise model.
        features: (P, S, F) the noise model's pair features (`noise.FEATURES`).
        nis, log_det: (P, S) of each row's innovation (0 where not used).
        accepted: (P, S) bool, the rows the filter used.
        measured: (P, S) bool, the rows given to the filter.
        status: (n,) int `eskf.FilterStatus` flags per IMU step.
    """

    positions: Float[Array, "N 3"]
    quaternions: Float[Array, "N 4"]
    pose_covariance: Float[Array, "N 6 6"]
    measurements: Float[Array, "p s 6"]
    measurement_covariance: Float[Array, "p s 6 6"]
    features: Float[Array, "p s f"]
    nis: Float[Array, "p s"]
    log_det: Float[Array, "p s"]
    accepted: Bool[Array, "p s"]
    measured: Bool[Array, "p s"]
    status: Int[Array, " n"]


def _pair_measurement(slot: PairArrays, j: Array) -> tuple[Array, Array, Array]:
    """BA of pair j from its RANSAC pose: the body measurement (z, R) before the noise model
    and the pair's features (`noise.pair_features`)."""
    pose0 = se3.Pose(slot.pose0.rotation[j], slot.pose0.translation[j])
    motion, cov, ba = refine_motion(
        pose0, slot.inliers[j], slot.points[j], slot.pixels[j], slot.mask[j], slot.camera,
        pixels_right_k1=slot.pixels_right[j], mask_right=slot.mask_right[j],
        baseline=slot.baseline, robust=slot.robust, scale=slot.scale,
        disparity_sigma=slot.disparity_sigma,
    )  # fmt: skip
    z, r = body_measurement(motion, cov, slot.body_from_camera)
    features = noise.pair_features(
        z, r, slot.inliers[j], slot.mask[j], slot.points[j], ba.cost, ba.num_inliers,
        slot.image_stats[j], slot.modality,
    )  # fmt: skip
    return z, r, features


class Measurements(eqx.Module):
    """The BA half of `estimate` for a batch, before the noise model: what does not depend on
    `VioParams` (so a fit of the parameters computes it once, `measure`).

    Attributes:
        z: (P, S, 6) body measurements per pair and slot (0 where not measured).
        covariance: (P, S, 6, 6) their BA covariance in the body frame (I where not measured).
        features: (P, S, F) the pair features of the noise model (0 where not measured).
        measured: (P, S) bool.
    """

    z: Float[Array, "p s 6"]
    covariance: Float[Array, "p s 6 6"]
    features: Float[Array, "p s f"]
    measured: Bool[Array, "p s"]


def _slot_bundle(slot: PairArrays) -> tuple[Array, Array, Array]:
    # BA per pair: a sequential `lax.map`, faster than `vmap` on CPU for while loops.
    z, r, f = jax.lax.map(lambda j: _pair_measurement(slot, j), jnp.arange(slot.measured.size))
    ok = slot.measured
    # Unmeasured pairs: their BA ran on whatever the pair had (maybe nothing); `where` keeps
    # their values and gradients out (their features are made finite first, so a network's
    # gradient never sees a NaN).
    f = jnp.where(ok[:, None] & jnp.isfinite(f), f, 0.0)
    z = jnp.where(ok[:, None], z, 0.0)
    r = jnp.where(ok[:, None, None], r, jnp.eye(6, dtype=r.dtype))
    return z, r, f


def measure(batch: VioBatch) -> Measurements:
    """BA of every pair and slot from its RANSAC pose: the body measurements, their Hessian
    covariance and the pair features (`Measurements`). Pure; differentiable w.r.t. the
    batch's points and pixels."""
    zs, rs, fs = zip(*(_slot_bundle(s) for s in batch.slots), strict=True)
    measured = jnp.stack([s.measured for s in batch.slots], axis=1)
    return Measurements(jnp.stack(zs, 1), jnp.stack(rs, 1), jnp.stack(fs, 1), measured)


def modality_indices(modalities: tuple[str, ...]) -> Int[Array, " s"]:
    """The index in `params.MODALITIES` of each slot's modality (what `fuse` takes)."""
    if unknown := [m for m in modalities if m not in MODALITIES]:
        raise ValueError(f"modalities must be among {MODALITIES}, got {unknown}")
    return jnp.asarray([MODALITIES.index(m) for m in modalities], jnp.int32)


def noise_covariance(
    params: VioParams,
    measurements: Measurements,
    modalities: tuple[str, ...] | Int[Array, " s"],
) -> Float[Array, "p s 6 6"]:
    """The covariances the filter takes: each measured row's BA covariance corrected by
    `params.vo_noise` (when set) and times its slot modality's `params.vo_variance_scale`
    factor (1 by default: the BA Hessian, the thesis's choice); `UNMEASURED_VARIANCE · I`
    elsewhere. `modalities`: per slot, a name or (traced, so that configurations share one
    compilation) its `modality_indices`."""
    r = measurements.covariance
    if params.vo_noise is not None:
        flat = jax.vmap(params.vo_noise)(measurements.features.reshape(-1, noise.NUM_FEATURES),
                                         r.reshape(-1, 6, 6))  # fmt: skip
        r = flat.reshape(r.shape)
    if isinstance(modalities, tuple):
        modalities = modality_indices(modalities)
    scale = jnp.exp(params.log_vo_variance_scale[modalities])
    eye = jnp.eye(6, dtype=r.dtype)
    ok = measurements.measured[..., None, None]
    return jnp.where(ok, r * scale[None, :, None, None], UNMEASURED_VARIANCE * eye)


def fuse(
    params: VioParams,
    dt: Float[Array, " n"],
    gyro: Float[Array, "n 3"],
    accel: Float[Array, "n 3"],
    steps: Int[Array, " p"],
    nominal0: NominalState,
    measurements: Measurements,
    modalities: tuple[str, ...] | Int[Array, " s"],
    *,
    smooth: bool = False,
) -> Estimate:
    """The filter half of `estimate` (`msjax run`'s EKF, `fusion.run_filter`): the noise model,
    the inputs (a clone at every frame) and the ESKF from `nominal0`; the poses at the frames
    (`steps`: the IMU step reaching frame j + 1; rows past the last IMU step are dropped, so
    rows and steps may be padded). `smooth` as in `estimate`."""
    z, features, measured = measurements.z, measurements.features, measurements.measured
    z_cov = noise_covariance(params, measurements, modalities)
    inputs = inputs_module.scatter(dt, gyro, accel, steps, z, z_cov, measured, True)
    sigma = params.initial_sigma()
    initial = initial_state(nominal0, jnp.repeat(sigma, 3))
    gate = chi2_ppf(params.gate_probability, 6.0)
    out = eskf.run(params.imu_noise, inputs, initial, model=RelativePose(), gate=gate,
                   smoother=smooth)  # fmt: skip
    if smooth:
        sm = smoother.smooth(out, steps, initial, inputs.clone_after)
        pos, quat, pose_cov = sm.states.position, sm.states.quaternion, sm.pose_covariance
    else:
        pos = jnp.concatenate([initial.nominal.position[None], out.states.position[steps]])
        quat = jnp.concatenate([initial.nominal.quaternion[None], out.states.quaternion[steps]])
        pose = np.r_[error_state.P, error_state.TH]
        cov0 = initial.covariance[pose][:, pose]
        pose_cov = jnp.concatenate([cov0[None], out.pose_covariance[steps]])
    return Estimate(
        pos, quat, pose_cov, z, z_cov, features, out.nis[steps], out.log_det[steps],
        out.accepted[steps], measured, out.status,
    )  # fmt: skip


def estimate(
    params: VioParams,
    batch: VioBatch,
    measurements: Measurements | None = None,
    *,
    smooth: bool = False,
) -> Estimate:
    """The ESKF trajectory of `batch` under `params` (module note). Pure, jit- and vmap-able.

    `measurements` (from `measure(batch)`) skips the BA half, which does not depend on
    `params`: the same result, for fitting parameters other than the observations.
    `smooth` (static): the poses and pose covariances of the fixed-interval RTS smoother over
    the error state and the clone (`msjax.filters.smoother`; the last frame's is the filter's);
    the other fields are the filter's."""
    meas = measure(batch) if measurements is None else measurements
    return fuse(params, batch.dt, batch.gyro, batch.accel, batch.steps, batch.nominal0, meas,
                tuple(s.modality for s in batch.slots), smooth=smooth)  # fmt: skip


def _ate(est: Estimate, batch: VioBatch) -> Array:
    gt = batch.groundtruth_positions
    fit = umeyama(est.positions, gt, with_scale=False)
    aligned = est.positions @ fit.rotation.T + fit.translation[None]
    return jnp.sqrt(jnp.mean(jnp.sum((aligned - gt) ** 2, axis=-1)))


def _relative_translations(positions: Array, quaternions: Array) -> Array:
    r = quaternion.to_matrix(quaternions[:-1])
    return jnp.einsum("kji,kj->ki", r, positions[1:] - positions[:-1])


def _rpe(est: Estimate, batch: VioBatch) -> Array:
    d_est = _relative_translations(est.positions, est.quaternions)
    d_gt = _relative_translations(batch.groundtruth_positions, batch.groundtruth_quaternions)
    return jnp.sqrt(jnp.mean(jnp.sum((d_est - d_gt) ** 2, axis=-1)))


def _nll(est: Estimate, batch: VioBatch) -> Array:
    del batch
    used = est.accepted
    terms = jnp.where(used, 0.5 * (est.nis + est.log_det), 0.0)
    return jnp.sum(terms) / jnp.maximum(jnp.sum(used), 1).astype(terms.dtype)


def _log_ate(est: Estimate, batch: VioBatch) -> Array:
    return jnp.log(_ate(est, batch))


def true_motions(batch: VioBatch) -> Float[Array, "p 6"]:
    """The ground-truth body motions between consecutive frames, `[t_b, Log R_b]` (the
    `RelativePose` measurement a perfect VO would give)."""
    r = quaternion.to_matrix(batch.groundtruth_quaternions)
    p = batch.groundtruth_positions
    t_b = jnp.einsum("kji,kj->ki", r[:-1], p[1:] - p[:-1])
    r_b = jnp.einsum("kji,kjl->kil", r[:-1], r[1:])
    return jnp.concatenate([t_b, so3.log(r_b)], axis=-1)


def vo_nll(
    z: Float[Array, "p s 6"],
    covariance: Float[Array, "p s 6 6"],
    measured: Bool[Array, "p s"],
    batch: VioBatch,
) -> Float[Array, ""]:
    """The Gaussian negative log-likelihood of the VO measurements' errors against the true
    body motions (`true_motions`), per measured row, without the constant `3 log 2π`: the
    direct fit of a measurement-noise model (it needs ground truth, not the filter). The error
    is the `RelativePose` residual: translation difference and right rotation error."""
    truth = true_motions(batch)[:, None]
    e_t = z[..., :3] - truth[..., :3]
    e_r = so3.log(jnp.einsum("psji,psjk->psik", so3.exp(truth[..., 3:]), so3.exp(z[..., 3:])))
    e = jnp.concatenate([e_t, e_r], axis=-1)
    eye = jnp.eye(6, dtype=covariance.dtype)
    cov = jnp.where(measured[..., None, None], covariance, eye)
    chol = jnp.linalg.cholesky(cov)
    white = jax.scipy.linalg.solve_triangular(chol, e[..., None], lower=True)[..., 0]
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    terms = jnp.where(measured, 0.5 * (jnp.sum(white**2, axis=-1) + log_det), 0.0)
    return jnp.sum(terms) / jnp.maximum(jnp.sum(measured), 1).astype(terms.dtype)


def measurement_loss(
    params: VioParams, batch: VioBatch, measurements: Measurements
) -> Float[Array, ""]:
    """`vo_nll` of the noise model `params` on precomputed `measure(batch)`, without the
    filter (what `msjax.vio.tune.fit` runs for the loss "vo_nll")."""
    r = noise_covariance(params, measurements, tuple(s.modality for s in batch.slots))
    return vo_nll(measurements.z, r, measurements.measured, batch)


def _vo_nll(est: Estimate, batch: VioBatch) -> Array:
    return vo_nll(est.measurements, est.measurement_covariance, est.measured, batch)


_LOSS_FNS = {"ate": _ate, "log_ate": _log_ate, "rpe": _rpe, "nll": _nll, "vo_nll": _vo_nll}


def gate_fraction(est: Estimate, probability: float = 0.95) -> Float[Array, ""]:
    """The fraction of the measured rows whose NIS is inside the chi-square gate of
    `probability` (6 degrees of freedom): about `probability` for consistent covariances
    (NaN when nothing was measured)."""
    inside = est.measured & (est.nis <= chi2_ppf(jnp.asarray(probability, est.nis.dtype), 6.0))
    return jnp.sum(inside) / jnp.sum(est.measured)


def estimate_loss(
    est: Estimate,
    batch: VioBatch,
    kind: str | Mapping[str, float] | tuple[tuple[str, float], ...] = "ate",
) -> Float[Array, ""]:
    """A scalar loss of an `Estimate` of `batch` (module note): "ate" (m), "log_ate" (its
    natural log: a mean over sequences is the log of their geometric mean), "rpe" (m per frame
    pair), "nll" (per used measurement row, without the constant `3 log 2π`), "vo_nll"
    (`vo_nll`: the VO errors' likelihood against the true motions) or weights of kinds, a
    mapping or (hashable, for a static `jit` argument) a tuple of (kind, weight)."""
    weights = {kind: 1.0} if isinstance(kind, str) else dict(kind)
    unknown = sorted(set(weights) - set(LOSSES))
    if unknown or not weights:
        raise ValueError(f"loss kinds must be among {LOSSES}, got {sorted(weights)}")
    return sum(w * _LOSS_FNS[k](est, batch) for k, w in weights.items())  # type: ignore[return-value]


def loss(
    params: VioParams,
    batch: VioBatch,
    kind: str | Mapping[str, float] | tuple[tuple[str, float], ...] = "ate",
    *,
    smooth: bool = False,
) -> Float[Array, ""]:
    """`estimate_loss(estimate(params, batch, smooth=smooth), batch, kind)`: the scalar to
    differentiate (with `smooth`, of the smoothed trajectory)."""
    return estimate_loss(estimate(params, batch, smooth=smooth), batch, kind)


def stack(batches: list[VioBatch]) -> VioBatch:
    """Batches of equal shapes (frames, IMU steps, capacity, configuration) stacked along a new
    leading axis, for `jax.vmap(estimate, in_axes=(None, 0))`."""
    if not batches:
        raise ValueError("stack needs at least one VioBatch")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *batches)


def _ransac_all(keys, points, pixels, mask, camera, num_hypotheses: int, threshold_px):
    def one(x):
        key, pk, px, m = x
        rs = pnp_ransac(key, pk, px, camera, m, num_hypotheses=num_hypotheses,
                        threshold_px=threshold_px)  # fmt: skip
        return rs.pose, rs.inliers

    return jax.lax.map(one, (keys, points, pixels, mask))


_RANSAC = jax.jit(_ransac_all, static_argnames=("num_hypotheses",))


def prepare_batch(
    sequence: Sequence,
    config: "str | configs.CameraConfig",
    *,
    frames: int | None = None,
    seed: int = 0,
    frontend_options: Any = None,
    vo_options: Any = None,
    min_inliers: int = MIN_INLIERS,
    progress: bool = False,
) -> VioBatch:
    """The `VioBatch` of a sequence with IMU and ground truth (module note).

    Args:
        sequence: with the cameras of `config`, an IMU and ground truth.
        config: a configuration (`msjax.vio.configs`) or its name; a composition ("union")
            gives one slot per part.
        frames: the first N frames (None: all).
        seed: RANSAC seed (as `msjax run --seed`).
        frontend_options, vo_options: as `run_sequence` takes them (None: the presets of the
            sequence's data source, as `msjax run`).
        min_inliers: as `visual_measurements`.
        progress: tqdm bars of the front-end.
    """
    from msjax.vio.pipeline import FRONTEND_OPTIONS, VO_OPTIONS

    cfg = configs.get(config)
    if sequence.imu is None or sequence.groundtruth is None:
        raise ValueError(f"sequence {sequence.name!r} needs an IMU and ground truth")
    if not cfg.available(sequence):
        raise ValueError(f"sequence {sequence.name!r} has no cameras for {cfg.name!r}")
    source = str(sequence.metadata.get("source", ""))
    fe_options = FRONTEND_OPTIONS.get(source) if frontend_options is None else frontend_options
    be_options = VO_OPTIONS.get(source) if vo_options is None else vo_options
    # The frames as `run_sequence` takes them: the visible reference camera's when it exists.
    first = configs.VISIBLE if "visible" in sequence.stereo_pairs else cfg
    fr = prepare(sequence, first.reference_camera(sequence), frames)
    n = len(fr.times)
    slots = []
    for part in cfg.slots:
        arrays = frontend_arrays(sequence, part, n, frontend_options=fe_options,
                                 progress=progress)  # fmt: skip
        vm = backend_measurements(sequence, part, arrays, seed=seed, vo_options=be_options,
                                  min_inliers=min_inliers)  # fmt: skip
        opts = resolved_vo_options(sequence, part, n, be_options)
        pose0, inliers = _RANSAC(
            pair_keys(seed, n - 1), arrays.points, arrays.pixels, arrays.mask, arrays.camera,
            num_hypotheses=opts.num_hypotheses, threshold_px=opts.threshold_px,
        )  # fmt: skip
        stats = image_statistics(sequence, part, n)
        slots.append(PairArrays(
            jnp.asarray(arrays.points), jnp.asarray(arrays.pixels),
            jnp.asarray(arrays.pixels_right), jnp.asarray(arrays.mask),
            jnp.asarray(arrays.mask_right), inliers, pose0, jnp.asarray(vm.ok),
            jnp.asarray(stats), arrays.camera,
            jnp.asarray(arrays.baseline), arrays.body_from_camera,
            part.modality, opts.robust, opts.scale, opts.disparity_sigma,
        ))  # fmt: skip
    local = fr.imu_index - fr.imu_index[0]
    inputs_module.check_timestamps(fr.imu_times)
    assert (gt := fr.groundtruth) is not None  # checked above
    return VioBatch(
        jnp.asarray(np.diff(fr.imu_times)), jnp.asarray(fr.gyro[:-1]),
        jnp.asarray(fr.accel[:-1]), jnp.asarray(local[1:] - 1), tuple(slots),
        initial_nominal(fr), jnp.asarray(gt.positions), jnp.asarray(gt.quaternions),
        jnp.asarray(fr.times),
    )  # fmt: skip

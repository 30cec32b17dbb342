"""The VO of one configuration over a sequence: the front-end and the batched back-end.

`visual_measurements` runs `msjax.vision.Frontend(seq.rig, config).process` on every frame pair
(k, k+1) (a Python loop with a tqdm bar, on one thread per core), then
`stereo_vo.estimate_motion` over the pairs in chunks of `BATCH` (`vmap`ped on accelerators, a
sequential `lax.map` on CPU), and turns each camera motion into the body's `RelativePose`
measurement (`msjax.vio.body_motion.body_measurement`). A pair whose front-end or VO status is
not ok, whose result is not finite or which has fewer than `MIN_INLIERS` BA inliers is not
measured; with an IMU, the gyro check (`msjax.vio.gyro_check`) may reject the whole
configuration.

Re-exported by `msjax.vio.visual`.
"""

import dataclasses
import os
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data.sequence import Sequence
from msjax.geometry import se3
from msjax.vio import configs, noise
from msjax.vio.body_motion import BATCH, VisualMeasurements, body_measurements
from msjax.vio.gyro_check import (
    GYRO_CONSISTENCY,
    GYRO_NOISE_DENSITY,
    gyro_consistency,
    gyro_gate,
    gyro_nis,
    gyro_rotations,
)
from msjax.vio.stereo_vo import VoOptions
from msjax.vision.frontend import FrontendOptions

__all__ = [
    "MIN_INLIERS", "PAIR_FEATURES", "FrontendArrays", "backend_batch", "backend_measurements",
    "frontend_arrays", "frontend_outputs", "masked", "pair_keys", "resolved_vo_options", "usable",
    "visual_measurements",
]

MIN_INLIERS = 20
"""A VO motion from fewer BA inliers is not used (counted as `few_inliers`): with ~10 inliers the
synthetic thermal VO is several standard deviations off while its covariance looks confident."""

_BIG = 1e6  # covariance (m², rad²) of a pair without measurement, never used by the EKF


_BACKENDS: dict[VoOptions, Callable] = {}


def backend_batch(options: VoOptions):
    """The jitted `estimate_motion` over a batch for one set of static options (compiled once):
    `jax.vmap` on accelerators, `jax.lax.map` on CPU."""
    if options not in _BACKENDS:
        from msjax.vio import stereo_vo

        kwargs = dataclasses.asdict(options)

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
    options: VoOptions,
    keys,
    arrays: dict[str, np.ndarray],
    camera,
    baseline,
    body_from_camera: se3.Pose,
    stats: np.ndarray,
    onehot: np.ndarray,
    batch: int = BATCH,
):
    """`estimate_motion`, `body_measurement` and the noise model's pair features
    (`noise.pair_features`, with the image statistics `stats` and the modality `onehot`) over
    all pairs in chunks of `batch` (the online `vio.estimator` takes chunks of one pair).

    The last chunk is padded with fully masked problems. Returns numpy `(z, z_cov,
    num_inliers, status values, features)`.
    """
    fn = backend_batch(options)
    m = keys.shape[0]
    pad = (-m) % batch
    if pad:
        keys = jnp.concatenate([keys, jax.random.split(jax.random.key(0), pad)])
        arrays = {k: np.concatenate([v, np.zeros((pad, *v.shape[1:]), v.dtype)])
                  for k, v in arrays.items()}  # fmt: skip
        stats = np.concatenate([stats, np.zeros((pad, 2))])
    outs = []
    for i in range(0, m + pad, batch):
        sl = slice(i, i + batch)
        est = fn(
            keys[sl], arrays["points"][sl], arrays["pixels"][sl], arrays["mask"][sl],
            arrays["pixels_right"][sl], arrays["mask_right"][sl], camera, baseline,
        )  # fmt: skip
        z, z_cov = body_measurements(est.motion, est.covariance, body_from_camera)
        feats = PAIR_FEATURES(z, z_cov, est.inliers, arrays["mask"][sl], arrays["points"][sl],
                          est.cost, est.num_inliers, stats[sl], onehot)  # fmt: skip
        outs.append((np.asarray(z), np.asarray(z_cov), np.asarray(est.num_inliers),
                     np.asarray(est.status).astype(int), np.asarray(feats)))  # fmt: skip
    return tuple(np.concatenate([o[i] for o in outs])[:m] for i in range(5))


# The noise model's pair features over a batch; the modality is an array argument (one-hot):
# one compilation serves every configuration.
PAIR_FEATURES = jax.jit(jax.vmap(noise.pair_features, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, None)))


def image_statistics(seq: Sequence, config: "str | configs.CameraConfig", num_frames: int):
    """(num_frames - 1, 2) `noise.image_statistics` of the reference camera's frames 1 to
    num_frames - 1 (frame k + 1 of pair k): features of the learned noise model."""
    camera = seq.cameras[configs.get(config).reference_camera(seq)]
    stats = [noise.image_statistics(camera.images[k]) for k in range(1, num_frames)]
    return np.asarray(stats, np.float64).reshape(num_frames - 1, 2)


def frontend_outputs(
    seq: Sequence, config: str, num_frames: int, options: FrontendOptions, workers: int | None,
    progress: bool,
):
    """`Frontend.process` of frame pairs (k, k+1) for k < num_frames - 1, on `workers` threads.

    The pairs are split into one contiguous block per thread, each with its own `Frontend`
    (whose cache of the previous frame then works within the block; each block recomputes one
    frame). The work is OpenCV and large numpy operations, which release the GIL, so threads
    scale: on the 2-core CI machine two threads run the visible front-end 2.1x and the
    multispectral one 1.8x faster. A pair's output depends only on frames k and k+1, so the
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
    rig = seq.rig
    fe = vision.Frontend(rig, config, options)
    blocks = [b for b in np.array_split(np.arange(pairs), min(workers, max(pairs, 1))) if len(b)]
    bar = tqdm(total=pairs, desc=f"{seq.name} {config}", unit="frame", disable=not progress,
               leave=False)  # fmt: skip

    def run(i: int, block: np.ndarray):
        f = fe if i == 0 else vision.Frontend(rig, config, options)
        out = []
        second = seq.frame(int(block[0]), f.cameras)
        for k in block:
            # Each frame is read once: frame k+1 of this pair is frame k of the next.
            first, second = second, seq.frame(int(k) + 1, f.cameras)
            out.append(f.process(first, second))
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
    config: "str | configs.CameraConfig",
    num_frames: int,
    *,
    seed: int = 0,
    progress: bool = True,
    frontend_options: "FrontendOptions | Mapping[str, Any] | None" = None,
    vo_options: "VoOptions | Mapping[str, Any] | None" = None,
    min_inliers: int = MIN_INLIERS,
    workers: int | None = None,
    gyro_check: float | None = GYRO_CONSISTENCY,
    keep_frontend: bool = False,
) -> VisualMeasurements:
    """Front-end over the frame pairs (tqdm), then the VO back-end batched over the pairs.

    The back-end runs on chunks of `BATCH` pairs (one compilation for any length); a pair with
    a front-end status other than ok enters it fully masked (and comes out `too_few_points`).

    Args:
        seq: the sequence.
        config: a measuring configuration (`msjax.vio.configs`, not a composition) or its
            name: "visible", "thermal", "multispectral" or "fourway".
        num_frames: N, the pairs (k, k+1) for k < N - 1.
        seed: RANSAC keys: `jax.random.key(seed)` split into one key per pair.
        progress: tqdm bar.
        frontend_options: the `vision.FrontendOptions`, or a mapping of its fields; None: the
            defaults.
        vo_options: the back-end's `stereo_vo.VoOptions` (threshold, priors, ...), or a mapping
            of its fields; None: the defaults.
        min_inliers: fewer BA inliers than this and the pair is not measured (`MIN_INLIERS`).
        workers: front-end threads (`frontend_outputs`); None: one per CPU core, at most 4.
        gyro_check: with an IMU in `seq`, the configuration is not measured at all (every pair
            `inconsistent_with_gyro`) when its `gyro_consistency` exceeds this
            (`GYRO_CONSISTENCY`); None: no check.
        keep_frontend: keep the stacked front-end output (`FrontendArrays`) in the result's
            `frontend` field (a viewer draws its tracks and points).

    Returns:
        `VisualMeasurements` in the body frame.
    """
    arrays = frontend_arrays(
        seq, config, num_frames, frontend_options=frontend_options, workers=workers,
        progress=progress,
    )  # fmt: skip
    vm = backend_measurements(
        seq, config, arrays, seed=seed, vo_options=vo_options, min_inliers=min_inliers,
        gyro_check=gyro_check,
    )  # fmt: skip
    return vm._replace(frontend=arrays) if keep_frontend else vm


class FrontendArrays(NamedTuple):
    """The front-end's output over the N - 1 frame pairs of one configuration, stacked.

    Attributes:
        points, pixels, pixels_right: (N-1, C, 3|2|2) as in `vision.FrontendOutput`.
        mask, mask_right: (N-1, C) bool; a pair whose front-end failed is fully masked.
        status: (N-1,) int `vision.FrontendStatus` codes.
        camera: the rectified reference camera (numpy float64 fields).
        baseline: metres, of the reference pair.
        body_from_camera: `T_bc` of the rectified reference camera.
        seconds: wall time of the front-end.
    """

    points: np.ndarray
    pixels: np.ndarray
    pixels_right: np.ndarray
    mask: np.ndarray
    mask_right: np.ndarray
    status: np.ndarray
    camera: Any
    baseline: float
    body_from_camera: se3.Pose
    seconds: float


def frontend_arrays(
    seq: Sequence,
    config: "str | configs.CameraConfig",
    num_frames: int,
    *,
    frontend_options: "FrontendOptions | Mapping[str, Any] | None" = None,
    workers: int | None = None,
    progress: bool = True,
) -> FrontendArrays:
    """The front-end of a measuring configuration over the first `num_frames` frames, stacked
    (`frontend_outputs` on `workers` threads). Arguments as in `visual_measurements`."""
    cfg = configs.get(config)
    if cfg.frontend is None:
        raise ValueError(f"{cfg.name} is a composition: measure each of its parts")
    t0 = time.perf_counter()
    fe_options = FrontendOptions.of(frontend_options)
    fe, outs = frontend_outputs(seq, cfg.frontend, num_frames, fe_options, workers, progress)
    stack = {f: np.stack([np.asarray(getattr(o, f)) for o in outs])
             for f in ("points", "pixels", "pixels_right", "mask", "mask_right")}  # fmt: skip
    fe_status = np.asarray([int(o.status) for o in outs])
    good = (fe_status == 0)[:, None]
    stack["mask"] = stack["mask"] & good
    stack["mask_right"] = stack["mask_right"] & stack["mask"]
    camera = type(fe.camera)(*(np.asarray(v, np.float64) for v in fe.camera))
    return FrontendArrays(
        stack["points"], stack["pixels"], stack["pixels_right"], stack["mask"],
        stack["mask_right"], fe_status, camera, float(fe.baseline), fe.body_from_camera,
        time.perf_counter() - t0,
    )  # fmt: skip


def resolved_vo_options(
    seq: Sequence,
    config: "str | configs.CameraConfig",
    num_frames: int,
    vo_options: "VoOptions | Mapping[str, Any] | None",
) -> VoOptions:
    """`VoOptions.of(vo_options)`, its prior interval `dt` (when a prior needs one and none is
    given) the median frame interval of the configuration's reference camera."""
    opts = VoOptions.of(vo_options)
    if opts.dt is None and (opts.max_speed is not None or opts.max_rate is not None):
        reference = configs.get(config).reference_camera(seq)
        times = np.asarray(seq.cameras[reference].timestamps)
        opts = opts.replace(dt=float(np.median(np.diff(times[:num_frames]))))
    return opts


def pair_keys(seed: int, pairs: int):
    """The RANSAC key of each frame pair: `jax.random.key(seed)` split `pairs` ways."""
    return jax.random.split(jax.random.key(seed), pairs)


def usable(fe_status, vo_status, z, z_cov, inliers, min_inliers: int) -> np.ndarray:
    """Which pairs give a measurement: front-end and VO ok, finite, `min_inliers` BA inliers."""
    finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(z_cov), axis=(1, 2))
    return (fe_status == 0) & (vo_status == 0) & finite & (inliers >= min_inliers)


def masked(ok, z, z_cov, features):
    """The pairs' `z`, `z_cov`, `features` with the unmeasured ones zero / `1e6 I` / zero."""
    z = np.where(ok[:, None], z, 0.0)
    z_cov = np.where(ok[:, None, None], z_cov, _BIG * np.eye(6))
    features = np.where(ok[:, None] & np.isfinite(features), features, 0.0)
    return z, z_cov, features


def backend_measurements(
    seq: Sequence,
    config: "str | configs.CameraConfig",
    arrays: FrontendArrays,
    *,
    seed: int = 0,
    vo_options: "VoOptions | Mapping[str, Any] | None" = None,
    min_inliers: int = MIN_INLIERS,
    gyro_check: float | None = GYRO_CONSISTENCY,
) -> VisualMeasurements:
    """The VO back-end over the stacked front-end output (`frontend_arrays`), batched, as the
    body's measurements, the pairs not measured marked (module note). Arguments as in
    `visual_measurements`."""
    t1 = time.perf_counter()
    num_frames = arrays.status.shape[0] + 1
    reference = configs.get(config).reference_camera(seq)
    opts = resolved_vo_options(seq, config, num_frames, vo_options)
    stack = {f: getattr(arrays, f)
             for f in ("points", "pixels", "pixels_right", "mask", "mask_right")}  # fmt: skip
    fe_status = arrays.status
    z, z_cov, inliers, vo_status, features = _run_backend(
        opts,
        pair_keys(seed, num_frames - 1),
        stack,
        arrays.camera,
        np.asarray(arrays.baseline),
        arrays.body_from_camera,
        image_statistics(seq, config, num_frames),
        noise.modality_onehot(configs.get(config).modality),
    )
    ok = usable(fe_status, vo_status, z, z_cov, inliers, min_inliers)
    consistency = None
    if gyro_check is not None and seq.imu is not None:
        times = np.asarray(seq.cameras[reference].timestamps)[:num_frames]
        rg = gyro_rotations(seq.imu.timestamps, seq.imu.gyro, times)
        nis = gyro_nis(np.where(ok[:, None], z, 0.0), np.where(ok[:, None, None], z_cov, np.eye(6)),
                       rg, np.diff(times), gyro_noise_density=GYRO_NOISE_DENSITY)  # fmt: skip
        consistency = gyro_consistency(nis, ok)
        ok, vo_status = gyro_gate(ok, vo_status, consistency, gyro_check)
    z, z_cov, features = masked(ok, z, z_cov, features)
    t2 = time.perf_counter()
    return VisualMeasurements(
        z, z_cov, ok, fe_status, vo_status, inliers,
        {"frontend_s": arrays.seconds, "backend_s": t2 - t1}, consistency, features,
    )  # fmt: skip

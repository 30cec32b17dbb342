"""INS and ESKF over the frames of a run (the "ins" and "ekf" rows of `msjax.vio.pipeline`).

`integrate_ins` integrates the IMU from the ground-truth state of frame 0. `run_filter` pads
the IMU steps and frame-pair measurement rows to buckets (so runs of similar length share one
compilation) and runs, for the relative model, `msjax.vio.graph.fuse` (the filter half of
`graph.estimate`: the noise model of `VioParams`, `filters.inputs.scatter`, `eskf.run`), and for
the absolute model `eskf.run_jit` on the chained VO poses.
"""

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data.sequence import Trajectory
from msjax.filters import eskf, ins, measurements
from msjax.filters import inputs as inputs_module
from msjax.filters.gate import chi2_ppf
from msjax.geometry import quaternion, se3
from msjax.vio import graph, noise
from msjax.vio import params as vio_params
from msjax.vio.frames import Frames, initial_nominal
from msjax.vio.params import MODALITIES, VioParams
from msjax.vio.visual import VisualMeasurements, chain_with_covariance, fill_constant_velocity

MODELS = ("relative", "absolute")


SLOTS = 2
"""Measurement slots of the EKF per frame step (two: "union" = visible + thermal)."""

# The sequential scan: on a few thousand samples the prefix product saves ~2 ms per run but
# costs ~1.5 s more to compile (2.3 s against 0.8 s at 2000 samples), and `msjax run` compiles.
_INS = jax.jit(lambda x0, g, a, dt: ins.integrate(x0, g, a, dt, method="euler", scan="sequential"))

_INITIAL_STATE = jax.jit(eskf.initial_state)  # one compilation instead of ~40 eager kernels

IMU_BUCKET = 1000
"""IMU steps of the INS and EKF runs are padded to a multiple of this (steps with dt = 0, which
both skip), so sequences of similar length share one compilation."""


def _padding(n: int) -> int:
    return (-n) % IMU_BUCKET


ROW_BUCKET = 100
"""Measurement rows (frame pairs) are padded to a multiple of this (rows past the last step,
which `inputs.scatter` drops), for the same reason."""

_SCATTER = jax.jit(inputs_module.scatter)


def _filter_inputs(fr: Frames, steps, z, z_cov, mask, *, clone: bool) -> eskf.RunInputs:
    """`RunInputs` of the frames' IMU and measurement rows, both padded to their buckets.

    The padded IMU steps have dt = 0 (skipped by the filter, no measurement, no clone).
    """
    inputs_module.check_timestamps(fr.imu_times)
    dt = np.diff(fr.imu_times)
    n = dt.shape[0]
    pad = _padding(n)
    extra = (-steps.shape[0]) % ROW_BUCKET

    def ext(x, count, fill=0.0):
        x = np.asarray(x)
        return np.concatenate([x, np.full((count, *x.shape[1:]), fill, x.dtype)])

    eye = np.broadcast_to(np.eye(z.shape[-1]), (extra, *z_cov.shape[1:]))
    return _SCATTER(
        ext(dt, pad), ext(fr.gyro[:-1], pad), ext(fr.accel[:-1], pad),
        ext(steps, extra, n + pad), ext(z, extra), np.concatenate([z_cov, eye]),
        ext(mask, extra, False), np.bool_(clone),
    )  # fmt: skip


def integrate_ins(fr: Frames) -> Trajectory:
    """INS alone from the ground-truth state of frame 0 with zero biases, at the frame times."""
    dt = np.diff(fr.imu_times)
    pad = _padding(dt.shape[0])
    # Padded steps have dt = 0, which `ins` skips: one compilation per IMU_BUCKET of length.
    states = _INS(
        initial_nominal(fr), np.pad(fr.gyro[:-1], ((0, pad), (0, 0))),
        np.pad(fr.accel[:-1], ((0, pad), (0, 0))), np.pad(dt, (0, pad)),
    )  # fmt: skip
    local = fr.imu_index - fr.imu_index[0]
    return Trajectory(
        fr.times, np.asarray(states.position)[local], np.asarray(states.quaternion)[local]
    )


class FilterResult(NamedTuple):
    """EKF trajectory at the frames and what happened to the measurements.

    Attributes:
        trajectory: N poses at the frame times.
        counts: measurement counts (given, used, gated, unusable, skipped, within_95 — NIS
            inside the 95% chi-square bound — per slot; IMU steps skipped).
        outputs: the relative model's `graph.Estimate` or the absolute model's
            `eskf.RunOutputs` (two slots; padded with skipped rows and steps at the end).
        pose_covariance: (N, 6, 6) numpy covariance of the pose error `[δp, δθ]` at the
            frame times (frame 0: the initial one).
    """

    trajectory: Trajectory
    counts: dict[str, Any]
    outputs: "graph.Estimate | eskf.RunOutputs"
    pose_covariance: np.ndarray


def run_filter(
    fr: Frames,
    slots: list[VisualMeasurements],
    *,
    model: str = "relative",
    params: VioParams | None = None,
    modalities: Sequence[str] | None = None,
) -> FilterResult:
    """The ESKF on the IMU with one measurement slot per VO source (module docstring).

    Args:
        fr: `prepare`d frames.
        slots: one `VisualMeasurements` per slot (two for "union").
        model: "relative" (cloning, default) or "absolute" (chained VO pose).
        params: IMU noise, initial standard deviations, gate and VO noise model
            (`msjax.vio.params`; None: the defaults of the frames' data source,
            `params.for_source`).
        modalities: the slots' modalities (`params.MODALITIES`): the learned noise model
            `params.vo_noise` and each modality's `vo_variance_scale` are applied to the slots'
            covariances, as `msjax.vio.graph.noise_covariance` (`run_sequence` passes the
            back-end's measurements so). None: the covariances are taken as given (already
            scaled, e.g. by `scale_measurements`).

    The relative model is `msjax.vio.graph.fuse`, the filter half of `graph.estimate`, on the
    slots' measurements (IMU steps and rows padded to their buckets, always `SLOTS` slots, so
    every configuration and similar lengths share one compilation).
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    params = vio_params.for_source(fr.source) if params is None else params
    if not 1 <= len(slots) <= SLOTS:
        raise ValueError(f"need 1 to {SLOTS} measurement slots, got {len(slots)}")
    if modalities is not None and len(modalities) != len(slots):
        raise ValueError(f"{len(modalities)} modalities for {len(slots)} slots")
    local = fr.imu_index - fr.imu_index[0]
    steps = local[1:] - 1  # step after which frame j + 1 is reached
    rows = steps.shape[0]
    for j, vm in enumerate(slots):
        if vm.z.shape[0] != rows:
            raise ValueError(f"slot {j}: {vm.z.shape[0]} pairs for {len(fr.times)} frames")
    if model == "relative":
        est = _relative(fr, slots, steps, params, modalities)
        has, acc, nis = (np.asarray(x)[:rows] for x in (est.measured, est.accepted, est.nis))
        status = np.asarray(est.status)[: local[-1]]
        pos, quat = np.asarray(est.positions)[: rows + 1], np.asarray(est.quaternions)[: rows + 1]
        pose_cov = np.asarray(est.pose_covariance)[: rows + 1]
        outputs: Any = est
    else:
        if modalities is not None:
            slots = [scale_measurements(vm, params, m) for vm, m in zip(slots, modalities,
                                                                          strict=True)]
        out, has = _absolute(fr, slots, steps, params)
        acc, nis, status = (np.asarray(out.accepted)[steps], np.asarray(out.nis)[steps],
                            np.asarray(out.status)[: local[-1]])  # fmt: skip
        x0 = initial_nominal(fr)
        pos = np.concatenate([np.asarray(x0.position)[None],
                              np.asarray(out.states.position)[steps]])  # fmt: skip
        quat = np.concatenate([np.asarray(x0.quaternion)[None],
                               np.asarray(out.states.quaternion)[steps]])  # fmt: skip
        sigma = np.asarray(params.initial_sigma(), np.float64)
        first = np.diag(np.repeat(sigma[[0, 2]], 3) ** 2)  # position and attitude
        pose_cov = np.concatenate([first[None], np.asarray(out.pose_covariance)[steps]])
        outputs = out
    gate = float(chi2_ppf(params.gate_probability, 6.0))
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
        # Consistency: the measurements whose NIS is inside the 95% chi-square bound (6 dof);
        # for a consistent covariance about 95% of `given` (computed here, not at import: a
        # JAX call at import starts the backend before `jax.distributed.initialize`).
        "within_95": (has & (nis <= float(chi2_ppf(0.95, 6.0)))).sum(axis=0).tolist(),
        "imu_steps_skipped": eskf.FilterStatus.counts(status)["imu_skipped"],
    }
    return FilterResult(Trajectory(fr.times, pos, quat), counts, outputs, pose_cov)


def _ext(x, count, fill=0.0):
    x = np.asarray(x)
    return np.concatenate([x, np.full((count, *x.shape[1:]), fill, x.dtype)])


_FUSE = jax.jit(graph.fuse)


def _relative(fr: Frames, slots, steps, params: VioParams, modalities) -> "graph.Estimate":
    """`graph.fuse` on the slots, padded (`run_filter`)."""
    rows = steps.shape[0]
    z = np.zeros((rows, SLOTS, 6))
    z_cov = np.broadcast_to(np.eye(6), (rows, SLOTS, 6, 6)).copy()
    features = np.zeros((rows, SLOTS, noise.NUM_FEATURES))
    mask = np.zeros((rows, SLOTS), bool)
    for j, vm in enumerate(slots):
        z[:, j], mask[:, j] = vm.z, vm.ok
        z_cov[:, j] = np.where(vm.ok[:, None, None], vm.z_cov, np.eye(6))
        if vm.features is not None:
            features[:, j] = np.where(vm.ok[:, None], vm.features, 0.0)
        elif modalities is not None and params.vo_noise is not None:
            raise ValueError(
                "the learned VO noise model (params.vo_noise) needs the pair features of the "
                "VO back-end; these measurements have none"
            )
    if modalities is None:  # the covariances as given
        params = params.replace(vo_variance_scale=np.ones(len(MODALITIES)))
        params = dataclasses.replace(params, vo_noise=None)
        names = ("visible",) * SLOTS
    else:
        names = (*modalities, *(("visible",) * (SLOTS - len(modalities))))
    inputs_module.check_timestamps(fr.imu_times)
    dt = np.diff(fr.imu_times)
    n = dt.shape[0]
    pad = _padding(n)
    extra = (-rows) % ROW_BUCKET
    meas = graph.Measurements(*(jnp.asarray(x) for x in (
        _ext(z, extra), np.concatenate([z_cov, np.broadcast_to(np.eye(6), (extra, SLOTS, 6, 6))]),
        _ext(features, extra), _ext(mask, extra, False),
    )))  # fmt: skip
    return _FUSE(
        params, _ext(dt, pad), _ext(fr.gyro[:-1], pad), _ext(fr.accel[:-1], pad),
        _ext(steps, extra, n + pad), initial_nominal(fr), meas, graph.modality_indices(names),
    )  # fmt: skip


def _absolute(fr: Frames, slots, steps, params: VioParams):
    """The thesis's absolute-pose option: the chained VO pose as `AbsolutePose`."""
    rows = steps.shape[0]
    z = np.zeros((rows, SLOTS, 6))
    z_cov = np.broadcast_to(np.eye(6), (rows, SLOTS, 6, 6)).copy()
    mask = np.zeros((rows, SLOTS), bool)
    x0 = initial_nominal(fr)
    start = se3.Pose(quaternion.to_matrix(x0.quaternion), x0.position)
    for j, vm in enumerate(slots):
        filled = fill_constant_velocity(vm.z, vm.ok)
        grown = np.array(vm.z_cov)
        last = np.eye(6) * 1e-6
        for k in range(grown.shape[0]):
            if vm.ok[k]:
                last = grown[k]
            else:
                grown[k] = last
        za, ca = chain_with_covariance(start, jnp.asarray(filled), jnp.asarray(grown))
        z[:, j], z_cov[:, j], mask[:, j] = np.asarray(za), np.asarray(ca), vm.ok
    inputs = _filter_inputs(fr, steps, z, z_cov, mask, clone=False)
    sig = np.asarray(params.initial_sigma(), np.float64)
    initial = _INITIAL_STATE(initial_nominal(fr), np.repeat(sig, 3))
    gate = np.asarray(chi2_ppf(params.gate_probability, 6.0))
    out = eskf.run_jit(params.imu_noise, inputs, initial, model=measurements.AbsolutePose(),
                       gate=gate)  # fmt: skip
    return out, np.asarray(inputs.has_measurement)[steps]


_NOISE_MODEL = jax.jit(lambda model, f, r: jax.vmap(model)(f, r))


def scale_measurements(vm: VisualMeasurements, params: VioParams, modality: str):
    """`vm` with its covariances as the filter takes them: corrected by the learned noise
    model `params.vo_noise` (when set; on the measured pairs, from `vm.features`) and times the
    modality's `params.vo_variance_scale` factor, as `msjax.vio.graph.noise_covariance`.

    Raises:
        ValueError: `params.vo_noise` is set and `vm` has no features (simulated VO).
    """
    z_cov = np.asarray(vm.z_cov)
    if params.vo_noise is not None:
        if vm.features is None:
            raise ValueError(
                "the learned VO noise model (params.vo_noise) needs the pair features of the "
                "VO back-end; these measurements have none"
            )
        safe = np.where(vm.ok[:, None, None], z_cov, np.eye(6))
        corrected = np.asarray(_NOISE_MODEL(params.vo_noise, vm.features, safe))
        z_cov = np.where(vm.ok[:, None, None], corrected, z_cov)
    factor = float(np.asarray(params.vo_scale(modality)))
    if factor == 1.0 and params.vo_noise is None:
        return vm
    return vm._replace(z_cov=z_cov * factor)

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
- no ground truth, no IMU: the VO starts at the identity (the world is the body at frame 0);
  its entry has the status `UNSCORED` with every metric None. `UNSCORED` is an estimate, not a
  failure (`msjax.studies.report.any_measured` counts it).
- no ground truth, with an IMU: the filter initialises itself per configuration
  (`msjax.vio.selfinit`: at rest from the IMU, moving from the first VO motions and gravity),
  in a world whose origin is the body at frame 0, z up, yaw the VO's. The INS, VO and EKF all
  start there (the VO chained from the identity, turned to gravity), so the three are
  comparable; all are `UNSCORED`, and the result's `init[config]` says how the start was found.
  Without `params` the IMU preset of the source (if any) runs with `selfinit.INITIAL_SIGMA`.
  A start that cannot be found (a moving start with no motion to align with) leaves the INS and
  EKF `ABSENT_NO_START`, the reason in `init`.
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
from typing import Any

import jax.numpy as jnp
import numpy as np

from msjax.data.sequence import Sequence, Trajectory
from msjax.errors import InputError
from msjax.filters.gate import chi2_ppf
from msjax.geometry import quaternion, se3
from msjax.vio import configs as camera_configs
from msjax.vio import params as vio_params
from msjax.vio import selfinit
from msjax.vio.configs import CameraConfig
from msjax.vio.frames import (
    TIME_TOLERANCE,
    Frames,
    frame_times,
    interpolate_groundtruth,
    prepare,
    start_pose,
)
from msjax.vio.fusion import (
    IMU_BUCKET,
    MODELS,
    SLOTS,
    FilterResult,
    integrate_ins,
    run_filter,
    scale_measurements,
)
from msjax.vio.params import VioParams
from msjax.vio.scoring import (
    ABSENT_NO_IMU,
    ABSENT_NO_START,
    UNSCORED,
    absent_entry,
    evaluate,
    failed_entry,
    score,
)
from msjax.vio.stereo_vo import VoOptions, VOStatus
from msjax.vio.visual import (
    MIN_INLIERS,
    VisualMeasurements,
    compose_trajectory,
    fill_constant_velocity,
    fuse_vo,
    visual_measurements,
)
from msjax.vision.frontend import FrontendOptions, FrontendStatus

# The frames, the INS/EKF and the scoring live in `frames`, `fusion` and `scoring`; their public
# names are part of this module's API.
__all__ = [
    "ABSENT_NO_IMU", "ABSENT_NO_START", "CONFIGS", "FRONTEND_OPTIONS", "IMU_BUCKET", "METHODS",
    "MODELS", "SLOTS", "TIME_TOLERANCE", "UNSCORED", "VO_OPTIONS", "FilterResult", "Frames",
    "LEARNED_CONFIG",
    "available_configs", "evaluate", "frame_times", "integrate_ins", "prepare", "run_filter",
    "run_sequence", "scale_measurements",
]  # fmt: skip

CONFIGS = tuple(camera_configs.CONFIGS)
"""Names of the camera configurations (`msjax.vio.configs`, DESIGN.md §7); "union" fuses the
visible and thermal VO in the EKF."""
METHODS = ("ins", "vo", "ekf")
LEARNED_CONFIG = "multispectral"
"""The configuration whose results hold the learned methods' rows: its cameras, the left
visible and left thermal ones, are those `msjax.vio.learned.CAMERAS` reads."""


FRONTEND_OPTIONS: dict[str, FrontendOptions] = {
    # Real driving at 1226x370 (README, "Real images"): five times the corners of a 640x480
    # image, bucketed over a wide grid; row correlation for stereo; a fourth pyramid level and
    # a 2 px forward-backward check for the large image motion of near points at the borders
    # (at 1 px the check dropped 40 % of the tracks, mostly the near ones that fix the scale);
    # points to 80 m (far points fix the rotation).
    "kitti": FrontendOptions(capacity=1500, grid=(16, 5), stereo_matcher="ncc", levels=4,
                             fb_threshold=2.0, max_depth=80.0),
}  # fmt: skip
"""`vision.Frontend` options by `sequence.metadata["source"]` when `run_sequence` gets none
(other sources: the Frontend's defaults, tuned on the synthetic world)."""

VO_OPTIONS: dict[str, VoOptions] = {
    # RANSAC at 1.5 px (the OpenCV references' threshold); BA with each point's depth
    # uncertainty from a 0.5 px disparity noise (`stereo_vo.estimate_motion`).
    "kitti": VoOptions(threshold_px=1.5, disparity_sigma=0.5),
}
"""`stereo_vo.estimate_motion` options by data source when `run_sequence` gets none."""


# --------------------------------------------------------------------------- frames, IMU, GT


def available_configs(seq: Sequence) -> tuple[str, ...]:
    """The names of the configurations a sequence's cameras support (e.g. only "visible" for
    EuRoC; `configs.available`)."""
    return tuple(c.name for c in camera_configs.available(seq))


# --------------------------------------------------------------------------- EKF


# --------------------------------------------------------------------------- evaluation


def _frames_per_second(pairs: int, slots: list[VisualMeasurements]) -> float | None:
    """Frame pairs per second of front-end + back-end time (None when nothing was timed)."""
    seconds = sum(s.timing.get("frontend_s", 0.0) + s.timing.get("backend_s", 0.0) for s in slots)
    return pairs / seconds if seconds > 0 else None


def _vo_counts(slots: list[VisualMeasurements]) -> dict[str, Any]:
    out = []
    for vm in slots:
        out.append(
            {
                "pairs": int(vm.ok.shape[0]),
                "measured": int(vm.ok.sum()),
                "frontend_status": FrontendStatus.counts(vm.frontend_status),
                "vo_status": VOStatus.counts(vm.vo_status),
                "few_inliers": int(
                    np.sum((vm.vo_status == 0) & (vm.frontend_status == 0) & ~vm.ok)
                ),
                "median_inliers": float(np.median(vm.num_inliers)) if vm.ok.size else 0.0,
            }
        )
    return {"slots": out}  # fmt: skip


def _self_initialized(fr: Frames, vo_poses: se3.Pose, motions) -> tuple[Frames | None, Any, dict]:
    """The frames with the self-initialised start, the VO turned into its world, and what the
    initialisation did (JSON-able); `(None, vo_poses, {"error": ...})` when it fails."""
    try:
        found = selfinit.self_initialize(fr, vo_poses)
    except InputError as e:
        return None, vo_poses, {"error": " ".join(str(e).split())}
    turned = compose_trajectory(se3.Pose(jnp.asarray(found.world_from_vo), jnp.zeros(3)), motions)
    return fr._replace(start=found.nominal), turned, found.as_dict()


def _learned_rows(name, method, seq, run_frames, start, groundtruth, model, params, results,
                  trajectories) -> dict[str, float]:  # fmt: skip
    """Add a learned method's `name` (chained) and `name+ekf` entries (`run_sequence`); returns
    the seconds of its network and its EKF (`{name}_network_s`, `{name}_ekf_s`)."""
    from msjax.vio import learned as learned_methods  # the networks load only when asked for

    fused = f"{name}+ekf"
    if run_frames is None:  # no IMU (or no start): the networks take the IMU window
        reason = ABSENT_NO_IMU if seq.imu is None else ABSENT_NO_START
        results[name], results[fused] = absent_entry(reason), absent_entry(reason)
        return {}
    try:
        t0 = time.perf_counter()
        vm = learned_methods.measurements(method, seq, run_frames)
        t1 = time.perf_counter()
        poses = compose_trajectory(start, fill_constant_velocity(vm.z, vm.ok))
        traj = Trajectory(run_frames.times, np.asarray(poses.translation),
                          np.asarray(quaternion.from_matrix(poses.rotation)))  # fmt: skip
        trajectories[name] = traj
        results[name] = {**score(groundtruth, traj), "counts": _vo_counts([vm])}
        filt = run_filter(run_frames, [vm], model=model, params=params)
        trajectories[fused] = filt.trajectory
        results[fused] = {**score(groundtruth, filt.trajectory), "counts": filt.counts}
        return {f"{name}_network_s": t1 - t0, f"{name}_ekf_s": time.perf_counter() - t1}
    except Exception as e:  # a learned method failing must not take the others with it (§15)
        failed = failed_entry(f"{type(e).__name__}: {e}")
        results[name], results[fused] = failed, dict(failed)
        return {}


def run_sequence(
    seq: Sequence,
    configs: Iterable[str | CameraConfig] = CONFIGS,
    *,
    frames: int | None = None,
    seed: int = 0,
    progress: bool = True,
    model: str = "relative",
    params: VioParams | None = None,
    frontend_options: FrontendOptions | Mapping[str, Any] | None = None,
    vo_options: VoOptions | Mapping[str, Any] | None = None,
    min_inliers: int = MIN_INLIERS,
    measure: Callable[[str], VisualMeasurements] | None = None,
    workers: int | None = None,
    details: bool = False,
    learned: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """INS, VO and EKF for each configuration, scored against the ground truth.

    Args:
        seq: a sequence with cameras, and optionally IMU and ground truth (module note: what
            is absent gives `ABSENT_NO_IMU` / `ABSENT_NO_START` / `UNSCORED` entries).
        configs: configurations (`msjax.vio.configs.CameraConfig`) or their names (`CONFIGS`);
            the results are keyed by name.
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
        details: also return what a viewer draws (`msjax.studies.viewer`): the result's
            "details" holds `{"frontend": {modality: vo_runner.FrontendArrays},
            "pose_covariance": {config: (N, 6, 6) EKF pose covariance at the frames},
            "frontend_options": the front-end options used}` (no front-end arrays with
            `measure`).
        learned: learned methods `{name: msjax.vio.learned.LearnedOdometry}` (e.g.
            `{"deepvio": ...}`); each adds the rows `name` (its motions chained from the start,
            as the VO) and `name+ekf` (its motions and covariances as the EKF's measurements,
            no stereo VO) to the configuration `LEARNED_CONFIG` ("multispectral", whose
            cameras it reads), which must be among `configs`. Without an IMU both are
            `ABSENT_NO_IMU` (the networks take the IMU window). Without ground truth the
            chain starts at the identity, not turned to gravity as the classical VO is.

    Returns:
        `{"sequence", "seed", "frames", "results": {config: {"ins"|"vo"|"ekf": {"ate",
        "rpe", "drift_percent", "status", ...}}}, "trajectories": {config: {method:
        Trajectory}} (only the methods that ran), "groundtruth": Trajectory or None, "timing":
        {config: {"frontend_s", "backend_s", "measure_wall_s", "vo_chain_s", "ekf_s",
        "frames_per_second"}}, "input_errors": {config: message}, "init": {config:
        `selfinit.SelfInit.as_dict()` or {"error"}} (without ground truth, with an IMU)}`; the
        first four keys and "init" are JSON-able. `frames_per_second` is the VO's frame pairs
        per second of front-end + back-end time (both modalities' for "union"; None with
        `measure`); it includes the back-end's compilation on its first call in a process
        (the msjax compile cache makes a
        second `msjax run` compile little). A configuration that raises is
        recorded as `"status": "failed: <message>"` for VO and EKF (INS does not depend on it)
        and the others go on; when what it raised is an `InputError` (bad input, e.g. an image
        that cannot be decoded) its one-line message is also in `input_errors`.
    """
    chosen = tuple(camera_configs.get(c) for c in configs)
    if learned and LEARNED_CONFIG not in [c.name for c in chosen]:
        raise ValueError(f"the learned methods ({', '.join(learned)}) join the "
                         f"{LEARNED_CONFIG!r} configuration; include it in configs")  # fmt: skip
    first = camera_configs.VISIBLE if "visible" in seq.stereo_pairs else chosen[0]
    reference = first.reference_camera(seq)
    source = str(seq.metadata.get("source", ""))
    fe_options = FRONTEND_OPTIONS.get(source) if frontend_options is None else frontend_options
    be_options = VO_OPTIONS.get(source) if vo_options is None else vo_options
    fr: Frames | None = None
    ins_traj: Trajectory | None = None
    groundtruth: Trajectory | None
    ins_entry = absent_entry(ABSENT_NO_IMU)
    if seq.imu is not None:
        fr = prepare(seq, reference, frames)
        times, groundtruth = fr.times, fr.groundtruth
        if groundtruth is not None:
            ins_traj = integrate_ins(fr)
            ins_entry = evaluate(groundtruth, ins_traj)
    else:  # VO only: the frames are the reference camera's times
        times = frame_times(seq, reference, frames)
        groundtruth = (
            None if seq.groundtruth is None else interpolate_groundtruth(seq, times)[0]
        )  # fmt: skip
    # Without ground truth the chains start at the identity (turned to gravity by the
    # self-initialisation where there is an IMU).
    start = se3.identity() if groundtruth is None else start_pose(groundtruth)
    n = len(times)
    if params is not None and not isinstance(params, VioParams):
        raise TypeError(f"params must be a msjax.vio.params.VioParams, got {type(params).__name__}")
    if params is None and seq.imu is not None:
        # The defaults, needed where the filter runs (an IMU); a source without a preset stops
        # here with what to pass, before any work (not per configuration, deep inside).
        params = vio_params.for_sequence(seq)
        if groundtruth is None:
            params = params.replace(initial_sigma=selfinit.INITIAL_SIGMA)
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
                    min_inliers=min_inliers, workers=workers, keep_frontend=details,
                )  # fmt: skip
        return cache[name]

    results: dict[str, Any] = {}
    trajectories: dict[str, dict[str, Trajectory]] = {}
    timing: dict[str, dict[str, float | None]] = {}
    input_errors: dict[str, str] = {}
    inits: dict[str, dict] = {}
    covariances: dict[str, np.ndarray] = {}
    for cfg in chosen:
        config = cfg.name
        trajectories[config] = {} if ins_traj is None else {"ins": ins_traj}
        try:
            t0 = time.perf_counter()
            if not cfg.available(seq):
                raise ValueError(f"sequence {seq.name!r} has no cameras for {config!r}")
            names = [part.modality for part in cfg.slots]
            slots = [base(m) if params is None else scale_measurements(base(m), params, m)
                     for m in names]  # fmt: skip
            t1 = time.perf_counter()
            z_vo, ok_vo = fuse_vo(slots, gate)
            motions = fill_constant_velocity(z_vo, ok_vo)
            vo_poses = compose_trajectory(start, motions)
            run_frames, config_ins, init = fr, ins_entry, None
            if fr is not None and groundtruth is None:
                run_frames, vo_poses, init = _self_initialized(fr, vo_poses, motions)
                if run_frames is not None:
                    ins = integrate_ins(run_frames)
                    trajectories[config]["ins"] = ins
                    config_ins = score(None, ins)
                else:
                    config_ins = absent_entry(ABSENT_NO_START)
            vo_traj = Trajectory(
                times,
                np.asarray(vo_poses.translation),
                np.asarray(quaternion.from_matrix(vo_poses.rotation)),
            )
            t2 = time.perf_counter()
            trajectories[config]["vo"] = vo_traj
            if run_frames is not None:
                # The EKF takes the back-end's measurements and applies the noise model itself
                # (`graph.fuse`, the filter half of `graph.estimate`).
                filt = run_filter(run_frames, [base(m) for m in names], model=model,
                                  params=params, modalities=names)  # fmt: skip
                trajectories[config]["ekf"] = filt.trajectory
                covariances[config] = filt.pose_covariance
                ekf_entry = {**score(groundtruth, filt.trajectory), "counts": filt.counts}
            else:
                ekf_entry = absent_entry(ABSENT_NO_IMU if fr is None else ABSENT_NO_START)
            t3 = time.perf_counter()
            results[config] = {
                "ins": config_ins,
                "vo": {**score(groundtruth, vo_traj), "counts": _vo_counts(slots)},
                "ekf": ekf_entry,
            }
            extra: dict[str, float] = {}
            if learned and config == LEARNED_CONFIG:
                for name, method in learned.items():
                    extra.update(_learned_rows(name, method, seq, run_frames, start,
                                               groundtruth, model, params, results[config],
                                               trajectories[config]))  # fmt: skip
            if init is not None:
                inits[config] = init
            timing[config] = {
                "frontend_s": sum(s.timing.get("frontend_s", 0.0) for s in slots),
                "backend_s": sum(s.timing.get("backend_s", 0.0) for s in slots),
                "measure_wall_s": t1 - t0, "vo_chain_s": t2 - t1, "ekf_s": t3 - t2,
                "frames_per_second": _frames_per_second(n - 1, slots), **extra,
            }  # fmt: skip
        except Exception as e:  # one configuration failing must not stop the others (§15)
            message = f"{type(e).__name__}: {e}"
            if isinstance(e, InputError):  # bad input (an undecodable image): the CLI's exit 2
                input_errors[config] = " ".join(str(e).split())
            failed = failed_entry(message)
            results[config] = {"ins": ins_entry, "vo": failed, "ekf": dict(failed)}
            if learned and config == LEARNED_CONFIG:
                for name in learned:  # never measured: said, not silently missing
                    results[config][name] = dict(failed)
                    results[config][f"{name}+ekf"] = dict(failed)
    out: dict[str, Any] = {
        "sequence": seq.name,
        "seed": int(seed),
        "frames": int(n),
        "results": results,
        "trajectories": trajectories,
        "groundtruth": groundtruth,
        "params": params,
        "timing": timing,
        "input_errors": input_errors,
        "init": inits,
    }
    if details:
        kept = {m: vm.frontend for m, vm in cache.items() if vm.frontend is not None}
        out["details"] = {"frontend": kept, "pose_covariance": covariances,
                          "frontend_options": fe_options}  # fmt: skip
    return out

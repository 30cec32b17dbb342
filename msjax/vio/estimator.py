"""The online estimator: IMU samples and frames in as they arrive, the pose after each frame out.

    est = Estimator(seq.rig, "visible", params=p, start=x0, start_time=t0)
    for each IMU sample:  est.add_imu(t, gyro, accel)
    for each frame:       out = est.add_frame(t, frame)   # a data.Frame of the rig's images

`add_frame` runs the batch path's pieces on the newest frame pair only: the front-end
(`vision.Frontend.process`, which keeps its work on the previous frame), the VO back-end
(`vo_runner`'s jitted `estimate_motion` on a chunk of one pair, its RANSAC key the batch's key
of that pair), the body measurement and the noise model's features, then the filter over the
IMU samples since the previous frame (`eskf.run` on that interval, padded with `dt = 0` steps,
which the filter skips exactly) with the pair's `RelativePose` update at the frame and a clone.
So on a sequence it reproduces `fusion.run_filter`'s relative-model EKF, which runs the same
functions over the whole sequence at once (tested to 1e-9), with one exception: the batch
path's gyro check (`vio.gyro_check`) judges a configuration on all its pairs and can reject it
whole, which no online estimator can know in advance; online it is not applied.

Frames must lie on IMU samples (`frames.TIME_TOLERANCE`), as in the batch path
(`data.sequence.imu_at_frames` puts them there for a recording); the IMU must have reached a
frame's time before the frame is added. The start is a `NominalState` at the first frame (e.g.
the ground truth's), or None: then the estimator initialises itself as the batch path does
without ground truth (`vio.selfinit.self_initialize` on the VO of the first frames: at rest as
soon as `REST_FRAMES` pairs are still, moving once a frame past `selfinit.WINDOW` seconds
arrives). Until then `add_frame` returns None; the frame that completes the start returns its
estimate, and `history` holds every estimate so far, the earlier frames' included (the filter
runs over the buffered intervals from the start found). Measuring configurations only
(visible, thermal, multispectral, fourway); "union" is the batch path's.

Each `FrameEstimate` carries the time spent in the front-end, back-end and filter, which
`benchmarks/online.py` reports as p50 / p99 latencies.
"""

import time
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data.calibration import Frame, RigCalibration
from msjax.errors import InputError
from msjax.filters import eskf
from msjax.filters import inputs as inputs_module
from msjax.filters.error_state import FilterState, initial_state
from msjax.filters.gate import chi2_ppf
from msjax.filters.measurements import RelativePose
from msjax.filters.state import NominalState
from msjax.geometry import se3
from msjax.vio import configs, graph, noise, selfinit
from msjax.vio.body_motion import body_measurements, compose_trajectory, fill_constant_velocity
from msjax.vio.frames import TIME_TOLERANCE, Frames
from msjax.vio.fusion import SLOTS
from msjax.vio.params import VioParams
from msjax.vio.stereo_vo import VoOptions
from msjax.vio.vo_runner import MIN_INLIERS, PAIR_FEATURES, backend_batch, masked, usable
from msjax.vision.frontend import FrontendOptions

INTERVAL_BUCKET = 16
"""IMU steps between two frames are padded to a multiple of this (one compilation per bucket)."""


class FrameEstimate(NamedTuple):
    """The estimate after one frame.

    Attributes:
        time: the frame's time (s).
        position: (3,) `p_wb`; quaternion: (4,) `q_wb`.
        covariance: (6, 6) of `[δp, δθ]`.
        measured: whether the frame pair gave a VO measurement; accepted: whether the filter
            used it (not gated).
        nis: its normalised innovation squared (0 when not used).
        timing: seconds in `frontend`, `backend` and `filter` for this frame.
    """

    time: float
    position: np.ndarray
    quaternion: np.ndarray
    covariance: np.ndarray
    measured: bool
    accepted: bool
    nis: float
    timing: dict[str, float]


def _interval(params: VioParams, fs: FilterState, dt, gyro, accel, last, meas, modalities):
    """The filter over one frame interval (`graph.fuse`'s work on one row): the noise model,
    the update at IMU step `last` and a clone after it."""
    z_cov = graph.noise_covariance(params, meas, modalities)
    inputs = inputs_module.scatter(dt, gyro, accel, last[None], meas.z, z_cov, meas.measured, True)
    gate = chi2_ppf(params.gate_probability, 6.0)
    out = eskf.run(params.imu_noise, inputs, fs, model=RelativePose(), gate=gate)
    return (out.final, out.states.position[last], out.states.quaternion[last],
            out.pose_covariance[last], out.nis[last], out.accepted[last])  # fmt: skip


_INTERVAL = jax.jit(_interval)


class Estimator:
    """The online stereo VIO of one measuring configuration (module note).

    Args:
        rig: the cameras' calibration (`data.RigCalibration`).
        config: "visible", "thermal", "multispectral" or "fourway".
        params: the filter's parameters (`vio.params.VioParams`; a self-initialised start
            calls for `selfinit.INITIAL_SIGMA`, which the batch path takes by default).
        start: the state at the first frame, or None to initialise itself (module note).
        start_time: the first frame's time (s).
        seed: RANSAC seed (the batch path's `seed`: pair k gets key k of it).
        frontend_options, vo_options, min_inliers: as `vio.visual.visual_measurements`
            (a prior's `dt` must be given in `vo_options`: there is no sequence to take it
            from).
        frontend_threads: `vision.Frontend(threads=)`: 2 (default) extracts a frame's right
            corners beside its left ones, for latency; the same estimates.
    """

    def __init__(
        self,
        rig: RigCalibration,
        config: str = "visible",
        *,
        params: VioParams,
        start: NominalState | None,
        start_time: float,
        seed: int = 0,
        frontend_options: "FrontendOptions | Mapping[str, Any] | None" = None,
        vo_options: "VoOptions | Mapping[str, Any] | None" = None,
        min_inliers: int = MIN_INLIERS,
        frontend_threads: int = 2,
    ):
        from msjax import vision

        cfg = configs.get(config)
        if cfg.frontend is None:
            raise InputError(f"the online estimator runs measuring configurations, not "
                             f"{cfg.name!r}")  # fmt: skip
        self.config = cfg
        self.frontend = vision.Frontend(rig, cfg.frontend, FrontendOptions.of(frontend_options),
                                        threads=frontend_threads)  # fmt: skip
        self.vo_options = VoOptions.of(vo_options)
        if self.vo_options.dt is None and (self.vo_options.max_speed is not None
                                           or self.vo_options.max_rate is not None):
            raise InputError("vo_options: a motion prior needs its frame interval dt online")
        self.reference = rig.stereo_pairs[cfg.reference_pair][0]
        self.params, self.seed, self.min_inliers = params, int(seed), int(min_inliers)
        self.state: FilterState | None = None
        if start is not None:
            self.state = initial_state(start, jnp.repeat(params.initial_sigma(), 3))
        self.init: selfinit.SelfInit | None = None
        self.history: list[FrameEstimate] = []
        self._pending: list[tuple] = []  # intervals measured before the start was found
        self._all_imu: list[tuple[float, np.ndarray, np.ndarray]] = []  # until the start
        self._frame_times = [float(start_time)]
        self._frame_imu = [0]  # each frame's index in `_all_imu`
        self._modalities = graph.modality_indices((cfg.modality,) + ("visible",) * (SLOTS - 1))
        self._onehot = noise.modality_onehot(cfg.modality)
        self._camera = type(self.frontend.camera)(
            *(np.asarray(v, np.float64) for v in self.frontend.camera))  # fmt: skip
        self._frame: Frame | None = None
        self._time = float(start_time)
        self._pairs = 0
        self._keys = jax.random.split(jax.random.key(self.seed), 1024)  # RANSAC keys by pair
        self._imu: list[tuple[float, np.ndarray, np.ndarray]] = []

    def add_imu(self, t: float, gyro, accel) -> None:
        """One IMU sample (s, rad/s (3,), m/s² (3,)); times must increase."""
        if self._imu and t <= self._imu[-1][0]:
            raise InputError(f"IMU samples must arrive in time order: {t} after "
                             f"{self._imu[-1][0]}")  # fmt: skip
        sample = (float(t), np.asarray(gyro, np.float64), np.asarray(accel, np.float64))
        self._imu.append(sample)
        if self.state is None:
            self._all_imu.append(sample)

    def _measure(self, first: Frame, second: Frame) -> tuple[dict, dict[str, float]]:
        t0 = time.perf_counter()
        out = self.frontend.process(first, second)
        t1 = time.perf_counter()
        status = np.asarray([int(out.status)])
        good = bool(status[0] == 0)
        mask = np.asarray(out.mask)[None] & good
        if self._pairs >= self._keys.shape[0]:  # split(key, n)[k] does not depend on n
            self._keys = jax.random.split(jax.random.key(self.seed), 2 * self._keys.shape[0])
        key = self._keys[self._pairs : self._pairs + 1]
        est = backend_batch(self.vo_options)(
            key, np.asarray(out.points)[None], np.asarray(out.pixels)[None], mask,
            np.asarray(out.pixels_right)[None], np.asarray(out.mask_right)[None] & mask,
            self._camera, np.asarray(float(self.frontend.baseline)),
        )  # fmt: skip
        z, z_cov = body_measurements(est.motion, est.covariance, self.frontend.body_from_camera)
        stats = np.asarray(noise.image_statistics(second.images[self.reference]), np.float64)
        feats = PAIR_FEATURES(z, z_cov, est.inliers, mask, np.asarray(out.points)[None], est.cost,
                          est.num_inliers, stats.reshape(1, 2), self._onehot)  # fmt: skip
        z, z_cov, feats = (np.asarray(x) for x in (z, z_cov, feats))
        inliers, vo_status = np.asarray(est.num_inliers), np.asarray(est.status).astype(int)
        ok = usable(status, vo_status, z, z_cov, inliers, self.min_inliers)
        z, z_cov, feats = masked(ok, z, z_cov, feats)
        t2 = time.perf_counter()
        return ({"z": z[0], "z_cov": z_cov[0], "features": feats[0], "ok": bool(ok[0])},
                {"frontend": t1 - t0, "backend": t2 - t1})  # fmt: skip

    def _interval_imu(self, t: float):
        """The IMU steps from the previous frame to the frame at `t` (module note)."""
        times = np.array([s[0] for s in self._imu])
        i0 = int(np.argmin(np.abs(times - self._time))) if times.size else 0
        i1 = int(np.argmin(np.abs(times - t))) if times.size else 0
        for at, i in ((self._time, i0), (t, i1)):
            if not times.size or abs(times[i] - at) > TIME_TOLERANCE:
                raise InputError(f"frame at {at:.9f} s has no IMU sample within "
                                 f"{TIME_TOLERANCE} s: frames must lie on IMU samples, and the "
                                 "IMU must reach a frame before it is added")  # fmt: skip
        if i1 <= i0:
            raise InputError(f"frame at {t:.9f} s is not after the previous frame")
        samples = self._imu[i0:i1 + 1]
        del self._imu[:i1]  # the frame's sample starts the next interval
        if self.state is None:
            self._frame_imu.append(self._frame_imu[-1] + i1 - i0)
        gyro = np.stack([s[1] for s in samples[:-1]])
        accel = np.stack([s[2] for s in samples[:-1]])
        return np.diff([s[0] for s in samples]), gyro, accel

    def add_frame(self, t: float, frame: Frame) -> FrameEstimate | None:
        """The estimate after the frame at time `t` (None for the first frame, at the start:
        the estimate there is the start itself)."""
        if self._frame is None:
            if abs(t - self._time) > TIME_TOLERANCE:
                raise InputError(f"the first frame is at {t} s, the start at {self._time} s")
            self._frame = frame
            if self.state is None:  # the IMU of the start's fit begins at the first frame
                times = np.array([x[0] for x in self._all_imu])
                if times.size:
                    self._all_imu = self._all_imu[int(np.argmin(np.abs(times - t))):]
            return None
        dt, gyro, accel = self._interval_imu(t)  # first: a frame the IMU has not reached
        meas, timing = self._measure(self._frame, frame)
        self._frame, self._time, self._pairs = frame, float(t), self._pairs + 1
        if self.state is None:
            self._pending.append((float(t), meas, timing, dt, gyro, accel))
            self._frame_times.append(float(t))
            if not self._start_found():
                return None
            pending, self._pending = self._pending, []
            for args in pending:
                self.history.append(self._filter(*args))
            return self.history[-1]
        self.history.append(self._filter(float(t), meas, timing, dt, gyro, accel))
        return self.history[-1]

    def _start_found(self) -> bool:
        """Try the self-initialisation on the frames so far (module note)."""
        times = np.asarray(self._frame_times)
        k = times.size
        motions = np.stack([p[1]["z"] for p in self._pending])
        ok = np.array([p[1]["ok"] for p in self._pending])
        poses = compose_trajectory(se3.identity(), fill_constant_velocity(motions, ok))
        rot, pos = np.asarray(poses.rotation), np.asarray(poses.translation)
        if k < selfinit.REST_FRAMES + 1:
            return False
        at_rest = selfinit.at_rest(rot[: selfinit.REST_FRAMES + 1],
                                   pos[: selfinit.REST_FRAMES + 1]) > selfinit.REST_FRAMES
        past = times[-1] > times[0] + selfinit.WINDOW
        if not (at_rest or (past and k >= 4)):
            return False
        # The frames the batch path would fit: those up to the window (at least 3).
        use = k if at_rest else max(3, int(np.searchsorted(times, times[0] + selfinit.WINDOW,
                                                           side="right")))  # fmt: skip
        imu = self._all_imu[: self._frame_imu[use - 1] + 1]
        fr = Frames(times[:use], np.asarray(self._frame_imu[:use]), None, np.zeros(3),
                    np.array([x[0] for x in imu]), np.stack([x[1] for x in imu]),
                    np.stack([x[2] for x in imu]), "")  # fmt: skip
        head = se3.Pose(poses.rotation[:use], poses.translation[:use])
        self.init = selfinit.self_initialize(fr, head)
        self.state = initial_state(self.init.nominal, jnp.repeat(self.params.initial_sigma(), 3))
        self._all_imu = []
        return True

    def _filter(self, t, meas, timing, dt, gyro, accel) -> FrameEstimate:
        t2 = time.perf_counter()
        n = dt.shape[0]
        pad = (-n) % INTERVAL_BUCKET
        rows = graph.Measurements(
            jnp.asarray(_slot(meas, "z")),
            jnp.asarray(_slot(meas, "z_cov")), jnp.asarray(_slot(meas, "features")),
            jnp.asarray(np.eye(SLOTS, dtype=bool)[:1] & meas["ok"]),
        )  # fmt: skip
        self.state, pos, quat, cov, nis, acc = _INTERVAL(
            self.params, self.state, np.pad(dt, (0, pad)), np.pad(gyro, ((0, pad), (0, 0))),
            np.pad(accel, ((0, pad), (0, 0))), np.asarray(n - 1), rows, self._modalities,
        )  # fmt: skip
        pos = np.asarray(pos)
        timing["filter"] = time.perf_counter() - t2
        return FrameEstimate(float(t), pos, np.asarray(quat), np.asarray(cov), meas["ok"],
                             bool(np.asarray(acc)[0]), float(np.asarray(nis)[0]), timing)


def _slot(meas: dict, name: str) -> np.ndarray:
    """One row of `SLOTS` slots: the measurement in slot 0, the others empty (as `run_filter`
    fills them: zeros, identity covariance)."""
    value = meas[name]
    if name == "z_cov":
        out = np.broadcast_to(np.eye(6), (1, SLOTS, 6, 6)).copy()
        out[0, 0] = np.where(meas["ok"], value, np.eye(6))
        return out
    out = np.zeros((1, SLOTS, *value.shape))
    out[0, 0] = value if meas["ok"] or name != "features" else 0.0
    return out

"""The frames of a VIO run: frame times on the IMU grid, the IMU slice, the ground truth there.

`prepare` takes a `Sequence` and its reference camera to `Frames`; the INS, the EKF
(`msjax.vio.fusion`) and the scoring (`msjax.vio.scoring`) work on them. Frame timestamps must
coincide with IMU timestamps (within `TIME_TOLERANCE`); the ground truth is interpolated at the
frame times (linear / slerp, exact where they coincide). Without ground truth `Frames.groundtruth`
is None and the INS and EKF start from `Frames.start`, which the caller sets
(`msjax.vio.selfinit`: the filter initialises itself).
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from msjax.data.sequence import Sequence, Trajectory, poses_at
from msjax.filters import state
from msjax.geometry import quaternion, se3

TIME_TOLERANCE = 1e-6
"""Seconds: a frame timestamp must equal an IMU timestamp to within this."""


class Frames(NamedTuple):
    """The frames of a run and the IMU samples between the first and the last.

    Attributes:
        times: (N,) frame timestamps (s).
        imu_index: (N,) index of each frame's IMU sample in `sequence.imu`.
        groundtruth: body ground truth at the frame times (N poses), or None.
        velocity0: (3,) ground-truth world velocity at frame 0 (m/s; zeros if unknown).
        imu_times: (n + 1,) IMU timestamps from frame 0 to the last frame.
        gyro: (n + 1, 3) rad/s; accel: (n + 1, 3) m/s² (the last sample is not integrated).
        source: `sequence.metadata["source"]`.
        start: the state the INS and EKF start from at frame 0; None: the ground truth's
            (`initial_nominal`).
    """

    times: np.ndarray
    imu_index: np.ndarray
    groundtruth: Trajectory | None
    velocity0: np.ndarray
    imu_times: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    source: str
    start: state.NominalState | None = None


def interpolate_groundtruth(seq: Sequence, times: np.ndarray):
    """Ground-truth poses (and velocity at times[0]) at `times`, slerp / linear in between."""
    if seq.groundtruth is None:
        raise ValueError(f"sequence {seq.name!r} has no ground truth")
    try:
        poses, lo, frac = poses_at(seq.groundtruth.trajectory, times, tolerance=TIME_TOLERANCE)
    except ValueError as e:
        raise ValueError(f"sequence {seq.name!r}: {e}") from None
    hi = lo + 1
    vel = seq.groundtruth.velocities
    if vel is None:
        v0 = np.zeros(3)
    else:
        v = np.asarray(vel, np.float64)
        v0 = v[lo[0]] + frac[0] * (v[hi[0]] - v[lo[0]])
    return poses, v0


def prepare(seq: Sequence, config_camera: str, frames: int | None = None) -> Frames:
    """The frame times of camera `config_camera`, their IMU indices, the IMU slice and the GT.

    Args:
        seq: a sequence with an IMU (`run_sequence` runs without one through `frame_times`);
            without ground truth `groundtruth` is None and the caller sets `start`.
        config_camera: the camera whose timestamps are the frames (the reference camera).
        frames: use the first `frames` frames (>= 2); None: all.

    Raises:
        ValueError: no IMU, too few frames, or a frame whose timestamp is no IMU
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
    gt, v0 = (None, np.zeros(3)) if seq.groundtruth is None else interpolate_groundtruth(seq, times)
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


def initial_nominal(fr: Frames) -> state.NominalState:
    """The INS and EKF start: `fr.start`, else the ground-truth state of frame 0 with zero
    biases.

    Raises:
        ValueError: neither is there.
    """
    if fr.start is not None:
        return fr.start
    if fr.groundtruth is None:
        raise ValueError("frames without ground truth need a start state (Frames.start; "
                         "msjax.vio.selfinit)")  # fmt: skip
    return state.make_state(
        np.asarray(fr.groundtruth.positions)[0],
        np.asarray(fr.groundtruth.quaternions)[0],
        velocity=fr.velocity0,
    )


def start_pose(groundtruth: Trajectory) -> se3.Pose:
    """The body-to-world pose of the first sample of `groundtruth` (the start of VO chains)."""
    q0 = np.asarray(groundtruth.quaternions)[0]
    return se3.Pose(
        quaternion.to_matrix(jnp.asarray(q0)), jnp.asarray(np.asarray(groundtruth.positions)[0])
    )

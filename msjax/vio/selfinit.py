"""The filter's start without ground truth: the INS and EKF initialise themselves.

`self_initialize(frames, vo_poses)` finds the state at frame 0 from the IMU and the chained VO
body poses of the first `WINDOW` seconds (the VO trajectory from the identity, metric from the
stereo baseline):

- **At rest** (`at_rest`: over the first `REST_FRAMES` VO pairs the camera moved less than
  `REST_TRANSLATION` and `REST_ROTATION` in all): `filters.measurements.static_initialization`
  on the IMU samples of that still span (roll and pitch from the mean specific force, the gyro
  bias from the mean rate), zero velocity, yaw zero.
- **Moving**: `filters.initialization.visual_inertial` (gyro bias from the VO rotations against
  the preintegrated gyro, then gravity and velocities by least squares) over the frames of the
  first `WINDOW` seconds (at least 3).

Either way the world is the VO frame turned to gravity: `world_from_vo` (`R_wv`) takes the VO's
body poses into it (its origin the body at frame 0, its z axis up, its yaw the VO's). The VO
trajectory reported beside the EKF is turned the same way, so the two are comparable without
alignment. The accelerometer bias starts at zero. The initial uncertainty of such a start is
`INITIAL_SIGMA`, used by `msjax.vio.pipeline` when no parameters are given.
"""

from typing import NamedTuple

import numpy as np

from msjax.filters import initialization
from msjax.filters.measurements import static_initialization
from msjax.filters.state import GRAVITY, NominalState, make_state
from msjax.geometry import quaternion, se3, so3
from msjax.vio.frames import Frames

WINDOW = 2.0
"""Seconds of frames the moving start is fitted over (VINS-Mono's window is ~10 frames)."""

REST_FRAMES = 5
"""VO pairs that must be still for a start at rest."""
REST_TRANSLATION = 0.01
"""m: the largest displacement from frame 0 over those pairs at rest."""
REST_ROTATION = np.deg2rad(0.5)
"""rad: the largest rotation from frame 0 over those pairs at rest."""

INITIAL_SIGMA = (1e-3, 0.05, 0.01, 0.1, 0.003, 0.0)
"""The initial standard deviations (p, v, θ, a_b, w_b, g) of a self-initialised start: the
position and yaw are the world's definition (the body at frame 0), roll and pitch carry the
unseparated accelerometer bias (|a_b| / |g|), the velocity and gyro bias the fit's error."""


class SelfInit(NamedTuple):
    """The start found by `self_initialize`.

    Attributes:
        nominal: the state at frame 0 in the gravity-aligned world.
        world_from_vo: (3, 3) `R_wv`, the VO frame's rotation into that world.
        method: "static" or "visual-inertial".
        frames: the frames the fit used.
        gravity_misfit: `| |g_ls| - |g| |` (m/s²) of the moving fit's unconstrained gravity, a
            check of it (None at rest).
    """

    nominal: NominalState
    world_from_vo: np.ndarray
    method: str
    frames: int
    gravity_misfit: float | None

    def as_dict(self) -> dict:
        """JSON-able: the method, frames, gravity misfit, start velocity and gyro bias."""
        return {
            "method": self.method, "frames": self.frames, "gravity_misfit": self.gravity_misfit,
            "velocity": np.asarray(self.nominal.velocity).tolist(),
            "gyro_bias": np.asarray(self.nominal.gyro_bias).tolist(),
        }  # fmt: skip


def at_rest(rotations: np.ndarray, positions: np.ndarray) -> int:
    """The number of leading frames (>= 1) the body stays within the rest bounds of frame 0;
    `REST_FRAMES + 1` or more means a start at rest."""
    r0t = rotations[0].T
    moved = np.linalg.norm(positions - positions[0], axis=1) > REST_TRANSLATION
    angle = np.array([np.linalg.norm(np.asarray(so3.log(r0t @ r))) for r in rotations])
    moved |= angle > REST_ROTATION
    first = np.flatnonzero(moved)
    return int(first[0]) if first.size else int(rotations.shape[0])


def self_initialize(
    fr: Frames, vo_poses: se3.Pose, *, gravity_norm: float = -GRAVITY[2]
) -> SelfInit:
    """The start state at frame 0 from the IMU and the VO body poses (module note).

    Args:
        fr: the run's frames (`frames.prepare`; the ground truth is not used).
        vo_poses: (N,) chained VO body poses at the frames, from the identity at frame 0.
        gravity_norm: `|g|` (m/s²), the filter's.

    Raises:
        InputError: a moving start with fewer than 3 frames or no motion to align with.
    """
    rot = np.asarray(vo_poses.rotation, np.float64)
    pos = np.asarray(vo_poses.translation, np.float64)
    local = fr.imu_index - fr.imu_index[0]
    still = at_rest(rot[: REST_FRAMES + 1], pos[: REST_FRAMES + 1])
    g = (0.0, 0.0, -gravity_norm)
    if still > REST_FRAMES:
        span = slice(0, int(local[still - 1]) + 1)
        q, bias = static_initialization(fr.gyro[span], fr.accel[span],
                                        gravity_norm=gravity_norm)  # fmt: skip
        q_wb = np.asarray(q)
        r_wv = np.asarray(quaternion.to_matrix(q_wb)) @ rot[0].T
        nominal = make_state(np.zeros(3), q_wb, gyro_bias=np.asarray(bias), gravity=g)
        return SelfInit(nominal, r_wv, "static", still, None)
    k = max(3, int(np.searchsorted(fr.times, fr.times[0] + WINDOW, side="right")))
    k = min(k, rot.shape[0])
    init = initialization.visual_inertial(rot[:k], pos[:k], local[:k], fr.imu_times, fr.gyro,
                                          fr.accel, gravity_norm=gravity_norm)  # fmt: skip
    return SelfInit(init.nominal, init.world_from_vo, "visual-inertial", k, init.gravity_misfit)

"""KITTI odometry pose and time files, and gtsam's text export of the KITTI raw OXTS IMU and GPS.

Formats:
- poses (`poses/XX.txt`, Geiger et al. 2012): one row-major 3x4 matrix `[R | t]` per line (12
  numbers), camera-0 to world (the world is camera 0 at the first frame), metres.
- times (`times.txt`): one time in seconds per line, strictly increasing.
- gtsam `KittiEquivBiasedImu.txt(.gz)`: header `Time dt accelX accelY accelZ omegaX omegaY omegaZ`,
  Time in seconds of day (UTC), m/s², rad/s in the OXTS frame (x forward, y left, z up).
- gtsam `KittiGps_converted.txt`: header `Time,X,Y,Z`, local metric positions (m).

Writers produce files that `evo.tools.file_interface.read_kitti_poses_file` reads.

Also the numpy float64 quaternion <-> rotation-matrix conversions of these files (and of `ms2`).

Public names: `read_poses`, `write_poses`, `read_times`, `read_oxts_imu`, `read_gps`,
`matrix_to_quaternion`, `quaternion_to_matrix`.
"""

import os

import numpy as np

from msjax.data._text import (
    PathLike,
    check_increasing,
    error,
    format_float,
    read_table,
)
from msjax.data.sequence import ImuData, Trajectory
from msjax.errors import InputError

_IMU_HEADER = ("Time", "dt", "accelX", "accelY", "accelZ", "omegaX", "omegaY", "omegaZ")
_GPS_HEADER = ("Time", "X", "Y", "Z")


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternions `[w, x, y, z]` (w >= 0) of (..., 3, 3) rotation matrices, in numpy float64.

    Shepperd's method (Shepperd 1978): the largest of `w², x², y², z²` is taken from the trace or
    a diagonal element and the other components from off-diagonal sums, so the result is accurate
    for every rotation. A numpy twin of `geometry.quaternion.from_matrix` for the file boundary,
    where the result must be float64 whatever JAX's precision setting.
    """
    r = np.asarray(rotation, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack(
        [
            np.stack(
                [
                    1 + tr,
                    r[..., 2, 1] - r[..., 1, 2],
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 1, 0] - r[..., 0, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    r[..., 2, 1] - r[..., 1, 2],
                    1 + m00 - m11 - m22,
                    r[..., 0, 1] + r[..., 1, 0],
                    r[..., 0, 2] + r[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 0, 1] + r[..., 1, 0],
                    1 - m00 + m11 - m22,
                    r[..., 1, 2] + r[..., 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    r[..., 1, 0] - r[..., 0, 1],
                    r[..., 0, 2] + r[..., 2, 0],
                    r[..., 1, 2] + r[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    diag = np.stack([tr, m00, m11, m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of quaternions `[w, x, y, z]` (normalised first), numpy."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def read_times(path: PathLike) -> np.ndarray:
    """Read a KITTI `times.txt`: (n,) float64 seconds, one per line, strictly increasing."""
    table = read_table(path, columns=1)
    check_increasing(path, table.values[:, 0], table.lines)
    return table.values[:, 0].copy()


def read_poses(path: PathLike, times: PathLike | np.ndarray | None = None) -> Trajectory:
    """Read a KITTI odometry pose file into a `Trajectory` of camera-0-to-world poses.

    Args:
        path: the pose file, 12 numbers per line (row-major 3x4 `[R | t]`, metres).
        times: a `times.txt` path, or an (n,) array of seconds, or None: then the frame index
            `0, 1, ..., n-1` stands in for the time (so KITTI's 10 Hz frames are 1 s apart).

    Returns:
        `Trajectory` (numpy float64): timestamps (n,), positions `t` (n, 3), quaternions of `R`
        (n, 4) `[w, x, y, z]` with w >= 0.

    Raises:
        DataFormatError: a row without 12 finite numbers, a rotation block that is not a
            rotation (to 1e-4, enough for the 7 significant digits KITTI prints), or times of
            the wrong length (or a malformed `times.txt`), naming file:line.
        InputError: `times` given as an array that is not finite and strictly increasing.
        FileNotFoundError: no such file.
    """
    table = read_table(path, columns=12)
    m = table.values.reshape(-1, 3, 4)
    rot = m[:, :, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # 1e308 entries: inf, then refused
        gram_err = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(rot) if len(rot) else np.zeros(0)
        bad = np.nonzero(~(gram_err <= 1e-4) | ~(det > 0))[0]
    if bad.size:
        raise error(path, int(table.lines[bad[0]]), "the 3x3 block is not a rotation matrix")
    if times is None:
        t = np.arange(len(m), dtype=np.float64)
    elif isinstance(times, str | os.PathLike):
        t = read_times(times)
    else:
        t = np.asarray(times, dtype=np.float64)
        if t.ndim != 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise InputError("times must be a finite, strictly increasing (n,) array")
    if t.shape[0] != len(m):
        raise error(path, None, f"{len(m)} poses but {t.shape[0]} times")
    return Trajectory(t, m[:, :, 3].copy(), matrix_to_quaternion(rot))


def write_poses(path: PathLike, trajectory: Trajectory) -> None:
    """Write a trajectory as a KITTI pose file (12 numbers per line, full float64 precision).

    Timestamps are not part of the format; write them with `numpy.savetxt` or `write_tum` if
    needed. Args: `path` (parent folders created), `trajectory` (body-to-world poses).
    """
    t, p, q = (np.asarray(x, dtype=np.float64) for x in trajectory)
    if p.shape != (t.shape[0], 3) or q.shape != (t.shape[0], 4):
        raise ValueError(f"trajectory: shapes {p.shape}, {q.shape} are not (n, 3), (n, 4)")
    m = np.concatenate([quaternion_to_matrix(q), p[:, :, None]], axis=2).reshape(-1, 12)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        for row in m:
            f.write(" ".join(format_float(x) for x in row) + "\n")


def read_oxts_imu(path: PathLike) -> ImuData:
    """Read gtsam's `KittiEquivBiasedImu.txt(.gz)` (KITTI raw OXTS IMU) into `ImuData`.

    The first data row is a seed row whose `dt` equals its `Time` (gtsam's integrator start,
    followed by a ~1.9 s gap), so it is no IMU sample and is dropped; a file whose first row is
    not such a seed row is read whole. `dt` is not returned (it is `diff(timestamps)`).

    Args:
        path: the file, with the header `Time dt accelX accelY accelZ omegaX omegaY omegaZ`.

    Returns:
        `ImuData`: timestamps (n,) seconds of day (UTC), gyro (n, 3) rad/s, accel (n, 3) m/s²,
        OXTS frame (x forward, y left, z up).

    Raises:
        DataFormatError: wrong header or rows, or times not strictly increasing (file:line).
    """
    table = read_table(path, columns=8, header=_IMU_HEADER)
    v, lines = table.values, table.lines
    if len(v) and v[0, 1] == v[0, 0]:
        v, lines = v[1:], lines[1:]
    check_increasing(path, v[:, 0], lines)
    return ImuData(v[:, 0].copy(), v[:, 5:8].copy(), v[:, 2:5].copy())


def read_gps(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read gtsam's `KittiGps_converted.txt` (header `Time,X,Y,Z`).

    Returns:
        (timestamps (n,) seconds of day, positions (n, 3) local metric coordinates in metres).
    """
    table = read_table(path, columns=4, delimiter=",", header=_GPS_HEADER)
    check_increasing(path, table.values[:, 0], table.lines)
    return table.values[:, 0].copy(), table.values[:, 1:4].copy()

"""KITTI odometry pose and time files, and gtsam's text export of the KITTI raw OXTS IMU and GPS.

Formats:
- poses (`poses/XX.txt`, Geiger et al. 2012): one row-major 3x4 matrix `[R | t]` per line (12
  numbers), camera-0 to world (the world is camera 0 at the first frame), metres.
- times (`times.txt`): one time in seconds per line, strictly increasing.
- gtsam `KittiEquivBiasedImu.txt(.gz)`: header `Time dt accelX accelY accelZ omegaX omegaY omegaZ`,
  Time in seconds of day (UTC), m/s², rad/s in the OXTS frame (x forward, y left, z up).
- gtsam `KittiGps_converted.txt`: header `Time,X,Y,Z`, local metric positions (m).

Writers produce files that `evo.tools.file_interface.read_kitti_poses_file` reads.

Folders read as a `msjax.data.sequence.Sequence`:
- odometry (`read_odometry`): `image_0/`, `image_1/` (the official layout
  `dataset/sequences/XX/`) or `image_l/`, `image_r/` of `NNNNNN.png`, the rectified grey left and
  right images; `calib.txt` with the rectified 3x4 projections P0..P3 (`P0: ...` lines, as the
  devkit writes them, or bare lines of 12 numbers in order P0, P1, ...); optional `times.txt`
  (without it the nominal 10 Hz, `t_k = 0.1 k`); optional ground truth (`poses.txt` beside the
  images, the official `dataset/poses/XX.txt`, or the `poses=` argument). Body frame = the
  rectified left camera cam0 (x right, y down, z forward); world = cam0 at frame 0, as KITTI's
  poses are; so the world is not z-up and there is no gravity: the sequence has no IMU (`imu=None`)
  and is for VO-only runs.
- raw synced + rectified drives (`read_raw`, the KITTI raw devkit, Geiger et al. IJRR 2013):
  `<date>/<date>_drive_XXXX_sync/` with `image_00/` and `image_01/` (grey left/right, `data/*.png`
  and `timestamps.txt`), `oxts/` (`data/*.txt`, one row of 30 OXTS values per frame, and
  `timestamps.txt`), and the date folder's `calib_cam_to_cam.txt`, `calib_imu_to_velo.txt`,
  `calib_velo_to_cam.txt`. Body frame = the OXTS IMU (x forward, y left, z up); the IMU is OXTS
  `wf wl wu` (rad/s) and `af al au` (m/s²); ground truth = the devkit's `convertOxtsToPose`
  (Mercator projection of lat/lon at the scale of the first latitude, altitude, `R = Rz(yaw)
  Ry(pitch) Rx(roll)`), relative to the first OXTS frame, so the world is the IMU at frame 0
  (z is up to within the first roll and pitch, a few degrees). Text dates
  (`2011-09-26 13:02:25.964389445`) become seconds since the midnight that starts the first OXTS
  timestamp (exact to the nanosecond, across midnight too).

  What a raw run needs: `msjax.vio.pipeline` takes the frame times as the reference camera's
  timestamps and requires each frame to lie on an IMU sample (within `pipeline.TIME_TOLERANCE`,
  1 µs). In synced raw data the OXTS is sampled at 10 Hz at its own times, milliseconds away from
  the camera's, so `run_sequence` refuses such a sequence with IMU (it raises naming the frame);
  the EKF cannot run on raw sync data as it is. A VO-only run works on
  `dataclasses.replace(seq, imu=None)` (the ground truth is interpolated to the frame times); a
  run with the IMU needs the unsynced 100 Hz `_extract` OXTS with the frame times resampled onto
  it, which `read_raw` does not do.

Public names: `read_poses`, `write_poses`, `read_times`, `read_oxts_imu`, `read_gps`,
`matrix_to_quaternion`, `read_calib`, `read_odometry`, `read_stamps`, `read_raw`,
`OXTS_FIELDS`, `NOMINAL_RATE_HZ`.
"""

import datetime
import glob
import math
import os
import re

import numpy as np

from msjax.data._text import (
    DataFormatError,
    PathLike,
    check_increasing,
    error,
    format_float,
    numpy_pose,
    open_text,
    read_table,
)
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
    read_image,
)
from msjax.errors import InputError
from msjax.geometry.camera import PinholeCamera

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


# --------------------------------------------------------------------------- calibration text

_KEY = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)")

NOMINAL_RATE_HZ = 10.0
"""Frame rate of KITTI's cameras, used for the frame times of an odometry folder without
`times.txt` (`t_k = k / 10`)."""


def read_calib(path: PathLike, sizes: dict[str, int]) -> dict[str, tuple[np.ndarray, int]]:
    """Read the named numeric entries of a KITTI calibration text file.

    Lines are `KEY: numbers` (the devkit's `calib.txt`, `calib_cam_to_cam.txt`, ...) or bare
    lines of numbers, named `P0`, `P1`, ... in order (a `calib.txt` written without keys). Lines
    of other keys (`calib_time: 09-Jan-2012 13:57:47`, `Tr: ...`) are skipped unread.

    Args:
        path: the file.
        sizes: the keys to read and how many numbers each must have, e.g. `{"P0": 12}`.

    Returns:
        by key, `(values (k,) float64, 1-based line)`.

    Raises:
        DataFormatError: a wanted key missing or repeated, or its line without exactly that many
            finite numbers (naming file:line); a file that is not text.
        FileNotFoundError: no such file.
    """
    try:
        with open_text(path) as f:
            text = f.readlines()
    except UnicodeDecodeError as e:
        raise error(path, None, f"cannot be read as text: {e}") from None
    found: dict[str, tuple[np.ndarray, int]] = {}
    bare = 0
    for number, raw in enumerate(text, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        match = _KEY.fullmatch(line)
        if match:
            key, rest = match[1], match[2]
        else:
            key, rest = f"P{bare}", line
            bare += 1
        if key not in sizes:
            continue
        if key in found:
            raise error(path, number, f"{key} given twice (first on line {found[key][1]})")
        fields = rest.split()
        if len(fields) != sizes[key]:
            raise error(path, number, f"{key}: expected {sizes[key]} numbers, got {len(fields)}")
        try:
            values = np.array([float(x) for x in fields], dtype=np.float64)
        except ValueError:
            raise error(path, number, f"{key}: non-numeric field in {rest.strip()!r:.60}") from None
        if not np.all(np.isfinite(values)):
            raise error(path, number, f"{key}: non-finite value")
        found[key] = (values, number)
    for key, size in sizes.items():
        if key not in found:
            raise error(path, None, f"no {key} line ({size} numbers) found")
    return found


def _rectified_pair(path: str, p_left, p_right) -> tuple[PinholeCamera, PinholeCamera, float]:
    """Intrinsics of two rectified 3x4 projections and the baseline `-P_r[0,3] / P_r[0,0]`."""
    cams = []
    for (values, line), name in ((p_left, "left"), (p_right, "right")):
        p = values.reshape(3, 4)
        if not (p[0, 0] > 0 and p[1, 1] > 0 and p[2, 2] == 1):
            raise error(path, line, f"{name} projection: fx, fy must be > 0 and P[2,2] = 1")
        cams.append(PinholeCamera(float(p[0, 0]), float(p[1, 1]), float(p[0, 2]), float(p[1, 2])))
    p_r = p_right[0].reshape(3, 4)
    baseline = -p_r[0, 3] / p_r[0, 0]
    if not baseline > 0:
        raise error(path, p_right[1], f"baseline -P[0,3]/P[0,0] = {baseline!r} m, must be > 0 "
                    "(the right camera's projection of a rectified pair)")  # fmt: skip
    return cams[0], cams[1], float(baseline)


def _pose(rotation=None, translation=(0.0, 0.0, 0.0)):
    return numpy_pose(np.eye(3) if rotation is None else rotation, np.asarray(translation))


def _stream(name: str, camera, paths: list[str], times: np.ndarray, body_from_camera):
    first = read_image(paths[0], frame=0)
    return CameraStream(
        name=name, modality="visible", camera=camera,
        resolution=(int(first.shape[1]), int(first.shape[0])),
        body_from_camera=body_from_camera, timestamps=times,
        images=LazyImages.from_files(paths), distortion=np.zeros(4),
    )  # fmt: skip


def _check_pair(left_dir: str, left: list[str], right_dir: str, right: list[str]) -> None:
    """The two image folders of a stereo pair must hold the same frames (paired by index)."""
    if not left:
        raise FileNotFoundError(f"no images (*.png) in {left_dir}")
    names_l = [os.path.basename(p) for p in left]
    names_r = [os.path.basename(p) for p in right]
    if names_l != names_r:
        n = min(len(names_l), len(names_r))
        k = next((i for i in range(n) if names_l[i] != names_r[i]), n)
        which = (
            f"{len(left)} images in {left_dir} but {len(right)} in {right_dir}"
            if len(left) != len(right) else "different file names"
        )  # fmt: skip
        shown = names_r[k] if k < len(names_r) else "(none)"
        raise DataFormatError(
            f"{right_dir}: frame {k} is {shown}, {left_dir} has "
            f"{names_l[k] if k < len(names_l) else '(none)'}: {which}; a stereo pair needs the "
            "same frames in both folders"
        )


# --------------------------------------------------------------------------- odometry folders


def _official_poses(root: str) -> str | None:
    """`dataset/poses/XX.txt` of an official `dataset/sequences/XX/` folder, if it exists."""
    seq_dir = os.path.abspath(root)
    parent = os.path.dirname(seq_dir)
    if os.path.basename(parent) != "sequences":
        return None
    path = os.path.join(os.path.dirname(parent), "poses", os.path.basename(seq_dir) + ".txt")
    return path if os.path.isfile(path) else None


def read_odometry(
    root: PathLike, *, name: str | None = None, poses: PathLike | None = None
) -> Sequence:
    """Read a KITTI odometry folder (module note) as a VO-only `Sequence`.

    Args:
        root: the folder holding `image_0/` + `image_1/` (or `image_l/` + `image_r/`) and
            `calib.txt`.
        name: the sequence name; default the folder's name.
        poses: a KITTI pose file to use as ground truth; default `poses.txt` in `root`, else
            the official `dataset/poses/XX.txt` of `dataset/sequences/XX/`, else none.

    Returns:
        `Sequence` with cameras "cam0" (left) and "cam1" (right), modality "visible", zero
        distortion, `stereo_pairs={"visible": ("cam0", "cam1")}`; body = cam0 (identity
        `T_bc`), cam1 at `(b, 0, 0)` with `b = -P1[0,3] / P1[0,0]` (m); intrinsics of each camera
        from its projection; frame times from `times.txt` or `t_k = 0.1 k` (then
        `metadata["times"] == "nominal 10 Hz"`); `imu=None`; ground truth (cam0-to-world, world
        = cam0 at frame 0: x right, y down, z forward, no gravity) at the frame times, or None.
        Images are read lazily (frame 0 once, for the resolution).

    Raises:
        FileNotFoundError: `root`, its image folders, any image, or `calib.txt` missing (or a
            `poses` file given but missing).
        DataFormatError: `calib.txt` without P0 / P1 lines of 12 finite numbers, a projection
            with fx or fy <= 0, a baseline <= 0 (file:line); left and right folders with
            different frames; a malformed `times.txt` or pose file, or a count of times or poses
            that differs from the frames (naming the file).
    """
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"no such folder: {root}")
    layouts = (("image_0", "image_1"), ("image_l", "image_r"))
    found = [pair for pair in layouts if os.path.isdir(os.path.join(root, pair[0]))]
    if not found:
        raise FileNotFoundError(f"{root}: no image_0/ (or image_l/) folder of left images")
    left_name, right_name = found[0]
    left_dir, right_dir = os.path.join(root, left_name), os.path.join(root, right_name)
    if not os.path.isdir(right_dir):
        raise FileNotFoundError(f"{root}: {left_name}/ but no {right_name}/ folder")
    left = sorted(glob.glob(os.path.join(glob.escape(left_dir), "*.png")))
    right = sorted(glob.glob(os.path.join(glob.escape(right_dir), "*.png")))
    _check_pair(left_dir, left, right_dir, right)
    calib = os.path.join(root, "calib.txt")
    entries = read_calib(calib, {"P0": 12, "P1": 12})
    cam_l, cam_r, baseline = _rectified_pair(calib, entries["P0"], entries["P1"])
    n = len(left)
    times_file = os.path.join(root, "times.txt")
    metadata: dict[str, object] = {"source": "kitti", "root": os.path.abspath(root),
                                   "calib_file": os.path.abspath(calib)}  # fmt: skip
    if os.path.isfile(times_file):
        times = read_times(times_file)
        if times.shape[0] != n:
            raise error(times_file, None, f"{times.shape[0]} times but {n} frames in {left_dir}")
        metadata["times"] = os.path.abspath(times_file)
    else:
        times = np.arange(n, dtype=np.float64) / NOMINAL_RATE_HZ
        metadata["times"] = "nominal 10 Hz"
    if poses is not None and not os.path.isfile(poses):
        raise FileNotFoundError(f"no such pose file: {os.fspath(poses)}")
    in_folder = os.path.join(root, "poses.txt")
    gt_file = (
        os.fspath(poses) if poses is not None
        else in_folder if os.path.isfile(in_folder) else _official_poses(root)
    )  # fmt: skip
    groundtruth = None
    if gt_file is not None:
        traj = read_poses(gt_file)
        if traj.num_poses != n:
            raise error(gt_file, None, f"{traj.num_poses} poses but {n} frames in {left_dir}")
        groundtruth = GroundTruth(Trajectory(times.copy(), traj.positions, traj.quaternions))
        metadata["groundtruth_file"] = os.path.abspath(gt_file)
    cameras = {
        "cam0": _stream("cam0", cam_l, left, times, _pose()),
        "cam1": _stream("cam1", cam_r, right, times, _pose(translation=(baseline, 0.0, 0.0))),
    }
    metadata["baseline_m"] = baseline
    return Sequence(
        name=name or os.path.basename(os.path.normpath(os.path.abspath(root))),
        cameras=cameras, imu=None, groundtruth=groundtruth,
        stereo_pairs={"visible": ("cam0", "cam1")}, metadata=metadata,
    )  # fmt: skip


# --------------------------------------------------------------------------- raw drives

OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
"""The 30 values of an OXTS row, in the order of the raw devkit's `dataformat.txt` (degrees for
lat/lon, metres, radians, m/s, m/s², rad/s; the last five are status flags and counts)."""

_COL = {f: i for i, f in enumerate(OXTS_FIELDS)}
_EARTH_RADIUS = 6378137.0  # m, the devkit's `er` (WGS84 equatorial radius)
_STAMP = re.compile(r"(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?")
_EPOCH = datetime.date(1970, 1, 1).toordinal()
_DAY_NS = 86_400 * 10**9


def _stamps_ns(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(n,) int64 nanoseconds since 1970-01-01 00:00 of the file's clock, and the lines."""
    ns, lines = [], []
    try:
        with open_text(path) as f:
            text = f.readlines()
    except UnicodeDecodeError as e:
        raise error(path, None, f"cannot be read as text: {e}") from None
    for number, raw in enumerate(text, start=1):
        line = raw.strip()
        if not line:
            continue
        m = _STAMP.fullmatch(line)
        if m is None:
            raise error(path, number, f"expected a time 'YYYY-MM-DD hh:mm:ss.fffffffff', got "
                        f"{line!r:.60}")  # fmt: skip
        y, mo, d, h, mi, s = (int(v) for v in m.groups()[:6])
        try:
            day = datetime.date(y, mo, d).toordinal() - _EPOCH
        except ValueError as e:
            raise error(path, number, f"invalid date {line!r}: {e}") from None
        if h > 23 or mi > 59 or s > 60:
            raise error(path, number, f"invalid time of day {line!r}")
        frac = int((m[7] or "").ljust(9, "0"))
        ns.append(day * _DAY_NS + ((h * 60 + mi) * 60 + s) * 10**9 + frac)
        lines.append(number)
    ns_arr, line_arr = np.asarray(ns, np.int64), np.asarray(lines, np.int64)
    check_increasing(path, ns_arr, line_arr)
    return ns_arr, line_arr


def read_stamps(path: PathLike) -> np.ndarray:
    """Read a raw `timestamps.txt` (`2011-09-26 13:02:25.964389445` per line): (n,) float64
    seconds since the midnight that starts the first time (strictly increasing, or a
    `DataFormatError` naming file:line)."""
    ns, _ = _stamps_ns(os.fspath(path))
    origin = (ns[0] // _DAY_NS) * _DAY_NS if ns.size else 0
    return (ns - origin) / 1e9


def _rotation(path: str, entry: tuple[np.ndarray, int], key: str) -> np.ndarray:
    """A 3x3 rotation of a calibration entry, projected onto SO(3) (KITTI prints 7 digits)."""
    r = entry[0].reshape(3, 3)
    if not (np.abs(r.T @ r - np.eye(3)).max() <= 1e-3 and np.linalg.det(r) > 0):
        raise error(path, entry[1], f"{key} is not a rotation matrix (to 1e-3)")
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def _rigid(path: str) -> np.ndarray:
    """4x4 `[R T]` of a raw devkit rigid calibration file (`R:` 9 numbers, `T:` 3)."""
    e = read_calib(path, {"R": 9, "T": 3})
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _rotation(path, e["R"], "R"), e["T"][0]
    return m


def _raw_images(drive: str, folder: str, origin_ns: int) -> tuple[list[str], np.ndarray]:
    base = os.path.join(drive, folder)
    paths = sorted(glob.glob(os.path.join(glob.escape(base), "data", "*.png")))
    if not paths:
        raise FileNotFoundError(f"no images (data/*.png) in {base}")
    stamps = os.path.join(base, "timestamps.txt")
    ns, _ = _stamps_ns(stamps)
    if ns.shape[0] != len(paths):
        raise error(stamps, None, f"{ns.shape[0]} times but {len(paths)} images in "
                    f"{os.path.join(base, 'data')}")  # fmt: skip
    return paths, (ns - origin_ns) / 1e9


def oxts_poses(oxts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMU-to-world poses of OXTS rows, the raw devkit's `convertOxtsToPose`, and velocities.

    The Mercator projection at the scale `s = cos(lat_0)` of the first latitude,
    `x = s r lon π/180`, `y = s r ln tan((90 + lat) π/360)` (r = 6378137 m), `z = alt`, and
    `R = Rz(yaw) Ry(pitch) Rx(roll)` give `T_i = [R_i | t_i]` (x east, y north, z up); the
    poses are `T_0⁻¹ T_i`, so the world is the IMU frame of row 0.

    Args:
        oxts: (n, 30) rows in `OXTS_FIELDS` order (n >= 1).

    Returns:
        (rotations (n, 3, 3) `R_wb`, positions (n, 3) m, velocities (n, 3) m/s in that world,
        from the east/north/up velocities `ve, vn, vu`).
    """
    v = np.asarray(oxts, np.float64)
    lat, lon = v[:, _COL["lat"]], v[:, _COL["lon"]]
    scale = math.cos(lat[0] * math.pi / 180.0)
    t = np.stack([
        scale * lon * math.pi * _EARTH_RADIUS / 180.0,
        scale * _EARTH_RADIUS * np.log(np.tan((90.0 + lat) * math.pi / 360.0)),
        v[:, _COL["alt"]],
    ], axis=1)  # fmt: skip

    def axis(angle: np.ndarray, i: int, j: int) -> np.ndarray:
        c, s = np.cos(angle), np.sin(angle)
        m = np.tile(np.eye(3), (angle.shape[0], 1, 1))
        m[:, i, i], m[:, i, j], m[:, j, i], m[:, j, j] = c, -s, s, c
        return m

    rx = axis(v[:, _COL["roll"]], 1, 2)
    ry = axis(v[:, _COL["pitch"]], 2, 0)  # [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    rz = axis(v[:, _COL["yaw"]], 0, 1)
    r = rz @ ry @ rx
    r0t = r[0].T
    enu_velocity = v[:, [_COL["ve"], _COL["vn"], _COL["vu"]]]
    return r0t @ r, (t - t[0]) @ r0t.T, enu_velocity @ r0t.T


def read_raw(drive_dir: PathLike, *, name: str | None = None) -> Sequence:
    """Read a synced + rectified KITTI raw drive (module note) as a `Sequence` with IMU and GT.

    Args:
        drive_dir: `<date>/<date>_drive_XXXX_sync/`; the calibration files are read from its
            parent (the date folder).
        name: the sequence name; default the drive folder's name.

    Returns:
        `Sequence`: cameras "cam0" / "cam1" (grey rectified `image_00` / `image_01`, modality
        "visible", intrinsics of `P_rect_00` / `P_rect_01`, zero distortion, frame times from
        each camera's `timestamps.txt`), `stereo_pairs={"visible": ("cam0", "cam1")}`; body =
        the OXTS IMU: `T_bc` of cam0 is `(R_rect_00 T_cam_velo T_velo_imu)⁻¹` (rotations
        projected onto SO(3)), cam1 the same moved by the baseline `b = -P_rect_01[0,3] /
        P_rect_01[0,0]` along cam0's x; `imu` = OXTS `wf wl wu` (rad/s), `af al au` (m/s²) at the
        OXTS times; ground truth `oxts_poses` (poses and world velocities) at the OXTS times.
        Times are seconds since the midnight starting the first OXTS time
        (`metadata["time_origin"]`).

    Raises:
        FileNotFoundError: the folder, an image folder, a `timestamps.txt`, an OXTS row file or a
            calibration file missing.
        DataFormatError: a malformed time (file:line), times not strictly increasing, counts of
            times and files that differ, an OXTS file that is not one row of 30 finite numbers,
            a calibration entry missing or malformed, a rotation that is not one, a baseline
            <= 0, a first image whose size is not `S_rect_00`, left and right cameras with
            different frame counts.
    """
    drive = os.path.abspath(os.fspath(drive_dir))
    if not os.path.isdir(drive):
        raise FileNotFoundError(f"no such folder: {os.fspath(drive_dir)}")
    date_dir = os.path.dirname(drive)
    oxts_dir = os.path.join(drive, "oxts")
    oxts_ns, _ = _stamps_ns(os.path.join(oxts_dir, "timestamps.txt"))
    rows = sorted(glob.glob(os.path.join(glob.escape(oxts_dir), "data", "*.txt")))
    if oxts_ns.shape[0] != len(rows) or not rows:
        raise error(os.path.join(oxts_dir, "timestamps.txt"), None,
                    f"{oxts_ns.shape[0]} times but {len(rows)} OXTS files in "
                    f"{os.path.join(oxts_dir, 'data')} (at least one is needed)")  # fmt: skip
    oxts = np.empty((len(rows), len(OXTS_FIELDS)))
    for i, row in enumerate(rows):
        table = read_table(row, columns=len(OXTS_FIELDS))
        if table.values.shape[0] != 1:
            raise error(row, None, f"{table.values.shape[0]} rows, expected one OXTS row")
        oxts[i] = table.values[0]
    origin_ns = int(oxts_ns[0] // _DAY_NS) * _DAY_NS
    t_oxts = (oxts_ns - origin_ns) / 1e9
    cam_file = os.path.join(date_dir, "calib_cam_to_cam.txt")
    cc = read_calib(cam_file, {"R_rect_00": 9, "P_rect_00": 12, "P_rect_01": 12, "S_rect_00": 2})
    cam_l, cam_r, baseline = _rectified_pair(cam_file, cc["P_rect_00"], cc["P_rect_01"])
    rect = np.eye(4)
    rect[:3, :3] = _rotation(cam_file, cc["R_rect_00"], "R_rect_00")
    cam_from_imu = (
        rect @ _rigid(os.path.join(date_dir, "calib_velo_to_cam.txt"))
        @ _rigid(os.path.join(date_dir, "calib_imu_to_velo.txt"))
    )  # fmt: skip
    imu_from_cam = np.linalg.inv(cam_from_imu)
    r_bc, t_bc = imu_from_cam[:3, :3], imu_from_cam[:3, 3]
    left, t_left = _raw_images(drive, "image_00", origin_ns)
    right, t_right = _raw_images(drive, "image_01", origin_ns)
    if len(left) != len(right):
        raise DataFormatError(
            f"{os.path.join(drive, 'image_01', 'data')}: {len(right)} images, but "
            f"{os.path.join(drive, 'image_00', 'data')} has {len(left)}; a stereo pair needs the "
            "same frames in both cameras"
        )
    cameras = {
        "cam0": _stream("cam0", cam_l, left, t_left, _pose(r_bc, t_bc)),
        "cam1": _stream("cam1", cam_r, right, t_right,
                        _pose(r_bc, t_bc + r_bc @ np.array([baseline, 0.0, 0.0]))),
    }  # fmt: skip
    w, h = (int(x) for x in cc["S_rect_00"][0])
    if cameras["cam0"].resolution != (w, h):
        rw, rh = cameras["cam0"].resolution
        raise error(left[0], None, f"frame 0: image {rw}x{rh}, but {cam_file}:"
                    f"{cc['S_rect_00'][1]} says S_rect_00 {w}x{h}")  # fmt: skip
    rot, pos, vel = oxts_poses(oxts)
    imu = ImuData(t_oxts, oxts[:, [_COL["wf"], _COL["wl"], _COL["wu"]]],
                  oxts[:, [_COL["af"], _COL["al"], _COL["au"]]])  # fmt: skip
    traj = Trajectory(t_oxts.copy(), pos, matrix_to_quaternion(rot))
    gt = GroundTruth(traj, velocities=vel)  # type: ignore[arg-type]  # numpy, not jax, arrays
    origin = datetime.date.fromordinal(_EPOCH + int(origin_ns // _DAY_NS)).isoformat()
    return Sequence(
        name=name or os.path.basename(drive), cameras=cameras, imu=imu, groundtruth=gt,
        stereo_pairs={"visible": ("cam0", "cam1")},
        metadata={"source": "kitti_raw", "root": drive, "calib_dir": date_dir,
                  "time_origin": f"{origin} 00:00:00", "baseline_m": baseline},
    )  # fmt: skip

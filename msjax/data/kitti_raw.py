"""KITTI raw synced + rectified drives read as a `msjax.data.sequence.Sequence` (`read_raw`).

Layout (the KITTI raw devkit, Geiger et al. IJRR 2013):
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

Public names: `read_raw`, `read_stamps`, `oxts_poses`, `OXTS_FIELDS`.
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
    open_text,
    read_table,
)
from msjax.data.kitti_calib import camera_pose, camera_stream, read_calib, rectified_pair
from msjax.data.kitti_poses import matrix_to_quaternion
from msjax.data.sequence import GroundTruth, ImuData, Sequence, Trajectory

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
    cam_l, cam_r, baseline = rectified_pair(cam_file, cc["P_rect_00"], cc["P_rect_01"])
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
        "cam0": camera_stream("cam0", cam_l, left, t_left, camera_pose(r_bc, t_bc)),
        "cam1": camera_stream("cam1", cam_r, right, t_right,
                              camera_pose(r_bc, t_bc + r_bc @ np.array([baseline, 0.0, 0.0]))),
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

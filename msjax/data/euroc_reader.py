"""EuRoC / ASL folders read: IMU and ground-truth csv files, and whole sequences with images.

The layout read is described in `msjax.data.euroc`; `msjax.data.euroc_writer` writes it.

Timestamps: `seconds = ns / 1e9` (float64 division of the int64 value) and back
`ns = round(seconds * 1e9)`, which recovers every timestamp made as `ns / 1e9` exactly.

Public names: `read_imu`, `read_groundtruth`, `read_sequence`, `seconds_from_ns`,
`ns_from_seconds`, `META_FILE`.
"""

import glob
import json
import os
import re

import numpy as np
from numpy.typing import ArrayLike

from msjax.data._text import (
    DataFormatError,
    PathLike,
    check_increasing,
    error,
    find_file,
    iter_rows,
    parse_int,
    read_table,
)
from msjax.data.euroc_calib import read_camera_yaml
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
    read_image,
)

_GT_FOLDERS = ("state_groundtruth_estimate0", "gt0")
META_FILE = "msjax.json"
"""The file of msjax's own sequence metadata in the `mav0` folder (written by `write_sequence`)."""


def seconds_from_ns(ns: ArrayLike) -> np.ndarray:
    """(n,) float64 seconds `ns / 1e9` of int64 nanoseconds."""
    return np.asarray(ns, dtype=np.int64) / 1e9


def ns_from_seconds(seconds: ArrayLike) -> np.ndarray:
    """(n,) int64 nanoseconds `round(seconds * 1e9)`; inverts `seconds_from_ns` exactly."""
    return np.round(np.asarray(seconds, dtype=np.float64) * 1e9).astype(np.int64)


def _base(root: PathLike) -> str:
    mav = os.path.join(root, "mav0")
    return mav if os.path.isdir(mav) else os.fspath(root)


def _data_file(path: PathLike, folders: tuple[str, ...]) -> str:
    """`path` itself if a file, else `data.csv[.gz]` in it or in one of `folders` below it."""
    if os.path.isfile(path):
        return os.fspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no such file or folder: {os.fspath(path)}")
    base = _base(path)
    cands = [os.path.join(base, "data.csv"), os.path.join(base, "data.csv.gz")]
    for f in folders:
        cands += [os.path.join(base, f, "data.csv"), os.path.join(base, f, "data.csv.gz")]
    return find_file(cands)


def _stamped(
    path: str, columns: int | tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    table = read_table(path, columns=columns, delimiter=",", int_columns=(0,))
    ns = table.integers[:, 0]
    check_increasing(path, ns, table.lines)
    return seconds_from_ns(ns), table.values, table.lines


def read_imu(path: PathLike) -> ImuData:
    """Read an EuRoC IMU csv into `ImuData` (seconds, rad/s, m/s², IMU frame).

    Args:
        path: the csv (`.gz` allowed), or a folder holding `data.csv[.gz]`, or a sequence root
            (with or without `mav0/`) holding `imu0/`.

    Raises:
        DataFormatError: rows without 7 finite numbers (a NaN sample is refused here, naming
            file:line; the filters skip NaN samples only when given them in memory),
            non-integer, duplicated or decreasing ns (file:line).
        FileNotFoundError: no such file or folder.
    """
    file = _data_file(path, ("imu0",))
    t, v, _ = _stamped(file, 7)
    return ImuData(t, v[:, 1:4].copy(), v[:, 4:7].copy())


def read_groundtruth(path: PathLike, *, fields: tuple[str, ...] | None = None) -> GroundTruth:
    """Read EuRoC ground truth: 17 columns (p, q wxyz, v, b_w, b_a) or 8 columns (p, q wxyz).

    Args:
        path: the csv, or a folder with `data.csv[.gz]`, or a sequence root holding
            `state_groundtruth_estimate0/` or `gt0/`.
        fields: which of "velocities", "gyro_bias", "accel_bias" of a 17-column file are real
            (the others become None); default all (msjax.json records it for written files).

    Returns:
        `GroundTruth` of body (IMU) poses in the world (Vicon/Leica) frame, numpy float64.

    Raises:
        DataFormatError: rows without 17 (or 8) finite numbers, non-increasing ns, or a
            quaternion that is zero or more than 1e-3 from unit (`Trajectory.checked`), at
            file:line.
    """
    file = _data_file(path, _GT_FOLDERS)
    t, v, lines = _stamped(file, (17, 8))
    traj = Trajectory.checked(t, v[:, 1:4], v[:, 4:8], path=file, lines=lines)
    if v.shape[1] == 8:
        return GroundTruth(traj)
    keep = ("velocities", "gyro_bias", "accel_bias") if fields is None else fields
    parts = {
        n: v[:, 8 + 3 * i : 11 + 3 * i].copy()
        for i, n in enumerate(("velocities", "gyro_bias", "accel_bias"))
    }
    vel, bw, ba = (parts[n] if n in keep else None for n in parts)
    return GroundTruth(traj, vel, bw, ba)  # type: ignore[arg-type]  # numpy, not jax, arrays


def _image_path(csv: str, number: int, folder: str, name: str) -> str:
    """`folder/name`, refusing a name that leaves `folder` (absolute, `..`, drive or NUL)."""
    parts = name.replace("\\", "/").split("/")
    if (
        "\x00" in name
        or os.path.isabs(name)
        or name.startswith(("/", "\\"))
        or os.path.splitdrive(name)[0]
        or ".." in parts
        or not name.strip()
    ):
        raise error(csv, number, f"image file name {name!r} leaves the folder {folder}")
    path = os.path.join(folder, name)
    # A symbolic link inside the folder that points outside it is refused too.
    real_folder = os.path.realpath(folder)
    if os.path.commonpath([real_folder, os.path.realpath(path)]) != real_folder:
        raise error(csv, number, f"image file {name!r} resolves outside the folder {folder}")
    return path


def _read_frames(csv: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Times (s), image paths and csv line numbers of a camera's `data.csv`.

    Every image must exist inside `camN/data/` (a file name naming another place is refused).
    """
    ns: list[int] = []
    paths: list[str] = []
    lines: list[int] = []
    folder = os.path.join(os.path.dirname(csv), "data")
    for number, fields in iter_rows(csv, columns=2, delimiter=","):
        ns.append(parse_int(csv, number, fields[0], 1))
        path = _image_path(csv, number, folder, fields[1])
        if not os.path.isfile(path):
            raise error(csv, number, f"image file {path} (frame {len(paths)}) does not exist")
        paths.append(path)
        lines.append(number)
    ns_arr = np.asarray(ns, dtype=np.int64)
    line_arr = np.asarray(lines, dtype=np.int64)
    check_increasing(csv, ns_arr, line_arr)
    return seconds_from_ns(ns_arr), paths, line_arr


def _find_groundtruth(base: str) -> str | None:
    for f in _GT_FOLDERS:
        for name in ("data.csv", "data.csv.gz"):
            if os.path.isfile(os.path.join(base, f, name)):
                return os.path.join(base, f, name)
    csvs = sorted(glob.glob(os.path.join(base, "groundtruth", "*.csv")))
    return csvs[0] if len(csvs) == 1 else None


def read_sequence(root: PathLike, *, name: str | None = None) -> Sequence:
    """Read an EuRoC/ASL folder (or one written by `write_sequence`) as a `Sequence`.

    Args:
        root: the folder holding `mav0/`, or the `mav0`-level folder itself.
        name: the sequence name; default the one in `msjax.json`, else the folder's name.

    Returns:
        `Sequence` with every `camN` folder as a camera (images loaded lazily with
        `cv2.imread(..., IMREAD_UNCHANGED)`), the IMU if `imu0/` exists, ground truth if found
        (see the module note), stereo pairs from `msjax.json` or `{"visible": ("cam0", "cam1")}`
        when both exist. A camera's modality is its YAML `modality` key, default "visible".

    Raises:
        FileNotFoundError: `root` or a required file (`camN/sensor.yaml`, `camN/data.csv`) is
            missing.
        DataFormatError: any malformed file (naming file:line, and the frame for images): a
            csv row (see `read_imu`, `read_groundtruth`), a `sensor.yaml`, `msjax.json`, an
            image name that leaves `camN/data/` (`../x`, an absolute path, a link outside) or
            names no file, a first image whose size is not the YAML resolution, the two
            cameras of a stereo pair with different frames. Images are read lazily: a frame
            that is missing, undecodable, or differs in shape or dtype from frame 0 raises
            `DataFormatError` naming the image and the frame index when it is read.
    """
    base = _base(root)
    if not os.path.isdir(base):
        raise FileNotFoundError(f"no such folder: {os.fspath(root)}")
    meta_path = os.path.join(base, META_FILE)
    meta = _read_meta(meta_path) if os.path.isfile(meta_path) else {}
    cam_dirs = sorted(
        (d for d in os.listdir(base) if re.fullmatch(r"cam\d+", d)), key=lambda d: int(d[3:])
    )
    names = meta.get("camera_names", {})
    cameras = {}
    frames: dict[str, tuple[str, np.ndarray]] = {}
    for cam in cam_dirs:
        folder = os.path.join(base, cam)
        info = read_camera_yaml(os.path.join(folder, "sensor.yaml"))
        csv = find_file([os.path.join(folder, "data.csv")])
        t, paths, lines = _read_frames(csv)
        if paths:
            first = read_image(paths[0], frame=0)
            w, h = info.resolution
            if first.shape[:2] != (h, w):
                raise DataFormatError(
                    f"{paths[0]}: frame 0: image {first.shape[1]}x{first.shape[0]}, but "
                    f"{os.path.join(folder, 'sensor.yaml')} says resolution {w}x{h}"
                )
        cam_name = names.get(cam, cam)
        frames[cam_name] = (csv, lines)
        cameras[cam_name] = CameraStream(
            name=cam_name,
            modality=info.modality or "visible",
            camera=info.camera,
            resolution=info.resolution,
            body_from_camera=info.body_from_camera,
            timestamps=t,
            images=LazyImages.from_files(paths),
            distortion=info.distortion,
        )
    imu = (
        read_imu(os.path.join(base, "imu0")) if os.path.isdir(os.path.join(base, "imu0")) else None
    )
    gt_file = _find_groundtruth(base)
    fields = meta.get("groundtruth_fields")
    gt = read_groundtruth(gt_file, fields=fields) if gt_file else None
    if "stereo_pairs" in meta:
        pairs = meta["stereo_pairs"]
        for pair, (left, right) in pairs.items():
            for cam in (left, right):
                if cam not in cameras:
                    msg = f"stereo pair {pair!r} names unknown camera {cam!r}"
                    raise error(meta_path, None, msg)
    elif "cam0" in cameras and "cam1" in cameras:
        pairs = {"visible": ("cam0", "cam1")}
    else:
        pairs = {}
    for pair, (left, right) in pairs.items():
        _check_stereo_frames(pair, cameras[left], frames[left], cameras[right], frames[right])
    default_name = os.path.basename(os.path.normpath(root))
    if default_name == "mav0":
        default_name = os.path.basename(os.path.dirname(os.path.abspath(root)))
    metadata = {"source": "euroc", "root": os.path.abspath(base), **meta.get("metadata", {})}
    if gt_file:
        metadata["groundtruth_file"] = os.path.abspath(gt_file)
    return Sequence(
        name=name or meta.get("name") or default_name,
        cameras=cameras,
        imu=imu,
        groundtruth=gt,
        stereo_pairs=pairs,
        metadata=metadata,
    )


def _check_stereo_frames(pair: str, left, left_rows, right, right_rows) -> None:
    """Refuse a stereo pair whose right camera lacks a frame of the left one, or vice versa.

    The pipelines pair stereo frames by index, so the two `data.csv` must list the same
    timestamps; the message names the file and line of the first frame without a partner.
    """
    tl, tr = np.asarray(left.timestamps), np.asarray(right.timestamps)
    (csv_l, lines_l), (csv_r, lines_r) = left_rows, right_rows
    n = min(tl.shape[0], tr.shape[0])
    differ = np.nonzero(tl[:n] != tr[:n])[0]
    if differ.size:
        k = int(differ[0])
        raise error(
            csv_r,
            int(lines_r[k]),
            f"frame {k} at {tr[k]!r} s, but {csv_l}:{int(lines_l[k])} has {tl[k]!r} s; stereo "
            f"pair {pair!r} needs the same timestamps in both cameras",
        )
    if tl.shape[0] != tr.shape[0]:
        short, long_, csv_long, lines_long = (
            (csv_r, csv_l, csv_l, lines_l) if tr.shape[0] < tl.shape[0] else
            (csv_l, csv_r, csv_r, lines_r)
        )
        raise error(
            csv_long,
            int(lines_long[n]),
            f"frame {n} has no partner: {short} has only {n} frames (stereo pair {pair!r} needs "
            f"the same frames in both cameras; {long_} has {max(tl.shape[0], tr.shape[0])})",
        )


def _read_meta(path: str) -> dict:
    """`msjax.json`, with every field `read_sequence` uses type-checked (file:line or key)."""
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise error(path, e.lineno, f"invalid JSON: {e.msg}") from None
    except (UnicodeDecodeError, RecursionError) as e:
        raise error(path, None, f"cannot be read as JSON: {type(e).__name__}") from None
    if not isinstance(meta, dict):
        raise error(path, None, f"expected a JSON object, got {type(meta).__name__}")

    def bad(key: str, want: str) -> DataFormatError:
        return error(path, None, f"{key!r} must be {want}, got {meta[key]!r:.80}")

    out: dict = {}
    if "name" in meta:
        if not isinstance(meta["name"], str):
            raise bad("name", "a string")
        out["name"] = meta["name"]
    if "camera_names" in meta:
        v = meta["camera_names"]
        if not (isinstance(v, dict) and all(isinstance(x, str) for x in v.values())):
            raise bad("camera_names", "an object of strings")
        out["camera_names"] = v
    if "groundtruth_fields" in meta:
        v = meta["groundtruth_fields"]
        allowed = ("velocities", "gyro_bias", "accel_bias")
        if not (isinstance(v, list) and all(x in allowed for x in v)):
            raise bad("groundtruth_fields", f"a list of {allowed}")
        out["groundtruth_fields"] = tuple(v)
    if "stereo_pairs" in meta:
        v = meta["stereo_pairs"]
        ok = isinstance(v, dict) and all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(c, str) for c in p)
            for p in v.values()
        )
        if not ok:
            raise bad("stereo_pairs", "an object of [left, right] camera names")
        out["stereo_pairs"] = {str(k): (p[0], p[1]) for k, p in v.items()}
    if "metadata" in meta:
        if not isinstance(meta["metadata"], dict):
            raise bad("metadata", "an object")
        out["metadata"] = meta["metadata"]
    return out

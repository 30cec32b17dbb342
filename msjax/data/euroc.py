"""EuRoC / ASL folders (Burri et al., IJRR 2016): IMU, ground truth, camera YAMLs, images; writer.

Layout read (`<root>/mav0/...`, or the same folders directly under `<root>`):
- `imu0/data.csv[.gz]`: `timestamp [ns], w_RS_S_xyz [rad/s], a_RS_S_xyz [m/s²]` (body/IMU frame S).
- `camN/data.csv` (`timestamp [ns], filename`), `camN/data/<filename>` images, `camN/sensor.yaml`
  (OpenCV `%YAML:1.0`: `T_BS` camera-to-body 4x4, `rate_hz`, `resolution`, `intrinsics`
  `[fu, fv, cu, cv]`, `distortion_coefficients` radial-tangential `[k1, k2, p1, p2]`).
- ground truth: `state_groundtruth_estimate0/data.csv` (17 columns: ns, `p_RS_R` xyz, `q_RS` wxyz,
  `v_RS_R` xyz, `b_w` xyz, `b_a` xyz; or 8 columns: ns, p, q), else `gt0/data.csv`, else the one
  csv in `groundtruth/` (OpenVINS's refined EuRoC ground truth has the same 17 columns).
- `msjax.json` (written by `write_sequence`): sequence name, stereo pairs, ground-truth fields
  present, and plain-data metadata.

Timestamps: `seconds = ns / 1e9` (float64 division of the int64 value) and back
`ns = round(seconds * 1e9)`, which recovers every timestamp made as `ns / 1e9` exactly.

Public names: `CameraInfo`, `read_imu`, `read_groundtruth`, `read_camera_yaml`, `read_sequence`,
`write_sequence`.
"""

import glob
import json
import os
import re
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike

from msjax.data._text import (
    DataFormatError,
    PathLike,
    check_increasing,
    error,
    find_file,
    format_float,
    iter_rows,
    numpy_pose,
    parse_int,
    read_table,
)
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
)
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

_GT_FOLDERS = ("state_groundtruth_estimate0", "gt0")
_META_FILE = "msjax.json"


class CameraInfo(NamedTuple):
    """A camera's `sensor.yaml`.

    Attributes:
        camera: pinhole intrinsics `(fu, fv, cu, cv)` in pixels.
        distortion: (k,) distortion coefficients (radial-tangential `[k1, k2, p1, p2]` in EuRoC).
        resolution: (width, height) pixels.
        body_from_camera: `T_BS`, camera (sensor) to body: `x_b = R x_c + t`, numpy float64.
        rate_hz: frame rate, or None when absent.
        modality: "visible" / "thermal" when the file has a `modality` key (msjax), else None.
    """

    camera: PinholeCamera
    distortion: np.ndarray
    resolution: tuple[int, int]
    body_from_camera: se3.Pose
    rate_hz: float | None
    modality: str | None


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


def _stamped(path: str, columns: int | tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    table = read_table(path, columns=columns, delimiter=",", int_columns=(0,))
    ns = table.integers[:, 0]
    check_increasing(path, ns, table.lines)
    return seconds_from_ns(ns), table.values


def read_imu(path: PathLike) -> ImuData:
    """Read an EuRoC IMU csv into `ImuData` (seconds, rad/s, m/s², IMU frame).

    Args:
        path: the csv (`.gz` allowed), or a folder holding `data.csv[.gz]`, or a sequence root
            (with or without `mav0/`) holding `imu0/`.

    Raises:
        DataFormatError: rows without 7 numbers, non-integer or non-increasing ns (file:line).
    """
    file = _data_file(path, ("imu0",))
    t, v = _stamped(file, 7)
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
    """
    file = _data_file(path, _GT_FOLDERS)
    t, v = _stamped(file, (17, 8))
    traj = Trajectory(t, v[:, 1:4].copy(), v[:, 4:8].copy())
    if v.shape[1] == 8:
        return GroundTruth(traj)
    keep = ("velocities", "gyro_bias", "accel_bias") if fields is None else fields
    parts = {
        n: v[:, 8 + 3 * i : 11 + 3 * i].copy()
        for i, n in enumerate(("velocities", "gyro_bias", "accel_bias"))
    }
    vel, bw, ba = (parts[n] if n in keep else None for n in parts)
    return GroundTruth(traj, vel, bw, ba)  # type: ignore[arg-type]  # numpy, not jax, arrays


def _yaml_error(path: str, e: Exception) -> DataFormatError:
    msg = str(e.__cause__ or e)
    m = re.search(r"\((\d+)\):\s*(.*)", msg)
    if m:
        return error(path, int(m.group(1)), f"YAML parse error: {m.group(2).strip()}")
    return error(path, None, f"YAML parse error: {msg.strip()}")


def _numbers(path: str, fs, key: str, count: int | None = None) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty() or not node.isSeq():
        raise error(path, None, f"missing or non-list key {key!r}")
    vals = []
    for i in range(node.size()):
        item = node.at(i)
        if not (item.isReal() or item.isInt()):
            raise error(path, None, f"{key!r}: element {i} is not a number")
        vals.append(item.real())
    if count is not None and len(vals) != count:
        raise error(path, None, f"{key!r}: expected {count} numbers, got {len(vals)}")
    return np.asarray(vals, dtype=np.float64)


def read_camera_yaml(path: PathLike) -> CameraInfo:
    """Read an EuRoC camera `sensor.yaml` (OpenCV `%YAML:1.0` dialect, via `cv2.FileStorage`).

    Args:
        path: the file; needs `T_BS.data` (16 numbers, row-major, camera-to-body), `intrinsics`
            `[fu, fv, cu, cv]`, `resolution` `[width, height]`; `distortion_coefficients`,
            `rate_hz` and msjax's `modality` are optional.

    Raises:
        DataFormatError: unparsable YAML (file:line) or missing/malformed keys (file).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        raise _yaml_error(path, e) from None
    try:
        if not fs.isOpened():
            raise error(path, None, "cannot be opened as OpenCV YAML (needs a %YAML:1.0 header)")
        tbs = fs.getNode("T_BS")
        if tbs.empty() or not tbs.isMap():
            raise error(path, None, "missing key 'T_BS' (a map with rows, cols, data)")
        m = _numbers(path, tbs, "data", 16).reshape(4, 4)
        if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise error(path, None, "T_BS: last row is not [0, 0, 0, 1]")
        rot = m[:3, :3]
        if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
            raise error(path, None, "T_BS: the 3x3 block is not a rotation matrix")
        k = _numbers(path, fs, "intrinsics", 4)
        res = _numbers(path, fs, "resolution", 2)
        dnode = fs.getNode("distortion_coefficients")
        dist = np.zeros(4) if dnode.empty() else _numbers(path, fs, "distortion_coefficients")
        rnode = fs.getNode("rate_hz")
        rate = None if rnode.empty() else float(rnode.real())
        mnode = fs.getNode("modality")
        modality = None if mnode.empty() else mnode.string()
    finally:
        fs.release()
    if modality not in (None, "visible", "thermal"):
        raise error(path, None, f"modality must be visible or thermal, got {modality!r}")
    return CameraInfo(
        PinholeCamera(*(float(x) for x in k)),
        dist,
        (int(res[0]), int(res[1])),
        numpy_pose(rot, m[:3, 3]),
        rate,
        modality,
    )


def _read_frames(csv: str) -> tuple[np.ndarray, list[str]]:
    ns, names, lines = [], [], []
    for number, fields in iter_rows(csv, columns=2, delimiter=","):
        ns.append(parse_int(csv, number, fields[0], 1))
        names.append(fields[1])
        lines.append(number)
    ns_arr = np.asarray(ns, dtype=np.int64)
    check_increasing(csv, ns_arr, np.asarray(lines))
    folder = os.path.join(os.path.dirname(csv), "data")
    paths = [os.path.join(folder, n) for n in names]
    for p, number in zip(paths, lines, strict=True):
        if not os.path.isfile(p):
            raise error(csv, number, f"image file {p} does not exist")
    return seconds_from_ns(ns_arr), paths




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
    """
    base = _base(root)
    if not os.path.isdir(base):
        raise FileNotFoundError(f"no such folder: {os.fspath(root)}")
    meta_path = os.path.join(base, _META_FILE)
    meta: dict = {}
    if os.path.isfile(meta_path):
        try:
            with open(meta_path, encoding="utf-8") as f:
                meta = json.load(f)
        except json.JSONDecodeError as e:
            raise error(meta_path, e.lineno, f"invalid JSON: {e.msg}") from None
    cam_dirs = sorted(
        (d for d in os.listdir(base) if re.fullmatch(r"cam\d+", d)), key=lambda d: int(d[3:])
    )
    names = {str(k): str(v) for k, v in meta.get("camera_names", {}).items()}
    cameras = {}
    for cam in cam_dirs:
        folder = os.path.join(base, cam)
        info = read_camera_yaml(os.path.join(folder, "sensor.yaml"))
        t, paths = _read_frames(find_file([os.path.join(folder, "data.csv")]))
        cameras[names.get(cam, cam)] = CameraStream(
            name=names.get(cam, cam),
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
    fields = tuple(meta["groundtruth_fields"]) if "groundtruth_fields" in meta else None
    gt = read_groundtruth(gt_file, fields=fields) if gt_file else None
    if "stereo_pairs" in meta:
        pairs = {k: (str(v[0]), str(v[1])) for k, v in meta["stereo_pairs"].items()}
    elif "cam0" in cameras and "cam1" in cameras:
        pairs = {"visible": ("cam0", "cam1")}
    else:
        pairs = {}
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


def _write_csv(path: str, header: str, ns: np.ndarray, values: np.ndarray) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        f.write(header + "\n")
        for stamp, row in zip(ns, values, strict=True):
            f.write(",".join([str(int(stamp)), *(format_float(x) for x in row)]) + "\n")


def _seq(values) -> str:
    return "[" + ", ".join(format_float(x) for x in values) + "]"


def _camera_yaml(stream: CameraStream) -> str:
    r = np.asarray(stream.body_from_camera.rotation, dtype=np.float64)
    t = np.asarray(stream.body_from_camera.translation, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    dt = np.diff(np.asarray(stream.timestamps, dtype=np.float64))
    rate = round(1.0 / float(np.median(dt)), 6) if dt.size else 0.0
    w, h = stream.resolution
    return (
        "%YAML:1.0\n"
        "sensor_type: camera\n"
        f"comment: msjax {stream.name}\n"
        "T_BS:\n  cols: 4\n  rows: 4\n"
        f"  data: {_seq(m.reshape(-1))}\n"
        f"rate_hz: {format_float(rate)}\n"
        f"resolution: [{int(w)}, {int(h)}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: {_seq(np.asarray(stream.camera, dtype=np.float64))}\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: {_seq(np.asarray(stream.distortion).reshape(-1))}\n"
        f"modality: {stream.modality}\n"
    )


def _plain(metadata) -> tuple[dict, list[str]]:
    kept, dropped = {}, []
    for k, v in metadata.items():
        try:
            json.dumps({str(k): v}, allow_nan=False)
        except (TypeError, ValueError):
            dropped.append(str(k))
        else:
            kept[str(k)] = v
    return kept, dropped


def write_sequence(sequence: Sequence, root: PathLike) -> str:
    """Write a `Sequence` as an EuRoC folder `<root>/mav0/` that `read_sequence` reads back.

    Writes `camN/data.csv` + `camN/data/<ns>.png` (8- or 16-bit PNG as the image dtype says),
    `camN/sensor.yaml` (EuRoC style plus `modality`), `imu0/data.csv` + `sensor.yaml`,
    `state_groundtruth_estimate0/data.csv` (17 columns; absent velocity/bias fields are written
    as zeros and listed as absent in `msjax.json`), and `msjax.json` (name, stereo pairs,
    ground-truth fields, JSON-serialisable metadata; keys that are not are listed under
    `dropped_metadata`). Numbers are written with `repr` precision, times as
    `ns = round(s * 1e9)`. Cameras not named `camN` are written to `cam0, cam1, ...` in order
    and their names restored by `read_sequence` (from `msjax.json`'s `camera_names`).

    Returns:
        the path of the `mav0` folder.
    """
    base = os.path.join(root, "mav0")
    os.makedirs(base, exist_ok=True)
    # EuRoC's layout needs camN folders: other names are numbered in order and restored on read.
    if all(re.fullmatch(r"cam\d+", c) for c in sequence.cameras):
        folders = {c: c for c in sequence.cameras}
    else:
        folders = {c: f"cam{i}" for i, c in enumerate(sequence.cameras)}
    for cam, stream in sequence.cameras.items():
        folder = os.path.join(base, folders[cam])
        os.makedirs(os.path.join(folder, "data"), exist_ok=True)
        ns = ns_from_seconds(stream.timestamps)
        with open(os.path.join(folder, "data.csv"), "w", encoding="utf-8") as f:
            f.write("#timestamp [ns],filename\n")
            for i, stamp in enumerate(ns):
                image = np.asarray(stream.images[i])
                if image.dtype not in (np.uint8, np.uint16):
                    raise ValueError(f"camera {cam} frame {i}: dtype {image.dtype} is not uint8/16")
                file = os.path.join(folder, "data", f"{int(stamp)}.png")
                if not cv2.imwrite(file, image):
                    raise OSError(f"cannot write {file}")
                f.write(f"{int(stamp)},{int(stamp)}.png\n")
        with open(os.path.join(folder, "sensor.yaml"), "w", encoding="utf-8") as f:
            f.write(_camera_yaml(stream))
    if sequence.imu is not None:
        imu = sequence.imu
        values = np.concatenate([np.asarray(imu.gyro), np.asarray(imu.accel)], axis=1)
        _write_csv(
            os.path.join(base, "imu0", "data.csv"),
            "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]",
            ns_from_seconds(imu.timestamps),
            values.astype(np.float64),
        )
        dt = np.diff(np.asarray(imu.timestamps, dtype=np.float64))
        rate = round(1.0 / float(np.median(dt)), 6) if dt.size else 0.0
        with open(os.path.join(base, "imu0", "sensor.yaml"), "w", encoding="utf-8") as f:
            f.write(
                "%YAML:1.0\nsensor_type: imu\ncomment: msjax imu0\nT_BS:\n  cols: 4\n  rows: 4\n"
                f"  data: {_seq(np.eye(4).reshape(-1))}\nrate_hz: {format_float(rate)}\n"
            )
    gt_fields: list[str] = []
    if sequence.groundtruth is not None:
        gt = sequence.groundtruth
        traj = gt.trajectory
        n = traj.num_poses
        cols = [np.asarray(traj.positions), np.asarray(traj.quaternions)]
        for field in ("velocities", "gyro_bias", "accel_bias"):
            value = getattr(gt, field)
            if value is not None:
                gt_fields.append(field)
            cols.append(np.zeros((n, 3)) if value is None else np.asarray(value))
        _write_csv(
            os.path.join(base, "state_groundtruth_estimate0", "data.csv"),
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
            "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
            "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
            "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]",
            ns_from_seconds(traj.timestamps),
            np.concatenate(cols, axis=1).astype(np.float64),
        )
    kept, dropped = _plain(sequence.metadata)
    meta = {
        "name": sequence.name,
        "stereo_pairs": {k: list(v) for k, v in sequence.stereo_pairs.items()},
        "camera_names": {folder: cam for cam, folder in folders.items() if folder != cam},
        "groundtruth_fields": gt_fields,
        "metadata": kept,
        "dropped_metadata": dropped,
    }
    with open(os.path.join(base, _META_FILE), "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    return base

"""EuRoC / ASL folders written: a `Sequence` as a `mav0` folder that `read_sequence` reads back.

The layout written is described in `msjax.data.euroc`.

Public names: `write_sequence`.
"""

import json
import os
import re

import cv2
import numpy as np

from msjax.data._text import PathLike, format_float
from msjax.data.euroc_reader import META_FILE, ns_from_seconds
from msjax.data.sequence import CameraStream, Sequence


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
    with open(os.path.join(base, META_FILE), "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    return base

"""Kalibr calibration files: `camchain.yaml` (cameras) and `imu.yaml` (IMU noise), read and written.

Kalibr (github.com/ethz-asl/kalibr, wiki "yaml formats") writes one top-level key per camera,
`cam0`, `cam1`, ..., each with `camera_model` (msjax takes `pinhole`), `intrinsics`
`[fu, fv, pu, pv]`, `distortion_model` (`radtan` `[k1, k2, r1, r2]` or `equidistant`
`[k1, k2, k3, k4]`), `distortion_coeffs`, `resolution` `[width, height]`, `rostopic`, and in a
camera-IMU calibration (`camchain-imucam.yaml`) `T_cam_imu` (IMU to camera, 4x4: `x_c = T x_imu`)
and `timeshift_cam_imu` (s, `t_imu = t_cam + shift`); `cam1` on also `T_cn_cnm1` (the previous
camera to this one). Its IMU file holds `accelerometer_noise_density` (m/s²/√Hz),
`accelerometer_random_walk` (m/s³/√Hz), `gyroscope_noise_density` (rad/s/√Hz),
`gyroscope_random_walk` (rad/s²/√Hz), `rostopic` and `update_rate` (Hz), under `imu0` in
Kalibr's output files (`imu0` is optional here: a flat file, as Kalibr's input `imu.yaml`, reads
the same).

msjax's conventions on top:
- The body frame is the IMU frame, so `CameraCalibration.body_from_camera = inv(T_cam_imu)`,
  with the rotation first made exactly orthonormal (the nearest rotation: Kalibr prints 8
  digits, so its matrices are rotations to ~1e-7 only; a matrix further than 1e-6 is refused).
  A camera without `T_cam_imu` takes it through `T_cn_cnm1` from the camera before it; with
  both, they must agree (1e-6), else the file is refused. `cam0` needs `T_cam_imu`.
- A camera is thermal when its entry has the extra key `modality: thermal` (Kalibr ignores keys
  it does not know; msjax writes it), visible otherwise (or with `modality: visible`).
- Stereo pairs, in camera order: the first two visible cameras are "visible", the first two
  thermal cameras "thermal", the first visible and the first thermal "multispectral".
- Only the pinhole model is read; other camera models and distortion models are refused with
  the file and camera named (`InputError`).

`read_camchain(path) -> Camchain`, `write_camchain(path, rig, ...)`, `read_imu(path) ->
KalibrImu`, `write_imu(path, noise, ...)`. The IMU noise enters the filter through the
parameter route: `VioParams.default(seq).replace(imu_noise=read_imu(path).noise)`.
"""

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from msjax.data.calibration import CameraCalibration, RigCalibration
from msjax.errors import InputError
from msjax.filters.imu import ImuNoise
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

DISTORTION_MODELS = ("radtan", "equidistant")


@dataclasses.dataclass(frozen=True)
class Camchain:
    """A Kalibr camchain as msjax's rig, with what Kalibr adds per camera.

    Attributes:
        rig: the cameras (named `cam0`, `cam1`, ...) and their stereo pairs (module note).
        rostopic: the image topic of each camera.
        timeshift: `timeshift_cam_imu` of each camera (s; 0 when absent).
        distortion_model: "radtan" or "equidistant" per camera.
    """

    rig: RigCalibration
    rostopic: Mapping[str, str]
    timeshift: Mapping[str, float]
    distortion_model: Mapping[str, str]


@dataclasses.dataclass(frozen=True)
class KalibrImu:
    """A Kalibr IMU file: the noise densities, the topic and the rate."""

    noise: ImuNoise
    rostopic: str
    update_rate: float


def _yaml():
    import yaml

    return yaml


def _load(path: str | os.PathLike) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            data = _yaml().safe_load(f)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    except _yaml().YAMLError as e:
        raise InputError(f"{path}: not YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of cameras or IMU fields")
    return data


def _numbers(path, where: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {where} must be numbers, got {value!r}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: {where} must be {shape} finite numbers, got {value!r}")
    return arr


def _rigid(path, where: str, value: Any) -> np.ndarray:
    t = _numbers(path, where, value, (4, 4))
    r = t[:3, :3]
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and np.linalg.det(r) > 0
            and np.allclose(t[3], [0, 0, 0, 1])):  # fmt: skip
        raise InputError(f"{path}: {where} is not a rigid transform")
    # Kalibr prints 8 digits, so R is orthonormal to ~1e-7 only: take the nearest rotation.
    u, _, vt = np.linalg.svd(r)
    t[:3, :3] = u @ vt
    return t


def read_camchain(path: str | os.PathLike) -> Camchain:
    """Read a Kalibr `camchain.yaml` / `camchain-imucam.yaml` (module note).

    Raises:
        InputError: unreadable or malformed file, a non-pinhole camera, an unknown distortion
            model, no `T_cam_imu` to start from, or `T_cam_imu` and `T_cn_cnm1` that disagree.
    """
    data = _load(path)
    names = sorted((k for k in data if k.startswith("cam") and k[3:].isdigit()),
                   key=lambda k: int(k[3:]))  # fmt: skip
    if not names:
        raise InputError(f"{path}: no cameras (keys cam0, cam1, ...)")
    cams: dict[str, CameraCalibration] = {}
    topics, shifts, models = {}, {}, {}
    previous: np.ndarray | None = None
    for name in names:
        entry = data[name]
        if not isinstance(entry, dict):
            raise InputError(f"{path}: {name} must be a mapping")
        where = f"{name}"
        if entry.get("camera_model", "pinhole") != "pinhole":
            raise InputError(f"{path}: {where}: camera_model {entry['camera_model']!r} is not "
                             "supported (pinhole only)")  # fmt: skip
        model = entry.get("distortion_model", "radtan")
        if model not in DISTORTION_MODELS:
            raise InputError(f"{path}: {where}: distortion_model {model!r} is not one of "
                             f"{', '.join(DISTORTION_MODELS)}")  # fmt: skip
        fu, fv, pu, pv = _numbers(path, f"{where}.intrinsics", entry.get("intrinsics"), (4,))
        dist = _numbers(path, f"{where}.distortion_coeffs", entry.get("distortion_coeffs",
                                                                       [0, 0, 0, 0]), (4,))
        w, h = _numbers(path, f"{where}.resolution", entry.get("resolution"), (2,))
        if w < 1 or h < 1 or w != int(w) or h != int(h):
            raise InputError(f"{path}: {where}.resolution must be two positive integers")
        t_cam_imu = None
        if "T_cam_imu" in entry:
            t_cam_imu = _rigid(path, f"{where}.T_cam_imu", entry["T_cam_imu"])
        if "T_cn_cnm1" in entry and previous is not None:
            chained = _rigid(path, f"{where}.T_cn_cnm1", entry["T_cn_cnm1"]) @ previous
            if t_cam_imu is None:
                t_cam_imu = chained
            elif not np.allclose(chained, t_cam_imu, atol=1e-6):
                raise InputError(f"{path}: {where}: T_cam_imu and T_cn_cnm1 disagree by "
                                 f"{np.abs(chained - t_cam_imu).max():.2e}")  # fmt: skip
        if t_cam_imu is None:
            raise InputError(f"{path}: {where} has no T_cam_imu (and no T_cn_cnm1 to "
                             "chain): a camera-IMU calibration (camchain-imucam.yaml) is "
                             "needed")  # fmt: skip
        previous = t_cam_imu
        modality = entry.get("modality", "visible")
        if modality not in ("visible", "thermal"):
            raise InputError(f"{path}: {where}.modality must be visible or thermal")
        body_from_camera = se3.inverse(se3.from_matrix(jnp.asarray(t_cam_imu)))
        cams[name] = CameraCalibration(
            name, modality, PinholeCamera(float(fu), float(fv), float(pu), float(pv)),
            (int(w), int(h)), body_from_camera,
            distortion=dist, distortion_model=model,
        )  # fmt: skip
        topics[name] = str(entry.get("rostopic", f"/{name}/image_raw"))
        shifts[name] = float(_numbers(path, f"{where}.timeshift_cam_imu",
                                      entry.get("timeshift_cam_imu", 0.0), ()))  # fmt: skip
        models[name] = model
    return Camchain(RigCalibration(cams, stereo_pairs(cams)), topics, shifts, models)


def stereo_pairs(cams: Mapping[str, CameraCalibration]) -> dict[str, tuple[str, str]]:
    """The stereo pairs of cameras in order (module note): visible, thermal, multispectral."""
    visible = [n for n, c in cams.items() if c.modality == "visible"]
    thermal = [n for n, c in cams.items() if c.modality == "thermal"]
    pairs: dict[str, tuple[str, str]] = {}
    if len(visible) >= 2:
        pairs["visible"] = (visible[0], visible[1])
    if len(thermal) >= 2:
        pairs["thermal"] = (thermal[0], thermal[1])
    if visible and thermal:
        pairs["multispectral"] = (visible[0], thermal[0])
    return pairs


def _matrix(pose: se3.Pose) -> list:
    return np.asarray(se3.as_matrix(pose), dtype=np.float64).tolist()


def write_camchain(
    path: str | os.PathLike,
    rig: RigCalibration,
    *,
    rostopic: Mapping[str, str] | None = None,
    timeshift: Mapping[str, float] | None = None,
) -> list[str]:
    """Write `rig`'s cameras as a Kalibr `camchain-imucam.yaml`, in the rig's camera order.

    The cameras become `cam0`, `cam1`, ... (returned, in order), each with `T_cam_imu`,
    `T_cn_cnm1` from the second on, `timeshift_cam_imu`, `rostopic` (default
    `/<camera name>/image_raw`) and msjax's `modality` key. Stereo pairs are not written: read
    back, they follow the rule of the module note (so write the rig's pairs' cameras first).
    """
    out: dict[str, Any] = {}
    keys = [f"cam{i}" for i in range(len(rig.cameras))]
    previous = None
    for key, (name, cam) in zip(keys, rig.cameras.items(), strict=True):
        t_cam_imu = se3.inverse(cam.body_from_camera)
        entry: dict[str, Any] = {
            "camera_model": "pinhole",
            "intrinsics": [float(np.asarray(v)) for v in cam.camera],
            "distortion_model": cam.distortion_model,
            "distortion_coeffs": [float(v) for v in np.asarray(cam.distortion).reshape(-1)],
            "resolution": [int(v) for v in cam.resolution],
            "T_cam_imu": _matrix(t_cam_imu),
            "timeshift_cam_imu": float((timeshift or {}).get(name, 0.0)),
            "rostopic": (rostopic or {}).get(name, f"/{name}/image_raw"),
            "modality": cam.modality,
        }
        if previous is not None:
            entry["T_cn_cnm1"] = _matrix(se3.compose(t_cam_imu, se3.inverse(previous)))
        previous = t_cam_imu
        out[key] = entry
    with open(path, "w", encoding="utf-8") as f:
        _yaml().safe_dump(out, f, default_flow_style=None, sort_keys=False)
    return keys


_IMU_KEYS = {
    "accel_noise_density": "accelerometer_noise_density",
    "accel_bias_random_walk": "accelerometer_random_walk",
    "gyro_noise_density": "gyroscope_noise_density",
    "gyro_bias_random_walk": "gyroscope_random_walk",
}


def read_imu(path: str | os.PathLike) -> KalibrImu:
    """Read a Kalibr IMU file (flat, or under `imu0`; module note)."""
    data = _load(path)
    entry = data.get("imu0", data)
    if not isinstance(entry, dict):
        raise InputError(f"{path}: imu0 must be a mapping")
    values = {}
    for field, key in _IMU_KEYS.items():
        if key not in entry:
            raise InputError(f"{path}: missing {key}")
        v = float(_numbers(path, key, entry[key], ()))
        if v < 0:
            raise InputError(f"{path}: {key} must be >= 0, got {v}")
        values[field] = v
    rate = float(_numbers(path, "update_rate", entry.get("update_rate", 200.0), ()))
    if rate <= 0:
        raise InputError(f"{path}: update_rate must be > 0, got {rate}")
    return KalibrImu(ImuNoise(**values), str(entry.get("rostopic", "/imu0")), rate)


def write_imu(
    path: str | os.PathLike, noise: ImuNoise, *, rostopic: str = "/imu0", update_rate: float = 200.0
) -> None:
    """Write `noise` as a Kalibr IMU file (flat, as Kalibr's input `imu.yaml`)."""
    out: dict[str, Any] = {key: float(getattr(noise, field)) for field, key in _IMU_KEYS.items()}
    out.update(rostopic=rostopic, update_rate=float(update_rate))
    with open(path, "w", encoding="utf-8") as f:
        _yaml().safe_dump(out, f, default_flow_style=None, sort_keys=False)

"""EuRoC / ASL camera calibration: a camera's `sensor.yaml` (OpenCV `%YAML:1.0`) as `CameraInfo`.

The keys read are listed in `msjax.data.euroc` (the layout) and `read_camera_yaml`.

Public names: `CameraInfo`, `read_camera_yaml`.
"""

import math
import os
import re
from typing import NamedTuple

import cv2
import numpy as np

from msjax.data._text import DataFormatError, PathLike, error, numpy_pose
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera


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


def _yaml_error(path: str, e: Exception) -> DataFormatError:
    msg = " ".join(str(e.__cause__ or e).split())  # one line, as the command line prints it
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
    out = np.asarray(vals, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise error(path, None, f"{key!r}: non-finite value in {out.tolist()}")
    return out


def read_camera_yaml(path: PathLike) -> CameraInfo:
    """Read an EuRoC camera `sensor.yaml` (OpenCV `%YAML:1.0` dialect, via `cv2.FileStorage`).

    Args:
        path: the file; needs `T_BS.data` (16 numbers, row-major, camera-to-body), `intrinsics`
            `[fu, fv, cu, cv]`, `resolution` `[width, height]`; `distortion_coefficients`,
            `rate_hz` and msjax's `modality` are optional.

    Raises:
        DataFormatError: unparsable YAML (file:line) or missing/malformed keys (file): every
            number must be finite, `T_BS` a rigid transform (rotation to 1e-6), `fu, fv > 0`,
            the resolution two positive integers, `rate_hz` positive.
        FileNotFoundError: no such file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        raise _yaml_error(path, e) from None
    try:
        return _camera_info(path, fs)
    except (cv2.error, SystemError) as e:
        raise _yaml_error(path, e) from None
    finally:
        fs.release()


def _camera_info(path: str, fs) -> CameraInfo:
    if not fs.isOpened():
        raise error(path, None, "cannot be opened as OpenCV YAML (needs a %YAML:1.0 header)")
    tbs = fs.getNode("T_BS")
    if tbs.empty() or not tbs.isMap():
        raise error(path, None, "missing key 'T_BS' (a map with rows, cols, data)")
    m = _numbers(path, tbs, "data", 16).reshape(4, 4)
    if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise error(path, None, "T_BS: last row is not [0, 0, 0, 1]")
    rot = m[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):
        not_rotation = not (np.abs(rot.T @ rot - np.eye(3)).max() <= 1e-6) or np.linalg.det(rot) < 0
    if not_rotation:
        raise error(path, None, "T_BS: the 3x3 block is not a rotation matrix")
    k = _numbers(path, fs, "intrinsics", 4)
    if not (k[0] > 0 and k[1] > 0):
        raise error(path, None, f"intrinsics: focal lengths must be > 0, got {k.tolist()}")
    res = _numbers(path, fs, "resolution", 2)
    if not np.all((res >= 1) & (res <= 1e6) & (res == np.round(res))):
        raise error(path, None, f"resolution must be two positive integers, got {res.tolist()}")
    dnode = fs.getNode("distortion_coefficients")
    dist = np.zeros(4) if dnode.empty() else _numbers(path, fs, "distortion_coefficients")
    rnode = fs.getNode("rate_hz")
    rate = None
    if not rnode.empty():
        rate = float(rnode.real()) if (rnode.isReal() or rnode.isInt()) else float("nan")
        if not (math.isfinite(rate) and rate > 0):
            raise error(path, None, "rate_hz must be a positive number")
    mnode = fs.getNode("modality")
    modality = None if mnode.empty() else (mnode.string() if mnode.isString() else "<not text>")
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

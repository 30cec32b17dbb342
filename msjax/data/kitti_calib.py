"""KITTI calibration text files, and the stereo-camera pieces both KITTI folder readers share.

`read_calib` reads the devkit's `KEY: numbers` files (`calib.txt`, `calib_cam_to_cam.txt`,
`calib_imu_to_velo.txt`, ...); `rectified_pair`, `camera_pose` and `camera_stream` turn the
rectified projections and image lists into the `CameraStream`s of `kitti_odometry.read_odometry`
and `kitti_raw.read_raw`.

Public names: `read_calib`, `rectified_pair`, `camera_pose`, `camera_stream`.
"""

import re

import numpy as np

from msjax.data._text import PathLike, error, numpy_pose, open_text
from msjax.data.sequence import CameraStream, LazyImages, read_image
from msjax.geometry.camera import PinholeCamera

_KEY = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)")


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


def rectified_pair(path: str, p_left, p_right) -> tuple[PinholeCamera, PinholeCamera, float]:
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


def camera_pose(rotation=None, translation=(0.0, 0.0, 0.0)):
    """`body_from_camera` of a camera stream (numpy float64; default identity rotation)."""
    return numpy_pose(np.eye(3) if rotation is None else rotation, np.asarray(translation))


def camera_stream(name: str, camera, paths: list[str], times: np.ndarray, body_from_camera):
    """A "visible" `CameraStream` of image files, read lazily (frame 0 now, for the resolution)."""
    first = read_image(paths[0], frame=0)
    return CameraStream(
        name=name, modality="visible", camera=camera,
        resolution=(int(first.shape[1]), int(first.shape[0])),
        body_from_camera=body_from_camera, timestamps=times,
        images=LazyImages.from_files(paths), distortion=np.zeros(4),
    )  # fmt: skip

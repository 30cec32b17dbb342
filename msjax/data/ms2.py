"""MS2, the KAIST Multi-Spectral Stereo driving data set (Shin, Park, Kweon, CVPR 2023).

Layout implemented (from the data set's `readme.txt` and its official data loader
`dataloader/MS2_dataset.py`, github.com/UkcheolShin/MS2-MultiSpectralStereoDataset, and a public
dump of one `calib.npy`; not checked against a downloaded sequence, which is unavailable here):

    <root>/sync_data/<seq>/rgb/img_left/NNNNNN.png, rgb/img_right/NNNNNN.png   (visible, rectified)
    <root>/sync_data/<seq>/thr/img_left/NNNNNN.png, thr/img_right/NNNNNN.png   (thermal, 16-bit)
    <root>/sync_data/<seq>/nir/...                                            (not read)
    <root>/sync_data/<seq>/calib.npy      a pickled dict (np.load(allow_pickle=True).item())
    <root>/odom/<seq>/rgb/NNNNNN.txt      4x4 pose of the left rgb camera w.r.t. its first frame

`calib.npy` keys used: `K_rgbL`, `K_rgbR`, `K_thrL`, `K_thrR` (3x3, rectified); `R_rgbR`,
`T_rgbR`, `R_thrR`, `T_thrR` (left-to-right, `x_R = R x_L + T`, T in millimetres); `R_nir2rgb`,
`T_nir2rgb`, `R_nir2thr`, `T_nir2thr`, `R_nir2imu`, `T_nir2imu` (NIR-left to rgb-left / thr-left /
IMU, same convention, mm). The body frame is the IMU; when `R_nir2imu` is missing it is the NIR
left camera. UNCERTAIN: the direction of the `*2*` transforms is read as the official loader
uses them (`ext_NIR2RGB = [R_nir2rgb | T_nir2rgb]` maps NIR points to RGB), and the `odom`
poses as camera-to-first-camera (the loader calls them "absolute pose w.r.t. first image").
NOT READ: `gps_imu/data/*.txt` (its field layout is not documented in the sources above), so
`imu` is None; `lidar/`, `proj_depth/`. MS2 ships no per-frame timestamps in the documented
layout: time is `frame index / rate_hz` (frame index when `rate_hz` is None).
`calib.npy` is a pickled dict, but it is never unpickled as such (DESIGN.md §15): a restricted
unpickler rebuilds only numpy arrays, numpy scalars and plain containers, so a crafted file (a
`__reduce__` that calls `os.system`) is refused with `DataFormatError` and runs nothing.

Public names: `read_sequence`.
"""

import io
import os
import pickle

import numpy as np

from msjax.data._text import DataFormatError, PathLike, error, numpy_pose, read_table
from msjax.data.kitti import matrix_to_quaternion
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    LazyImages,
    Sequence,
    Trajectory,
    read_image,
)
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

_MODALITIES = (("rgb", "visible"), ("thr", "thermal"))




def _pngs(folder: str) -> list[str]:
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no such folder: {folder}")
    names = sorted(n for n in os.listdir(folder) if n.endswith(".png"))
    if not names:
        raise DataFormatError(f"{folder}: no .png images")
    return names


def _matrix(calib: dict, path: str, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in calib:
        raise error(path, None, f"missing key {key!r}")
    try:
        m = np.asarray(calib[key], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise error(path, None, f"{key!r} is not numeric: {type(calib[key]).__name__}") from None
    if m.size != int(np.prod(shape)):
        raise error(path, None, f"{key!r} has shape {m.shape}, expected {shape}")
    if not np.all(np.isfinite(m)):
        raise error(path, None, f"{key!r} has non-finite values")
    m = m.reshape(shape)
    if key.startswith("R_"):
        with np.errstate(over="ignore", invalid="ignore"):
            ok = np.abs(m.T @ m - np.eye(3)).max() <= 1e-4 and np.linalg.det(m) > 0
        if not ok:
            raise error(path, None, f"{key!r} is not a rotation matrix (to 1e-4)")
    if key.startswith("K_") and not (m[0, 0] > 0 and m[1, 1] > 0):
        raise error(path, None, f"{key!r}: focal lengths must be > 0")
    return m


def _transform(calib: dict, path: str, r_key: str, t_key: str) -> np.ndarray:
    """4x4 homogeneous transform from a rotation key and a translation key in millimetres."""
    m = np.eye(4)
    m[:3, :3] = _matrix(calib, path, r_key, (3, 3))
    m[:3, 3] = _matrix(calib, path, t_key, (3,)) * 1e-3
    return m


def _pose(m: np.ndarray) -> se3.Pose:
    return numpy_pose(m[:3, :3], m[:3, 3])


def _pinhole(k: np.ndarray) -> PinholeCamera:
    return PinholeCamera(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))


try:  # numpy 2 (numpy 1 pickles name numpy.core.multiarray: both map here)
    from numpy._core import multiarray as _MULTIARRAY
except ImportError:  # numpy 1
    from numpy.core import multiarray as _MULTIARRAY  # type: ignore[no-redef]


def _latin1_encode(text, encoding="latin1"):
    """`_codecs.encode` as Python 2-era pickles use it for bytes: latin-1 text only."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is allowed for latin-1 text only")
    return text.encode("latin1")


class _CalibUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays, numpy scalars and plain containers, and nothing else.

    `find_class` is the only way a pickle reaches code; it answers only the names numpy's
    array pickling uses (`_reconstruct`, `ndarray`, `dtype`, `scalar`; either numpy 1's
    `numpy.core` or numpy 2's `numpy._core` module path) and containers, so a pickle naming
    `os.system`, `builtins.eval` or anything else is refused before it is called.
    """

    _NUMPY = {"_reconstruct", "scalar"}
    _ALLOWED = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("builtins", "dict"): dict,
        ("builtins", "list"): list,
        ("builtins", "tuple"): tuple,
        ("builtins", "complex"): complex,
        ("collections", "OrderedDict"): dict,
        ("_codecs", "encode"): _latin1_encode,
    }

    def find_class(self, module, name):
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name in self._NUMPY:
            return getattr(_MULTIARRAY, name)  # the one implementation behind both paths
        if (module, name) in self._ALLOWED:
            return self._ALLOWED[(module, name)]
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def _read_npy(path: str):
    """The object stored in a `.npy` file, unpickling object arrays with `_CalibUnpickler`."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
        if not dtype.hasobject:
            f.seek(0)
            return np.load(f, allow_pickle=False)
        payload = f.read()
    obj = _CalibUnpickler(io.BytesIO(payload)).load()
    if isinstance(obj, np.ndarray) and obj.shape == () and obj.dtype.hasobject:
        return obj.item()
    return obj


def _load_calib(path: str) -> dict:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    try:
        calib = _read_npy(path)
    except pickle.UnpicklingError as e:
        raise error(path, None, f"not a plain calibration pickle: {e}") from None
    except Exception as e:  # noqa: BLE001
        # Malformed pickle or .npy bytes raise many types (EOFError, ValueError, TypeError,
        # KeyError, struct.error, MemoryError...) from numpy's and pickle's reconstructors.
        raise error(path, None, f"cannot be read as a .npy file: {type(e).__name__}: {e}") from None
    if not isinstance(calib, dict):
        raise error(path, None, f"expected a pickled dict, got {type(calib).__name__}")
    return calib


def _read_odom(folder: str, names: list[str]) -> np.ndarray | None:
    files = [os.path.join(folder, n[:-4] + ".txt") for n in names]
    if not os.path.isdir(folder) or not all(os.path.isfile(f) for f in files):
        return None
    mats = []
    for f in files:
        table = read_table(f, columns=(4, 16))
        if table.values.size != 16:
            raise error(f, None, f"expected a 4x4 pose (16 numbers), got {table.values.size}")
        m = table.values.reshape(4, 4)
        with np.errstate(over="ignore", invalid="ignore"):
            rot_err = np.abs(m[:3, :3].T @ m[:3, :3] - np.eye(3)).max()
            ok = rot_err <= 1e-4 and np.linalg.det(m[:3, :3]) > 0
        if not ok or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise error(f, None, "not a rigid 4x4 pose (rotation to 1e-4, last row 0 0 0 1)")
        mats.append(m)
    return np.stack(mats)


def read_sequence(root: PathLike, seq: str, *, rate_hz: float | None = None) -> Sequence:
    """Read one MS2 sequence (rgb and thermal stereo pairs, calibration, odometry).

    Args:
        root: the MS2 folder holding `sync_data/` (and optionally `odom/`).
        seq: the sequence folder name, e.g. "_2021-08-06-11-23-45".
        rate_hz: frame rate used to turn frame indices into seconds; None: time = frame index.

    Returns:
        `Sequence` with cameras "visible_left", "visible_right", "thermal_left",
        "thermal_right" (images lazily loaded as stored: 8-bit rgb, 16-bit thermal),
        stereo pairs "visible" and "thermal", `body_from_camera` relative to the IMU (module
        note), and ground truth from `odom/<seq>/rgb` when present: body (IMU) poses in the world
        frame defined as the body frame at the first frame, `T_wb(k) = T_bc T_c0ck T_cb`.

    Raises:
        FileNotFoundError: `calib.npy` or an image folder is missing.
        DataFormatError: `calib.npy` not a plain pickled dict of arrays (a pickle naming any
            other code is refused, nothing is run), calib keys missing, non-finite, of the
            wrong shape, rotations that are not rotations; image folders empty or with
            different left/right names, a first image that cannot be decoded; an odometry
            file that is not a rigid 4x4 pose. Later frames are read lazily: one that cannot
            be decoded or differs from frame 0 raises `DataFormatError` naming file and frame.
    """
    root = os.fspath(root)
    sync = os.path.join(root, "sync_data", seq)
    calib_path = os.path.join(sync, "calib.npy")
    calib = _load_calib(calib_path)
    if "R_nir2imu" in calib:
        body_from_nir = _transform(calib, calib_path, "R_nir2imu", "T_nir2imu")
    else:
        body_from_nir = np.eye(4)
    cameras: dict[str, CameraStream] = {}
    pairs: dict[str, tuple[str, str]] = {}
    first_names: list[str] = []
    body_from_rgb = np.eye(4)
    for key, modality in _MODALITIES:
        left_dir = os.path.join(sync, key, "img_left")
        right_dir = os.path.join(sync, key, "img_right")
        names = _pngs(left_dir)
        if _pngs(right_dir) != names:
            raise DataFormatError(f"{left_dir} and {right_dir} hold different file names")
        left_from_nir = _transform(calib, calib_path, f"R_nir2{key}", f"T_nir2{key}")
        body_from_left = body_from_nir @ np.linalg.inv(left_from_nir)
        right_from_left = _transform(calib, calib_path, f"R_{key}R", f"T_{key}R")
        body_from_right = body_from_left @ np.linalg.inv(right_from_left)
        if key == "rgb":
            first_names, body_from_rgb = names, body_from_left
        n = len(names)
        t = np.arange(n, dtype=np.float64) / (1.0 if rate_hz is None else float(rate_hz))
        for side, folder, k_key, body_from_cam in (
            ("left", left_dir, f"K_{key}L", body_from_left),
            ("right", right_dir, f"K_{key}R", body_from_right),
        ):
            paths = [os.path.join(folder, f) for f in names]
            h, w = read_image(paths[0], frame=0).shape[:2]
            cam = f"{modality}_{side}"
            cameras[cam] = CameraStream(
                name=cam,
                modality=modality,
                camera=_pinhole(_matrix(calib, calib_path, k_key, (3, 3))),
                resolution=(int(w), int(h)),
                body_from_camera=_pose(body_from_cam),
                timestamps=t,
                images=LazyImages.from_files(paths),
            )
        pairs[modality] = (f"{modality}_left", f"{modality}_right")
    odom = _read_odom(os.path.join(root, "odom", seq, "rgb"), first_names)
    gt = None
    if odom is not None:
        cam_from_body = np.linalg.inv(body_from_rgb)
        world_from_body = body_from_rgb[None] @ odom @ cam_from_body[None]
        t = cameras["visible_left"].timestamps
        gt = GroundTruth(
            Trajectory.checked(
                t,
                world_from_body[:, :3, 3],
                matrix_to_quaternion(world_from_body[:, :3, :3]),
                name=os.path.join(root, "odom", seq, "rgb"),
            )
        )
    return Sequence(
        name=seq,
        cameras=cameras,
        imu=None,
        groundtruth=gt,
        stereo_pairs=pairs,
        metadata={
            "source": "ms2",
            "root": os.path.abspath(root),
            "time_source": "frame index" if rate_hz is None else f"frame index / {rate_hz} Hz",
            "frames": [f[:-4] for f in first_names],
        },
    )

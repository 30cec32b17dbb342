"""Containers for recorded or simulated data: `Trajectory`, `ImuData`, `CameraStream`, `Sequence`.

`Trajectory` and `ImuData` are pytrees of arrays (they go into `jit`); `CameraStream` and
`Sequence` are plain frozen dataclasses at the Python boundary that hold numpy arrays and load
images lazily, one frame at a time. Frames (DESIGN.md §2): world z-up; `T_wb` body (IMU) to world;
each camera's extrinsic is `T_bc`, camera to body (IMU): `x_b = R_bc x_c + t_bc`.
"""

import dataclasses
import os
from collections.abc import Callable, Mapping
from collections.abc import Sequence as SequenceOf
from typing import NamedTuple

import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.data.calibration import CameraCalibration, Frame, RigCalibration
from msjax.errors import DataFormatError, InputError
from msjax.geometry import quaternion, se3
from msjax.geometry.camera import PinholeCamera, StereoRig
from msjax.kinematics import Trajectory


class ImuData(NamedTuple):
    """IMU samples in the IMU (body) frame.

    Attributes:
        timestamps: (n,) seconds, strictly increasing.
        gyro: (n, 3) angular rate `w_m`, rad/s.
        accel: (n, 3) specific force `a_m`, m/s² (reads +9.81 upwards at rest).
    """

    timestamps: Float[ArrayLike, " n"]
    gyro: Float[ArrayLike, "n 3"]
    accel: Float[ArrayLike, "n 3"]

    @property
    def num_samples(self) -> int:
        """Number of samples n (`len()` would count the three fields of the tuple)."""
        return int(np.shape(self.timestamps)[0])


class GroundTruth(NamedTuple):
    """Ground-truth body (IMU) states; fields that a source lacks are `None`.

    Attributes:
        trajectory: body-to-world poses.
        velocities: (n, 3) world-frame velocity, m/s, or None.
        gyro_bias: (n, 3) rad/s, or None.
        accel_bias: (n, 3) m/s², or None.
    """

    trajectory: Trajectory
    velocities: Float[Array, "n 3"] | None = None
    gyro_bias: Float[Array, "n 3"] | None = None
    accel_bias: Float[Array, "n 3"] | None = None


class LazyImages:
    """A read-only, indexable sequence of images produced on demand by `load(i)`.

    `len(images)` frames; `images[i]` calls `load(i)` (reading a file or rendering a frame)
    every time, so a long sequence never sits in memory. Negative indices count from the end;
    an index out of range is a programming error (`IndexError`), a frame that cannot be read
    or does not match the others is bad data (`DataFormatError`, see `from_files`).
    """

    def __init__(self, load: Callable[[int], np.ndarray], length: int):
        if length < 0:
            raise ValueError(f"length must be >= 0, got {length}")
        self._load = load
        self._length = int(length)

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, index: int | np.integer) -> np.ndarray:
        i = int(index)
        if i < 0:
            i += self._length
        if not 0 <= i < self._length:
            raise IndexError(f"frame {index} out of range for {self._length} frames")
        return self._load(i)

    def __iter__(self):
        return (self[i] for i in range(self._length))

    @classmethod
    def from_files(
        cls,
        paths: SequenceOf[str],
        *,
        shape: tuple[int, ...] | None = None,
        dtype: np.dtype | type | None = None,
    ) -> "LazyImages":
        """Images read from `paths` on access, at their stored bit depth (`read_image`).

        Every frame must match `shape` and `dtype` (each default: those of the first frame
        read, so one odd frame anywhere in the sequence is caught); a frame that is missing,
        cannot be decoded or differs raises `DataFormatError` naming the file and the frame
        index when it is read.
        """
        paths = list(paths)
        want: dict[str, object] = {
            "shape": None if shape is None else tuple(shape),
            "dtype": None if dtype is None else np.dtype(dtype),
        }

        def load(i: int) -> np.ndarray:
            image = read_image(paths[i], frame=i)
            if want["shape"] is None or want["dtype"] is None:
                # The reference frame: frame 0 (read once), so every frame is compared with it.
                first = image if i == 0 else read_image(paths[0], frame=0)
                if want["shape"] is None:
                    want["shape"] = first.shape
                if want["dtype"] is None:
                    want["dtype"] = first.dtype
            if image.shape != want["shape"] or image.dtype != want["dtype"]:
                raise DataFormatError(
                    f"{paths[i]}: frame {i}: image {image.shape} {image.dtype}, expected "
                    f"{want['shape']} {want['dtype']} (as the sequence's other frames)"
                )
            return image

        return cls(load, len(paths))


def read_image(path: str, *, frame: int | None = None) -> np.ndarray:
    """An image file at its stored bit depth and channels (8- or 16-bit PNG, BMP, ...).

    Raises `DataFormatError` naming the file (and `frame`, when given) if it is missing or
    cannot be decoded.
    """
    import cv2

    which = "" if frame is None else f" (frame {frame})"
    if not os.path.isfile(path):
        raise DataFormatError(f"{path}: image file{which} does not exist")
    try:
        image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    except (cv2.error, SystemError) as e:
        raise DataFormatError(f"{path}: image{which} cannot be decoded: {e}") from None
    if image is None:
        raise DataFormatError(f"{path}: image{which} cannot be decoded")
    return image


@dataclasses.dataclass(frozen=True)
class CameraStream:
    """One camera: calibration, frame timestamps and lazily loaded images.

    Attributes:
        name, modality, camera, resolution, body_from_camera, distortion: the calibration, as
            in `msjax.data.calibration.CameraCalibration` (`calibration` gives it alone).
        timestamps: (n,) seconds.
        images: (n) frames; uint8 for visible, uint8 or uint16 for thermal.
    """

    name: str
    modality: str
    camera: PinholeCamera
    resolution: tuple[int, int]
    body_from_camera: se3.Pose
    timestamps: np.ndarray
    images: LazyImages
    distortion: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(4))

    def __post_init__(self):
        self.calibration  # noqa: B018 (validates the modality)
        if len(self.images) != len(self.timestamps):
            raise InputError(
                f"camera {self.name}: {len(self.images)} images but "
                f"{len(self.timestamps)} timestamps"
            )

    @property
    def calibration(self) -> CameraCalibration:
        """The camera's calibration, without its frames."""
        return CameraCalibration(
            self.name, self.modality, self.camera, self.resolution, self.body_from_camera,
            self.distortion,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Sequence:
    """A recording: cameras, IMU, optional ground truth, and which cameras form stereo pairs.

    Attributes:
        name: sequence name (e.g. "traj1-none-empty", "V1_01_easy").
        cameras: camera streams by name.
        imu: IMU samples, or None.
        groundtruth: body (IMU) ground truth, or None.
        stereo_pairs: by configuration name, the (left, right) camera names, e.g.
            `{"visible": ("cam0", "cam1"), "thermal": ("cam2", "cam3")}`.
        metadata: free-form facts (source, seed, interference intervals, ...).
    """

    name: str
    cameras: Mapping[str, CameraStream]
    imu: ImuData | None = None
    groundtruth: GroundTruth | None = None
    stereo_pairs: Mapping[str, tuple[str, str]] = dataclasses.field(default_factory=dict)
    metadata: Mapping[str, object] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for pair, (left, right) in self.stereo_pairs.items():
            for cam in (left, right):
                if cam not in self.cameras:
                    raise InputError(f"stereo pair {pair!r} names unknown camera {cam!r}")

    @property
    def rig(self) -> RigCalibration:
        """The calibration of the cameras and their stereo pairs (what the front-end takes)."""
        cams = {name: stream.calibration for name, stream in self.cameras.items()}
        return RigCalibration(cams, dict(self.stereo_pairs))

    @property
    def num_frames(self) -> int:
        """Frames of the shortest camera stream (0 without cameras)."""
        return min((len(c.images) for c in self.cameras.values()), default=0)

    def frame(self, k: int, cameras: SequenceOf[str] | None = None) -> Frame:
        """Frame k of the named cameras (default: all), each image read once."""
        names = list(self.cameras) if cameras is None else list(cameras)
        for name in names:
            if name not in self.cameras:
                raise InputError(f"sequence {self.name!r} has no camera {name!r}")
        return Frame(int(k), {name: self.cameras[name].images[k] for name in names})

    def stereo_rig(self, pair: str) -> StereoRig:
        """The `StereoRig` of a stereo pair, from the two cameras' extrinsics."""
        left, right = (self.cameras[c] for c in self.stereo_pairs[pair])
        right_from_left = se3.compose(se3.inverse(right.body_from_camera), left.body_from_camera)
        return StereoRig(left.camera, right.camera, right_from_left)


def poses_at(
    trajectory: Trajectory, times: np.ndarray, *, tolerance: float = 1e-6
) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """`trajectory`'s poses at `times`: positions linear and orientations slerped between the
    samples around each time, a time within `tolerance` (s) of a sample taking it exactly.

    Returns:
        `(poses at times, lo, frac)`: per time the sample index below it and the fraction
        toward the next, to interpolate other per-sample fields the same way.

    Raises:
        ValueError: times outside the trajectory's span (by more than `tolerance`).
    """
    t = np.asarray(trajectory.timestamps, np.float64)
    p = np.asarray(trajectory.positions, np.float64)
    q = np.asarray(trajectory.quaternions, np.float64)
    times = np.asarray(times, np.float64)
    if times[0] < t[0] - tolerance or times[-1] > t[-1] + tolerance:
        raise ValueError(f"ground truth covers {t[0]:.6f}..{t[-1]:.6f} s, frames "
                         f"{times[0]:.6f}..{times[-1]:.6f} s")  # fmt: skip
    hi = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    lo = hi - 1
    frac = np.clip((times - t[lo]) / np.maximum(t[hi] - t[lo], 1e-12), 0.0, 1.0)
    frac = np.where(np.abs(times - t[lo]) <= tolerance, 0.0, frac)
    frac = np.where(np.abs(times - t[hi]) <= tolerance, 1.0, frac)
    pos = p[lo] + frac[:, None] * (p[hi] - p[lo])
    if np.all((frac == 0.0) | (frac == 1.0)):
        quat = np.where((frac == 0.0)[:, None], q[lo], q[hi])
    else:
        quat = np.asarray(quaternion.slerp(q[lo], q[hi], frac))
    return Trajectory(times, pos, quat), lo, frac


def _subset(images: LazyImages, keep: np.ndarray) -> LazyImages:
    """The frames `keep` of `images`, still loaded lazily."""

    def load(i: int) -> np.ndarray:
        return images[int(keep[i])]

    return LazyImages(load, int(keep.size))


def imu_at_frames(seq: Sequence, camera: str, *, tolerance: float = 1e-6) -> Sequence:
    """`seq` with an IMU sample at every frame time of `camera`, as the filter needs
    (`msjax.vio.frames.prepare`: frames lie on IMU samples).

    A frame time within `tolerance` (s) of an IMU sample keeps that sample (a synthetic or a
    hardware-synchronised recording is returned as it is). Elsewhere a sample is inserted,
    its gyro and accelerometer linear between the two around it, as OpenVINS and VINS-Mono
    interpolate the IMU at a camera time. Frames outside the IMU's time span are dropped, from
    each camera (they have no IMU to propagate with). What was done is counted in
    `metadata["imu_at_frames"]` (`{"inserted", "frames_dropped"}`, the latter over all cameras).

    Raises:
        ValueError: no IMU, an unknown camera, or no frame inside the IMU's span.
    """
    if seq.imu is None:
        raise ValueError(f"sequence {seq.name!r} has no IMU")
    if camera not in seq.cameras:
        raise ValueError(f"sequence {seq.name!r} has no camera {camera!r}")
    t = np.asarray(seq.imu.timestamps, np.float64)
    frames = np.asarray(seq.cameras[camera].timestamps, np.float64)
    inside = (frames >= t[0] - tolerance) & (frames <= t[-1] + tolerance)
    if not inside.any():
        raise ValueError(f"sequence {seq.name!r}: no frame of {camera} lies within the IMU's "
                         f"{t[0]:.6f}..{t[-1]:.6f} s")  # fmt: skip
    cameras, dropped = dict(seq.cameras), 0
    for name, cam in seq.cameras.items():
        own = np.asarray(cam.timestamps, np.float64)
        keep = np.flatnonzero((own >= t[0] - tolerance) & (own <= t[-1] + tolerance))
        if keep.size < own.size:
            dropped += own.size - keep.size
            cameras[name] = dataclasses.replace(
                cam, timestamps=own[keep], images=_subset(cam.images, keep)
            )
    times = frames[inside]
    j = np.clip(np.searchsorted(t, times), 0, t.size - 1)
    near = np.minimum(np.abs(t[j] - times), np.abs(t[np.maximum(j - 1, 0)] - times))
    new = np.unique(times[near > tolerance])
    gyro, accel = np.asarray(seq.imu.gyro, np.float64), np.asarray(seq.imu.accel, np.float64)
    if new.size:
        hi = np.clip(np.searchsorted(t, new), 1, t.size - 1)
        lo = hi - 1
        w = ((new - t[lo]) / (t[hi] - t[lo]))[:, None]
        at = np.concatenate([t, new])
        order = np.argsort(at, kind="stable")
        gyro = np.concatenate([gyro, gyro[lo] + w * (gyro[hi] - gyro[lo])])[order]
        accel = np.concatenate([accel, accel[lo] + w * (accel[hi] - accel[lo])])[order]
        t = at[order]
    meta = {**seq.metadata, "imu_at_frames": {"inserted": int(new.size),
                                              "frames_dropped": int(dropped)}}
    return dataclasses.replace(seq, cameras=cameras, imu=ImuData(t, gyro, accel), metadata=meta)

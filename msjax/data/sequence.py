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

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.data._text import DataFormatError
from msjax.errors import InputError
from msjax.geometry import quaternion, se3
from msjax.geometry.camera import PinholeCamera, StereoRig

QUATERNION_TOL = 1e-3
"""Largest `| |q| - 1 |` of a trajectory row that `Trajectory.checked` accepts (printing to 6-7
digits, as TUM and EuRoC files do, drifts by ~1e-7; a hand-typed `0.7071` by ~1e-5); a larger
deviation, a zero or a non-finite quaternion is refused, naming the row."""


class Trajectory(NamedTuple):
    """Poses `T_wb` of a body b in a world frame w at increasing timestamps.

    A pytree of arrays (numpy or JAX), so it passes through `jit` and `vmap`.

    Attributes:
        timestamps: (n,) seconds, strictly increasing.
        positions: (n, 3) `p_wb`, the body origin in the world frame (metres).
        quaternions: (n, 4) `q_wb`, Hamilton `[w, x, y, z]`, body-to-world rotation.
    """

    timestamps: Float[ArrayLike, " n"]
    positions: Float[ArrayLike, "n 3"]
    quaternions: Float[ArrayLike, "n 4"]

    @classmethod
    def checked(
        cls,
        timestamps: ArrayLike,
        positions: ArrayLike,
        quaternions: ArrayLike,
        *,
        path: str | os.PathLike | None = None,
        lines: ArrayLike | None = None,
        name: str = "trajectory",
    ) -> "Trajectory":
        """A validated trajectory of numpy float64 arrays, from rows read or built by hand.

        Checks shapes `(n,)`, `(n, 3)`, `(n, 4)`, finite values, strictly increasing times, and
        quaternions within `QUATERNION_TOL` of unit norm (a zero, a non-finite or a
        far-from-unit quaternion is no rotation and is refused). Accepted rows are kept as
        given, not renormalised, so a file reads back exactly as printed; the consumers
        (`to_matrix` via `metrics`, `eval`) normalise. The plain
        constructor checks nothing (it also builds pytrees inside `jit`); loaders and callers
        at the Python boundary use this one.

        Args:
            timestamps, positions, quaternions: the rows (seconds, metres, `[w, x, y, z]`).
            path, lines: the file and the (n,) 1-based line of each row, for the message:
                then a `DataFormatError` "<path>:<line>: ..."; else `InputError` naming
                `name` and the 0-based row.

        Raises:
            DataFormatError (with `path`) or InputError: the first bad row.
        """
        t = np.asarray(timestamps, dtype=np.float64)
        p = np.asarray(positions, dtype=np.float64)
        q = np.asarray(quaternions, dtype=np.float64)
        n = t.shape[0] if t.ndim == 1 else -1
        if t.ndim != 1 or p.shape != (n, 3) or q.shape != (n, 4):
            raise InputError(
                f"{os.fspath(path) if path is not None else name}: shapes {t.shape}, {p.shape}, "
                f"{q.shape} are not (n,), (n, 3), (n, 4)"
            )
        line_of = None if lines is None else np.asarray(lines).reshape(-1)

        def fail(i: int, message: str) -> InputError:
            if path is not None:
                where = f"{os.fspath(path)}:{int(line_of[i])}" if line_of is not None else (
                    f"{os.fspath(path)}: row {i}"
                )
                return DataFormatError(f"{where}: {message}")
            return InputError(f"{name} row {i}: {message}")

        finite = np.isfinite(t) & np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
        if not finite.all():
            raise fail(int(np.argmin(finite)), "non-finite value")
        if n > 1 and np.any(t[1:] <= t[:-1]):
            i = int(np.argmax(t[1:] <= t[:-1])) + 1
            kind = "duplicated" if t[i] == t[i - 1] else "decreasing"
            raise fail(i, f"{kind} timestamp {t[i]!r} after {t[i - 1]!r}")
        with np.errstate(over="ignore", invalid="ignore"):
            big = np.max(np.abs(q), axis=1, initial=0.0)
            norm = big * np.linalg.norm(q / np.where(big > 0, big, 1.0)[:, None], axis=1)
        bad = ~(np.abs(norm - 1.0) <= QUATERNION_TOL)
        if bad.any():
            i = int(np.argmax(bad))
            what = "zero" if norm[i] == 0 else f"norm {float(norm[i])!r}, not unit (to 1e-3)"
            raise fail(i, f"quaternion {q[i].tolist()} is {what}: no rotation")
        return cls(t.copy(), p.copy(), q.copy())

    @property
    def num_poses(self) -> int:
        """Number of poses n (`len()` would count the three fields of the tuple)."""
        return int(np.shape(self.timestamps)[0])

    @property
    def rotations(self) -> Float[Array, "n 3 3"]:
        """(n, 3, 3) rotation matrices `R_wb`."""
        return quaternion.to_matrix(self.quaternions)

    def poses(self) -> se3.Pose:
        """The poses as an `se3.Pose` batch (body-to-world: `x_w = R x_b + p`)."""
        return se3.Pose(self.rotations, jnp.asarray(self.positions))

    @classmethod
    def from_poses(cls, timestamps, poses: se3.Pose) -> "Trajectory":
        """Build from timestamps and body-to-world `se3.Pose`s."""
        return cls(
            jnp.asarray(timestamps),
            jnp.asarray(poses.translation),
            quaternion.from_matrix(poses.rotation),
        )

    @classmethod
    def from_matrices(cls, timestamps, matrices) -> "Trajectory":
        """Build from timestamps and (n, 4, 4) body-to-world homogeneous matrices."""
        return cls.from_poses(timestamps, se3.from_matrix(jnp.asarray(matrices)))

    def as_matrices(self) -> Float[Array, "n 4 4"]:
        """(n, 4, 4) body-to-world homogeneous matrices."""
        return se3.as_matrix(self.poses())

    def to_numpy(self) -> "Trajectory":
        """A copy with numpy float64 arrays (for writers and printing)."""
        return Trajectory(*(np.asarray(x, dtype=np.float64) for x in self))

    def slice(self, start: int, stop: int | None = None) -> "Trajectory":
        """Poses `start:stop` (Python slicing semantics)."""
        return Trajectory(*(np.asarray(x)[start:stop] for x in self))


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

    def __getitem__(self, index: int) -> np.ndarray:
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
        name: e.g. "cam0", "visible_left", "thermal_right".
        modality: "visible" or "thermal".
        camera: pinhole intrinsics (of the images as stored).
        resolution: (width, height) in pixels.
        body_from_camera: `T_bc`, camera to body (IMU) frame.
        timestamps: (n,) seconds.
        images: (n) frames; uint8 for visible, uint8 or uint16 for thermal.
        distortion: radial-tangential coefficients `[k1, k2, p1, p2]` (zeros if rectified).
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
        if self.modality not in ("visible", "thermal"):
            raise InputError(f"camera {self.name}: modality must be visible or thermal")
        if len(self.images) != len(self.timestamps):
            raise InputError(
                f"camera {self.name}: {len(self.images)} images but "
                f"{len(self.timestamps)} timestamps"
            )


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

    def stereo_rig(self, pair: str) -> StereoRig:
        """The `StereoRig` of a stereo pair, from the two cameras' extrinsics."""
        left, right = (self.cameras[c] for c in self.stereo_pairs[pair])
        right_from_left = se3.compose(se3.inverse(right.body_from_camera), left.body_from_camera)
        return StereoRig(left.camera, right.camera, right_from_left)

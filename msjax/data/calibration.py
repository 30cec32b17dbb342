"""What the vision front-end takes: a rig's calibration (`CameraCalibration`, `RigCalibration`)
and the images of one instant (`Frame`), with no recording around them.

A `Sequence` gives both (`Sequence.rig`, `Sequence.frame(k)`); so will a ROS bag read with a
Kalibr calibration, or a live camera driver. Frames (DESIGN.md §2): each camera's extrinsic is
`T_bc`, camera to body (IMU): `x_b = R_bc x_c + t_bc`.
"""

import dataclasses
from collections.abc import Mapping

import numpy as np

from msjax.errors import InputError
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

MODALITIES = ("visible", "thermal")


@dataclasses.dataclass(frozen=True)
class CameraCalibration:
    """One camera's calibration.

    Attributes:
        name: e.g. "cam0", "visible_left", "thermal_right".
        modality: "visible" or "thermal".
        camera: pinhole intrinsics (of the images as stored).
        resolution: (width, height) in pixels.
        body_from_camera: `T_bc`, camera to body (IMU) frame.
        distortion: the 4 coefficients of `distortion_model` (zeros if rectified).
        distortion_model: "radtan" (radial-tangential `[k1, k2, p1, p2]`, OpenCV's and EuRoC's)
            or "equidistant" (fisheye `[k1, k2, k3, k4]`, Kalibr's name for OpenCV's fisheye).
    """

    name: str
    modality: str
    camera: PinholeCamera
    resolution: tuple[int, int]
    body_from_camera: se3.Pose
    distortion: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(4))
    distortion_model: str = "radtan"

    def __post_init__(self):
        if self.modality not in MODALITIES:
            raise InputError(f"camera {self.name}: modality must be visible or thermal")
        if self.distortion_model not in ("radtan", "equidistant"):
            raise InputError(f"camera {self.name}: distortion_model must be radtan or "
                             f"equidistant, got {self.distortion_model!r}")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class RigCalibration:
    """The calibration of a camera rig: cameras by name and the stereo pairs they form.

    Attributes:
        cameras: `CameraCalibration` by camera name.
        stereo_pairs: by pair name ("visible", "thermal", "multispectral"), the (left, right)
            camera names.
    """

    cameras: Mapping[str, CameraCalibration]
    stereo_pairs: Mapping[str, tuple[str, str]] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name, calib in self.cameras.items():
            if not isinstance(calib, CameraCalibration):
                raise InputError(
                    f"camera {name!r} must be a CameraCalibration, got {type(calib).__name__}"
                )
        for pair, (left, right) in self.stereo_pairs.items():
            for cam in (left, right):
                if cam not in self.cameras:
                    raise InputError(f"stereo pair {pair!r} names unknown camera {cam!r}")

    def pair(self, name: str) -> tuple[CameraCalibration, CameraCalibration]:
        """The (left, right) calibrations of stereo pair `name` (`InputError` if absent)."""
        if name not in self.stereo_pairs:
            raise InputError(f"the rig has no stereo pair {name!r}: {sorted(self.stereo_pairs)}")
        left, right = self.stereo_pairs[name]
        return self.cameras[left], self.cameras[right]


@dataclasses.dataclass(frozen=True)
class Frame:
    """The images of one instant, by camera name.

    Attributes:
        index: the frame's number in its stream; the front-end caches its work on a frame by
            this number, so two frames with the same index must hold the same images.
        images: by camera name, the image as stored (uint8 visible, uint8 or uint16 thermal).
    """

    index: int
    images: Mapping[str, np.ndarray]

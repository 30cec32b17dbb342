"""Tests of msjax/data/calibration.py: the rig's calibration and the frames the front-end takes,
and how a `Sequence` gives them (`Sequence.rig`, `Sequence.frame`)."""

import numpy as np
import pytest

from msjax.data import CameraCalibration, Frame, RigCalibration
from msjax.errors import InputError
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera
from tests.vision import plane_sequence


def _calib(name: str, modality: str = "visible", x: float = 0.0) -> CameraCalibration:
    pose = se3.Pose(np.eye(3), np.array([x, 0.0, 0.0]))
    return CameraCalibration(name, modality, PinholeCamera(400.0, 400.0, 320.0, 240.0),
                             (640, 480), pose)  # fmt: skip


def test_rig_validates_and_gives_pairs(unchecked):
    rig = RigCalibration({"a": _calib("a"), "b": _calib("b", x=0.1)}, {"visible": ("a", "b")})
    left, right = rig.pair("visible")
    assert (left.name, right.name) == ("a", "b")
    np.testing.assert_array_equal(left.distortion, np.zeros(4))
    with pytest.raises(InputError, match="no stereo pair 'thermal'"):
        rig.pair("thermal")
    with pytest.raises(InputError, match="unknown camera 'c'"):
        RigCalibration({"a": _calib("a")}, {"visible": ("a", "c")})
    with unchecked(), pytest.raises(InputError, match="must be a CameraCalibration"):
        RigCalibration({"a": "cam0"})  # type: ignore[dict-item]
    with pytest.raises(InputError, match="modality"):
        _calib("a", modality="infrared")


def test_sequence_gives_its_rig_and_frames():
    seq = plane_sequence(frames=2)
    rig = seq.rig
    assert set(rig.cameras) == set(seq.cameras)
    assert dict(rig.stereo_pairs) == dict(seq.stereo_pairs)
    for name, stream in seq.cameras.items():
        calib = rig.cameras[name]
        assert calib.modality == stream.modality and calib.resolution == stream.resolution
        assert calib.camera == stream.camera and calib.body_from_camera is stream.body_from_camera
    assert seq.num_frames == 2
    frame = seq.frame(1, ["visible_left", "thermal_left"])
    assert isinstance(frame, Frame) and frame.index == 1
    assert list(frame.images) == ["visible_left", "thermal_left"]
    np.testing.assert_array_equal(frame.images["thermal_left"],
                                  seq.cameras["thermal_left"].images[1])  # fmt: skip
    assert set(seq.frame(0).images) == set(seq.cameras)
    with pytest.raises(InputError, match="no camera 'cam9'"):
        seq.frame(0, ["cam9"])

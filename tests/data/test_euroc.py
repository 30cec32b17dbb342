"""EuRoC/ASL reader and writer: exact round trip of a synthetic 4-camera sequence, real files."""

import dataclasses
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.data import CameraStream, GroundTruth, ImuData, LazyImages, Sequence, Trajectory
from msjax.data._text import DataFormatError
from msjax.data.euroc import (
    read_camera_yaml,
    read_groundtruth,
    read_imu,
    read_sequence,
    write_sequence,
)
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera


def _synthetic(rng):
    t0 = 1403715273262142976
    cams = {}
    specs = [
        ("cam0", "visible", np.uint8, (24, 32)),
        ("cam1", "visible", np.uint8, (24, 32)),
        ("cam2", "thermal", np.uint16, (12, 16)),
        ("cam3", "thermal", np.uint16, (12, 16)),
    ]
    frame_ns = t0 + np.arange(5) * 50_000_000 + rng.integers(0, 1000, 5)
    for k, (name, modality, dtype, (h, w)) in enumerate(specs):
        images = [
            rng.integers(0, np.iinfo(dtype).max, (h, w), endpoint=True).astype(dtype)
            for _ in range(5)
        ]
        rot = Rotation.random(random_state=k).as_matrix()
        cams[name] = CameraStream(
            name=name,
            modality=modality,
            camera=PinholeCamera(*rng.uniform(10, 40, 4).tolist()),
            resolution=(w, h),
            body_from_camera=se3.Pose(rot, rng.normal(size=3)),
            timestamps=frame_ns / 1e9,  # the simulator's convention
            images=LazyImages(lambda i, im=images: im[i], 5),
            distortion=rng.normal(size=4) * 1e-3,
        )
    imu_t = (t0 + np.arange(50) * 5_000_000) / 1e9
    imu = ImuData(imu_t, rng.normal(size=(50, 3)), rng.normal(size=(50, 3)))
    q = Rotation.random(50, random_state=9).as_quat(scalar_first=True)
    gt = GroundTruth(
        Trajectory(imu_t, rng.normal(size=(50, 3)), q),
        rng.normal(size=(50, 3)),
        rng.normal(size=(50, 3)),
        rng.normal(size=(50, 3)),
    )
    return Sequence(
        "synthetic",
        cams,
        imu,
        gt,
        {"visible": ("cam0", "cam1"), "thermal": ("cam2", "cam3")},
        {"seed": 0, "rooms": ["a", "b"], "callable": print},
    )


def test_round_trip_identical(tmp_path, rng):
    seq = _synthetic(rng)
    write_sequence(seq, tmp_path)
    back = read_sequence(tmp_path)
    assert back.name == "synthetic"
    assert dict(back.stereo_pairs) == {"visible": ("cam0", "cam1"), "thermal": ("cam2", "cam3")}
    assert back.metadata["seed"] == 0 and "callable" not in back.metadata
    for name, cam in seq.cameras.items():
        got = back.cameras[name]
        assert got.modality == cam.modality and got.resolution == cam.resolution
        np.testing.assert_array_equal(got.timestamps, cam.timestamps)  # ns / 1e9 exactly
        assert tuple(got.camera) == tuple(cam.camera)
        np.testing.assert_array_equal(got.distortion, cam.distortion)
        np.testing.assert_array_equal(got.body_from_camera.rotation, cam.body_from_camera.rotation)
        np.testing.assert_array_equal(
            got.body_from_camera.translation, cam.body_from_camera.translation
        )
        for i in range(5):
            a, b = got.images[i], cam.images[i]
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
    for a, b in zip(seq.imu, back.imu, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(seq.groundtruth.trajectory, back.groundtruth.trajectory, strict=True):
        np.testing.assert_array_equal(a, b)
    for f in ("velocities", "gyro_bias", "accel_bias"):
        np.testing.assert_array_equal(getattr(seq.groundtruth, f), getattr(back.groundtruth, f))


def test_camera_names_other_than_camN_are_restored(tmp_path, rng):
    seq = _synthetic(rng)
    rename = {"cam0": "visible_left", "cam1": "visible_right", "cam2": "thermal_left",
              "cam3": "thermal_right"}
    cams = {rename[k]: dataclasses.replace(v, name=rename[k]) for k, v in seq.cameras.items()}
    pairs = {
        "visible": ("visible_left", "visible_right"),
        "thermal": ("thermal_left", "thermal_right"),
    }
    named = dataclasses.replace(seq, cameras=cams, stereo_pairs=pairs)
    base = write_sequence(named, tmp_path)
    assert sorted(os.listdir(base)) == [
        "cam0", "cam1", "cam2", "cam3", "imu0", "msjax.json", "state_groundtruth_estimate0"
    ]
    back = read_sequence(tmp_path)
    assert list(back.cameras) == list(cams) and dict(back.stereo_pairs) == pairs
    for name, cam in cams.items():
        assert back.cameras[name].name == name and back.cameras[name].modality == cam.modality
        np.testing.assert_array_equal(back.cameras[name].images[2], cam.images[2])


def test_groundtruth_8_columns_and_missing_fields(tmp_path, rng):
    p = tmp_path / "gt.csv"
    p.write_text("#t,p,q\n1000000000,1,2,3,1,0,0,0\n2000000000,1,2,3,1,0,0,0\n")
    gt = read_groundtruth(p)
    assert gt.velocities is None and gt.trajectory.num_poses == 2
    np.testing.assert_array_equal(gt.trajectory.timestamps, [1.0, 2.0])


def test_bad_files(tmp_path):
    p = tmp_path / "data.csv"
    p.write_text("#h\n100,1,2,3,4,5,6\n100,1,2,3,4,5,6\n")
    with pytest.raises(DataFormatError, match=r"data\.csv:3: duplicated"):
        read_imu(p)
    y = tmp_path / "sensor.yaml"
    y.write_text("%YAML:1.0\nT_BS:\n  cols: 4\n  data: [1, 2,\n  foo: [3\n")
    with pytest.raises(DataFormatError, match=r"sensor\.yaml:\d+: YAML parse error"):
        read_camera_yaml(y)
    y.write_text("%YAML:1.0\nintrinsics: [1, 2, 3, 4]\nresolution: [5, 6]\n")
    with pytest.raises(DataFormatError, match=r"sensor\.yaml: missing key 'T_BS'"):
        read_camera_yaml(y)


def test_real_euroc_v101(shared_data):
    seq = read_sequence(shared_data / "euroc_v101_stereo")
    assert dict(seq.stereo_pairs) == {"visible": ("cam0", "cam1")}
    for name in ("cam0", "cam1"):
        cam = seq.cameras[name]
        assert len(cam.images) == 10 and cam.resolution == (752, 480)
        img = cam.images[9]
        assert img.shape == (480, 752) and img.dtype == np.uint8
    np.testing.assert_array_equal(seq.cameras["cam0"].timestamps, seq.cameras["cam1"].timestamps)
    assert seq.cameras["cam0"].timestamps[0] == 1403715273262142976 / 1e9
    cam0 = read_camera_yaml(shared_data / "euroc_v101_stereo" / "cam0" / "sensor.yaml")
    assert tuple(cam0.camera) == (458.654, 457.296, 367.215, 248.375) and cam0.rate_hz == 20.0
    np.testing.assert_array_equal(
        cam0.body_from_camera.translation, [-0.0216401454975, -0.064676986768, 0.00981073058949]
    )
    np.testing.assert_array_equal(
        seq.cameras["cam1"].body_from_camera.translation,
        [-0.0198435579556, 0.0453689425024, 0.00786212447038],
    )
    assert seq.imu.num_samples == 29120
    assert np.median(np.diff(seq.imu.timestamps)) == pytest.approx(0.005, abs=1e-6)  # 200 Hz
    gt = seq.groundtruth
    assert gt.trajectory.num_poses == 2895 and gt.accel_bias is not None
    np.testing.assert_array_equal(
        gt.trajectory.quaternions[0], [0.069433, -0.824237, -0.106942, -0.551702]
    )


def test_real_euroc_v102(shared_data):
    d = shared_data / "euroc_v102_imu_gt"
    imu = read_imu(d / "imu0_data.csv")
    assert imu.num_samples == 7999
    assert np.median(np.diff(imu.timestamps)) == pytest.approx(0.005, abs=1e-6)  # 200 Hz
    np.testing.assert_array_equal(imu.accel[0], [9.218251, 0.3023717083, -3.1544724167])
    gt = read_groundtruth(d / "gt0_data.csv")
    assert gt.trajectory.num_poses == 3340
    np.testing.assert_array_equal(gt.gyro_bias[0], [-0.002153, 0.020744, 0.075806])
    full = read_groundtruth(shared_data / "evo_fixtures" / "V102_groundtruth.csv")
    assert full.trajectory.num_poses == 16702
    np.testing.assert_array_equal(full.trajectory.positions[0], [0.515356, 1.996773, 0.971104])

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


# --------------------------------------------------------------------------- malformed folders


def _tiny(root, frames=4):
    """A small 2-camera EuRoC folder (8x6 uint8 images, IMU, ground truth); its mav0 path."""
    rng = np.random.default_rng(0)
    t = (1_000_000_000 + np.arange(frames) * 50_000_000) / 1e9
    images = [rng.integers(0, 255, (6, 8), dtype=np.uint8) for _ in range(frames)]
    cams = {
        c: CameraStream(c, "visible", PinholeCamera(10.0, 10.0, 4.0, 3.0), (8, 6),
                        se3.Pose(np.eye(3), np.zeros(3)), t,
                        LazyImages(lambda i: images[i], frames))
        for c in ("cam0", "cam1")
    }  # fmt: skip
    imu_t = (1_000_000_000 + np.arange(10) * 5_000_000) / 1e9
    imu = ImuData(imu_t, rng.normal(size=(10, 3)), rng.normal(size=(10, 3)))
    gt = GroundTruth(Trajectory(imu_t, np.zeros((10, 3)), np.tile([1.0, 0, 0, 0], (10, 1))))
    return write_sequence(Sequence("tiny", cams, imu, gt, {"visible": ("cam0", "cam1")}), root)


def _read_rows(path):
    with open(path, encoding="utf-8") as f:
        return f.read().splitlines()


def _rewrite_line(path, line, text):
    rows = _read_rows(path)
    rows[line - 1] = text
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(rows) + "\n")


def test_malformed_image_is_named_with_its_frame(tmp_path):
    import cv2

    base = _tiny(tmp_path)
    data = os.path.join(base, "cam0", "data")
    names = sorted(os.listdir(data))
    cv2.imwrite(os.path.join(data, names[2]), np.zeros((7, 8), np.uint8))  # wrong size
    with open(os.path.join(data, names[3]), "wb") as f:
        f.write(b"\x89PNG not really")  # undecodable
    images = read_sequence(tmp_path).cameras["cam0"].images
    images[1]
    with pytest.raises(DataFormatError, match=rf"{names[2]}: frame 2: image \(7, 8\)"):
        images[2]
    with pytest.raises(DataFormatError, match=rf"{names[3]}: image \(frame 3\) cannot be decoded"):
        images[3]
    # Frame 0 is checked against sensor.yaml's resolution at load.
    cv2.imwrite(os.path.join(data, names[0]), np.zeros((6, 9), np.uint8))
    with pytest.raises(DataFormatError, match="frame 0: image 9x6, but .*resolution 8x6"):
        read_sequence(tmp_path)


def test_missing_image_names_csv_line(tmp_path):
    base = _tiny(tmp_path)
    data = os.path.join(base, "cam1", "data")
    os.remove(os.path.join(data, sorted(os.listdir(data))[1]))
    with pytest.raises(DataFormatError, match=r"cam1/data\.csv:3: image file .* \(frame 1\)"):
        read_sequence(tmp_path)


def test_shorter_right_camera_names_the_unpaired_frame(tmp_path):
    base = _tiny(tmp_path)
    csv = os.path.join(base, "cam1", "data.csv")
    rows = _read_rows(csv)
    with open(csv, "w", encoding="utf-8") as f:
        f.write("\n".join(rows[:-1]) + "\n")  # cam1 lacks the last frame
    with pytest.raises(DataFormatError, match=r"cam0/data\.csv:5: frame 3 has no partner"):
        read_sequence(tmp_path)
    _rewrite_line(csv, 2, rows[1].replace("1000000000,", "1000000001,", 1).split(",")[0]
                  + ",1000000000.png")  # fmt: skip
    with pytest.raises(DataFormatError, match=r"cam1/data\.csv:2: frame 0 at"):
        read_sequence(tmp_path)


@pytest.mark.parametrize(
    "text",
    [b"\x00\xff\xfe garbage", b"%YAML:1.0\nT_BS: [1, 2\n", b"%YAML:1.0\nT_BS: 3\n",
     b"%YAML:1.0\nT_BS:\n  data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n"
     b"intrinsics: [.nan, 1, 1, 1]\nresolution: [8, 6]\n",
     b"%YAML:1.0\nT_BS:\n  data: [2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n"],
    ids=["bytes", "unclosed", "not a map", "nan intrinsics", "not a rotation"],
)
def test_garbage_sensor_yaml(tmp_path, text):
    base = _tiny(tmp_path)
    with open(os.path.join(base, "cam0", "sensor.yaml"), "wb") as f:
        f.write(text)
    with pytest.raises(DataFormatError, match=r"cam0/sensor\.yaml"):
        read_sequence(tmp_path)


@pytest.mark.parametrize(
    ("row", "message"),
    [("1000005000,nan,0,0,0,0,0", r"imu0/data\.csv:3: non-finite value 'nan' in column 2"),
     ("1000000000,0,0,0,0,0,0", r"imu0/data\.csv:3: duplicated timestamp"),
     ("999999999,0,0,0,0,0,0", r"imu0/data\.csv:3: decreasing timestamp"),
     ("1000005000,0,0,0,0,0", r"imu0/data\.csv:3: expected 7 columns, got 6")],
    ids=["nan", "duplicated", "decreasing", "truncated"],
)
def test_bad_imu_row_names_file_and_line(tmp_path, row, message):
    base = _tiny(tmp_path)
    _rewrite_line(os.path.join(base, "imu0", "data.csv"), 3, row)
    with pytest.raises(DataFormatError, match=message):
        read_sequence(tmp_path)


@pytest.mark.parametrize("name", ["../../../../etc/passwd", "/etc/passwd", "..\\x.png",
                                  "sub/../../x.png"])
def test_image_name_leaving_the_dataset_is_refused(tmp_path, name):
    base = _tiny(tmp_path)
    _rewrite_line(os.path.join(base, "cam0", "data.csv"), 3, f"1000050000,{name}")
    with pytest.raises(DataFormatError, match=r"cam0/data\.csv:3: image file name .* leaves"):
        read_sequence(tmp_path)


def test_image_link_leaving_the_dataset_is_refused(tmp_path):
    base = _tiny(tmp_path)
    outside = tmp_path / "outside.png"
    outside.write_bytes(b"secret")
    os.symlink(outside, os.path.join(base, "cam0", "data", "link.png"))
    _rewrite_line(os.path.join(base, "cam0", "data.csv"), 3, "1000050000,link.png")
    with pytest.raises(DataFormatError, match=r"cam0/data\.csv:3: .* resolves outside"):
        read_sequence(tmp_path)


def test_zero_quaternion_groundtruth_row_names_line(tmp_path):
    base = _tiny(tmp_path)
    gt = os.path.join(base, "state_groundtruth_estimate0", "data.csv")
    row = _read_rows(gt)[4].split(",")
    row[4:8] = ["0", "0", "0", "0"]
    _rewrite_line(gt, 5, ",".join(row))
    with pytest.raises(DataFormatError, match=r"data\.csv:5: quaternion .* is zero"):
        read_sequence(tmp_path)


@pytest.mark.parametrize(
    "meta", ["[1, 2]", '{"stereo_pairs": {"v": ["cam0", "cam9"]}}', '{"stereo_pairs": 3}',
             '{"camera_names": {"cam0": 5}}', '{"groundtruth_fields": ["x"]}', '{"name": 1',
             '{"metadata": []}'],
)
def test_bad_msjax_json(tmp_path, meta):
    base = _tiny(tmp_path)
    with open(os.path.join(base, "msjax.json"), "w", encoding="utf-8") as f:
        f.write(meta)
    with pytest.raises(DataFormatError, match=r"msjax\.json"):
        read_sequence(tmp_path)

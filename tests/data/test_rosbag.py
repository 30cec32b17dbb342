"""Tests of msjax.data.rosbag (issue 18 item 2): ROS 1 / ROS 2 (sqlite3, MCAP) bags."""

import cv2
import numpy as np
import pytest

from msjax.data import kalibr, rosbag
from msjax.data.calibration import CameraCalibration, RigCalibration
from msjax.data.sequence import CameraStream, ImuData, LazyImages, Sequence
from msjax.errors import InputError
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

SIZES = {"cam0": (32, 24, np.uint8, "visible"), "cam1": (16, 12, np.uint16, "thermal")}


def rig() -> RigCalibration:
    pose = se3.Pose(np.eye(3), np.zeros(3))
    cams = {n: CameraCalibration(n, mod, PinholeCamera(20.0, 20.0, w / 2, h / 2), (w, h), pose)
            for n, (w, h, _, mod) in SIZES.items()}  # fmt: skip
    return RigCalibration(cams, {"multispectral": ("cam0", "cam1")})


def small_sequence(rng) -> Sequence:
    t_cam = 100.0 + np.arange(5) * 0.1
    cams = {}
    for name, (w, h, dtype, mod) in SIZES.items():
        top = 255 if dtype == np.uint8 else 60000
        images = [rng.integers(0, top, (h, w)).astype(dtype) for _ in t_cam]
        c = rig().cameras[name]
        cams[name] = CameraStream(name, mod, c.camera, c.resolution, c.body_from_camera, t_cam,
                                  LazyImages(images.__getitem__, len(images)))  # fmt: skip
    t_imu = 100.0 + np.arange(50) * 0.01
    imu = ImuData(t_imu, rng.normal(size=(50, 3)), rng.normal(size=(50, 3)) + [0, 0, 9.81])
    return Sequence("small", cams, imu, None, {"multispectral": ("cam0", "cam1")})


@pytest.mark.parametrize("fmt", rosbag.FORMATS)
def test_write_then_read_gives_the_same_arrays(tmp_path, rng, fmt):
    seq = small_sequence(rng)
    path = tmp_path / ("run.bag" if fmt == "rosbag1" else "run")
    topics = rosbag.write(path, seq, fmt=fmt)
    assert topics == {"cam0": "/cam0/image_raw", "cam1": "/cam1/image_raw", "imu": "/imu0"}
    back = rosbag.read(path, rig(), camera_topics={"cam0": topics["cam0"],
                                                   "cam1": topics["cam1"]})  # fmt: skip
    assert back.groundtruth is None and back.stereo_pairs == {"multispectral": ("cam0", "cam1")}
    for name, stream in seq.cameras.items():
        got = back.cameras[name]
        np.testing.assert_allclose(got.timestamps, stream.timestamps, atol=1e-9)
        for a, b in zip(got.images, stream.images, strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    np.testing.assert_allclose(back.imu.timestamps, seq.imu.timestamps, atol=1e-9)
    np.testing.assert_array_equal(back.imu.gyro, seq.imu.gyro)  # float64 in the message
    np.testing.assert_array_equal(back.imu.accel, seq.imu.accel)
    assert all(v == {"messages": v["messages"], "out_of_order": 0, "duplicates": 0,
                     "unmatched": 0} for v in back.metadata["bag"].values())  # fmt: skip
    with pytest.raises(InputError, match="never written over"):
        rosbag.write(path, seq, fmt=fmt)


def test_another_writers_bag_and_the_time_policy(tmp_path, rng):
    # Written here with rosbags directly, other topic names, as a driver would: colour and
    # PNG-compressed frames, IMU stamps out of order and duplicated, a dropped frame.
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types

    def header(t):
        ns = int(round(t * 1e9))
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=ns // 10**9, nanosec=ns % 10**9), frame_id="x")  # fmt: skip

    path = tmp_path / "driver"
    colour = [rng.integers(0, 255, (24, 32, 3)).astype(np.uint8) for _ in range(4)]
    thermal = [rng.integers(0, 60000, (12, 16)).astype(np.uint16) for _ in range(4)]
    imu_t = [0.00, 0.01, 0.03, 0.02, 0.03, 0.04]  # one out of order, one duplicate (0.03)
    with Writer(path, version=8) as w:
        c_left = w.add_connection("/rig/left/color", "sensor_msgs/msg/Image", typestore=store)
        c_ir = w.add_connection("/rig/ir/compressed", "sensor_msgs/msg/CompressedImage",
                                typestore=store)  # fmt: skip
        c_imu = w.add_connection("/rig/imu", "sensor_msgs/msg/Imu", typestore=store)
        for k, img in enumerate(colour):
            msg = T["sensor_msgs/msg/Image"](header=header(0.1 * k), height=24, width=32,
                                             encoding="bgr8", is_bigendian=0, step=96,
                                             data=img.reshape(-1))  # fmt: skip
            w.write(c_left, 10**9 + k, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))
        for k, img in enumerate(thermal):
            if k == 2:
                continue  # dropped: frame 2 of the left camera has no partner
            png = np.frombuffer(cv2.imencode(".png", img)[1].tobytes(), np.uint8)
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(0.1 * k + 2e-4),
                                                       format="png", data=png)  # fmt: skip
            w.write(c_ir, 10**9 + k, store.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))
        v3, q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        for i, t in enumerate(imu_t):
            msg = T["sensor_msgs/msg/Imu"](
                header=header(t), orientation=q(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9), angular_velocity=v3(x=float(i), y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=v3(x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9))  # fmt: skip
            w.write(c_imu, 10**9 + i, store.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
    seq = rosbag.read(path, rig(), camera_topics={"cam0": "/rig/left/color",
                                                  "cam1": "/rig/ir/compressed"},
                      imu_topic="/rig/imu")  # fmt: skip
    np.testing.assert_allclose(seq.cameras["cam0"].timestamps, [0.0, 0.1, 0.3], atol=1e-9)
    assert np.array_equal(seq.cameras["cam0"].images[2],
                          cv2.cvtColor(colour[3], cv2.COLOR_BGR2GRAY))  # fmt: skip
    assert seq.cameras["cam1"].images[1].dtype == np.uint16
    assert np.array_equal(seq.cameras["cam1"].images[1], thermal[1])
    # Sorted by stamp, the first of the two 0.03 samples kept (gyro x = 2, not 4).
    np.testing.assert_allclose(seq.imu.timestamps, [0.0, 0.01, 0.02, 0.03, 0.04], atol=1e-9)
    np.testing.assert_array_equal(seq.imu.gyro[:, 0], [0, 1, 3, 2, 5])
    bag = seq.metadata["bag"]
    assert bag["/rig/imu"] == {"messages": 6, "out_of_order": 1, "duplicates": 1, "unmatched": 0}
    assert bag["/rig/left/color"]["unmatched"] == 1 and bag["/rig/ir/compressed"]["unmatched"] == 0
    # Errors name the bag and the topic.
    with pytest.raises(InputError, match="no topic '/cam0/image_raw'"):
        rosbag.read(path, rig(), camera_topics={"cam0": "/cam0/image_raw"})
    with pytest.raises(InputError, match="is sensor_msgs/msg/Imu, not"):
        rosbag.read(path, rig(), camera_topics={"cam0": "/rig/imu"}, imu_topic=None)
    small = RigCalibration({"cam0": CameraCalibration(
        "cam0", "visible", PinholeCamera(1.0, 1.0, 1.0, 1.0), (8, 8), rig().cameras["cam0"]
        .body_from_camera)})  # fmt: skip
    with pytest.raises(InputError, match="a 32x24 frame, the calibration of cam0 says 8x8"):
        rosbag.read(path, small, camera_topics={"cam0": "/rig/left/color"}, imu_topic=None)
    with pytest.raises(InputError, match="not a readable ROS bag"):
        rosbag.read(tmp_path / "nothing", rig(), camera_topics={"cam0": "/x"})


def test_kalibr_topics_name_the_bag_topics(tmp_path, rng):
    # With a Kalibr camchain, the cameras' `rostopic` fields select the bag's topics.
    seq = small_sequence(rng)
    topics = rosbag.write(tmp_path / "k", seq, fmt="mcap",
                          camera_topics={"cam0": "/left", "cam1": "/ir"})  # fmt: skip
    kalibr.write_camchain(tmp_path / "camchain.yaml", rig(),
                          rostopic={"cam0": topics["cam0"], "cam1": topics["cam1"]})  # fmt: skip
    chain = kalibr.read_camchain(tmp_path / "camchain.yaml")
    back = rosbag.read(tmp_path / "k", chain.rig, camera_topics=chain.rostopic)
    assert back.stereo_pairs == {"multispectral": ("cam0", "cam1")}
    assert np.array_equal(back.cameras["cam1"].images[4], seq.cameras["cam1"].images[4])


@pytest.mark.slow
def test_simulate_writes_a_bag_with_kalibr_files_that_reads_back(tmp_path, capsys):
    # `msjax simulate --format F`: the grid sequence as a bag, camchain-imucam.yaml, imu.yaml and
    # the ground truth; read back through the Kalibr files' topics, the same arrays as the
    # synthetic loader's (images bit for bit, IMU to float64 exactly).
    from msjax import cli
    from msjax.data import synthetic, tum

    seq = synthetic.sequence("traj1-none-empty", duration=0.5, resolution=(64, 48))
    for fmt in ("mcap", "rosbag1"):
        out = tmp_path / fmt
        argv = ["simulate", "traj1-none-empty", "--duration", "0.5", "--resolution", "64x48",
                "--format", fmt, "--out", str(out), "--quiet"]  # fmt: skip
        assert cli.main(argv) == 0
        chain = kalibr.read_camchain(out / "camchain-imucam.yaml")
        noise = kalibr.read_imu(out / "imu.yaml")
        bag = out / ("traj1-none-empty.bag" if fmt == "rosbag1" else "traj1-none-empty")
        back = rosbag.read(bag, chain.rig, camera_topics=chain.rostopic, imu_topic=noise.rostopic)
        assert sorted(back.stereo_pairs) == ["multispectral", "thermal", "visible"]
        for key, name in zip(chain.rig.cameras, seq.cameras, strict=True):
            np.testing.assert_allclose(back.cameras[key].timestamps, seq.cameras[name].timestamps,
                                       atol=1e-9)  # fmt: skip
            for k in (0, len(seq.cameras[name].images) - 1):
                assert np.array_equal(back.cameras[key].images[k], seq.cameras[name].images[k])
        np.testing.assert_array_equal(back.imu.gyro, np.asarray(seq.imu.gyro))
        assert noise.update_rate == pytest.approx(200.0)
        gt = tum.read_tum(out / "groundtruth.txt")
        np.testing.assert_allclose(gt.positions, np.asarray(seq.groundtruth.trajectory.positions),
                                   atol=1e-12)  # fmt: skip
    capsys.readouterr()

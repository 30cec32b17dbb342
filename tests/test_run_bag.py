"""`msjax run --bag` (issue 18's acceptance): a synthetic sequence exported as ROS 2 (MCAP, sqlite3)
and ROS 1 bags with Kalibr files and no ground truth; the filter initialises itself, VO and EKF
trajectories are written without metrics, and scored here afterwards against the sequence's
ground truth: the VO equals the run from msjax's own loader, the EKF beats the VO.

One of the bags is written by rosbags directly, as another driver would: other topic names
(given with `--topics`), colour frames, camera stamps half an IMU period off the IMU samples
(so the IMU is interpolated at the frames) and IMU messages written out of order.
"""

import json

import numpy as np
import pytest

from msjax import cli
from msjax.data import kalibr, synthetic, tum
from msjax.eval import metrics
from msjax.geometry import quaternion
from msjax.vio import pipeline as pl

NAME, DURATION, RESOLUTION = "traj1-none-empty", 3.0, (320, 240)
OFFSET = 2.5e-3  # s: the other writer's camera stamps, half the 200 Hz IMU period late


@pytest.fixture(scope="module")
def own():
    """The sequence, its ground truth at the frames and the VO of msjax's own loader."""
    seq = synthetic.sequence(NAME, duration=DURATION, resolution=RESOLUTION)
    out = pl.run_sequence(seq, ["visible"], progress=False)
    return seq, out["groundtruth"], out["trajectories"]["visible"]["vo"]


def _motions(traj):
    """(N-1, 4, 4) relative body motions between consecutive poses (start-independent)."""
    r = np.asarray(quaternion.to_matrix(np.asarray(traj.quaternions)))
    p = np.asarray(traj.positions)
    m = np.zeros((len(p) - 1, 4, 4))
    m[:, :3, :3] = np.einsum("kji,kjl->kil", r[:-1], r[1:])
    m[:, :3, 3] = np.einsum("kji,kj->ki", r[:-1], p[1:] - p[:-1])
    return m


def _other_writer(path, seq, topics):
    """The visible pair (bgr8) and the IMU of `seq` as a ROS 2 sqlite3 bag, written with rosbags
    directly: camera stamps `OFFSET` late, IMU messages swapped in pairs."""
    import cv2
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types

    def header(t):
        ns = int(round(t * 1e9))
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=ns // 10**9, nanosec=ns % 10**9), frame_id="rig")  # fmt: skip

    with Writer(path, version=8) as w:
        for cam in ("visible_left", "visible_right"):
            conn = w.add_connection(topics[cam], "sensor_msgs/msg/Image", typestore=store)
            stream = seq.cameras[cam]
            for k, t in enumerate(np.asarray(stream.timestamps)):
                img = cv2.cvtColor(stream.images[k], cv2.COLOR_GRAY2BGR)
                h, wd = img.shape[:2]
                msg = T["sensor_msgs/msg/Image"](header=header(t + OFFSET), height=h, width=wd,
                                                 encoding="bgr8", is_bigendian=0, step=3 * wd,
                                                 data=img.reshape(-1))  # fmt: skip
                w.write(conn, int(t * 1e9) + 1, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))
        conn = w.add_connection(topics["imu"], "sensor_msgs/msg/Imu", typestore=store)
        v3, q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        t_imu = np.asarray(seq.imu.timestamps)
        order, even = np.arange(t_imu.size), t_imu.size - t_imu.size % 2
        order[:even] = order[:even].reshape(-1, 2)[:, ::-1].reshape(-1)  # (1, 0, 3, 2, ...)
        for pos, i in enumerate(order):  # received in order, stamped (1, 0, 3, 2, ...)
            g, a = np.asarray(seq.imu.gyro)[i], np.asarray(seq.imu.accel)[i]
            msg = T["sensor_msgs/msg/Imu"](
                header=header(t_imu[i]), orientation=q(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.r_[-1.0, np.zeros(8)],
                angular_velocity=v3(x=g[0], y=g[1], z=g[2]),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=v3(x=a[0], y=a[1], z=a[2]),
                linear_acceleration_covariance=np.zeros(9))  # fmt: skip
            w.write(conn, int(t_imu[pos] * 1e9), store.serialize_cdr(msg, "sensor_msgs/msg/Imu"))


def _run(argv, capsys):
    code = cli.main(argv)
    text = capsys.readouterr().out
    assert code == 0, text
    return text


@pytest.mark.slow  # three VO runs of 60 frames at 320x240 (and the sequence's rendering)
def test_run_on_bags_without_groundtruth(tmp_path, capsys, own):
    seq, gt, own_vo = own
    for fmt in ("mcap", "rosbag1", "other"):
        sim = tmp_path / f"sim-{fmt}"
        argv = ["simulate", NAME, "--duration", str(DURATION), "--resolution", "320x240",
                "--format", "rosbag2" if fmt == "other" else fmt, "--out", str(sim), "--quiet"]
        _run(argv, capsys)
        calib, imu = sim / "camchain-imucam.yaml", sim / "imu.yaml"
        bag = sim / (NAME + (".bag" if fmt == "rosbag1" else ""))
        extra = []
        if fmt == "other":  # the same cameras and IMU, another writer's bag and topic names
            bag = sim / "driver"
            names = {"visible_left": "/stereo/left/image_rect",
                     "visible_right": "/stereo/right/image_rect", "imu": "/xsens/imu/data"}
            _other_writer(bag, seq, names)
            chain = kalibr.read_camchain(calib)
            by_cam = {c: n for c, n in zip(chain.rig.cameras, seq.cameras, strict=True)}
            pairs = [f"{c}={names[n]}" for c, n in by_cam.items() if n in names]
            extra = ["--topics", ",".join([*pairs, f"imu={names['imu']}"])]
        out = tmp_path / f"run-{fmt}"
        text = _run(["run", "--bag", str(bag), "--calib", str(calib), "--imu", str(imu),
                     "--config", "visible", "--out", str(out), "--quiet", *extra], capsys)
        summary = json.loads((out / "summary.json").read_text())
        res = summary["results"]["visible"]
        for method in ("ins", "vo", "ekf"):  # written, not scored
            assert res[method]["status"] == pl.UNSCORED and res[method]["ate"] is None
        assert summary["init"]["visible"]["method"] == "visual-inertial"
        assert "self-initialised (visual-inertial" in text
        assert not (out / "groundtruth.tum").exists()
        vo, ekf = (tum.read_tum(out / f"visible_{m}.tum") for m in ("vo", "ekf"))
        # The VO is the own loader's: the same images and rig give the same motions (the
        # Kalibr round trip rounds the extrinsics to ~1e-9).
        np.testing.assert_allclose(_motions(vo), _motions(own_vo), atol=1e-6)
        if fmt == "other":
            at = summary["input"]["imu_at_frames"]
            assert at == {"inserted": len(vo.timestamps), "frames_dropped": 0}
            assert summary["input"]["bag"]["/xsens/imu/data"]["out_of_order"] > 0
            assert "out of order (sorted)" in text
            np.testing.assert_allclose(vo.timestamps, np.asarray(gt.timestamps) + OFFSET,
                                       atol=1e-6)  # fmt: skip
        else:
            np.testing.assert_allclose(vo.timestamps, gt.timestamps, atol=1e-6)
        # Scored afterwards, frame by frame (the other writer's frames carry its OFFSET-late
        # stamps, a timing error the filter sees), with the 4-DoF alignment a self-initialised
        # start leaves free.
        ate = {m: float(metrics.ate(gt, t, align="posyaw").stats["rmse"])
               for m, t in (("vo", vo), ("ekf", ekf))}  # fmt: skip
        assert ate["ekf"] < ate["vo"], (fmt, ate)


def test_bag_flags_bad_input_gets_one_line_and_exit_2(tmp_path, capsys, rng):
    from msjax.data import rosbag
    from tests.data.test_rosbag import rig, small_sequence

    seq = small_sequence(rng)
    bag = tmp_path / "small"
    topics = rosbag.write(bag, seq, fmt="mcap")
    calib = tmp_path / "camchain.yaml"
    kalibr.write_camchain(calib, rig(), rostopic={c: topics[c] for c in ("cam0", "cam1")})
    base = ["run", "--out", str(tmp_path / "out"), "--quiet"]
    cases = [
        (["--calib", str(calib)], "--calib is for --bag runs"),
        (["--bag", str(tmp_path / "none")], "no such file or folder"),
        (["--bag", str(bag)], "needs --calib camchain.yaml"),
        (["--bag", str(bag), "--calib", str(calib), "--topics", "cam0"], "expected NAME=TOPIC"),
        (["--bag", str(bag), "--calib", str(calib), "--topics", "cam7=/x"], "no camera 'cam7'"),
        (["--bag", str(bag), "--calib", str(calib), "--topics", "imu=/imu0"],
         "the filter needs the IMU's noise"),
        (["--bag", str(bag), "--calib", str(tmp_path / "no.yaml")], "--calib"),
    ]  # fmt: skip
    for extra, message in cases:
        assert cli.main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (extra, err)
    assert not (tmp_path / "out").exists()

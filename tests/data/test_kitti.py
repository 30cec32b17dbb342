"""KITTI pose/time files and gtsam's KITTI OXTS IMU/GPS text."""

import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from msjax.data import Trajectory
from msjax.data._text import DataFormatError
from msjax.data.kitti import (
    matrix_to_quaternion,
    read_gps,
    read_oxts_imu,
    read_poses,
    read_times,
    write_poses,
)


def test_matrix_to_quaternion_matches_scipy(rng):
    rots = Rotation.random(200, random_state=0)
    # include near-pi rotations, where the trace branch of a naive method fails
    mats = np.concatenate(
        [rots.as_matrix(), Rotation.from_rotvec([[np.pi - 1e-7, 0, 0]]).as_matrix()]
    )
    q = matrix_to_quaternion(mats)
    ref = Rotation.from_matrix(mats).as_quat(scalar_first=True)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-12)  # float64 algebra on unit quaternions


def test_write_read_and_evo(tmp_path, rng):
    q = Rotation.random(10, random_state=1).as_quat(scalar_first=True)
    q = np.where(q[:, :1] < 0, -q, q)
    traj = Trajectory(np.arange(10.0), rng.normal(size=(10, 3)), q)
    path = tmp_path / "poses.txt"
    write_poses(path, traj)
    back = read_poses(path)
    np.testing.assert_array_equal(back.timestamps, np.arange(10.0))  # frame index default
    np.testing.assert_array_equal(back.positions, traj.positions)
    np.testing.assert_allclose(back.quaternions, q, atol=1e-14)  # via matrix: rounding only
    evo_path = file_interface.read_kitti_poses_file(str(path))
    mats = np.stack(evo_path.poses_se3)
    np.testing.assert_array_equal(mats[:, :3, 3], traj.positions)
    np.testing.assert_allclose(
        mats[:, :3, :3], Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-15
    )


def test_bad_pose_files(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataFormatError, match=r"p\.txt:2: .*not a rotation"):
        read_poses(p)
    p.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataFormatError, match=r"p\.txt:1"):
        read_poses(p)
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataFormatError, match="1 poses but 2 times"):
        read_poses(p, times=np.array([0.0, 1.0]))


def test_real_kitti(shared_data):
    d = shared_data / "kitti00_imu_gps"
    traj = read_poses(d / "KITTI_00_gt.txt", d / "KITTI_00_gt_times.txt")
    assert traj.num_poses == 4541
    assert traj.timestamps[0] == 0.0 and traj.timestamps[-1] == pytest.approx(470.5816, abs=1e-9)
    np.testing.assert_array_equal(traj.positions[1], [-4.690294e-02, -2.839928e-02, 8.586941e-01])
    assert len(read_times(d / "KITTI_00_gt_times.txt")) == 4541
    imu = read_oxts_imu(d / "KittiEquivBiasedImu.txt.gz")
    assert imu.num_samples == 46967  # 46,968 rows minus the seed row (dt == Time)
    assert np.all(np.diff(imu.timestamps) > 0)
    assert imu.timestamps[0] == 46536.397971133  # first real sample, after the 1.92 s gap
    np.testing.assert_array_equal(
        imu.accel[0], [0.83423778879884, 0.68519339662861, 10.098361301744]
    )
    np.testing.assert_array_equal(
        imu.gyro[0], [0.0061682862311423, 0.0074921554772265, 0.018982074411509]
    )
    t, xyz = read_gps(d / "KittiGps_converted.txt")
    assert t.shape == (470,) and xyz.shape == (470, 3)


# --------------------------------------------------------------------------- odometry folders

import math  # noqa: E402

import cv2  # noqa: E402

from msjax.data.kitti import (  # noqa: E402
    OXTS_FIELDS,
    oxts_poses,
    read_odometry,
    read_raw,
    read_stamps,
)
from tests.conftest import data_dir, missing_data  # noqa: E402

P0 = "7.0 0 8.0 0 0 7.0 4.0 0 0 0 1 0"
P1 = "7.0 0 8.0 -3.5 0 7.0 4.0 0 0 0 1 0"  # baseline 3.5 / 7 = 0.5 m


def _png(path, value=0, shape=(8, 16), dtype=np.uint8):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full(shape, value, dtype))


def _odometry(root, frames=3, calib=None, times=True):
    """An official-layout odometry folder: image_0/ image_1/ of 16x8 PNGs, `P0:` calib."""
    for k in range(frames):
        _png(root / "image_0" / f"{k:06d}.png", k)
        _png(root / "image_1" / f"{k:06d}.png", k)
    (root / "calib.txt").write_text(
        calib if calib is not None else f"P0: {P0}\nP1: {P1}\nP2: {P0}\nP3: {P1}\nTr: {P0}\n"
    )
    if times:
        (root / "times.txt").write_text("".join(f"{0.1037 * k:e}\n" for k in range(frames)))
    return root


def test_real_odometry_clip():
    root = data_dir()
    if root is None or not (root / "kitti_odometry_clip").is_dir():
        missing_data("the KITTI odometry clip (kitti_odometry_clip)")
    seq = read_odometry(root / "kitti_odometry_clip")
    left, right = seq.cameras["cam0"], seq.cameras["cam1"]
    assert seq.stereo_pairs == {"visible": ("cam0", "cam1")} and seq.imu is None
    assert len(left.images) == len(right.images) == 51
    image = right.images[50]
    assert image.shape == (370, 1226) and image.dtype == np.uint8
    assert left.resolution == (1226, 370) and left.modality == right.modality == "visible"
    assert left.camera.fx == 707.0912 and left.camera.cy == 183.1104
    # The README's numbers: baseline 379.8145 / 707.0912 m, to the 4 digits it quotes.
    rig = seq.stereo_rig("visible")
    np.testing.assert_allclose(np.asarray(rig.right_from_left.translation), [-0.5372, 0, 0],
                               atol=1e-4)  # fmt: skip
    assert seq.metadata["baseline_m"] == 379.8145 / 707.0912
    assert seq.metadata["times"] == "nominal 10 Hz" and seq.metadata["source"] == "kitti"
    np.testing.assert_array_equal(left.timestamps, np.arange(51) / 10)
    assert left.timestamps[-1] == 5.0
    gt = seq.groundtruth.trajectory
    assert gt.num_poses == 51
    np.testing.assert_array_equal(gt.timestamps, left.timestamps)
    np.testing.assert_allclose(gt.positions[0], 0, atol=1e-6)  # relative to frame 0


def test_official_layout_with_times_and_dataset_poses(tmp_path):
    root = _odometry(tmp_path / "dataset" / "sequences" / "07")
    poses = tmp_path / "dataset" / "poses" / "07.txt"
    poses.parent.mkdir(parents=True)
    poses.write_text("".join(f"1 0 0 {k} 0 1 0 0 0 0 1 {2 * k}\n" for k in range(3)))
    seq = read_odometry(root)
    assert seq.name == "07" and seq.metadata["groundtruth_file"] == str(poses)
    np.testing.assert_array_equal(seq.cameras["cam1"].timestamps, 0.1037 * np.arange(3))
    assert seq.cameras["cam0"].resolution == (16, 8)
    assert seq.cameras["cam1"].images[2][0, 0] == 2
    np.testing.assert_array_equal(np.asarray(seq.cameras["cam1"].body_from_camera.translation),
                                  [0.5, 0, 0])  # fmt: skip
    np.testing.assert_array_equal(seq.groundtruth.trajectory.positions[2], [2, 0, 4])
    np.testing.assert_array_equal(seq.groundtruth.trajectory.timestamps, 0.1037 * np.arange(3))
    # no ground truth anywhere: None; an explicit poses= file wins over poses.txt
    poses.unlink()
    assert read_odometry(root).groundtruth is None
    (root / "poses.txt").write_text("1 0 0 9 0 1 0 0 0 0 1 0\n" * 3)
    other = tmp_path / "other.txt"
    other.write_text("1 0 0 5 0 1 0 0 0 0 1 0\n" * 3)
    assert read_odometry(root).groundtruth.trajectory.positions[0, 0] == 9
    assert read_odometry(root, poses=other).groundtruth.trajectory.positions[0, 0] == 5


BAD_CALIB = [
    ("", r"calib\.txt: no P0 line"),
    (f"P0: {P0}\n", r"calib\.txt: no P1 line"),
    (f"P0: {P0}\nP1: 7.0 0 8.0\n", r"calib\.txt:2: P1: expected 12 numbers, got 3"),
    (f"P0: {P0}\nP1: {P1.replace('-3.5', 'x')}\n", r"calib\.txt:2: P1: non-numeric"),
    (f"P0: {P0}\nP1: {P1.replace('-3.5', '3.5')}\n", r"calib\.txt:2: baseline .* must be > 0"),
    (f"{P0}\n{P1.replace('-3.5', '0')}\n", r"calib\.txt:2: baseline"),  # bare lines
    (f"P0: {P0.replace('7.0', '-7.0', 1)}\nP1: {P1}\n", r"calib\.txt:1: left projection"),
    (f"P0: {P0}\nP0: {P0}\nP1: {P1}\n", r"calib\.txt:2: P0 given twice"),
    (f"P0: {P0}\nP1: {P1.replace('-3.5', 'nan')}\n", r"calib\.txt:2: P1: non-finite"),
]


@pytest.mark.parametrize("calib,match", BAD_CALIB, ids=[m for _, m in BAD_CALIB])
def test_missing_or_garbled_calib_names_the_file(tmp_path, calib, match):
    root = _odometry(tmp_path / "seq", calib=calib)
    with pytest.raises(DataFormatError, match=match):
        read_odometry(root)


def test_missing_files_and_count_mismatches(tmp_path):
    root = _odometry(tmp_path / "seq")
    (root / "calib.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"calib\.txt"):
        read_odometry(root)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        read_odometry(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no image_0/"):
        read_odometry(tmp_path)
    root = _odometry(tmp_path / "seq2")
    (root / "image_1" / "000002.png").unlink()
    with pytest.raises(DataFormatError, match=r"image_1: frame 2 .*3 images in .*image_0 but 2"):
        read_odometry(root)
    root = _odometry(tmp_path / "seq3")
    (root / "times.txt").write_text("0\n0.1\n")
    with pytest.raises(DataFormatError, match=r"times\.txt: 2 times but 3 frames"):
        read_odometry(root)
    (root / "times.txt").write_text("0\n0.1\n0.1\n")
    with pytest.raises(DataFormatError, match=r"times\.txt:3: duplicated"):
        read_odometry(root)
    (root / "times.txt").unlink()
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 4)
    with pytest.raises(DataFormatError, match=r"poses\.txt: 4 poses but 3 frames"):
        read_odometry(root)
    with pytest.raises(FileNotFoundError, match="no such pose file"):
        read_odometry(root, poses=tmp_path / "none.txt")
    for k in range(3):
        (root / "image_0" / f"{k:06d}.png").unlink()
        (root / "image_1" / f"{k:06d}.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"no images \(\*\.png\) in .*image_0"):
        read_odometry(root)


# --------------------------------------------------------------------------- raw drives

CAM_TO_CAM = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0 0 1
R_rect_00: {rect}
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_00: 1.600000e+01 8.000000e+00
S_rect_01: 1.600000e+01 8.000000e+00
R_rect_01: 1 0 0 0 1 0 0 0 1
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
"""  # noqa: E501  (the devkit's line layout, values of 2011_09_26 rounded)
VELO_TO_CAM = """calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""  # noqa: E501
IMU_TO_VELO = """calib_time: 25-May-2012 16:47:16
R: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 2.024406e-03 1.482454e-02 9.998881e-01
T: -8.086759e-01 3.195559e-01 -7.997231e-01
"""  # noqa: E501
# across midnight, with nanosecond digits
STAMPS = ["2011-09-26 23:59:59.900000000", "2011-09-27 00:00:00.000000001", "2011-09-27 00:00:00.1"]
CAM_STAMPS = ["2011-09-26 23:59:59.95", *STAMPS[1:]]


def _oxts_row(k: int) -> list[float]:
    row = dict.fromkeys(OXTS_FIELDS, 0.0)
    row.update(lat=49.0 + 1e-5 * k, lon=8.4 + 2e-5 * k, alt=110.0 + 0.1 * k, roll=0.01 * k,
               pitch=-0.02, yaw=0.3 + 0.05 * k, vn=1.0, ve=2.0, vu=0.1, af=0.5 + k, al=-0.2,
               au=9.8, wf=0.001 * k, wl=0.002, wu=0.05, navstat=4, numsats=9)  # fmt: skip
    return [row[f] for f in OXTS_FIELDS]


def _raw_drive(tmp_path, rect="1 0 0 0 1 0 0 0 1"):
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    for cam in ("image_00", "image_01"):
        for k in range(3):
            _png(drive / cam / "data" / f"{k:010d}.png", 10 * k)
        (drive / cam / "timestamps.txt").write_text("\n".join(CAM_STAMPS) + "\n")
    (drive / "oxts" / "data").mkdir(parents=True)
    for k in range(3):
        (drive / "oxts" / "data" / f"{k:010d}.txt").write_text(
            " ".join(repr(v) for v in _oxts_row(k)) + "\n"
        )
    (drive / "oxts" / "timestamps.txt").write_text("\n".join(STAMPS) + "\n")
    (date / "calib_cam_to_cam.txt").write_text(CAM_TO_CAM.format(rect=rect))
    (date / "calib_velo_to_cam.txt").write_text(VELO_TO_CAM)
    (date / "calib_imu_to_velo.txt").write_text(IMU_TO_VELO)
    return drive


def _rotations(roll, pitch, yaw):
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()  # Rz(yaw) Ry(pitch) Rx(roll)


def test_raw_drive_calibration_chain_imu_and_mercator_groundtruth(tmp_path):
    drive = _raw_drive(tmp_path)
    seq = read_raw(drive)
    assert seq.name == "2011_09_26_drive_0001_sync" and seq.metadata["source"] == "kitti_raw"
    assert seq.metadata["time_origin"] == "2011-09-26 00:00:00"
    # Seconds since the midnight that starts the first OXTS time, across midnight, exact.
    np.testing.assert_array_equal(seq.imu.timestamps,
                                  [86399.9, 86400.000000001, 86400.1])  # fmt: skip
    np.testing.assert_array_equal(seq.cameras["cam0"].timestamps,
                                  [86399.95, 86400.000000001, 86400.1])  # fmt: skip
    rows = np.array([_oxts_row(k) for k in range(3)])
    np.testing.assert_array_equal(seq.imu.gyro, rows[:, 20:23])
    np.testing.assert_array_equal(seq.imu.accel, rows[:, 14:17])
    left = seq.cameras["cam0"]
    assert left.camera.fx == 7.215377e02 and left.resolution == (16, 8)
    assert seq.metadata["baseline_m"] == pytest.approx(0.5371, abs=1e-4)

    # T_bc (camera to IMU) = inverse of R_rect_00 T_cam_velo T_velo_imu (pykitti's T_cam0_imu).
    def rigid(text):
        vals = dict(line.split(":", 1) for line in text.splitlines())
        m = np.eye(4)
        m[:3, :3] = np.array(vals["R"].split(), float).reshape(3, 3)
        m[:3, 3] = np.array(vals["T"].split(), float)
        return m

    cam_from_imu = rigid(VELO_TO_CAM) @ rigid(IMU_TO_VELO)
    pose = left.body_from_camera
    bc = np.eye(4)
    bc[:3, :3], bc[:3, 3] = pose.rotation, pose.translation
    np.testing.assert_allclose(bc @ cam_from_imu, np.eye(4), atol=1e-5)  # SO(3) projection of
    # 7-digit rotations moves them by ~1e-6
    rig = seq.stereo_rig("visible")
    np.testing.assert_allclose(np.asarray(rig.right_from_left.translation),
                               [-seq.metadata["baseline_m"], 0, 0], atol=1e-9)  # fmt: skip
    # Ground truth: the devkit's Mercator construction relative to frame 0, recomputed here.
    er, scale = 6378137.0, math.cos(math.radians(rows[0, 0]))
    t = np.stack(
        [
            scale * np.radians(rows[:, 1]) * er,
            scale * er * np.log(np.tan(np.radians(90 + rows[:, 0]) / 2)),
            rows[:, 2],
        ],
        1,
    )
    r = np.stack([_rotations(*rows[k, 3:6]) for k in range(3)])
    gt = seq.groundtruth.trajectory
    np.testing.assert_allclose(gt.positions, (t - t[0]) @ r[0], atol=1e-6)  # R0ᵀ (t - t0)
    rel = Rotation.from_matrix(np.einsum("ji,njk->nik", r[0], r))
    q = Rotation.from_quat(gt.quaternions, scalar_first=True)
    np.testing.assert_allclose((q.inv() * rel).magnitude(), 0, atol=1e-9)
    np.testing.assert_array_equal(gt.positions[0], 0)
    np.testing.assert_allclose(gt.quaternions[0], [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(seq.groundtruth.velocities, [[2.0, 1.0, 0.1]] * 3 @ r[0],
                               atol=1e-12)  # fmt: skip
    rot, pos, _ = oxts_poses(rows[1:])
    assert np.allclose(pos[0], 0) and np.allclose(rot[0], np.eye(3))


def test_raw_drive_bad_input(tmp_path):
    drive = _raw_drive(tmp_path / "a", rect="1 0 0 0 2 0 0 0 1")
    with pytest.raises(DataFormatError, match=r"calib_cam_to_cam\.txt:5: R_rect_00 is not a rot"):
        read_raw(drive)
    drive = _raw_drive(tmp_path / "b")
    (drive / "oxts" / "data" / "0000000002.txt").write_text("1 2 3\n")
    with pytest.raises(DataFormatError, match=r"0000000002\.txt:1: expected 30 columns"):
        read_raw(drive)
    drive = _raw_drive(tmp_path / "c")
    (drive / "oxts" / "timestamps.txt").write_text("2011-09-26 13:02:25.964\n2011-09-26 x\n")
    with pytest.raises(DataFormatError, match=r"oxts.timestamps\.txt:2: expected a time"):
        read_raw(drive)
    (drive / "oxts" / "timestamps.txt").write_text("2011-09-26 13:02:25.9\n" * 3)
    with pytest.raises(DataFormatError, match=r"timestamps\.txt:2: duplicated"):
        read_raw(drive)
    drive = _raw_drive(tmp_path / "d")
    (drive / "image_01" / "data" / "0000000002.png").unlink()
    with pytest.raises(DataFormatError, match=r"image_01.timestamps\.txt: 3 times but 2 images"):
        read_raw(drive)
    drive = _raw_drive(tmp_path / "e")
    (drive.parent / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"calib_imu_to_velo\.txt"):
        read_raw(drive)
    assert read_stamps(drive / "oxts" / "timestamps.txt")[1] == 86400.000000001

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

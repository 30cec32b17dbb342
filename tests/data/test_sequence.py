"""Containers of msjax.data.sequence: `Trajectory.checked`, lazily read image files, the IMU,
ground-truth, camera and sequence containers and their validation."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.data import (
    CameraStream,
    DataFormatError,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
)
from msjax.data.sequence import read_image
from msjax.errors import InputError
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera
from msjax.kinematics import QUATERNION_TOL


def test_checked_trajectory_refuses_rows_that_are_no_rotation():
    t, p = np.arange(3.0), np.zeros((3, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    traj = Trajectory.checked(t, p, q)
    assert traj.num_poses == 3 and traj.quaternions.dtype == np.float64
    for bad, message in (([0.0, 0, 0, 0], "row 1: quaternion .* is zero"),
                         ([np.nan, 0, 0, 0], "row 1: non-finite"),
                         ([1.01, 0, 0, 0], "row 1: quaternion .* norm 1.01")):  # fmt: skip
        q_bad = q.copy()
        q_bad[1] = bad
        with pytest.raises(InputError, match=message):
            Trajectory.checked(t, p, q_bad)
    with pytest.raises(DataFormatError, match=r"f\.txt:7: quaternion"):
        Trajectory.checked(t, p, q * 0, path="f.txt", lines=[7, 8, 9])
    with pytest.raises(InputError, match="duplicated timestamp"):
        Trajectory.checked([0.0, 1.0, 1.0], p, q)
    with pytest.raises(InputError, match="shapes"):
        Trajectory.checked(t, p[:2], q)


def test_lazy_files_name_the_bad_frame(tmp_path):
    paths = []
    for i, shape in enumerate([(4, 5), (4, 5), (5, 5)]):
        paths.append(str(tmp_path / f"{i}.png"))
        cv2.imwrite(paths[-1], np.zeros(shape, np.uint8))
    paths.append(str(tmp_path / "missing.png"))
    images = LazyImages.from_files(paths)
    assert images[1].shape == (4, 5)
    with pytest.raises(DataFormatError, match=r"2\.png: frame 2: image \(5, 5\) uint8, expected"):
        images[2]
    with pytest.raises(DataFormatError, match=r"missing\.png: image file \(frame 3\) does not"):
        images[3]
    with pytest.raises(IndexError):  # an index out of range is the caller's bug, not bad data
        images[4]
    typed = LazyImages.from_files(paths[:1], dtype=np.uint16)
    with pytest.raises(DataFormatError, match="expected \\(4, 5\\) uint16"):
        typed[0]


IDENTITY_Q = [1.0, 0.0, 0.0, 0.0]


def _rows(n=3):
    return np.arange(float(n)), np.zeros((n, 3)), np.tile(IDENTITY_Q, (n, 1))


def test_checked_names_the_first_bad_row_and_its_file_line():
    t, p, q = _rows(4)
    with pytest.raises(InputError, match="poses row 2: decreasing timestamp") as info:
        Trajectory.checked([0.0, 1.0, 0.5, 2.0], p, q, name="poses")
    assert not isinstance(info.value, DataFormatError)  # no file: the caller's input
    # A non-finite position (not only a quaternion) is refused; with a file and its lines the
    # message is "<path>:<line>", the 1-based line of the bad row, not its index.
    p_bad = p.copy()
    p_bad[3, 1] = np.inf
    with pytest.raises(DataFormatError, match=r"^gt\.csv:12: non-finite value$"):
        Trajectory.checked(t, p_bad, q, path="gt.csv", lines=[3, 5, 8, 12])
    # A file without line numbers: the 0-based row.
    with pytest.raises(DataFormatError, match=r"^gt\.csv: row 3: non-finite value$"):
        Trajectory.checked(t, p_bad, q, path="gt.csv")
    # Several bad rows: the first one is named.
    t_bad = np.array([0.0, np.nan, 2.0, np.nan])
    with pytest.raises(InputError, match="^trajectory row 1: non-finite"):
        Trajectory.checked(t_bad, p, q)
    with pytest.raises(InputError, match=r"^gt\.csv: shapes \(4,\), \(4, 3\), \(3, 4\)"):
        Trajectory.checked(t, p, q[:3], path="gt.csv")


def test_checked_timestamp_message_prints_plain_numbers():
    _, p, q = _rows(3)
    with pytest.raises(InputError, match=r"row 2: decreasing timestamp 0\.5 after 1\.0$"):
        Trajectory.checked([0.0, 1.0, 0.5], p, q)


def test_checked_quaternion_tolerance_keeps_rows_as_given():
    t, p, q = _rows(3)
    q = q.copy()
    # Just inside the tolerance (|q| = 1 + 0.9e-3): accepted and kept as given, unnormalised.
    q[1] = [1.0 + 0.9 * QUATERNION_TOL, 0.0, 0.0, 0.0]
    traj = Trajectory.checked(t, p, q)
    np.testing.assert_array_equal(traj.quaternions, q)
    # The arrays are copies: editing the caller's rows later does not change the trajectory.
    q[0, 0] = 5.0
    assert traj.quaternions[0, 0] == 1.0
    # Just outside (1 + 1.1e-3), and a huge quaternion whose squared norm overflows: refused,
    # with the norm (1e300 * sqrt(2) computed without overflow), not an inf or a warning.
    for bad, norm in (([0.0, 1.0 + 1.1 * QUATERNION_TOL, 0.0, 0.0], "1.0011"),
                      ([1e300, 1e300, 0.0, 0.0], r"1.41421356237309\d*e\+300")):  # fmt: skip
        q_bad = np.tile(IDENTITY_Q, (3, 1))
        q_bad[2] = bad
        with pytest.raises(InputError, match=f"row 2: quaternion .* is norm {norm}"):
            Trajectory.checked(t, p, q_bad)
    # A single pose is a trajectory (no ordering to check); integer input becomes float64.
    one = Trajectory.checked([3], [[1, 2, 3]], [[0, 0, 0, 1]])
    assert one.positions.dtype == np.float64 and one.num_poses == 1


def test_imu_and_groundtruth_containers():
    imu = ImuData(np.arange(5) * 0.005, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)))
    assert imu.num_samples == 5 and len(imu) == 3  # the tuple has three fields
    traj = Trajectory(*_rows(2))
    gt = GroundTruth(traj)
    assert gt.velocities is None and gt.gyro_bias is None and gt.accel_bias is None
    assert gt.trajectory.num_poses == 2


def test_lazy_images_load_on_every_access_and_count_from_the_end():
    calls = []

    def load(i):
        calls.append(i)
        return np.full((2, 2), i, np.uint8)

    images = LazyImages(load, 3)
    assert len(images) == 3 and calls == []  # nothing read up front
    assert images[-1][0, 0] == 2 and images[-3][0, 0] == 0
    assert [int(im[0, 0]) for im in images] == [0, 1, 2]
    images[1]
    assert calls == [2, 0, 0, 1, 2, 1]  # no caching: every access loads again
    for bad in (3, -4):
        with pytest.raises(IndexError, match=f"frame {bad} out of range for 3 frames"):
            images[bad]
    assert list(LazyImages(load, 0)) == []
    with pytest.raises(ValueError, match="length must be >= 0"):
        LazyImages(load, -1)


def test_read_image_keeps_bit_depth_and_names_bad_files(tmp_path):
    deep = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000).astype(np.uint16)  # <= 55000
    cv2.imwrite(str(tmp_path / "t.png"), deep)
    back = read_image(str(tmp_path / "t.png"))
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, deep)  # PNG is lossless, 16 bits kept
    color = np.zeros((2, 3, 3), np.uint8)
    color[..., 2] = 200
    cv2.imwrite(str(tmp_path / "c.png"), color)
    np.testing.assert_array_equal(read_image(str(tmp_path / "c.png")), color)  # channels kept
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(DataFormatError, match=r"junk\.png: image \(frame 7\) cannot be decoded"):
        read_image(str(tmp_path / "junk.png"), frame=7)
    with pytest.raises(DataFormatError, match=r"nope\.png: image file does not exist$"):
        read_image(str(tmp_path / "nope.png"))
    with pytest.raises(DataFormatError, match="does not exist"):
        read_image(str(tmp_path))  # a folder is not an image file


def test_lazy_files_compare_every_frame_with_frame_zero(tmp_path):
    paths = []
    for i, shape in enumerate([(4, 5), (4, 5), (5, 5)]):
        paths.append(str(tmp_path / f"{i}.png"))
        cv2.imwrite(paths[-1], np.full(shape, i, np.uint8))
    # The odd frame is caught even when it is the first one read.
    images = LazyImages.from_files(paths)
    with pytest.raises(DataFormatError, match=r"2\.png: frame 2: image \(5, 5\) uint8"):
        images[2]
    assert images[1][0, 0] == 1
    # An explicit shape makes frame 2 the good one and frames 0, 1 the odd ones.
    fixed = LazyImages.from_files(paths, shape=(5, 5), dtype=np.uint8)
    assert fixed[2].shape == (5, 5)
    with pytest.raises(DataFormatError, match=r"0\.png: frame 0: image \(4, 5\) uint8, expect"):
        fixed[0]


def _camera(name, timestamps, *, modality="visible", pose=None):
    n = len(timestamps)
    images = LazyImages(lambda i: np.zeros((2, 2), np.uint8), n)
    return CameraStream(name, modality, PinholeCamera(100.0, 100.0, 1.0, 1.0), (2, 2),
                        pose or se3.identity(), np.asarray(timestamps, float), images)  # fmt: skip


def test_camera_stream_validation_and_default_distortion():
    cam = _camera("cam0", [0.0, 0.1])
    other = _camera("cam1", [0.0, 0.1])
    np.testing.assert_array_equal(cam.distortion, np.zeros(4))
    assert cam.distortion is not other.distortion  # not one shared default array
    with pytest.raises(InputError, match="camera cam0: modality must be visible or thermal"):
        _camera("cam0", [0.0], modality="infrared")
    with pytest.raises(InputError, match="camera cam2: 2 images but 3 timestamps"):
        CameraStream("cam2", "thermal", cam.camera, (2, 2), se3.identity(),
                     np.arange(3.0), cam.images)  # fmt: skip


def test_sequence_stereo_pairs_and_rig_extrinsics():
    # Two cameras with general extrinsics T_bc (the right one also tilted 5 deg about x); the
    # rig's T_rl is checked against scipy's rotation algebra.
    r_l = Rotation.from_euler("z", 90, degrees=True)
    r_r = Rotation.from_euler("zx", [90, 5], degrees=True)
    t_l, t_r = np.array([0.1, 0.0, 0.0]), np.array([0.1, 0.12, 0.02])
    left = _camera("L", [0.0, 0.1], pose=se3.Pose(r_l.as_matrix(), t_l))
    right = _camera("R", [0.0, 0.1], modality="thermal", pose=se3.Pose(r_r.as_matrix(), t_r))
    seq = Sequence("s", {"L": left, "R": right}, stereo_pairs={"mixed": ("L", "R")})
    assert seq.imu is None and seq.groundtruth is None and dict(seq.metadata) == {}
    rig = seq.stereo_rig("mixed")
    assert rig.left is left.camera and rig.right is right.camera
    # x_r = R_r^T (R_l x_l + t_l - t_r): rotation R_r^T R_l, translation R_r^T (t_l - t_r).
    np.testing.assert_allclose(rig.right_from_left.rotation, (r_r.inv() * r_l).as_matrix(),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(rig.right_from_left.translation, r_r.inv().apply(t_l - t_r),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(rig.baseline, np.linalg.norm(t_l - t_r), atol=1e-12)
    with pytest.raises(InputError, match="stereo pair 'thermal' names unknown camera 'R2'"):
        Sequence("s", {"L": left, "R": right}, stereo_pairs={"thermal": ("L", "R2")})
    with pytest.raises(KeyError):
        seq.stereo_rig("visible")


def test_imu_at_frames_inserts_interpolated_samples_and_drops_frames_outside():
    # Frames off the IMU grid get a sample linear between the two around them; a frame on a
    # sample (to 1e-6 s) keeps it; frames before the first / after the last sample are dropped
    # from every camera, and the counts say so.
    from msjax.data.sequence import imu_at_frames

    t_imu = np.arange(11) * 0.1  # 0.0 .. 1.0 s
    gyro = np.stack([t_imu, 2 * t_imu, np.ones(11)], axis=1)
    accel = np.stack([np.zeros(11), -t_imu, 9.81 + t_imu], axis=1)
    frames = [-0.05, 0.2 + 1e-7, 0.25, 0.73, 1.2]
    cams = {}
    for n in ("cam0", "cam1"):  # frame k's image is all k, to see which frames are kept
        c = _camera(n, frames)
        cams[n] = CameraStream(n, c.modality, c.camera, c.resolution, c.body_from_camera,
                               c.timestamps, LazyImages(lambda i: np.full((2, 2), i, np.uint8),
                                                        len(frames)))  # fmt: skip
    seq = Sequence("s", cams, ImuData(t_imu, gyro, accel))
    out = imu_at_frames(seq, "cam0")
    assert out.metadata["imu_at_frames"] == {"inserted": 2, "frames_dropped": 4}
    for cam in out.cameras.values():
        np.testing.assert_array_equal(cam.timestamps, frames[1:4])
        assert len(cam.images) == 3
        assert [int(cam.images[i][0, 0]) for i in range(3)] == [1, 2, 3]
    t = np.asarray(out.imu.timestamps)
    assert t.size == 13 and np.all(np.diff(t) > 0)
    for time in (0.25, 0.73):  # the linear function of t, exactly interpolated
        k = int(np.flatnonzero(t == time)[0])
        np.testing.assert_allclose(out.imu.gyro[k], [time, 2 * time, 1.0], atol=1e-12)
        np.testing.assert_allclose(out.imu.accel[k], [0.0, -time, 9.81 + time], atol=1e-12)
    np.testing.assert_array_equal(np.delete(t, [3, 9]), t_imu)  # the originals kept as they were
    on_grid = imu_at_frames(Sequence("s", {"cam0": _camera("cam0", [0.1, 0.5])},
                                     ImuData(t_imu, gyro, accel)), "cam0")  # fmt: skip
    assert on_grid.metadata["imu_at_frames"] == {"inserted": 0, "frames_dropped": 0}
    np.testing.assert_array_equal(on_grid.imu.gyro, gyro)
    with pytest.raises(ValueError, match="no frame of cam0 lies within"):
        imu_at_frames(Sequence("s", {"cam0": _camera("cam0", [2.0, 3.0])},
                               ImuData(t_imu, gyro, accel)), "cam0")  # fmt: skip

"""Tests of msjax.data.kitti_writer: a stereo pair written as a KITTI odometry folder."""

import dataclasses

import numpy as np
import pytest

from msjax.data import CameraStream, GroundTruth, LazyImages, Sequence, Trajectory
from msjax.data.kitti import read_odometry, write_odometry
from msjax.geometry import quaternion, se3
from msjax.geometry.camera import PinholeCamera

# The synthetic rig's camera axes in the body (x forward, z up): camera z forward, x right.
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
BASELINE = 0.12


def _stream(name, images, times, translation, rotation=R_BC, camera=(50.0, 52.0, 15.5, 11.5)):
    return CameraStream(
        name=name, modality="visible", camera=PinholeCamera(*camera),
        resolution=(images.shape[2], images.shape[1]),
        body_from_camera=se3.Pose(np.asarray(rotation), np.asarray(translation, np.float64)),
        timestamps=times, images=LazyImages(lambda i: images[i], len(images)),
    )  # fmt: skip


def _sequence(rng, *, frames=4, dtype=np.uint8, **right):
    """A rectified pair over a turning, climbing body; frames 0, 1, 3 on ground-truth samples,
    frame 2 between two (so it is interpolated)."""
    top = 255 if dtype == np.uint8 else 65535
    images = [rng.integers(0, top, (frames, 24, 32)).astype(dtype) for _ in range(2)]
    times = np.array([0.0, 0.1, 0.23, 0.3])[:frames]
    t_gt = np.arange(0.0, 0.31, 0.05)
    yaw = 0.8 * t_gt
    q = np.stack([np.cos(yaw / 2), 0.1 * np.sin(yaw / 2), 0 * yaw, np.sin(yaw / 2)], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = np.stack([2.0 * t_gt, np.sin(t_gt), 0.3 * t_gt**2], axis=1)
    left = _stream("left", images[0], times, (0.15, 0.06, 0.3))
    right_stream = _stream("right", images[1], times.copy(), (0.15, 0.06 - BASELINE, 0.3))
    right_stream = dataclasses.replace(right_stream, **right)
    return Sequence(
        name="pair", cameras={"left": left, "right": right_stream},
        groundtruth=GroundTruth(Trajectory(t_gt, p, q)),
        stereo_pairs={"visible": ("left", "right")},
    ), images  # fmt: skip


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_write_then_read_back(tmp_path, rng, dtype):
    seq, images = _sequence(rng, dtype=dtype)
    write_odometry(seq, tmp_path)
    back = read_odometry(tmp_path)
    assert back.stereo_pairs == {"visible": ("cam0", "cam1")}
    for name, written in zip(("cam0", "cam1"), images, strict=True):
        cam = back.cameras[name]
        np.testing.assert_array_equal(cam.timestamps, seq.cameras["left"].timestamps)
        for k in range(len(written)):
            got = cam.images[k]
            assert got.dtype == dtype
            np.testing.assert_array_equal(got, written[k])
    assert [float(v) for v in back.cameras["cam0"].camera] == [50.0, 52.0, 15.5, 11.5]
    assert back.metadata["baseline_m"] == pytest.approx(BASELINE, abs=1e-12)
    # The left camera in KITTI's world (the left camera at frame 0), from the body's ground
    # truth by se3 (slerp between the samples around frame 2).
    gt = seq.groundtruth.trajectory
    t_gt = np.asarray(gt.timestamps)
    expected = []
    for t in seq.cameras["left"].timestamps:
        hi = int(np.searchsorted(t_gt, t - 1e-12))
        if abs(t_gt[hi] - t) < 1e-12:
            qb, pb = gt.quaternions[hi], gt.positions[hi]
        else:
            f = (t - t_gt[hi - 1]) / (t_gt[hi] - t_gt[hi - 1])
            qb = quaternion.slerp(gt.quaternions[hi - 1], gt.quaternions[hi], f)
            pb = gt.positions[hi - 1] + f * (gt.positions[hi] - gt.positions[hi - 1])
        expected.append(se3.compose(se3.Pose(quaternion.to_matrix(qb), pb),
                                    seq.cameras["left"].body_from_camera))  # fmt: skip
    first = se3.inverse(expected[0])
    pg = back.groundtruth.trajectory
    for k, pose in enumerate(expected):
        rel = se3.compose(first, pose)
        np.testing.assert_allclose(pg.positions[k], rel.translation, atol=1e-12)
        np.testing.assert_allclose(quaternion.to_matrix(pg.quaternions[k]), rel.rotation,
                                   atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(pg.positions[0], 0.0, atol=1e-15)


def test_pairs_kitti_cannot_hold_are_refused(tmp_path, rng):
    turned = np.array([[0.0, 0.0, 1.0], [-0.995, 0.0998, 0.0], [-0.0998, -0.995, 0.0]])
    for right, match in (
        ({"camera": PinholeCamera(51.0, 52.0, 15.5, 11.5)}, "differ in intrinsics"),
        ({"distortion": np.array([0.1, 0.0, 0.0, 0.0])}, "distortion"),
        ({"body_from_camera": se3.Pose(turned, np.array([0.15, -0.06, 0.3]))},
         "rotated relative"),
        ({"body_from_camera": se3.Pose(R_BC, np.array([0.15, -0.06, 0.35]))}, "along \\+x only"),
        ({"body_from_camera": se3.Pose(R_BC, np.array([0.15, 0.18, 0.3]))}, "along \\+x only"),
        ({"timestamps": np.array([0.0, 0.1, 0.2, 0.3])}, "different times"),
    ):
        seq, _ = _sequence(rng, **right)
        with pytest.raises(ValueError, match=match):
            write_odometry(seq, tmp_path / "x")
    seq, _ = _sequence(rng)
    with pytest.raises(ValueError, match="no stereo pair 'thermal'"):
        write_odometry(seq, tmp_path / "y", pair="thermal")

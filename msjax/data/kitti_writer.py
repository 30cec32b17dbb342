"""KITTI odometry folders written: a sequence's stereo pair as a folder `read_odometry` reads back.

Layout (`msjax.data.kitti_odometry`): `image_0/`, `image_1/` of `NNNNNN.png` (the pair's left
and right frames, grey, 8- or 16-bit as the images are), `calib.txt` (`P0:` and `P1:`, the
rectified 3x4 projections, `P1 = K [I | (-b, 0, 0)]`), `times.txt` (the left camera's times,
seconds) and, with ground truth, `poses.txt` (the left camera's pose in the world of KITTI, the
left camera at frame 0, at the frame times). KITTI has no IMU and no thermal band: the IMU and
the other cameras are not written.

Public names: `write_odometry`.
"""

import os

import cv2
import numpy as np

from msjax.data._text import PathLike, format_float
from msjax.data.kitti_poses import matrix_to_quaternion, quaternion_to_matrix, write_poses
from msjax.data.sequence import CameraStream, Sequence, Trajectory, poses_at

TOLERANCE = 1e-9
"""How close (m, rad, pixels, s) the two cameras must be to a rectified pair with shared times."""


def _rectified_baseline(left: CameraStream, right: CameraStream) -> float:
    """The baseline (m) of a rectified pair; ValueError naming what is not rectified."""
    who = f"{left.name}/{right.name}"
    k_l, k_r = (np.asarray(s.camera, np.float64) for s in (left, right))
    same_size = tuple(left.resolution) == tuple(right.resolution)
    if not same_size or not np.allclose(k_l, k_r, atol=TOLERANCE):
        raise ValueError(f"{who}: the two cameras differ in intrinsics or resolution; KITTI "
                         "holds a rectified pair (rectify it first)")  # fmt: skip
    for s in (left, right):
        if np.any(np.abs(np.asarray(s.distortion, np.float64)) > 0):
            raise ValueError(f"{s.name}: distortion {np.asarray(s.distortion).tolist()}; KITTI "
                             "holds undistorted, rectified images")  # fmt: skip
    r_l, r_r = (np.asarray(s.body_from_camera.rotation, np.float64) for s in (left, right))
    if not np.allclose(r_l, r_r, atol=TOLERANCE):
        raise ValueError(f"{who}: the cameras are rotated relative to each other; KITTI holds a "
                         "rectified pair")  # fmt: skip
    t_l, t_r = (np.asarray(s.body_from_camera.translation, np.float64) for s in (left, right))
    offset = r_l.T @ (t_r - t_l)  # the right camera's centre in the left camera's frame
    if abs(offset[1]) > TOLERANCE or abs(offset[2]) > TOLERANCE or offset[0] <= 0:
        raise ValueError(f"{who}: the right camera sits at {offset.tolist()} m from the left; "
                         "a KITTI pair is offset along +x only")  # fmt: skip
    t_left, t_right = (np.asarray(s.timestamps, np.float64) for s in (left, right))
    if t_left.shape != t_right.shape or np.max(np.abs(t_left - t_right), initial=0) > TOLERANCE:
        raise ValueError(f"{who}: the two cameras' frames have different times")
    return float(offset[0])


def write_odometry(sequence: Sequence, root: PathLike, *, pair: str = "visible") -> str:
    """Write `sequence`'s stereo pair `pair` as a KITTI odometry folder `root` (module note).

    `read_odometry(root)` reads it back: the same images bit for bit, the same times, the left
    camera's intrinsics, the baseline, and the left camera's ground-truth poses.

    Returns:
        `root`.

    Raises:
        ValueError: no stereo pair `pair`; a pair that is not rectified (different intrinsics
            or resolution, distortion, a relative rotation, an offset off the +x axis, other
            frame times); an image that is not 2-D uint8 / uint16; ground truth that does not
            cover the frames.
        OSError: an image that cannot be written.
    """
    if pair not in sequence.stereo_pairs:
        raise ValueError(f"sequence {sequence.name!r} has no stereo pair {pair!r} (it has "
                         f"{', '.join(sorted(sequence.stereo_pairs)) or 'none'})")  # fmt: skip
    left, right = (sequence.cameras[c] for c in sequence.stereo_pairs[pair])
    baseline = _rectified_baseline(left, right)
    root = os.fspath(root)
    for folder, stream in (("image_0", left), ("image_1", right)):
        os.makedirs(os.path.join(root, folder), exist_ok=True)
        for k in range(len(stream.timestamps)):
            image = np.asarray(stream.images[k])
            if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
                raise ValueError(f"{stream.name} frame {k}: {image.dtype} {image.shape} is not a "
                                 "2-D uint8/uint16 grey image")  # fmt: skip
            path = os.path.join(root, folder, f"{k:06d}.png")
            if not cv2.imwrite(path, image):
                raise OSError(f"cannot write {path}")
    fx, fy, cx, cy = (float(v) for v in np.asarray(left.camera, np.float64))
    intrinsics = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    p0 = np.concatenate([intrinsics, np.zeros((3, 1))], axis=1)
    p1 = p0.copy()
    p1[0, 3] = -fx * baseline
    with open(os.path.join(root, "calib.txt"), "w", encoding="utf-8") as f:
        for name, p in (("P0", p0), ("P1", p1)):
            f.write(f"{name}: " + " ".join(format_float(x) for x in p.reshape(-1)) + "\n")
    times = np.asarray(left.timestamps, np.float64)
    with open(os.path.join(root, "times.txt"), "w", encoding="utf-8") as f:
        f.writelines(format_float(t) + "\n" for t in times)
    if sequence.groundtruth is not None:
        body, _, _ = poses_at(sequence.groundtruth.trajectory, times, tolerance=TOLERANCE)
        r_wb, p_wb = quaternion_to_matrix(np.asarray(body.quaternions)), np.asarray(body.positions)
        r_bc = np.asarray(left.body_from_camera.rotation, np.float64)
        t_bc = np.asarray(left.body_from_camera.translation, np.float64)
        r_wc, p_wc = r_wb @ r_bc, p_wb + r_wb @ t_bc
        rot = np.einsum("ji,njk->nik", r_wc[0], r_wc)  # R_wc(0)^T R_wc(k)
        pos = (p_wc - p_wc[0]) @ r_wc[0]  # R_wc(0)^T (p_wc(k) - p_wc(0))
        write_poses(os.path.join(root, "poses.txt"),
                    Trajectory(times, pos, matrix_to_quaternion(rot)))  # fmt: skip
    return root

"""KITTI odometry folders read as a VO-only `msjax.data.sequence.Sequence` (`read_odometry`).

Layout: `image_0/`, `image_1/` (the official layout
`dataset/sequences/XX/`) or `image_l/`, `image_r/` of `NNNNNN.png`, the rectified grey left and
right images; `calib.txt` with the rectified 3x4 projections P0..P3 (`P0: ...` lines, as the
devkit writes them, or bare lines of 12 numbers in order P0, P1, ...); optional `times.txt`
(without it the nominal 10 Hz, `t_k = 0.1 k`); optional ground truth (`poses.txt` beside the
images, the official `dataset/poses/XX.txt`, or the `poses=` argument). Body frame = the
rectified left camera cam0 (x right, y down, z forward); world = cam0 at frame 0, as KITTI's
poses are; so the world is not z-up and there is no gravity: the sequence has no IMU (`imu=None`)
and is for VO-only runs.

Public names: `read_odometry`, `NOMINAL_RATE_HZ`.
"""

import glob
import os

import numpy as np

from msjax.data._text import DataFormatError, PathLike, error
from msjax.data.kitti_calib import camera_pose, camera_stream, read_calib, rectified_pair
from msjax.data.kitti_poses import read_poses, read_times
from msjax.data.sequence import GroundTruth, Sequence, Trajectory

NOMINAL_RATE_HZ = 10.0
"""Frame rate of KITTI's cameras, used for the frame times of an odometry folder without
`times.txt` (`t_k = k / 10`)."""


def _check_pair(left_dir: str, left: list[str], right_dir: str, right: list[str]) -> None:
    """The two image folders of a stereo pair must hold the same frames (paired by index)."""
    if not left:
        raise FileNotFoundError(f"no images (*.png) in {left_dir}")
    names_l = [os.path.basename(p) for p in left]
    names_r = [os.path.basename(p) for p in right]
    if names_l != names_r:
        n = min(len(names_l), len(names_r))
        k = next((i for i in range(n) if names_l[i] != names_r[i]), n)
        which = (
            f"{len(left)} images in {left_dir} but {len(right)} in {right_dir}"
            if len(left) != len(right) else "different file names"
        )  # fmt: skip
        shown = names_r[k] if k < len(names_r) else "(none)"
        raise DataFormatError(
            f"{right_dir}: frame {k} is {shown}, {left_dir} has "
            f"{names_l[k] if k < len(names_l) else '(none)'}: {which}; a stereo pair needs the "
            "same frames in both folders"
        )


def _official_poses(root: str) -> str | None:
    """`dataset/poses/XX.txt` of an official `dataset/sequences/XX/` folder, if it exists."""
    seq_dir = os.path.abspath(root)
    parent = os.path.dirname(seq_dir)
    if os.path.basename(parent) != "sequences":
        return None
    path = os.path.join(os.path.dirname(parent), "poses", os.path.basename(seq_dir) + ".txt")
    return path if os.path.isfile(path) else None


def read_odometry(
    root: PathLike, *, name: str | None = None, poses: PathLike | None = None
) -> Sequence:
    """Read a KITTI odometry folder (module note) as a VO-only `Sequence`.

    Args:
        root: the folder holding `image_0/` + `image_1/` (or `image_l/` + `image_r/`) and
            `calib.txt`.
        name: the sequence name; default the folder's name.
        poses: a KITTI pose file to use as ground truth; default `poses.txt` in `root`, else
            the official `dataset/poses/XX.txt` of `dataset/sequences/XX/`, else none.

    Returns:
        `Sequence` with cameras "cam0" (left) and "cam1" (right), modality "visible", zero
        distortion, `stereo_pairs={"visible": ("cam0", "cam1")}`; body = cam0 (identity
        `T_bc`), cam1 at `(b, 0, 0)` with `b = -P1[0,3] / P1[0,0]` (m); intrinsics of each camera
        from its projection; frame times from `times.txt` or `t_k = 0.1 k` (then
        `metadata["times"] == "nominal 10 Hz"`); `imu=None`; ground truth (cam0-to-world, world
        = cam0 at frame 0: x right, y down, z forward, no gravity) at the frame times, or None.
        Images are read lazily (frame 0 once, for the resolution).

    Raises:
        FileNotFoundError: `root`, its image folders, any image, or `calib.txt` missing (or a
            `poses` file given but missing).
        DataFormatError: `calib.txt` without P0 / P1 lines of 12 finite numbers, a projection
            with fx or fy <= 0, a baseline <= 0 (file:line); left and right folders with
            different frames; a malformed `times.txt` or pose file, or a count of times or poses
            that differs from the frames (naming the file).
    """
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"no such folder: {root}")
    layouts = (("image_0", "image_1"), ("image_l", "image_r"))
    found = [pair for pair in layouts if os.path.isdir(os.path.join(root, pair[0]))]
    if not found:
        raise FileNotFoundError(f"{root}: no image_0/ (or image_l/) folder of left images")
    left_name, right_name = found[0]
    left_dir, right_dir = os.path.join(root, left_name), os.path.join(root, right_name)
    if not os.path.isdir(right_dir):
        raise FileNotFoundError(f"{root}: {left_name}/ but no {right_name}/ folder")
    left = sorted(glob.glob(os.path.join(glob.escape(left_dir), "*.png")))
    right = sorted(glob.glob(os.path.join(glob.escape(right_dir), "*.png")))
    _check_pair(left_dir, left, right_dir, right)
    calib = os.path.join(root, "calib.txt")
    entries = read_calib(calib, {"P0": 12, "P1": 12})
    cam_l, cam_r, baseline = rectified_pair(calib, entries["P0"], entries["P1"])
    n = len(left)
    times_file = os.path.join(root, "times.txt")
    metadata: dict[str, object] = {"source": "kitti", "root": os.path.abspath(root),
                                   "calib_file": os.path.abspath(calib)}  # fmt: skip
    if os.path.isfile(times_file):
        times = read_times(times_file)
        if times.shape[0] != n:
            raise error(times_file, None, f"{times.shape[0]} times but {n} frames in {left_dir}")
        metadata["times"] = os.path.abspath(times_file)
    else:
        times = np.arange(n, dtype=np.float64) / NOMINAL_RATE_HZ
        metadata["times"] = "nominal 10 Hz"
    if poses is not None and not os.path.isfile(poses):
        raise FileNotFoundError(f"no such pose file: {os.fspath(poses)}")
    in_folder = os.path.join(root, "poses.txt")
    gt_file = (
        os.fspath(poses) if poses is not None
        else in_folder if os.path.isfile(in_folder) else _official_poses(root)
    )  # fmt: skip
    groundtruth = None
    if gt_file is not None:
        traj = read_poses(gt_file)
        if traj.num_poses != n:
            raise error(gt_file, None, f"{traj.num_poses} poses but {n} frames in {left_dir}")
        groundtruth = GroundTruth(Trajectory(times.copy(), traj.positions, traj.quaternions))
        metadata["groundtruth_file"] = os.path.abspath(gt_file)
    cameras = {
        "cam0": camera_stream("cam0", cam_l, left, times, camera_pose()),
        "cam1": camera_stream(
            "cam1", cam_r, right, times, camera_pose(translation=(baseline, 0.0, 0.0))
        ),
    }
    metadata["baseline_m"] = baseline
    return Sequence(
        name=name or os.path.basename(os.path.normpath(os.path.abspath(root))),
        cameras=cameras, imu=None, groundtruth=groundtruth,
        stereo_pairs={"visible": ("cam0", "cam1")}, metadata=metadata,
    )  # fmt: skip

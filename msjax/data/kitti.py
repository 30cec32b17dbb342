"""KITTI: odometry pose and time files, gtsam's text export of the raw OXTS IMU and GPS, and
odometry and raw folders read as a `msjax.data.sequence.Sequence`.

The formats and layouts are described where they are read:
- `msjax.data.kitti_poses`: pose files (`poses/XX.txt`), `times.txt`, gtsam's
  `KittiEquivBiasedImu.txt(.gz)` and `KittiGps_converted.txt`; the pose writer; the numpy
  quaternion <-> rotation-matrix conversions.
- `msjax.data.kitti_calib`: calibration text files (`calib.txt`, `calib_cam_to_cam.txt`, ...).
- `msjax.data.kitti_odometry`: odometry folders (`read_odometry`), VO-only (no IMU).
- `msjax.data.kitti_writer`: a sequence's rectified stereo pair written as an odometry folder
  (`write_odometry`).
- `msjax.data.kitti_raw`: raw synced + rectified drives (`read_raw`), with the OXTS IMU and
  ground truth, and what a raw run needs.

This module re-exports their public names.

Public names: `read_poses`, `write_poses`, `read_times`, `read_oxts_imu`, `read_gps`,
`matrix_to_quaternion`, `quaternion_to_matrix`, `read_calib`, `read_odometry`, `read_stamps`,
`read_raw`, `oxts_poses`, `OXTS_FIELDS`, `NOMINAL_RATE_HZ`, `write_odometry`.
"""

from msjax.data.kitti_calib import read_calib
from msjax.data.kitti_odometry import NOMINAL_RATE_HZ, read_odometry
from msjax.data.kitti_poses import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    read_gps,
    read_oxts_imu,
    read_poses,
    read_times,
    write_poses,
)
from msjax.data.kitti_raw import OXTS_FIELDS, oxts_poses, read_raw, read_stamps
from msjax.data.kitti_writer import write_odometry

__all__ = [
    "NOMINAL_RATE_HZ",
    "OXTS_FIELDS",
    "matrix_to_quaternion",
    "oxts_poses",
    "quaternion_to_matrix",
    "read_calib",
    "read_gps",
    "read_odometry",
    "read_oxts_imu",
    "read_poses",
    "read_raw",
    "read_stamps",
    "read_times",
    "write_odometry",
    "write_poses",
]

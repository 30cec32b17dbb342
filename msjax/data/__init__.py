"""Data: sequences and trajectories, loaders and writers, and the synthetic multispectral world.

Loaders (`euroc`, `kitti`, `tum`, `ms2`, `tno`) read files into the containers of `sequence`;
malformed files raise `DataFormatError` naming the file and line. `calibration` holds what the
vision front-end takes: a rig's calibration and the images of one instant (`Frame`). `synthetic`
is the thesis's multispectral data set as a deterministic simulator (`synthetic.GRID`,
`synthetic.sequence`).
"""

from msjax.data import (
    euroc,
    kalibr,
    kitti,
    ms2,
    render,
    rosbag,
    scene,
    synthetic,
    tno,
    trajectories,
    tum,
)
from msjax.data._text import DataFormatError
from msjax.data.calibration import CameraCalibration, Frame, RigCalibration
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
)

__all__ = [
    "CameraCalibration",
    "CameraStream",
    "DataFormatError",
    "Frame",
    "GroundTruth",
    "ImuData",
    "LazyImages",
    "RigCalibration",
    "Sequence",
    "Trajectory",
    "euroc",
    "kalibr",
    "rosbag",
    "kitti",
    "ms2",
    "render",
    "scene",
    "synthetic",
    "tno",
    "trajectories",
    "tum",
]

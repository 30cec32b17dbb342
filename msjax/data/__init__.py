"""Data: sequences and trajectories, loaders and writers, and the synthetic multispectral world.

Loaders (`euroc`, `kitti`, `tum`, `ms2`, `tno`) read files into the containers of `sequence`;
malformed files raise `DataFormatError` naming the file and line. `synthetic` is the thesis's
multispectral data set as a deterministic simulator (`synthetic.GRID`, `synthetic.sequence`).
"""

from msjax.data import euroc, kitti, ms2, render, scene, synthetic, tno, trajectories, tum
from msjax.data._text import DataFormatError
from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
)

__all__ = [
    "CameraStream",
    "DataFormatError",
    "GroundTruth",
    "ImuData",
    "LazyImages",
    "Sequence",
    "Trajectory",
    "euroc",
    "kitti",
    "ms2",
    "render",
    "scene",
    "synthetic",
    "tno",
    "trajectories",
    "tum",
]

"""Data: sequences and trajectories, loaders and writers, and the synthetic multispectral world."""

from msjax.data.sequence import (
    CameraStream,
    GroundTruth,
    ImuData,
    LazyImages,
    Sequence,
    Trajectory,
)

__all__ = ["CameraStream", "GroundTruth", "ImuData", "LazyImages", "Sequence", "Trajectory"]

"""Image front-end (OpenCV + numpy): rectification, features, stereo, tracking, thermal, configs.

Everything here takes numpy images and returns numpy arrays padded to a fixed capacity with a
boolean mask (DESIGN.md §7), ready for the JAX back-end (`msjax.vio`).
"""

from msjax.vision.features import Features, describe, detect, extract, match_descriptors
from msjax.vision.multispectral import (
    CONFIGS,
    CrossModalMatches,
    FourWayLinks,
    Frontend,
    FrontendOptions,
    FrontendOutput,
    FrontendStatus,
    link_fourway,
    match_cross_modal,
)
from msjax.vision.stereo import (
    Rectifier,
    StereoMatches,
    match,
    match_ncc,
    refine,
    triangulate,
)
from msjax.vision.thermal import destripe, is_blank, normalize
from msjax.vision.tracking import track

__all__ = [
    "CONFIGS",
    "CrossModalMatches",
    "Features",
    "FourWayLinks",
    "Frontend",
    "FrontendOptions",
    "FrontendOutput",
    "FrontendStatus",
    "Rectifier",
    "StereoMatches",
    "describe",
    "destripe",
    "detect",
    "extract",
    "is_blank",
    "link_fourway",
    "match",
    "match_cross_modal",
    "match_descriptors",
    "match_ncc",
    "normalize",
    "refine",
    "track",
    "triangulate",
]

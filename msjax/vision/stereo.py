"""Stereo rectification from calibration, epipolar-band matching, triangulation from disparity.

Rectification rotates both cameras into one orientation whose x axis points from the left
optical centre to the right one, and resamples both images with one shared pinhole camera, so
that a scene point has the same row in both images and a positive disparity `d = u_l - u_r`.
Two constructions, picked by `method`:
- "opencv": `cv2.stereoRectify` (Bouguet's: each camera rotates half of the relative rotation;
  zero-disparity principal points, `alpha=0`, output size of the left image). It serves rigs
  whose baseline is mostly horizontal with the right camera on the right (visible, thermal,
  EuRoC). For the synthetic visible and thermal pairs (identical orientation, horizontal
  baseline, no distortion) its result is the identity, and `rectify` then copies no pixels.
- "fusiello": the x axis along the baseline, the y axis orthogonal to it and to the left
  optical axis, the z axis completing the frame (Fusiello, Trucco and Verri, "A compact
  algorithm for rectification of stereo pairs", MVA 2000). This serves any baseline
  direction (shared camera: the left camera's mean focal length, scaled to `size`). OpenCV's
  construction would turn the cross-modal pair of the synthetic rig
  (thermal_left 6.5 cm left of, 8 cm below and 3 cm behind visible_left) into a VERTICAL
  stereo pair, which a row-wise matcher cannot use; Fusiello's turns it into a horizontal pair,
  with both images rolled by about 129 degrees about the optical axis and the principal point
  moved so that the mean optical axis lands at the image centre. The thermal image
  (320x256) is resampled into the visible image's size (640x480), i.e. magnified about 1.6x,
  so the shared camera keeps the visible resolution; the rectified thermal image covers only
  the part of that view that its narrower field of view sees, the rest is black (`valid`).
- "auto" (default): "opencv" when it yields a horizontal pair with positive disparity, else
  "fusiello".

Matching (DESIGN.md §7): candidates in the band `|v_l - v_r| < band`, nearest descriptor with
Lowe's ratio test and the left-right (mutual) check, kept if its disparity lies in
`[min_disparity, max_disparity]`. Triangulation: `Z = f b / d`, `X = (u_l - c_x) Z / f_x`,
`Y = (v_l - c_y) Z / f_y` (thesis eq. 1).

Dense epipolar matching (`match_ncc`): for each left corner, the right pixel on the same row
whose window best correlates with the corner's window (zero-mean normalised cross-correlation,
`cv2.matchTemplate`), with a score threshold, a uniqueness (ratio) test against the best peak
elsewhere on the line, a right-to-left back-check and a parabolic sub-pixel fit. It needs no
corner in the right image. For a cross-modal pair, corners detected independently in the two
bands rarely coincide (on the synthetic rig 14 % of the visible corners have a thermal corner
within 2 px of their partner), while printed texture is inverted but present in LWIR; the
absolute value of the correlation (`absolute=True`) matches such inverted patches.

Public names: `Rectifier`, `StereoMatches`, `match`, `match_ncc`, `refine`, `triangulate`.

`Rectifier` lives in `msjax.vision.stereo_rectify`, `StereoMatches`, `match`, `refine` and
`match_ncc` in `msjax.vision.stereo_match`; this module re-exports them and holds `triangulate`.
"""

import numpy as np

from msjax.geometry.camera import PinholeCamera
from msjax.vision.stereo_match import StereoMatches, match, match_ncc, refine
from msjax.vision.stereo_rectify import Rectifier

__all__ = ["Rectifier", "StereoMatches", "match", "match_ncc", "refine", "triangulate"]


def triangulate(
    matches: StereoMatches,
    camera: PinholeCamera,
    baseline: float,
    *,
    min_depth: float = 0.1,
    max_depth: float = 50.0,
) -> tuple[np.ndarray, np.ndarray]:
    """3D points in the rectified left camera from stereo matches (thesis eq. 1).

    Args:
        matches: matches of a rectified pair.
        camera: the shared rectified camera.
        baseline: metres (> 0).
        min_depth, max_depth: depth limits in metres.

    Returns:
        points (N, 3) float64 `(X, Y, Z)`, `Z = f_x b / d`, and mask (N,) bool: valid match,
        disparity > 0 and depth within limits. Invalid rows are 0.
    """
    if not baseline > 0:
        raise ValueError(f"baseline must be positive, got {baseline}")
    fx, fy, cx, cy = (float(np.asarray(v)) for v in camera)
    ul, vl = matches.left[:, 0], matches.left[:, 1]
    d = ul - matches.right[:, 0]
    ok = matches.mask & (d > 0)
    z = fx * baseline / np.where(ok, d, 1.0)
    ok &= (z >= min_depth) & (z <= max_depth)
    pts = np.stack([(ul - cx) * z / fx, (vl - cy) * z / fy, z], axis=1)
    return np.where(ok[:, None], pts, 0.0), ok

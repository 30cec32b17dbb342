"""Cross-modal (visible-thermal) matching: descriptor matching with a geometric check, and
the four-way link of a visible stereo point into both thermal images.

Why each tool exists is described in the module note of `msjax.vision.multispectral`, which
re-exports these names; "module note" below means that one.
"""

from typing import NamedTuple

import cv2
import numpy as np

from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera
from msjax.vision import features as ft
from msjax.vision import stereo


class CrossModalMatches(NamedTuple):
    """Matches between a visible and a thermal image, padded to the visible capacity N.

    Attributes:
        visible: (N, 2) float64 pixels in the visible image.
        thermal: (N, 2) float64 pixels in the thermal image.
        mask: (N,) bool, matches that passed the descriptor tests and the geometric check.
        descriptor_mask: (N,) bool, matches that passed the descriptor tests only.
    """

    visible: np.ndarray
    thermal: np.ndarray
    mask: np.ndarray
    descriptor_mask: np.ndarray


def match_cross_modal(
    visible: ft.Features,
    thermal_features: ft.Features,
    *,
    ratio: float = 0.9,
    max_distance: float | None = None,
    search_radius: float | None = None,
    geometric: str = "homography",
    threshold_px: float = 3.0,
) -> CrossModalMatches:
    """Match visible to thermal features: descriptors, then a geometric check.

    Args:
        visible, thermal_features: features of the two images, described with
            `polarity_invariant=True` (module note).
        ratio: Lowe's ratio (looser than within a modality: cross-modal descriptors are less
            distinctive, the geometric check removes what the ratio test lets through).
        max_distance: optional absolute bound on the descriptor distance.
        search_radius: if given, candidates lie within this many pixels of the same position
            (registered or nearly registered images).
        geometric: "homography" (RANSAC homography with `threshold_px`; right for registered
            images and distant scenes), or "none".
        threshold_px: RANSAC reprojection threshold, pixels.

    Returns:
        `CrossModalMatches`; fewer than 4 descriptor matches leave `mask` all False under
        "homography".
    """
    if geometric not in ("homography", "none"):
        raise ValueError(f"geometric must be 'homography' or 'none', got {geometric!r}")
    allowed = None
    if search_radius is not None:
        diff = visible.points[:, None, :] - thermal_features.points[None, :, :]
        allowed = np.sum(diff * diff, axis=-1) < search_radius**2
    index, valid, _ = ft.match_descriptors(
        visible, thermal_features, allowed=allowed, ratio=ratio, max_distance=max_distance
    )
    pv = np.where(valid[:, None], visible.points, 0.0)
    pt = np.where(valid[:, None], thermal_features.points[index], 0.0)
    mask = valid.copy()
    if geometric == "homography":
        mask[:] = False
        idx = np.flatnonzero(valid)
        if len(idx) >= 4:
            _, inl = cv2.findHomography(
                pv[idx].astype(np.float32), pt[idx].astype(np.float32), cv2.RANSAC,
                float(threshold_px), maxIters=2000, confidence=0.999,
            )  # fmt: skip
            if inl is not None:
                mask[idx] = inl.reshape(-1).astype(bool)
    return CrossModalMatches(pv, pt, mask, valid)


class FourWayLinks(NamedTuple):
    """For each visible stereo match, its partners in the two thermal images.

    Attributes:
        thermal_left: (N, 2) float64 pixels in the rectified thermal-left image (thermal pair).
        thermal_right: (N, 2) float64 pixels in the rectified thermal-right image.
        mask: (N,) bool, four-way matched.
    """

    thermal_left: np.ndarray
    thermal_right: np.ndarray
    mask: np.ndarray


def _project(camera: PinholeCamera, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Pixels of camera-frame points and a mask of those in front.
    fx, fy, cx, cy = (float(np.asarray(v)) for v in camera)
    front = x[:, 2] > 1e-6
    z = np.where(front, x[:, 2], 1.0)
    return np.stack([fx * x[:, 0] / z + cx, fy * x[:, 1] / z + cy], axis=1), front


def link_fourway(
    visible_points: np.ndarray,
    visible_mask: np.ndarray,
    cross: tuple[np.ndarray, np.ndarray],
    cross_rig: tuple[np.ndarray, PinholeCamera, float],
    thermal: tuple[np.ndarray, np.ndarray],
    thermal_rig: tuple[se3.Pose, np.ndarray, PinholeCamera, float],
    *,
    link_radius: float = 4.0,
    window: int = 15,
    min_score: float = 0.7,
) -> FourWayLinks:
    """Find each visible stereo point in both thermal images (the four-way matching, module note).

    Args:
        visible_points: (N, 3) triangulated in the rectified visible-left camera, metres.
        visible_mask: (N,) bool.
        cross: the rectified cross-modal pair (visible_left, thermal_left) images, uint8.
        cross_rig: (`R` (3, 3) rectified-cross-left from rectified-visible-left axes (the same
            optical centre), the cross pair's rectified camera, its baseline in metres).
        thermal: the rectified thermal pair (left, right) images, uint8.
        thermal_rig: (`thermal_from_visible` (`x_t = R x_v + t`, rectified visible-left to
            rectified thermal-left), `R` (3, 3) rectified-thermal-left from rectified-cross-
            right axes (both the thermal_left optical centre), the thermal pair's rectified
            camera, its baseline in metres).
        link_radius: pixels of disparity searched around the disparity each pair's geometry
            predicts from the visible depth.
        window, min_score: `stereo.match_ncc` window and least correlation.

    Returns:
        `FourWayLinks` (N).
    """
    pts, mask = ft.check_points(visible_points[:, :2], visible_mask)
    xv = np.asarray(visible_points, np.float64)
    r_cv, cam_c, base_c = cross_rig
    x_c = xv @ np.asarray(r_cv).T
    p_c, front = _project(cam_c, x_c)
    mask = mask & front
    d_c = float(np.asarray(cam_c.fx)) * base_c / np.where(front, x_c[:, 2], 1.0)
    # Cross-modal: |NCC| (inverted contrast), in a narrow window around the predicted disparity.
    cm, _ = stereo.match_ncc(
        cross[0], cross[1], p_c, mask, window=window, min_disparity=d_c - link_radius,
        max_disparity=d_c + link_radius, min_score=min_score, ratio=None, absolute=True,
    )  # fmt: skip
    t_from_v, r_tc, cam_t, base_t = thermal_rig
    # The matched thermal pixel, from the cross pair's rectification into the thermal pair's.
    fx, fy, cx, cy = (float(np.asarray(v)) for v in cam_c)
    ray = np.stack([(cm.right[:, 0] - cx) / fx, (cm.right[:, 1] - cy) / fy,
                    np.ones(len(pts))], axis=1)  # fmt: skip
    p_t, front_t = _project(cam_t, ray @ np.asarray(r_tc).T)
    x_t = xv @ np.asarray(t_from_v.rotation).T + np.asarray(t_from_v.translation)
    ok = cm.mask & front_t & (x_t[:, 2] > 1e-6)
    d_t = float(np.asarray(cam_t.fx)) * base_t / np.where(ok, x_t[:, 2], 1.0)
    tm, _ = stereo.match_ncc(
        thermal[0], thermal[1], p_t, ok, window=window, min_disparity=d_t - link_radius,
        max_disparity=d_t + link_radius, min_score=min_score, ratio=None,
    )  # fmt: skip
    return FourWayLinks(tm.left, tm.right, tm.mask)

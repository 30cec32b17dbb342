"""The stereo VO on real KITTI images (`../shared/data/kitti_odometry_clip`, README "Real images").

The fast test checks the stereo stage against OpenCV's StereoSGBM on real frames (no JAX); the
slow one runs `pipeline.run_sequence` on the whole clip with the KITTI preset and bounds its
accuracy. Missing data skips them, or fails them under `MSJAX_REQUIRE_DATA=1` (as CI sets).
"""

import cv2
import numpy as np
import pytest

from msjax.data import kitti
from msjax.vision import features, stereo
from tests.conftest import data_dir, missing_data


def _clip():
    root = data_dir()
    if root is None or not (root / "kitti_odometry_clip").is_dir():
        missing_data("the KITTI odometry clip (kitti_odometry_clip)")
    return kitti.read_odometry(root / "kitti_odometry_clip")


def _sgbm(left, right):
    sgbm = cv2.StereoSGBM_create(0, 128, 7, 8 * 49, 32 * 49, 1, 63, 10, 100, 32,
                                 cv2.STEREO_SGBM_MODE_SGBM_3WAY)  # fmt: skip
    return sgbm.compute(left, right).astype(np.float32) / 16.0


def test_ncc_stereo_matches_sgbm_on_real_frames():
    """Row correlation pairs more left corners than descriptor matching and agrees with SGBM.

    Measured on frames 0, 25, 50 (1500 corners, grid 16x5): "ncc" pairs 49-55 % of the corners
    (the descriptor matcher with its KLT refinement 25-31 %), and its disparity differs from
    SGBM's (at the nearest pixel, where SGBM has one and the two agree to 2 px) by a median
    +0.06 % (0.016 px); the refined descriptor matches sit 0.6-1.7 % below SGBM at disparities
    under 20 px. Bounds: at least 40 % paired, median relative difference within 0.2 % (a
    0.1 px bias at the median disparity of about 20 px would be 0.5 %).
    """
    seq = _clip()
    left_cam, right_cam = (seq.cameras[c] for c in seq.stereo_pairs["visible"])
    fx, b = float(left_cam.camera.fx), float(right_cam.body_from_camera.translation[0])
    paired, rel = [], []
    for k in (0, 25, 50):
        il, ir = left_cam.images[k], right_cam.images[k]
        pts, mask = features.detect(il, capacity=1500, grid=(16, 5))
        m, _ = stereo.match_ncc(il, ir, pts, mask, window=7, min_disparity=fx * b / 80.0,
                                max_disparity=fx * b / 0.1)  # fmt: skip
        paired.append(m.num_valid / mask.sum())
        d = m.left[:, 0] - m.right[:, 0]
        q = np.rint(m.left).astype(int)
        ref = _sgbm(il, ir)[q[:, 1], q[:, 0]]
        ok = m.mask & (ref > 1.0) & (np.abs(d - ref) < 2.0)
        assert ok.sum() > 0.8 * m.num_valid  # gross disagreement is rare
        rel.append((d[ok] - ref[ok]) / ref[ok])
    assert min(paired) >= 0.4, paired
    assert abs(np.median(np.concatenate(rel))) < 0.002


def test_frontend_ncc_and_left_only_tracking_on_a_real_pair():
    """`Frontend(stereo_matcher="ncc")` pairs more corners than the descriptor matcher on a real
    pair (measured on pair 10: 1500 corners, 780 ncc stereo matches against 431), and
    `track_right=False` leaves the left correspondences as they are with no right pixels."""
    from msjax import vision

    seq = _clip()
    opts = dict(capacity=1500, grid=(16, 5), max_depth=80.0)
    pair = (seq.frame(10), seq.frame(11))
    ncc = vision.Frontend(seq.rig, "visible", stereo_matcher="ncc", **opts).process(*pair)
    desc = vision.Frontend(seq.rig, "visible", **opts).process(*pair)
    left = vision.Frontend(seq.rig, "visible", stereo_matcher="ncc", track_right=False, **opts)
    left_only = left.process(*pair)
    assert ncc.status == desc.status == vision.FrontendStatus.ok
    assert ncc.counts["stereo_matches"] > 1.4 * desc.counts["stereo_matches"]
    assert ncc.mask_right.sum() > 0.5 * ncc.mask.sum()
    np.testing.assert_array_equal(left_only.mask, ncc.mask)
    np.testing.assert_array_equal(left_only.pixels, ncc.pixels)
    assert not left_only.mask_right.any() and not left_only.pixels_right.any()


@pytest.mark.slow
def test_vo_on_the_real_clip():
    """`msjax run --kitti` on the clip: nearly every pair measured, drift and ATE bounded.

    Measured (README, "Real images"): 50/50 pairs, drift 0.83 %, ATE 0.085 m, end rotation
    error 1.05 deg. The OpenCV references of the clip's README give 0.66 % / 0.054 m (SGBM) and
    1.22 % / 0.178 m (LK); the SGBM pipeline with 1000 or 2000 corners instead of 1500 gives
    0.72 % / 0.079 m and 0.68 % / 0.059 m. The bounds, 1.0 % and 0.11 m, sit between the SGBM
    family and the LK reference, and the front-end's defaults (tuned on the synthetic world:
    1.51 % and 0.234 m) fail them.
    """
    from msjax.vio import pipeline

    seq = _clip()
    result = pipeline.run_sequence(seq, ["visible"], progress=False)
    vo = result["results"]["visible"]["vo"]
    assert vo["status"] == "ok"
    # A pair goes unmeasured if its BA inliers drop under visual.MIN_INLIERS (20). Measured: all
    # 50 pairs, median 389 inliers (19x that floor), far beyond what image noise moves.
    # At least 45 of 50 (90 %) leaves room to retune the front-end. A front-end or RANSAC
    # regression loses most pairs and fails; the drift and ATE bounds below check accuracy.
    slot = vo["counts"]["slots"][0]
    assert slot["pairs"] == 50 and slot["measured"] >= 45
    assert vo["drift_percent"] < 1.0
    assert vo["ate"]["rmse"] < 0.11
    assert vo["final_rotation_error_deg"] < 1.5

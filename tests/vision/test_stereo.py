"""Tests of msjax/vision/stereo.py: rectification, epipolar matching, triangulation."""

import cv2
import numpy as np
import pytest

from msjax.data import euroc, synthetic
from msjax.vision import features as ft
from msjax.vision import stereo
from tests.vision import plane_sequence


@pytest.fixture(scope="module")
def plane():
    return plane_sequence(frames=1, depth=3.0)


def _project(k, x):
    return (x[:, :2] / x[:, 2:]) @ k[:2, :2].T + k[:2, 2]


def test_synthetic_pairs_rectify_to_identity(plane):
    for pair, baseline in (("visible", 0.12), ("thermal", 0.25)):
        r = stereo.Rectifier.for_pair(plane.rig, pair)
        left = plane.cameras[plane.stereo_pairs[pair][0]]
        assert r.method == "opencv" and r.identity
        np.testing.assert_allclose(r.rect_from_left, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(r.rect_from_right, np.eye(3), atol=1e-12)
        np.testing.assert_allclose([float(v) for v in r.camera], [float(v) for v in left.camera],
                                   rtol=1e-12)  # fmt: skip
        np.testing.assert_allclose(r.baseline, baseline, rtol=1e-6)  # float32 rig constants
        np.testing.assert_allclose(r.body_from_rectified_left.rotation,
                                   left.body_from_camera.rotation, atol=1e-12)  # fmt: skip
        img = left.images[0]
        a, b = r.rectify(img, img)
        assert a is img and b is img  # identity: no resampling


def test_cross_modal_rectification_is_exact():
    """visible_left + thermal_left: different intrinsics and sizes, a mostly vertical offset."""
    seq = plane_sequence(frames=1)
    r = stereo.Rectifier.for_pair(seq.rig, "multispectral")
    assert r.method == "fusiello" and not r.identity and r.size == (640, 480)
    for rot in (r.rect_from_left, r.rect_from_right):
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    # Random points 1-10 m in front: same row in both rectified cameras, positive disparity
    # f b / Z, to float64 precision.
    vis, th = seq.cameras["visible_left"], seq.cameras["thermal_left"]
    rng = np.random.default_rng(0)
    x_l = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 10, 50)]
    r_bl, t_bl = (np.asarray(a, np.float64) for a in vis.body_from_camera)
    r_bt, t_bt = (np.asarray(a, np.float64) for a in th.body_from_camera)
    x_t = (x_l @ r_bl.T + t_bl - t_bt) @ r_bt  # visible_left -> body -> thermal_left
    rl = x_l @ r.rect_from_left.T
    rr = x_t @ r.rect_from_right.T
    ul, ur = _project(r.k, rl), _project(r.k, rr)
    np.testing.assert_allclose(ul[:, 1], ur[:, 1], atol=1e-9)
    np.testing.assert_allclose(ul[:, 0] - ur[:, 0], r.k[0, 0] * r.baseline / rl[:, 2], rtol=1e-9)
    np.testing.assert_allclose(r.baseline, np.linalg.norm(t_bt - t_bl), rtol=1e-6)
    with pytest.raises(ValueError, match="vertical"):
        stereo.Rectifier(vis.calibration, th.calibration, method="opencv")


def test_plane_matches_and_depth(plane):
    r = stereo.Rectifier.for_pair(plane.rig, "visible")
    left = plane.cameras["visible_left"].images[0]
    right = plane.cameras["visible_right"].images[0]
    fl, fr = ft.extract(left), ft.extract(right, capacity=600)
    m = stereo.refine(left, right, stereo.match(fl, fr, band=1.5), band=1.5)
    assert m.num_valid >= 150
    assert np.all(np.abs(m.left[m.mask, 1] - m.right[m.mask, 1]) < 1.5)
    pts, ok = stereo.triangulate(m, r.camera, r.baseline)
    assert ok.sum() == m.num_valid
    # Plane at exactly 3 m; the disparity is 19.2 px, KLT-refined to ~0.02 px: 0.1 % of depth.
    # The block texture repeats, so a wrong match can survive the band and ratio tests (one of
    # ~200 here); the VO back-end's RANSAC removes such outliers.
    rel = np.abs(pts[ok, 2] - 3.0) / 3.0
    assert np.mean(rel < 5e-3) > 0.98
    # Thesis eq. 1 written out.
    fx, fy, cx, cy = (float(np.asarray(v)) for v in r.camera)
    d = m.left[ok, 0] - m.right[ok, 0]
    z = fx * r.baseline / d
    expected = np.c_[(m.left[ok, 0] - cx) * z / fx, (m.left[ok, 1] - cy) * z / fy, z]
    np.testing.assert_allclose(pts[ok], expected, rtol=1e-12)
    assert not pts[~ok].any()


def test_zero_disparity_and_invalid_depth(plane):
    img = plane.cameras["visible_left"].images[0]
    f = ft.extract(img)
    m = stereo.match(f, f)  # right == left: every true partner at zero disparity
    assert m.num_valid == 0 and not m.left.any()
    bad = stereo.StereoMatches(np.array([[100.0, 50.0], [100.0, 50.0], [100.0, 50.0]]),
                               np.array([[100.0, 50.0], [101.0, 50.0], [99.999, 50.0]]),
                               np.ones(3, bool))  # fmt: skip
    cam = synthetic.rig()["visible_left"][1]
    pts, ok = stereo.triangulate(bad, cam, 0.12)  # d = 0, -1, 0.001 px (Z = 57.6 km)
    assert not ok.any() and np.all(np.isfinite(pts)) and not pts.any()


def test_euroc_rectified_rows_agree(shared_data):
    seq = euroc.read_sequence(shared_data / "euroc_v101_stereo")
    r = stereo.Rectifier.for_pair(seq.rig, "visible")
    assert r.method == "opencv" and not r.identity
    dys, depths = [], []
    for k in range(0, 10, 2):
        left, right = r.rectify(seq.cameras["cam0"].images[k], seq.cameras["cam1"].images[k])
        fl = ft.extract(left, region=r.valid_left)
        fr = ft.extract(right, capacity=600, region=r.valid_right)
        # A 3 px band: the rectification itself is judged here, not forced by the matcher.
        m = stereo.refine(left, right, stereo.match(fl, fr, band=3.0), band=3.0)
        dys.append(np.abs(m.left[m.mask, 1] - m.right[m.mask, 1]))
        pts, ok = stereo.triangulate(m, r.camera, r.baseline)
        depths.append(pts[ok, 2])
    dy, z = np.concatenate(dys), np.concatenate(depths)
    print(f"EuRoC V1_01 rectified |dy|: median {np.median(dy):.3f} px, "
          f"95% {np.quantile(dy, 0.95):.3f} px over {dy.size} matches; depth median "
          f"{np.median(z):.2f} m")  # fmt: skip
    assert dy.size > 400
    # Calibrated EuRoC rig: rows agree to a fraction of a pixel (measured median 0.08 px,
    # 99.8 % below 1 px); the rare |dy| > 1 px are wrong matches inside the 3 px band.
    assert np.median(dy) < 0.2 and np.mean(dy < 1.0) > 0.98
    # The MAV stands in the Vicon room: the scene lies 1-10 m away.
    assert 1.0 < np.median(z) < 10.0 and np.quantile(z, 0.05) > 0.3


@pytest.mark.slow
def test_rendered_synthetic_depth(tmp_path, monkeypatch):
    """On the renderer's images, stereo depth agrees with its ground-truth depth map."""
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path))
    seq = synthetic.sequence("traj1-none-objects", duration=1.0, resolution=(320, 240))
    r = stereo.Rectifier.for_pair(seq.rig, "visible")
    assert r.identity
    left, right = seq.cameras["visible_left"].images[0], seq.cameras["visible_right"].images[0]
    fl, fr = ft.extract(left, capacity=200), ft.extract(right, capacity=400)
    m = stereo.refine(left, right, stereo.match(fl, fr))
    assert np.all(np.abs(m.left[m.mask, 1] - m.right[m.mask, 1]) < 1.5)
    pts, ok = stereo.triangulate(m, r.camera, r.baseline)
    depth = synthetic.frame_labels(seq, "visible_left", 0).depth
    ij = np.rint(m.left[ok]).astype(int)
    truth = depth[ij[:, 1], ij[:, 0]]
    rel = np.abs(pts[ok, 2] - truth) / truth
    print(f"rendered synthetic: {ok.sum()} points, median relative depth error "
          f"{np.median(rel):.4f}")  # fmt: skip
    assert ok.sum() >= 20
    # Sub-pixel disparities of 4-25 px at 320x240: a few % for most points; corners on depth
    # edges read the ground truth of the wrong surface, hence the quantile.
    assert np.median(rel) < 0.03 and np.quantile(rel, 0.8) < 0.08


def _shifted_pair(shift: float):
    """A blurred random-block image and the same image moved left by `shift` px (sub-pixel)."""
    rng = np.random.default_rng(3)
    blocks = rng.integers(20, 236, size=(24, 32)).astype(np.uint8)
    img = cv2.GaussianBlur(cv2.resize(blocks, (320, 240), interpolation=cv2.INTER_NEAREST),
                           (0, 0), 1.5)  # fmt: skip
    warp = np.array([[1.0, 0.0, -shift], [0.0, 1.0, 0.0]])
    right = cv2.warpAffine(img, warp, (320, 240), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)  # fmt: skip
    return img, right


def test_match_ncc_recovers_subpixel_disparity_and_inverted_contrast():
    left, right = _shifted_pair(12.3)
    f = ft.extract(left, capacity=100)
    m, score = stereo.match_ncc(left, right, f.points, f.mask, max_disparity=40.0)
    assert m.num_valid >= 40
    d = m.left[m.mask, 0] - m.right[m.mask, 0]
    # Parabolic peak on a 1.5-px-blurred texture: the bias is a few hundredths of a pixel.
    np.testing.assert_allclose(np.median(d), 12.3, atol=0.05)
    assert np.quantile(np.abs(d - 12.3), 0.9) < 0.15
    assert np.all(score[m.mask] >= 0.7) and not score[~m.mask].any()
    assert np.all(m.left[m.mask, 1] == m.right[m.mask, 1])
    # Inverted contrast (a cross-modal pair): only |NCC| finds the partners.
    inverted = (255 - right).astype(np.uint8)
    signed, _ = stereo.match_ncc(left, inverted, f.points, f.mask, max_disparity=40.0)
    absolute, _ = stereo.match_ncc(left, inverted, f.points, f.mask, max_disparity=40.0,
                                   absolute=True)  # fmt: skip
    # Signed NCC still finds look-alike edges elsewhere on the row, never the partner.
    d_signed = signed.left[signed.mask, 0] - signed.right[signed.mask, 0]
    assert not np.any(np.abs(d_signed - 12.3) < 1.0)
    # NCC(left, 255 - right) = -NCC(left, right) exactly, so |NCC| keeps the same peaks; its
    # uniqueness test also sees the inverted look-alikes, so it keeps a subset (most of them).
    assert not np.any(absolute.mask & ~m.mask)
    assert absolute.num_valid >= 0.8 * m.num_valid
    np.testing.assert_allclose(absolute.right[absolute.mask], m.right[absolute.mask], atol=1e-6)


def test_match_ncc_windows_textureless_and_bad_arguments():
    left, right = _shifted_pair(12.3)
    f = ft.extract(left, capacity=60)
    # A per-point disparity window that excludes the truth leaves nothing at a true peak:
    # the winner sits at the window's edge and is not a peak, or fails the back-check.
    lo = np.full(len(f.points), 20.0)
    m, _ = stereo.match_ncc(left, right, f.points, f.mask, min_disparity=lo, max_disparity=lo + 8)
    assert m.num_valid <= 2
    m, _ = stereo.match_ncc(left, right, f.points, f.mask, min_disparity=10.0, max_disparity=15.0,
                            ratio=None)  # fmt: skip
    assert m.num_valid >= 40
    flat = np.full_like(left, 128)
    m, score = stereo.match_ncc(left, flat, f.points, f.mask, max_disparity=40.0)
    assert m.num_valid == 0 and not m.right.any() and not score.any()
    with pytest.raises(ValueError, match="window"):
        stereo.match_ncc(left, right, f.points, f.mask, window=4)
    with pytest.raises(ValueError, match="right_image"):
        stereo.match_ncc(left, right.astype(np.float32), f.points, f.mask)


def test_bad_arguments(plane, unchecked):
    vis = plane.cameras["visible_left"]
    with unchecked(), pytest.raises(ValueError, match="left"):
        stereo.Rectifier("cam0", vis.calibration)  # type: ignore[arg-type]
    with unchecked(), pytest.raises(ValueError, match="CameraCalibration"):
        stereo.Rectifier(vis, vis.calibration)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="method"):
        stereo.Rectifier(vis.calibration, plane.rig.cameras["visible_right"], method="bouguet")
    with pytest.raises(ValueError, match="baseline"):
        stereo.Rectifier(vis.calibration, vis.calibration)
    with unchecked(), pytest.raises(ValueError, match="RigCalibration"):
        stereo.Rectifier.for_pair(plane, "visible")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pair"):
        stereo.Rectifier.for_pair(plane.rig, "infrared")
    r = stereo.Rectifier.for_pair(plane.rig, "visible")
    with pytest.raises(ValueError, match="left"):
        r.rectify(np.zeros((10, 10), np.uint8), np.zeros((480, 640), np.uint8))
    f = ft.extract(vis.images[0], capacity=10)
    with pytest.raises(ValueError, match="band"):
        stereo.match(f, f, band=0.0)
    with pytest.raises(ValueError, match="max_disparity"):
        stereo.match(f, f, min_disparity=5.0, max_disparity=2.0)
    with pytest.raises(ValueError, match="baseline"):
        stereo.triangulate(stereo.match(f, f), r.camera, -0.1)

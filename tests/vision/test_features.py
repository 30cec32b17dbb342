"""Tests of msjax/vision/features.py: bucketed GFTT, gradient-histogram descriptors, matching."""

import cv2
import numpy as np
import pytest

from msjax.vision import features as ft
from tests.vision import texture


@pytest.fixture(scope="module")
def image():
    return cv2.resize(texture(0)[:960, :1280], (640, 480), interpolation=cv2.INTER_AREA)


def _reference_hog(img, point, cell=5, fold=False):
    """Plain-loop version of the descriptor (4x4 cells x 8 bins, soft orientation binning)."""
    size = 4 * cell
    h, w = img.shape
    u, v = (int(np.rint(c)) for c in point)
    hist = np.zeros((4, 4, 8))
    sigma = size / 2.0
    for i in range(size):
        for j in range(size):
            y, x = v - (size + 2) // 2 + 1 + i, u - (size + 2) // 2 + 1 + j
            pix = lambda yy, xx: float(img[min(max(yy, 0), h - 1), min(max(xx, 0), w - 1)])  # noqa: E731
            gx = pix(y, x + 1) - pix(y, x - 1)
            gy = pix(y + 1, x) - pix(y - 1, x)
            mag = np.hypot(gx, gy)
            ang = np.arctan2(gy, gx) % (np.pi if fold else 2 * np.pi)
            pos = ang / (np.pi if fold else 2 * np.pi) * 8
            b0 = int(np.floor(pos)) % 8
            frac = pos - np.floor(pos)
            r2 = (i - (size - 1) / 2) ** 2 + (j - (size - 1) / 2) ** 2
            wgt = mag * np.exp(-r2 / (2 * sigma**2))
            hist[i // cell, j // cell, b0] += wgt * (1 - frac)
            hist[i // cell, j // cell, (b0 + 1) % 8] += wgt * frac
    d = hist.ravel()
    d = d / max(np.linalg.norm(d), 1e-12)
    d = np.minimum(d, 0.2)
    return d / max(np.linalg.norm(d), 1e-12)


def test_detect_capacity_mask_and_border(image):
    pts, mask = ft.detect(image, capacity=150, border=12)
    assert pts.shape == (150, 2) and pts.dtype == np.float64 and mask.dtype == np.bool_
    assert mask.sum() == 150
    h, w = image.shape
    p = pts[mask]
    # cornerSubPix moves a corner by less than 1.5 px (it is reverted otherwise).
    assert np.all((p >= 12 - 1.5) & (p <= np.array([w, h]) - 1 - 12 + 1.5))
    d = np.max(np.abs(p[:, None] - p[None]), axis=-1) + np.eye(len(p)) * 1e9
    # Each corner is the maximum of the 9x9 square around it (min_distance / 2 = 4), so no two
    # lie within 4 px (Chebyshev), less the sub-pixel moves of both.
    assert d.min() > 4.0 - 2 * 1.5


def test_grid_bucketing_spreads_corners(image):
    # Left half: strong texture; right half: the same texture at 1/10 contrast. Plain GFTT
    # puts nearly all corners on the left; bucketing gives each cell its share.
    img = image.copy()
    img[:, 320:] = (128 + (img[:, 320:].astype(int) - 128) // 10).astype(np.uint8)
    pts, mask = ft.detect(img, capacity=200, grid=(8, 6), quality=0.001)
    right = np.count_nonzero(mask & (pts[:, 0] > 330))
    plain = cv2.goodFeaturesToTrack(img, 200, 0.001, 8.0).reshape(-1, 2)
    assert right >= 80  # about half of 200 (each of the 48 cells holds ~4-5)
    assert np.count_nonzero(plain[:, 0] > 330) < 0.5 * right


def test_blank_image_has_no_features():
    for value in (0, 128, 255):
        pts, mask = ft.detect(np.full((120, 160), value, np.uint8), capacity=50)
        assert not mask.any() and not pts.any()
        f = ft.extract(np.full((120, 160), value, np.uint8), capacity=50)
        assert f.num_valid == 0 and not f.descriptors.any()


@pytest.mark.parametrize("fold", [False, True])
def test_descriptor_matches_reference_loop(image, fold):
    pts = np.array([[100.3, 200.7], [320.0, 240.0], [3.0, 4.0]])  # the last one at the border
    d = ft.describe(image, pts, np.ones(3, bool), polarity_invariant=fold)
    assert d.shape == (3, 128) and d.dtype == np.float32
    for i in range(3):
        # cv2.cartToPolar's angle is accurate to about 0.3 degrees (OpenCV documentation),
        # which moves up to 0.3/45 of a pixel's weight between neighbouring bins; on these
        # unit-norm descriptors that is below 1e-3 (measured: at most 4e-5).
        np.testing.assert_allclose(d[i], _reference_hog(image, pts[i], fold=fold), atol=1e-3)


def test_descriptor_properties(image):
    pts, mask = ft.detect(image, capacity=100)
    mask[5] = False
    d = ft.describe(image, pts, mask)
    np.testing.assert_allclose(np.linalg.norm(d[mask], axis=1), 1.0, rtol=1e-5)
    assert not d[5].any()
    # Integer translation of the image and the points: identical descriptors.
    shifted = np.roll(image, (7, 11), axis=(0, 1))
    ok = mask & np.all((pts > 40) & (pts < [600, 440]), axis=1)
    np.testing.assert_allclose(ft.describe(shifted, pts + [11, 7], ok)[ok], d[ok], atol=1e-6)
    # Inverted contrast: identical when polarity-invariant, different otherwise.
    inv = 255 - image
    pi = ft.describe(image, pts, ok, polarity_invariant=True)
    np.testing.assert_allclose(ft.describe(inv, pts, ok, polarity_invariant=True)[ok], pi[ok],
                               atol=1e-6)  # fmt: skip
    assert np.mean(np.sum(ft.describe(inv, pts, ok)[ok] * d[ok], axis=1)) < 0.5


def test_sift_method(image):
    pts, mask = ft.detect(image, capacity=40)
    d = ft.describe(image, pts, mask, method="sift")
    np.testing.assert_allclose(np.linalg.norm(d[mask], axis=1), 1.0, rtol=1e-5)
    # Translation-covariant like "hog": the shifted image at the shifted points matches.
    shifted = np.roll(image, (7, 11), axis=(0, 1))
    d2 = ft.describe(shifted, pts + [11, 7], mask, method="sift")
    a = ft.Features(pts, d, mask)
    idx, ok, _ = ft.match_descriptors(a, ft.Features(pts + [11, 7], d2, mask))
    assert ok.sum() >= 0.9 * mask.sum() and np.all(idx[ok] == np.flatnonzero(ok))


def test_match_descriptors(image):
    f = ft.extract(image, capacity=120)
    idx, ok, dist = ft.match_descriptors(f, f)
    n = f.num_valid
    assert ok.sum() == n and np.all(idx[f.mask] == np.flatnonzero(f.mask))
    np.testing.assert_allclose(dist[ok], 0.0, atol=1e-3)
    # A duplicated corner in b: two equally good candidates, the ratio test rejects both.
    b = ft.Features(np.vstack([f.points, f.points[:1]]), np.vstack([f.descriptors,
                    f.descriptors[:1]]), np.append(f.mask, True))  # fmt: skip
    idx, ok, _ = ft.match_descriptors(f, b)
    assert not ok[0] and ok[1:n].all()
    # Candidates restricted by `allowed`: none allowed, nothing matched.
    _, ok, _ = ft.match_descriptors(f, f, allowed=np.zeros((120, 120), bool))
    assert not ok.any()


def test_bad_arguments(image):
    with pytest.raises(ValueError, match="image"):
        ft.detect(image.astype(np.float32))
    with pytest.raises(ValueError, match="capacity"):
        ft.detect(image, capacity=0)
    with pytest.raises(ValueError, match="region"):
        ft.detect(image, region=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="points"):
        ft.describe(image, np.zeros((3, 3)), np.ones(3, bool))
    with pytest.raises(ValueError, match="mask"):
        ft.describe(image, np.zeros((3, 2)), np.ones(3, int))
    with pytest.raises(ValueError, match="method"):
        ft.describe(image, np.zeros((3, 2)), np.ones(3, bool), method="orb")
    f = ft.extract(image, capacity=10)
    with pytest.raises(ValueError, match="ratio"):
        ft.match_descriptors(f, f, ratio=1.5)
    with pytest.raises(ValueError, match="allowed"):
        ft.match_descriptors(f, f, allowed=np.ones((3, 3), bool))

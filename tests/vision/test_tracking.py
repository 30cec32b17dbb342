"""Tests of msjax/vision/tracking.py: pyramidal KLT with a forward-backward check."""

import cv2
import numpy as np
import pytest

from msjax.vision import features as ft
from msjax.vision.tracking import track
from tests.vision import texture


@pytest.fixture(scope="module")
def image():
    return cv2.resize(texture(0)[:960, :1280], (640, 480), interpolation=cv2.INTER_AREA)


def _shift(img, du, dv):
    m = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)  # fmt: skip


def test_known_shift_is_recovered(image):
    shift = np.array([6.3, -4.7])  # beyond a 21 px window's linear range at level 0
    nxt = _shift(image, *shift)
    pts, mask = ft.detect(image, capacity=200)
    out, ok = track(image, nxt, pts, mask)
    assert ok.sum() >= 0.95 * mask.sum()
    # Bilinear warp of a blurred texture: KLT is accurate to about 0.01 px (median) and
    # 0.06 px (worst of 200, measured); 0.1 px bounds it.
    err = out[ok] - pts[ok] - shift
    assert np.max(np.abs(err)) < 0.1 and np.median(np.abs(err)) < 0.03
    assert np.all(out[~ok] == 0.0)


def test_forward_backward_rejects_occlusions(image):
    nxt = _shift(image, 2.0, 1.0)
    # An occluder: a different texture (larger blocks, another seed) over a block of the next
    # image. (The same block statistics would let about a fifth of the occluded corners lock
    # onto a look-alike corner both ways.)
    nxt[100:300, 200:400] = texture(1)[:200, :200]
    pts, mask = ft.detect(image, capacity=300)
    out, ok = track(image, nxt, pts, mask)
    inside = (pts[:, 0] > 215) & (pts[:, 0] < 385) & (pts[:, 1] > 115) & (pts[:, 1] < 285) & mask
    outside = mask & ~((pts[:, 0] > 185) & (pts[:, 0] < 415) & (pts[:, 1] > 85)
                       & (pts[:, 1] < 315))  # fmt: skip
    assert inside.sum() >= 20
    # Occluded points: the backward track starts on foreign texture and does not come back
    # (measured: 2 of 33 pass).
    assert ok[inside].mean() < 0.15
    assert ok[outside].mean() > 0.9
    # Away from the occluder's edge (beyond the coarse pyramid windows) the tracks are exact.
    far = ok & ~((pts[:, 0] > 130) & (pts[:, 0] < 470) & (pts[:, 1] > 30) & (pts[:, 1] < 370))
    np.testing.assert_allclose(out[far] - pts[far], np.broadcast_to([2.0, 1.0], (far.sum(), 2)),
                               atol=0.1)  # fmt: skip


def test_points_leaving_the_image_and_masked_rows(image):
    nxt = _shift(image, 40.0, 0.0)
    pts = np.array([[630.0, 240.0], [300.0, 240.0], [100.0, 100.0]])
    mask = np.array([True, True, False])
    out, ok = track(image, nxt, pts, mask)
    assert not ok[0]  # lands outside (u > 639)
    assert not ok[2] and np.all(out[2] == 0.0)
    nothing, none_ok = track(image, nxt, pts, np.zeros(3, bool))
    assert not none_ok.any() and not nothing.any()


def test_bad_arguments(image):
    pts, mask = np.zeros((2, 2)), np.ones(2, bool)
    with pytest.raises(ValueError, match="next_image"):
        track(image, image[:100], pts, mask)
    with pytest.raises(ValueError, match="prev_image"):
        track(image.astype(np.float32), image, pts, mask)
    with pytest.raises(ValueError, match="points"):
        track(image, image, np.zeros((2, 3)), mask)
    with pytest.raises(ValueError, match="mask"):
        track(image, image, pts, np.ones(3, bool))
    with pytest.raises(ValueError, match="window"):
        track(image, image, pts, mask, window=4)

"""Tests of msjax/vision/thermal.py: percentile AGC, CLAHE, blank detection."""

import numpy as np
import pytest

from msjax.vision import thermal


def _counts(rng, shape=(64, 80)):
    """16-bit LWIR-like counts: a smooth scene near 8100 plus one very hot blob."""
    y, x = np.mgrid[: shape[0], : shape[1]]
    img = 8100.0 + 60.0 * np.sin(x / 7.0) * np.cos(y / 9.0) + rng.normal(0, 2.0, shape)
    img[5:9, 5:9] = 30000.0  # a heat source, 0.3 % of the pixels
    return img.astype(np.uint16)


def test_agc_on_16_bit_matches_percentile_stretch(rng):
    img = _counts(rng)
    out = thermal.normalize(img)
    assert out.dtype == np.uint8 and out.shape == img.shape
    sample = img[::2, ::2].astype(np.float64)
    lo, hi = np.percentile(sample, [1.0, 99.0])
    expected = np.clip((img - lo) * 255.0 / (hi - lo), 0, 255)
    # uint8 rounding: within one grey level of the float64 formula.
    assert np.max(np.abs(out.astype(np.float64) - expected)) <= 0.5 + 1e-3
    # The hot blob saturates instead of compressing the scene into a few grey levels.
    assert out[6, 6] == 255 and np.ptp(out[20:, 20:]) > 200


def test_agc_is_monotonic_and_uint8_passes():
    # Each grey level twice per row: the percentiles (taken on every second pixel) see 0..255.
    ramp = np.repeat(np.arange(256, dtype=np.uint8), 2)[None, :].repeat(4, axis=0)
    out = thermal.normalize(ramp, low=0.0, high=100.0)
    np.testing.assert_array_equal(out, ramp)  # full-range 8-bit input is unchanged
    assert np.all(np.diff(thermal.normalize(ramp).astype(int), axis=1) >= 0)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("method", ["agc", "clahe"])
def test_constant_and_saturated_images_give_zeros(dtype, method):
    top = np.iinfo(dtype).max
    for value in (0, 1234 % (top + 1), top):
        img = np.full((32, 40), value, dtype)
        out = thermal.normalize(img, method=method)
        assert out.dtype == np.uint8 and not out.any()
        assert thermal.is_blank(out)


def test_clahe_raises_local_contrast(rng):
    # A bright, contrasted half and a dim half with faint texture: the global stretch leaves
    # the dim half in a few grey levels, CLAHE equalises it locally.
    y, x = np.mgrid[:64, :128]
    img = np.where(x < 64, 8000.0 + 400.0 * (np.sin(x / 3.0) > 0), 8000.0 + 8.0 * np.sin(y / 2.0))
    img = (img + rng.normal(0, 1.0, img.shape)).astype(np.uint16)
    agc = thermal.normalize(img)
    clahe = thermal.normalize(img, method="clahe")
    assert clahe.dtype == np.uint8
    dim = (slice(8, 56), slice(72, 120))
    assert clahe[dim].std() > 2.0 * agc[dim].std()


def test_is_blank():
    rng = np.random.default_rng(1)
    textured = rng.integers(0, 256, (48, 64)).astype(np.uint8)
    assert not thermal.is_blank(textured)
    noise_only = (128 + rng.normal(0, 0.5, (48, 64))).astype(np.uint8)
    assert thermal.is_blank(noise_only)
    glare = np.full((48, 64), 255, np.uint8)
    glare[:2] = 0  # saturated except a black strip: no texture in between
    assert thermal.is_blank(glare)


def test_bad_arguments():
    img = np.zeros((8, 8), np.uint16)
    with pytest.raises(ValueError, match="image"):
        thermal.normalize(np.zeros((8, 8), np.float32))
    with pytest.raises(ValueError, match="image"):
        thermal.normalize(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="method"):
        thermal.normalize(img, method="hist")
    with pytest.raises(ValueError, match="low, high"):
        thermal.normalize(img, low=50.0, high=10.0)


def test_destripe_removes_column_offsets_and_keeps_edges():
    rng = np.random.default_rng(5)
    h, w = 64, 80
    u = np.arange(w, dtype=np.float64)
    # A gentle ramp across columns (a running median keeps the offsets where the profile
    # climbs faster than they scatter: then destriping leaves them, it does no harm).
    scene = 8000.0 + 0.5 * u[None, :] + np.zeros((h, 1))
    scene[:, 40:] += 300.0  # a vertical scene edge
    offsets = rng.normal(0.0, 6.0, w)  # the renderer's column FPN
    img = np.round(scene + offsets[None, :]).astype(np.uint16)
    out = thermal.destripe(img)
    assert out.dtype == np.uint16 and out.shape == img.shape
    err = out.astype(np.float64) - scene
    # The offsets (sigma 6 counts) drop to the running median's own scatter (about
    # 1.25 sigma / sqrt(15) per column) plus rounding: measured 2.6, half of them at most.
    assert np.std(err[:, 8:-8]) < 0.5 * np.std(offsets)
    # The 300-count edge is kept: the step between the 7 columns on either side of it.
    step = out[:, 41:48].astype(float).mean() - out[:, 33:40].astype(float).mean()
    np.testing.assert_allclose(step, 300.0 + 0.5 * 8, atol=6.0)
    np.testing.assert_array_equal(thermal.destripe(np.full((8, 8), 7, np.uint8)), 7)
    with pytest.raises(ValueError, match="width"):
        thermal.destripe(img, width=4)

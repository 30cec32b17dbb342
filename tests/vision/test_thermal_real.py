"""Thermal KLT tracking on real LWIR frames (issue 14, item 4): the TNO pan, frame k to k+1.

The measurement lives in `benchmarks/thermal_tracking.py` (which prints the full table, with
the visible frames and OpenCV's GFTT + LK beside it); these tests run its functions: the
front-end's thermal path (`thermal.destripe`, `thermal.normalize("agc")`, `features.detect`
with the Frontend's thermal options, `tracking.track` window 21, levels 3, fb_threshold 1.0).
numpy/OpenCV only, no JAX compile. Measured values (opencv 5.1.0) are in the comments.

The TNO "slow pan" barely moves: apart from pair 0-1 (a real jump of 10 px, vertical) the
median flow is 0.2 px with no steady direction, so survival alone would not tell a tracker that
returns its input. Hence two checks with motion: the real 10 px pair, and a known shift of real
frames (`test_known_shift_of_real_lwir_frames`); and negative checks against flipped frames.
"""

import importlib.util
import pathlib

import cv2
import numpy as np
import pytest

_PATH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "thermal_tracking.py"
_spec = importlib.util.spec_from_file_location("thermal_tracking", _PATH)
assert _spec is not None and _spec.loader is not None
tt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tt)

Q = tt.QUALITY["thermal"]  # the Frontend's thermal_quality, 0.02


@pytest.fixture(scope="module")
def lwir() -> list[np.ndarray]:
    """The 32 LWIR frames, destriped and AGC-normalised as the front-end does."""
    from tests.conftest import data_dir, missing_data

    root = data_dir()
    if root is None or not (root / tt.FOLDER).is_dir():
        missing_data(tt.FOLDER)
    assert root is not None
    return tt.load(root, "thermal")


@pytest.fixture(scope="module")
def pairs(lwir) -> list[dict]:
    """detect + track for the 31 consecutive pairs (about 0.5 s)."""
    return [tt.msjax_pair(lwir[k], lwir[k + 1], Q) for k in range(len(lwir) - 1)]


def test_real_lwir_frames_are_the_tno_pan(lwir):
    assert len(lwir) == 32
    assert all(f.shape == (270, 360) and f.dtype == np.uint8 for f in lwir)


def test_real_lwir_track_survival(pairs):
    """Corners fill the capacity and nearly all survive the 1 px forward-backward check."""
    total = tt.pooled(pairs)
    # Measured: 300 corners on every frame (9300 in all).
    assert all(r["detected"] >= 250 for r in pairs)
    # Measured: pooled survival 0.975 (9071 / 9300); worst pair 0.830 (18-19), then 0.857
    # (8-9) and 0.867 (0-1, the 10 px jump). Bounds: 0.9 pooled, 0.7 per pair. A tracker run
    # against a flipped frame keeps 0.008 (`test_tracking_against_a_flipped_frame_fails`).
    assert total["fraction"] >= 0.9
    assert min(r["fraction"] for r in pairs) >= 0.7


def test_real_lwir_forward_backward_error(pairs):
    """FB error (forward, then back from the forward result, distance to the start)."""
    total = tt.pooled(pairs)
    # What `track` keeps is what the independently computed FB error accepts.
    assert all(np.all(r["_fb"][r["_alive"]] < tt.FB_THRESHOLD) for r in pairs)
    # Measured (pooled): survivors' median 0.025 px, 95th percentile 0.238 px; median over
    # every forward track, before the check, 0.025 px (45 px against a flipped frame).
    # Bounds 4x the median (0.1 px) and 2x the p95 (0.5 px): the 1 px check alone would
    # let the median reach about 0.5 px.
    assert total["fb_median"] <= 0.1
    assert total["fb_p95"] <= 0.5
    assert total["fb_all_median"] <= 0.1
    assert max(r["fb_median"] for r in pairs) <= 0.1  # measured at most 0.034


def test_real_lwir_pair_with_large_motion(pairs):
    """Pair 0-1: the one real jump of the sequence, about 10 px upwards in the image."""
    r = pairs[0]
    d = (r["_p1"] - r["_p0"])[r["_alive"]]
    # Measured: survival 0.867, median flow 9.97 px, mean flow (0.06, -9.99) px.
    assert r["fraction"] >= 0.7
    assert 9.0 <= r["flow_median"] <= 11.0
    np.testing.assert_allclose(d.mean(axis=0), [0.0, -10.0], atol=0.5)
    # The other pairs barely move: measured pooled median 0.21 px (at most 0.32 px per pair).
    assert np.median([r["flow_median"] for r in pairs[1:]]) < 0.5


@pytest.mark.parametrize("shift", [(7.0, -4.0), (15.0, 9.0)])
def test_known_shift_of_real_lwir_frames(lwir, shift):
    """Frame k against itself translated by `shift` (bilinear, reflected border): real LWIR
    texture, exact motion. Measured on these 4 frames: survival 0.983 / 0.977, flow error
    median 0.0008 / 0.0010 px, 95th percentile 0.003 / 0.059 px (for (7, -4) / (15, 9)); on
    all of frames 1..30 0.981 / 0.972 and the same errors. Bounds: survival 0.9, median
    0.05 px (50x), p95 0.3 px (5x)."""
    m = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    rows = []
    for k in (3, 10, 17, 24):
        moved = cv2.warpAffine(lwir[k], m, (360, 270), borderMode=cv2.BORDER_REFLECT)
        rows.append(tt.msjax_pair(lwir[k], moved, Q))
    d = np.concatenate([(r["_p1"] - r["_p0"])[r["_alive"]] for r in rows])
    err = np.linalg.norm(d - np.asarray(shift), axis=1)
    assert tt.pooled(rows)["fraction"] >= 0.9
    assert np.median(err) < 0.05
    assert np.percentile(err, 95) < 0.3


@pytest.mark.parametrize("flip", ["left-right", "up-down"])
def test_tracking_against_a_flipped_frame_fails(lwir, pairs, flip):
    """Frame k against frame k+1 flipped: same texture statistics, wrong geometry. Measured
    over all 31 pairs: survival 0.008 (left-right) and 0.006 (up-down), median FB error of
    the forward tracks 45 px and 37 px; against the real k+1, 0.975 and 0.025 px."""
    ks = range(0, 31, 4)
    rows = []
    for k in ks:
        b = lwir[k + 1][:, ::-1] if flip == "left-right" else lwir[k + 1][::-1]
        rows.append(tt.msjax_pair(lwir[k], np.ascontiguousarray(b), Q))
    bad = tt.pooled(rows)
    good = tt.pooled([pairs[k] for k in ks])
    assert bad["fraction"] <= 0.1
    assert bad["fraction"] < 0.2 * good["fraction"]
    assert bad["fb_all_median"] > 5.0

"""Tests of msjax/vision/multispectral.py: cross-modal and four-way matching, the front-end."""

import numpy as np
import pytest

from msjax.data import synthetic, tno
from msjax.vision import features as ft
from msjax.vision import multispectral as ms
from msjax.vision.multispectral import CONFIGS, Frontend, FrontendOptions, FrontendStatus
from tests.vision import plane_sequence, replace_images

DEPTH = 3.0
STEP = np.array([0.02, 0.0, 0.03])


def _process(fe: Frontend, seq, k: int):
    """The front-end on the frame pair (k, k+1) of `seq`."""
    return fe.process(seq.frame(k, fe.cameras), seq.frame(k + 1, fe.cameras))


@pytest.fixture(scope="module")
def plane():
    return plane_sequence(frames=3, depth=DEPTH, step=STEP)


def _ground_truth(fe: Frontend, out, k: int):
    """Exact plane depth residual, and the expected pixels at k+1, of the output's points."""
    vl = synthetic.rig()["visible_left"][3]
    r_bv, t_bv = np.asarray(vl.rotation, np.float64), np.asarray(vl.translation, np.float64)
    r_bc = np.asarray(fe.body_from_camera.rotation)
    t_bc = np.asarray(fe.body_from_camera.translation)
    p = out.points[out.mask]
    x_vl = (p @ r_bc.T + t_bc - t_bv) @ r_bv  # reference camera -> body -> visible_left
    plane_err = x_vl[:, 2] - (DEPTH - k * STEP[2])
    r_cv = r_bc.T @ r_bv  # visible_left axes -> reference camera axes
    p1 = p - r_cv @ STEP  # the rig moved by STEP (no rotation)
    fx, fy, cx, cy = (float(np.asarray(v)) for v in fe.camera)

    def proj(x):
        return np.stack([fx * x[:, 0] / x[:, 2] + cx, fy * x[:, 1] / x[:, 2] + cy], axis=1)

    return plane_err, proj(p1), proj(p1 - np.array([fe.baseline, 0.0, 0.0]))


@pytest.mark.parametrize("config", CONFIGS)
def test_frontend_recovers_exact_geometry(plane, config):
    fe = Frontend(plane.rig, config)
    for k in (0, 1):  # the second call reuses frame 1's work
        out = _process(fe, plane, k)
        assert out.status == FrontendStatus.ok
        n = fe.capacity
        assert out.points.shape == (n, 3) and out.pixels.shape == (n, 2)
        assert out.pixels_right.shape == (n, 2) and out.mask.shape == out.mask_right.shape == (n,)
        assert not np.any(out.mask_right & ~out.mask)
        # A textured plane filling the view: most of the corners survive every stage.
        assert out.counts["valid"] >= 80, out.counts
        plane_err, pix1, pix1_r = _ground_truth(fe, out, k)
        # Depth from disparity: a 0.1 px disparity error is 0.3-1 % of depth on these baselines
        # (disparities 10-25 px); every configuration measures 0.2-0.3 % here (the cross-modal
        # pair by |NCC| with a parabolic sub-pixel peak).
        assert np.quantile(np.abs(plane_err) / DEPTH, 0.9) < 0.01
        # KLT on a blurred texture: well below a pixel for nearly all tracks.
        err = np.linalg.norm(out.pixels[out.mask] - pix1, axis=1)
        assert np.quantile(err, 0.95) < 0.5
        err_r = np.linalg.norm(out.pixels_right[out.mask] - pix1_r, axis=1)[
            out.mask_right[out.mask]
        ]
        assert np.quantile(err_r, 0.9) < 0.5


def test_frontend_attributes(plane):
    vis = Frontend(plane.rig, "visible")
    np.testing.assert_allclose(vis.baseline, 0.12, rtol=1e-6)  # rig: +-6 cm
    assert vis.cameras == ("visible_left", "visible_right")
    th = Frontend(plane.rig, "thermal")
    np.testing.assert_allclose(th.baseline, 0.25, rtol=1e-6)
    assert Frontend(plane.rig, "fourway").cameras == (
        "visible_left", "visible_right", "thermal_left", "thermal_right"
    )
    msp = Frontend(plane.rig, "multispectral")
    # visible_left to thermal_left: 6.5 cm left, 8 cm down, 3 cm back.
    np.testing.assert_allclose(msp.baseline, np.sqrt(0.065**2 + 0.08**2 + 0.03**2), rtol=1e-5)
    r = np.asarray(msp.body_from_camera.rotation)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def _constant(value):
    return lambda name, k, img: np.full_like(img, value)


@pytest.mark.parametrize(
    ("config", "camera", "status"),
    [
        ("visible", "visible_left", FrontendStatus.blank_image),
        ("thermal", "thermal_right", FrontendStatus.blank_image),
        ("fourway", "thermal_left", FrontendStatus.blank_image),
        ("multispectral", "thermal_left", FrontendStatus.blank_image),
    ],
)
def test_blacked_out_modality_gives_status(config, camera, status):
    seq = plane_sequence(frames=2, override=lambda n, k, img: img * 0 if n == camera else img)
    out = _process(Frontend(seq.rig, config), seq, 0)
    assert out.status == status
    assert not out.mask.any() and not out.mask_right.any()
    assert np.all(np.isfinite(out.points))


def test_zero_features_zero_disparity_and_saturation():
    # A linear ramp has texture (not blank) but no corner anywhere.
    ramp = np.tile(np.linspace(0, 255, 640).astype(np.uint8), (480, 1))
    seq = plane_sequence(frames=2, override=lambda n, k, img: ramp if "visible" in n else img)
    assert _process(Frontend(seq.rig, "visible"), seq, 0).status == FrontendStatus.no_features
    # Right image == left image: zero disparity everywhere, no stereo match may survive.
    seq = plane_sequence(frames=2)
    same = replace_images(seq, "visible_right", lambda k: seq.cameras["visible_left"].images[k])
    out = _process(Frontend(same.rig, "visible"), same, 0)
    assert out.status == FrontendStatus.no_stereo_matches and not out.mask.any()
    # A saturated visible image (glare): blank.
    sat = plane_sequence(frames=2, override=lambda n, k, img: img * 0 + 255 if n == "visible_left"
                         else img)  # fmt: skip
    assert _process(Frontend(sat.rig, "visible"), sat, 0).status == FrontendStatus.blank_image


def test_frontend_rejects_bad_arguments(plane, unchecked):
    with pytest.raises(ValueError, match="config"):
        Frontend(plane.rig, "infrared")
    fe = Frontend(plane.rig, "visible")
    with pytest.raises(ValueError, match="same index"):
        fe.process(plane.frame(1), plane.frame(1))
    with pytest.raises(ValueError, match="no image of camera"):
        fe.process(plane.frame(0, ["visible_left"]), plane.frame(1))
    with unchecked(), pytest.raises(ValueError, match="must be msjax.data.Frame"):
        fe.process(plane.frame(0), {"visible_left": 0})  # type: ignore[arg-type]
    with unchecked(), pytest.raises(ValueError, match="RigCalibration"):
        Frontend(plane, "visible")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="capacity"):
        Frontend(plane.rig, "visible", capacity=0)


def test_frontend_needs_the_stereo_pair(shared_data):
    pairs = tno.read_pairs(shared_data / "tno_vis_lwir")
    with pytest.raises(ValueError, match="stereo pair"):
        Frontend(pairs.rig, "visible")


def test_cross_modal_polarity_invariance():
    # A visible image and its contrast-inverted copy ("thermal"): every polarity-invariant
    # match lands on the same pixel; ordinary descriptors fail on the inverted copy.
    seq = plane_sequence(frames=1)
    img = seq.cameras["visible_left"].images[0]
    inv = 255 - img
    a = ft.extract(img, polarity_invariant=True)
    b = ft.extract(inv, polarity_invariant=True)
    m = ms.match_cross_modal(a, b, geometric="homography")
    d = np.linalg.norm(m.visible - m.thermal, axis=1)[m.mask]
    assert m.mask.sum() > 150 and np.all(d < 1.0)  # cornerSubPix localises to < 1 px
    a2, b2 = ft.extract(img), ft.extract(inv)
    m2 = ms.match_cross_modal(a2, b2, geometric="none")
    d2 = np.linalg.norm(m2.visible - m2.thermal, axis=1)[m2.mask]
    assert np.count_nonzero(d2 < 1.0) < 0.2 * np.count_nonzero(d < 1.0)


def test_cross_modal_inlier_ratio_tno(shared_data):
    """Visible vs LWIR on real TNO pairs: fraction of matches at the registered position."""
    seq = tno.read_pairs(shared_data / "tno_vis_lwir")
    raw = inl_raw = geo = inl_geo = 0
    for k in range(2, 30, 3):  # 10 of the 32 pairs (the first/last visible frames are shifted)
        v = ft.extract(seq.cameras["visible"].images[k], polarity_invariant=True)
        t = ft.extract(seq.cameras["thermal"].images[k], polarity_invariant=True)
        m = ms.match_cross_modal(v, t, search_radius=30.0, geometric="homography")
        dist = np.linalg.norm(m.visible - m.thermal, axis=1)
        # 5 px: the pairs are registered up to an offset of about 3.5 px (measured by phase
        # correlation of gradient images), plus a pixel of independent corner localisation.
        raw += np.count_nonzero(m.descriptor_mask)
        inl_raw += np.count_nonzero(m.descriptor_mask & (dist < 5.0))
        geo += np.count_nonzero(m.mask)
        inl_geo += np.count_nonzero(m.mask & (dist < 5.0))
    ratio_raw, ratio_geo = inl_raw / raw, inl_geo / max(geo, 1)
    print(f"TNO cross-modal inlier ratio: descriptors {ratio_raw:.3f} ({inl_raw}/{raw}), "
          f"after RANSAC homography {ratio_geo:.3f} ({inl_geo}/{geo})")  # fmt: skip
    # Chance level inside a 30 px radius is (5/30)^2 = 2.8 %; measured 0.29 and 0.60.
    assert ratio_raw > 0.2
    assert ratio_geo > 0.4


def test_frontend_on_euroc_at_rest(shared_data):
    """Real EuRoC stereo (radtan distortion, the MAV at rest): tracks stay put, depth plausible."""
    from msjax.data import euroc

    seq = euroc.read_sequence(shared_data / "euroc_v101_stereo")
    fe = Frontend(seq.rig, "visible")
    assert seq.num_frames == 10
    moves, valid = [], []
    for k in range(0, 9, 4):
        out = _process(fe, seq, k)
        assert out.status == FrontendStatus.ok
        valid.append(out.counts["valid"])
        moves.append(np.linalg.norm(out.pixels[out.mask] - _left_pixels(fe, out), axis=1))
        assert np.median(out.points[out.mask, 2]) > 1.0  # the room is metres away
    move = np.concatenate(moves)
    print(f"EuRoC front-end: {np.mean(valid):.0f} valid correspondences per frame pair, "
          f"median image motion {np.median(move):.3f} px")  # fmt: skip
    assert min(valid) >= 50
    # 0.4 mm of ground-truth motion over the 10 frames: well under 0.1 px of image motion;
    # KLT noise on real images is a few hundredths of a pixel.
    assert np.median(move) < 0.1


def _left_pixels(fe: Frontend, out) -> np.ndarray:
    """The rectified left pixels at k of the output's points (reprojection of `points`)."""
    fx, fy, cx, cy = (float(np.asarray(v)) for v in fe.camera)
    p = out.points[out.mask]
    return np.stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy], axis=1)


@pytest.mark.parametrize("config", ["visible", "fourway"])
def test_threaded_frontend_equals_sequential(plane, config):
    from msjax.vio import vo_runner

    n = len(plane.cameras["visible_left"].timestamps)
    _, seq_out = vo_runner.frontend_outputs(plane, config, n, FrontendOptions(), 1, False)
    _, par_out = vo_runner.frontend_outputs(plane, config, n, FrontendOptions(), 2, False)
    assert len(seq_out) == len(par_out) == n - 1
    for a, b in zip(seq_out, par_out, strict=True):
        assert a.status == b.status and a.counts == b.counts
        for f in ("points", "pixels", "pixels_right", "mask", "mask_right"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    with pytest.raises(ValueError, match="workers"):
        vo_runner.frontend_outputs(plane, config, n, FrontendOptions(), 0, False)


@pytest.mark.parametrize("config", ["visible", "fourway"])
def test_two_thread_frontend_equals_one(plane, config):
    # threads=2 extracts the right image's corners beside the left's: the same output.
    one, two = Frontend(plane.rig, config), Frontend(plane.rig, config, threads=2)
    for k in range(2):
        a, b = _process(one, plane, k), _process(two, plane, k)
        assert a.status == b.status == FrontendStatus.ok and a.counts == b.counts
        for f in ("points", "pixels", "pixels_right", "mask", "mask_right"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    with pytest.raises(ValueError, match="threads must be 1 or 2"):
        Frontend(plane.rig, config, threads=3)
    with pytest.raises(ValueError, match="has no image of camera"):
        two.rectified(plane.frame(0, ["visible_left"]))


def test_frontend_options_are_validated_and_override():
    opts = FrontendOptions.of({"capacity": 500, "grid": [16, 5]})
    assert opts.grid == (16, 5) and hash(opts) == hash(FrontendOptions(capacity=500, grid=(16, 5)))
    assert opts.replace(levels=4).levels == 4 and opts.levels == 3
    for bad, match in (
        ({"capacity": 0}, "capacity must be >= 1"),
        ({"stereo_matcher": "sgbm"}, "stereo_matcher must be"),
        ({"thermal_method": "hist"}, "thermal_method must be"),
        ({"min_depth": 60.0}, "min_depth < max_depth"),
        ({"capcity": 3}, "unknown front-end option"),
    ):
        with pytest.raises(ValueError, match=match):
            FrontendOptions.of(bad)

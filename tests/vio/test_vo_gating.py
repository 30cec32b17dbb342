"""Tests of the VO's gyro consistency check in msjax.vio.visual (numpy, no front-end)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.vio import visual


def _rotvec_cov(rng, m, sigma):
    """(m, 6, 6) covariances with a random rotation block of standard deviation ~sigma (rad)."""
    out = np.tile(np.eye(6) * 1e-6, (m, 1, 1))
    for k in range(m):
        a = rng.normal(size=(3, 3))
        out[k, 3:, 3:] = sigma**2 * (0.5 * np.eye(3) + 0.5 * a @ a.T / 3.0)
    return out


def _vo(rng, rotations, cov, error_scale):
    """Body motions whose rotations are the true ones perturbed (right) by error_scale x N(0, C)."""
    m = rotations.shape[0]
    z = np.zeros((m, 6))
    for k in range(m):
        d = error_scale * rng.multivariate_normal(np.zeros(3), cov[k, 3:, 3:])
        z[k, 3:] = (Rotation.from_matrix(rotations[k]) * Rotation.from_rotvec(d)).as_rotvec()
    return z


def test_gyro_rotations_integrate_a_constant_rate_also_between_imu_samples():
    # 200 Hz IMU, frames at 30 Hz (not on IMU samples): a constant rate gives Exp(w dt) exactly.
    w = np.array([0.3, -0.2, 0.5])
    imu_t = np.arange(0.0, 1.0, 0.005)
    frames = np.array([0.0012, 0.0345, 0.0679, 0.1012])
    r = visual.gyro_rotations(imu_t, np.tile(w, (imu_t.size, 1)), frames)
    assert r.shape == (3, 3, 3)
    for k in range(3):
        ref = Rotation.from_rotvec(w * (frames[k + 1] - frames[k])).as_matrix()
        np.testing.assert_allclose(r[k], ref, atol=1e-12)  # float64 composition
    with pytest.raises(ValueError, match="gyro"):
        visual.gyro_rotations(imu_t, np.zeros((3, 3)), frames)


def test_gyro_consistency_is_about_one_when_calibrated_and_large_when_overconfident(rng):
    m = 200
    rot = Rotation.from_rotvec(rng.normal(scale=0.02, size=(m, 3))).as_matrix()
    cov = _rotvec_cov(rng, m, 2e-3)
    ok = np.ones(m, bool)
    dt = np.full(m, 0.05)
    # Gyro without noise and bias allowance: the NIS is that of the VO's own errors.
    kw = dict(gyro_noise_density=0.0, bias_sigma=0.0)
    calibrated = visual.gyro_consistency(visual.gyro_nis(_vo(rng, rot, cov, 1.0), cov, rot, dt,
                                                         **kw), ok)  # fmt: skip
    # The median of 200 chi-square(3) / its median: within 0.75-1.3 with probability > 0.999.
    assert calibrated is not None and 0.75 < calibrated < 1.3
    # Errors 3 times the stated sigma: the ratio is about 9, far above the threshold.
    wrong = visual.gyro_consistency(visual.gyro_nis(_vo(rng, rot, cov, 3.0), cov, rot, dt, **kw),
                                    ok)  # fmt: skip
    assert wrong is not None and wrong > 2 * visual.GYRO_CONSISTENCY
    # A conservative VO (errors half its sigma) passes.
    conservative = visual.gyro_consistency(
        visual.gyro_nis(_vo(rng, rot, cov, 0.5), cov, rot, dt, **kw), ok
    )
    assert conservative is not None and conservative < 0.5


def test_gyro_nis_allows_for_the_gyro_bias_and_is_inf_for_a_bad_covariance(rng):
    m = 20
    rot = Rotation.from_rotvec(rng.normal(scale=0.02, size=(m, 3))).as_matrix()
    cov = _rotvec_cov(rng, m, 1e-3)
    z = _vo(rng, rot, cov, 1.0)
    dt = np.full(m, 0.05)
    # A gyro biased by GYRO_BIAS_SIGMA on one axis: without the allowance the NIS grows.
    bias = Rotation.from_rotvec([visual.GYRO_BIAS_SIGMA * 0.05, 0.0, 0.0]).as_matrix()
    biased = rot @ bias
    strict = visual.gyro_nis(z, cov, biased, dt, gyro_noise_density=0.0, bias_sigma=0.0)
    allowed = visual.gyro_nis(z, cov, biased, dt, gyro_noise_density=0.0)
    assert np.all(allowed < strict)
    bad = cov.copy()
    bad[3, 3:, 3:] = -np.eye(3)
    nis = visual.gyro_nis(z, bad, rot, dt, gyro_noise_density=visual.GYRO_NOISE_DENSITY)
    assert np.isinf(nis[3]) and np.all(np.isfinite(np.delete(nis, 3)))


def test_gyro_gate_drops_every_pair_only_above_the_threshold():
    ok = np.array([True, True, False, True] * 3)
    status = np.array([0, 0, 1, 0] * 3)
    # Fewer measured pairs than GYRO_MIN_PAIRS: no decision.
    assert visual.gyro_consistency(np.full(12, 100.0), ok) is None
    assert visual.gyro_consistency(np.full(12, 100.0), np.ones(12, bool)) == pytest.approx(
        100.0 / 2.365973884375338, rel=1e-12
    )
    for value in (None, 0.3, visual.GYRO_CONSISTENCY):
        g_ok, g_status = visual.gyro_gate(ok, status, value, visual.GYRO_CONSISTENCY)
        np.testing.assert_array_equal(g_ok, ok)
        np.testing.assert_array_equal(g_status, status)
    g_ok, g_status = visual.gyro_gate(ok, status, 4.6, visual.GYRO_CONSISTENCY)
    assert not g_ok.any()
    np.testing.assert_array_equal(
        g_status, np.where(ok, visual.INCONSISTENT_WITH_GYRO, status)
    )  # the pairs already unmeasured keep their own status

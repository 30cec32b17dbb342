"""Tests for msjax.filters.preintegration (Forster 2017 IMU preintegration).

Reference: GTSAM 4.3's `PreintegratedImuMeasurements`. The installed wheel is built with
`GTSAM_TANGENT_PREINTEGRATION` (the default), which integrates the rotation in the tangent space
`θ <- θ + J_r(θ)⁻¹ ŵ dt` instead of Forster's `ΔR <- ΔR Exp(ŵ dt)`; the two agree exactly only
when the corrected rate keeps a fixed axis (then `J_r(θ)⁻¹ ŵ = ŵ`), and their covariances only
without rotation. So GTSAM is compared in those regimes to 1e-9, the general case is shown to
differ from GTSAM by the tangent scheme's first-order error (it halves with dt), and the general
covariance and bias Jacobians are checked to 1e-9 against `jax.jacfwd` of the deltas, of which
Forster's recursions are the exact linearisation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.filters import ins
from msjax.filters.imu import ADIS16448
from msjax.filters.preintegration import bias_corrected, predict, preintegrate
from msjax.filters.state import make_state
from msjax.geometry import so3

gtsam = pytest.importorskip("gtsam", reason="GTSAM comparisons need the dev extra (gtsam)")

N = 100
NOISE = ADIS16448
# Forster's order [φ, v, p] from GTSAM's [rot, pos, vel].
GTSAM_TO_FORSTER = [0, 1, 2, 6, 7, 8, 3, 4, 5]

pre_jit = jax.jit(preintegrate)
pre_jit_vmap = jax.jit(
    jax.vmap(lambda g, a, h, bg, ba: preintegrate(g, a, h, gyro_bias=bg, accel_bias=ba))
)
predict_jit = jax.jit(predict)
ins_jit = jax.jit(ins.integrate)


def _inputs(rng, n=N, *, gyro=None):
    dt = rng.uniform(0.004, 0.006, n)
    accel = rng.normal(size=(n, 3)) * 2.0 + np.array([0.0, 0.0, 9.81])
    if gyro is None:
        gyro = rng.normal(size=(n, 3))
    bg = rng.normal(size=3) * 0.01
    ba = rng.normal(size=3) * 0.1
    return gyro, accel, dt, bg, ba


def _gtsam(gyro, accel, dt, bg, ba):
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    # GTSAM takes continuous-time covariances σ² (units²/Hz) and uses σ²/dt per sample.
    params.setAccelerometerCovariance(np.eye(3) * NOISE.accel_noise_density**2)
    params.setGyroscopeCovariance(np.eye(3) * NOISE.gyro_noise_density**2)
    params.setIntegrationCovariance(np.zeros((3, 3)))  # not part of Forster's model
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias(ba, bg))
    for k in range(len(dt)):
        pim.integrateMeasurement(accel[k], gyro[k], dt[k])
    return pim


def _run(gyro, accel, dt, bg, ba):
    return pre_jit(gyro, accel, dt, gyro_bias=bg, accel_bias=ba, noise=NOISE)


def test_deltas_match_gtsam_for_fixed_axis_rate(rng):
    # A constant gyro: GTSAM's tangent scheme is exact there, so both are the same algebra.
    gyro, accel, dt, bg, ba = _inputs(rng)
    gyro = np.tile(rng.normal(size=3), (N, 1))
    pre, pim = _run(gyro, accel, dt, bg, ba), _gtsam(gyro, accel, dt, bg, ba)
    # 1e-9: float64 algebra over 100 steps of O(1) quantities.
    np.testing.assert_allclose(pre.delta_rotation, pim.deltaRij().matrix(), atol=1e-9)
    np.testing.assert_allclose(pre.delta_velocity, pim.deltaVij(), atol=1e-9)
    np.testing.assert_allclose(pre.delta_position, pim.deltaPij(), atol=1e-9)
    np.testing.assert_allclose(pre.delta_time, pim.deltaTij(), atol=1e-12)
    assert int(pre.num_skipped) == 0


def test_covariance_matches_gtsam_without_rotation(rng):
    # Gyro equal to the bias: ΔR = I, where GTSAM's tangent covariance is Forster's.
    gyro, accel, dt, bg, ba = _inputs(rng)
    gyro = np.tile(bg, (N, 1))
    pre, pim = _run(gyro, accel, dt, bg, ba), _gtsam(gyro, accel, dt, bg, ba)
    ref = np.asarray(pim.preintMeasCov())[np.ix_(GTSAM_TO_FORSTER, GTSAM_TO_FORSTER)]
    # 1e-9 relative to the largest entry: float64 algebra.
    scale = np.abs(ref).max()
    np.testing.assert_allclose(pre.covariance / scale, ref / scale, atol=1e-9)
    np.testing.assert_allclose(pre.delta_position, pim.deltaPij(), atol=1e-9)


def test_general_difference_to_gtsam_is_its_first_order_tangent_error():
    # Smooth rates over a fixed 0.5 s: Forster's product is exact for held samples, GTSAM's
    # tangent update is first order, so their gap must shrink ~2x when dt halves (bounds
    # [1.6, 2.4]: first order with a small second-order remainder); a wrong product or wrong
    # Jacobian in msjax would not converge to GTSAM at all.
    gaps = []
    for n in (50, 100):
        t = np.arange(n) * (0.5 / n)
        gyro = np.stack([np.sin(3 * t), np.cos(2 * t), 0.5 + t], axis=1) * 2.0
        accel = np.stack([np.cos(t), np.sin(t), 9.81 + t], axis=1)
        dt = np.full(n, 0.5 / n)
        zero = np.zeros(3)
        pre = preintegrate(gyro, accel, dt, noise=NOISE)
        pim = _gtsam(gyro, accel, dt, zero, zero)
        gaps.append(np.abs(np.asarray(pre.delta_rotation) - pim.deltaRij().matrix()).max())
    assert 1.6 < gaps[0] / gaps[1] < 2.4, gaps


def _right_deltas(pre_hat):
    """The deltas as a 9-vector in Forster's error coordinates [δφ, δv, δp] around `pre_hat`."""

    def f(gyro, accel, dt, bg, ba):
        p = preintegrate(gyro, accel, dt, gyro_bias=bg, accel_bias=ba)
        dphi = so3.log(pre_hat.delta_rotation.T @ p.delta_rotation)
        return jnp.concatenate([dphi, p.delta_velocity, p.delta_position])

    return f


def test_covariance_and_bias_jacobians_are_exact_linearisations(rng):
    # Random rates and accelerations: Forster's recursions must equal the derivatives of the
    # discrete deltas (noise enters each measurement additively, so ∂/∂noise = ∂/∂sample).
    gyro, accel, dt, bg, ba = _inputs(rng)
    pre = _run(gyro, accel, dt, bg, ba)
    f = _right_deltas(pre)
    d_gyro, d_accel, d_bg, d_ba = jax.jit(jax.jacfwd(f, argnums=(0, 1, 3, 4)))(
        gyro, accel, dt, bg, ba
    )
    d_gyro, d_accel = np.asarray(d_gyro), np.asarray(d_accel)  # (9, n, 3)
    var_g = NOISE.gyro_noise_density**2 / dt
    var_a = NOISE.accel_noise_density**2 / dt
    ref = np.einsum("ikc,k,jkc->ij", d_gyro, var_g, d_gyro) + np.einsum(
        "ikc,k,jkc->ij", d_accel, var_a, d_accel
    )
    # 1e-9 relative to the largest entry: float64 algebra, both sides exact linearisations.
    scale = np.abs(ref).max()
    np.testing.assert_allclose(pre.covariance / scale, ref / scale, atol=1e-9)
    # Bias Jacobians (the δφ rows of the accel bias vanish: ΔR does not depend on b_a).
    # 1e-9: float64 algebra on O(0.1-1) entries.
    np.testing.assert_allclose(pre.d_rotation_d_gyro_bias, d_bg[0:3], atol=1e-9)
    np.testing.assert_allclose(d_ba[0:3], 0.0, atol=1e-12)
    np.testing.assert_allclose(pre.d_velocity_d_gyro_bias, d_bg[3:6], atol=1e-9)
    np.testing.assert_allclose(pre.d_velocity_d_accel_bias, d_ba[3:6], atol=1e-9)
    np.testing.assert_allclose(pre.d_position_d_gyro_bias, d_bg[6:9], atol=1e-9)
    np.testing.assert_allclose(pre.d_position_d_accel_bias, d_ba[6:9], atol=1e-9)


def test_predict_equals_ins_euler_endpoint(rng):
    gyro, accel, dt, bg, ba = _inputs(rng)
    x0 = make_state(
        rng.normal(size=3),
        rng.normal(size=4),
        velocity=rng.normal(size=3),
        accel_bias=ba,
        gyro_bias=bg,
    )
    pre = _run(gyro, accel, dt, bg, ba)
    got = predict_jit(pre, x0)
    want = jax.tree.map(lambda f: f[-1], ins_jit(x0, gyro, accel, dt))
    # 1e-9: both are the same sums (predict's docstring) evaluated in float64.
    for name, a, b in zip(got._fields, got, want, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9, err_msg=name)


def test_bias_corrected_is_second_order(rng):
    # Re-preintegration at b̄ + s δ for s = 1, 1/2, 1/4 must differ from the first-order update
    # by O(s²): successive error ratios in [3, 5] (4 for a pure quadratic remainder).
    gyro, accel, dt, bg, ba = _inputs(rng)
    pre = _run(gyro, accel, dt, bg, ba)
    d_bg, d_ba = np.array([0.02, -0.03, 0.01]), np.array([0.2, 0.1, -0.3])
    scales = np.array([1.0, 0.5, 0.25])
    new_bg, new_ba = bg + scales[:, None] * d_bg, ba + scales[:, None] * d_ba
    tile = lambda x: np.broadcast_to(x, (3, *x.shape))  # noqa: E731
    again = pre_jit_vmap(tile(gyro), tile(accel), tile(dt), new_bg, new_ba)
    errors = []
    for i in range(3):
        cor = bias_corrected(pre, new_bg[i], new_ba[i])
        err = max(
            np.abs(np.asarray(cor.delta_rotation) - np.asarray(again.delta_rotation[i])).max(),
            np.abs(np.asarray(cor.delta_velocity) - np.asarray(again.delta_velocity[i])).max(),
            np.abs(np.asarray(cor.delta_position) - np.asarray(again.delta_position[i])).max(),
        )
        errors.append(err)
        np.testing.assert_allclose(cor.gyro_bias, new_bg[i], atol=0)
    assert 3.0 < errors[0] / errors[1] < 5.0, errors
    assert 3.0 < errors[1] / errors[2] < 5.0, errors
    # Zero change is the identity (exact up to Exp(0) rounding).
    same = bias_corrected(pre, bg, ba)
    np.testing.assert_allclose(same.delta_rotation, pre.delta_rotation, atol=1e-15)


def test_vmap_matches_single_runs(rng):
    gyro, accel, dt, bg, ba = _inputs(rng)
    batch = [np.stack([x, x[::-1] if x.ndim else x, 0.5 * x]) for x in (gyro, accel, dt)]
    biases = [np.stack([b, 2 * b, -b]) for b in (bg, ba)]
    out = pre_jit_vmap(*batch, *biases)
    for i in range(3):
        one = pre_jit(
            batch[0][i], batch[1][i], batch[2][i], gyro_bias=biases[0][i], accel_bias=biases[1][i]
        )
        # 1e-12: same arithmetic, batched vs unbatched kernels.
        np.testing.assert_allclose(out.delta_position[i], one.delta_position, atol=1e-12)
        np.testing.assert_allclose(
            out.d_position_d_gyro_bias[i], one.d_position_d_gyro_bias, atol=1e-12
        )


def test_bad_samples_are_skipped_and_counted(rng):
    gyro, accel, dt, bg, ba = _inputs(rng)
    bad_gyro, bad_accel, bad_dt = gyro.copy(), accel.copy(), dt.copy()
    bad_gyro[3] = np.nan
    bad_accel[10, 1] = np.inf
    bad_dt[20], bad_dt[30], bad_dt[40] = 0.0, -1e-3, np.nan
    bad = [3, 10, 20, 30, 40]
    out = _run(bad_gyro, bad_accel, bad_dt, bg, ba)
    # The clean run over the good samples only (zero dt makes a sample a no-op).
    clean_dt = dt.copy()
    clean_dt[bad] = 0.0
    ref = _run(gyro, accel, clean_dt, bg, ba)
    assert int(out.num_skipped) == 5
    assert int(ref.num_skipped) == 5
    for name, a, b in zip(out._fields, out, ref, strict=True):
        assert np.all(np.isfinite(a)), name
        # 1e-12: identical arithmetic on the good samples.
        np.testing.assert_allclose(a, b, atol=1e-12, err_msg=name)
    huge = _run(gyro * 1e300, accel, dt, bg, ba)  # Exp overflows: every sample rejected
    assert all(np.all(np.isfinite(f)) for f in huge)


def test_gradients_finite_at_zero_rotation(rng):
    # Gyro exactly at the bias makes every step an Exp(0): values and gradients must be finite.
    _, accel, dt, bg, ba = _inputs(rng, n=8)
    gyro = np.tile(bg, (8, 1))

    def loss(g):
        p = preintegrate(g, accel, dt, gyro_bias=bg, accel_bias=ba, noise=NOISE)
        return sum(jnp.sum(f) for f in p[:10])

    grad = jax.jit(jax.grad(loss))(gyro)
    assert np.all(np.isfinite(grad))
    assert np.abs(grad).max() > 0  # the loss does depend on the rates


def test_float32_matches_float64(rng):
    gyro, accel, dt, bg, ba = _inputs(rng)
    ref = _run(gyro, accel, dt, bg, ba)
    f32 = [x.astype(np.float32) for x in (gyro, accel, dt, bg, ba)]
    out = _run(*f32)
    assert out.delta_rotation.dtype == jnp.float32
    rot = np.asarray(out.delta_rotation)
    # 1e-5: float32 rounding (6e-8) accumulated over 100 steps, relative to O(1) values; the
    # quaternion carry keeps ΔR orthonormal to float32 precision.
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-5)
    for name in ("delta_rotation", "delta_velocity", "delta_position", "d_position_d_gyro_bias"):
        np.testing.assert_allclose(getattr(out, name), getattr(ref, name), atol=1e-4, err_msg=name)


def test_no_noise_gives_zero_covariance_and_same_deltas(rng):
    gyro, accel, dt, bg, ba = _inputs(rng)
    ref = _run(gyro, accel, dt, bg, ba)
    out = pre_jit(gyro, accel, dt, gyro_bias=bg, accel_bias=ba)
    np.testing.assert_array_equal(out.covariance, 0.0)
    assert np.abs(ref.covariance).max() > 0
    np.testing.assert_allclose(out.delta_position, ref.delta_position, atol=0)


@pytest.mark.parametrize(
    ("gyro", "accel", "dt", "match"),
    [
        (np.zeros((5, 2)), np.zeros((5, 2)), 0.01, "gyro"),
        (np.zeros((5, 3)), np.zeros((4, 3)), 0.01, "accel"),
        (np.zeros((5, 3)), np.zeros((5, 3)), np.ones(4), "dt"),
    ],
)
def test_bad_shapes_raise(gyro, accel, dt, match, unchecked):
    with unchecked(), pytest.raises(ValueError, match=match):
        preintegrate(gyro, accel, dt)

"""Tests of msjax.filters.imu: noise presets, ideal and simulated measurements."""

import math
import re

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.filters import imu

N = 20000  # samples for the noise statistics: sample-std relative error ~ 1/sqrt(2 N 3) ~ 0.3%


def random_kinematics(rng: np.random.Generator, n: int, timestamps: np.ndarray) -> imu.Kinematics:
    """Random attitudes, accelerations and body rates (not a consistent trajectory: the
    measurement model is pointwise, so it does not need one)."""
    q = rng.normal(size=(n, 4))
    return imu.Kinematics(
        timestamps=timestamps,
        quaternions=q / np.linalg.norm(q, axis=-1, keepdims=True),
        positions=rng.normal(size=(n, 3)),
        velocities=rng.normal(size=(n, 3)),
        accelerations=rng.normal(size=(n, 3)),
        angular_velocities=rng.normal(size=(n, 3)),
    )


def irregular_times(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps with intervals alternating 5 ms and 20 ms, and each sample's interval."""
    intervals = np.where(np.arange(n - 1) % 2 == 0, 0.005, 0.02)
    t = np.concatenate([[0.0], np.cumsum(intervals)])
    return t, np.concatenate([intervals, intervals[-1:]])


simulate = jax.jit(imu.simulate_measurements)
ideal_of = jax.jit(imu.ideal_measurements)
simulate_keys = jax.jit(jax.vmap(imu.simulate_measurements, in_axes=(0, None, None)))


def test_ideal_measurements_against_scipy(rng):
    kin = random_kinematics(rng, 50, np.arange(50) * 0.01)
    meas = ideal_of(kin)
    # a_m = R_wbᵀ (a - g), with scipy's Rotation (scalar-last quaternions) as the reference.
    r = Rotation.from_quat(np.roll(kin.quaternions, -1, axis=-1))
    expected = r.inv().apply(kin.accelerations - np.array([0.0, 0.0, -9.81]))
    np.testing.assert_allclose(meas.accel, expected, atol=1e-12)  # float64 rotations
    np.testing.assert_array_equal(meas.gyro, kin.angular_velocities)
    np.testing.assert_array_equal(meas.accel_bias, np.zeros((50, 3)))
    # A level body at rest measures +9.81 up (the specific force opposes gravity).
    level = kin._replace(
        quaternions=np.tile([1.0, 0, 0, 0], (50, 1)), accelerations=np.zeros((50, 3))
    )
    np.testing.assert_allclose(ideal_of(level).accel, np.tile([0, 0, 9.81], (50, 1)), atol=1e-15)


def test_zero_noise_is_ideal_plus_initial_bias(rng, key):
    t, _ = irregular_times(N)
    kin = random_kinematics(rng, N, t)
    zero = imu.ImuNoise(0.0, 0.0, 0.0, 0.0)
    ba, bg = np.array([0.1, -0.2, 0.3]), np.array([0.01, 0.02, -0.03])
    meas = simulate(key, kin, zero, initial_accel_bias=ba, initial_gyro_bias=bg)
    ideal = jax.tree.map(np.asarray, ideal_of(kin))
    np.testing.assert_allclose(meas.accel, ideal.accel + ba, atol=1e-14)  # rounding of a sum
    np.testing.assert_allclose(meas.gyro, ideal.gyro + bg, atol=1e-15)
    np.testing.assert_array_equal(meas.accel_bias, np.tile(ba, (N, 1)))


def test_noise_statistics_with_irregular_dt(rng, key):
    t, dt = irregular_times(N)
    kin = random_kinematics(rng, N, t)
    noise = imu.ADIS16448
    meas = simulate(key, kin, noise, initial_accel_bias=0.5, initial_gyro_bias=-0.1)
    ideal = jax.tree.map(np.asarray, ideal_of(kin))
    np.testing.assert_array_equal(meas.accel_bias[0], [0.5] * 3)
    np.testing.assert_array_equal(meas.gyro_bias[0], [-0.1] * 3)
    white = {
        "accel": (meas.accel - ideal.accel - meas.accel_bias) / noise.accel_noise_density,
        "gyro": (meas.gyro - ideal.gyro - meas.gyro_bias) / noise.gyro_noise_density,
    }
    steps = {
        "accel": np.diff(meas.accel_bias, axis=0) / noise.accel_bias_random_walk,
        "gyro": np.diff(meas.gyro_bias, axis=0) / noise.gyro_bias_random_walk,
    }
    for name in ("accel", "gyro"):
        # White noise std density / sqrt(dt), per sample dt: checked separately on the 5 ms and
        # the 20 ms samples (1e4 x 3 draws each: std error 0.4%; 3% is > 7 sigma and still
        # catches a missing or wrong sqrt(dt), which is off by a factor 2 between groups).
        for group in (dt == 0.005, dt == 0.02):
            z = np.asarray(white[name])[group] * np.sqrt(dt[group])[:, None]
            assert abs(np.std(z) - 1.0) < 0.03, (name, np.std(z))
            assert abs(np.mean(z)) < 0.03  # mean 0: std error of the mean 0.6%
        # Bias random walk increments: std rw * sqrt(dt_k) per interval.
        for group in (dt[:-1] == 0.005, dt[:-1] == 0.02):
            z = np.asarray(steps[name])[group] / np.sqrt(dt[:-1][group])[:, None]
            assert abs(np.std(z) - 1.0) < 0.03, (name, np.std(z))
    # The four noise sources are independent (different keys): correlation ~ 1/sqrt(3N).
    corr = np.corrcoef(np.ravel(white["accel"]), np.ravel(white["gyro"]))[0, 1]
    assert abs(corr) < 0.03


def test_vmap_over_keys_and_bad_timestamps(rng, key):
    n = 200
    t = np.arange(n) * 0.005
    t[50] = t[49]  # a duplicated timestamp: dt = 0 must not give an infinite or NaN std
    kin = random_kinematics(rng, n, t)
    keys = jax.random.split(key, 3)
    batch = simulate_keys(keys, kin, imu.MTI_G_710)
    assert batch.accel.shape == (3, n, 3)
    assert np.all(np.isfinite(batch.accel)) and np.all(np.isfinite(batch.gyro_bias))
    one = simulate(keys[1], kin, imu.MTI_G_710)
    np.testing.assert_allclose(batch.accel[1], one.accel, atol=1e-14)  # same draws
    assert not np.allclose(batch.accel[0], batch.accel[1])  # different keys, different noise
    ideal = jax.tree.map(np.asarray, ideal_of(kin))
    # The sample whose interval is zero gets no white noise and its bias does not step.
    np.testing.assert_allclose(one.accel[49] - one.accel_bias[49], ideal.accel[49], atol=1e-14)
    np.testing.assert_array_equal(one.accel_bias[50], one.accel_bias[49])


def test_from_datasheet_conversions():
    deg = math.pi / 180.0
    n = imu.from_datasheet(
        accel_noise_density_ug=60.0,
        accel_bias_instability_ug=15.0,
        gyro_bias_instability_dph=10.0,
        gyro_noise_density_dps=0.01,
    )
    assert n == imu.MTI_G_710
    # Hand-computed SI values (docstring of MTI_G_710); 1e-12 relative: pure float arithmetic.
    expected = (
        60e-6 * 9.80665,
        0.01 * deg,
        15e-6 * 9.80665 * math.sqrt(3.0 / 100.0),
        10.0 * deg / 3600.0 * math.sqrt(3.0 / 100.0),
    )
    np.testing.assert_allclose(n, expected, rtol=1e-12)
    np.testing.assert_allclose(n, [5.884e-4, 1.745e-4, 2.548e-5, 8.397e-6], rtol=1e-3)
    # 0.6 °/√h angle random walk is the same white noise as 0.01 °/s/√Hz.
    arw = imu.from_datasheet(
        accel_noise_density_ug=60.0,
        accel_bias_instability_ug=15.0,
        gyro_bias_instability_dph=10.0,
        gyro_angle_random_walk_dpsh=0.6,
    )
    assert arw.gyro_noise_density == pytest.approx(n.gyro_noise_density, rel=1e-12)
    common = dict(
        accel_noise_density_ug=60.0, accel_bias_instability_ug=15.0, gyro_bias_instability_dph=10.0
    )
    with pytest.raises(ValueError, match="exactly one"):
        imu.from_datasheet(**common)
    with pytest.raises(ValueError, match="gyro_noise_density_dps"):
        imu.from_datasheet(**common, gyro_noise_density_dps=-1.0)
    with pytest.raises(ValueError, match="averaging_time"):
        imu.from_datasheet(**common, gyro_noise_density_dps=0.01, averaging_time=0.0)


def test_adis16448_matches_euroc_sensor_yaml(shared_data):
    path = shared_data / "euroc_v102_imu_gt" / "imu0_sensor.yaml"
    text = path.read_text()
    values = {
        m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+):\s*([-+0-9.eE]+)", text, re.M)
    }
    assert values["accelerometer_noise_density"] == imu.ADIS16448.accel_noise_density
    assert values["gyroscope_noise_density"] == imu.ADIS16448.gyro_noise_density
    assert values["accelerometer_random_walk"] == imu.ADIS16448.accel_bias_random_walk
    assert values["gyroscope_random_walk"] == imu.ADIS16448.gyro_bias_random_walk


def test_bad_shapes_raise(rng, key):
    kin = random_kinematics(rng, 10, np.arange(10) * 0.01)
    with pytest.raises(ValueError, match="kinematics.accelerations"):
        imu.ideal_measurements(kin._replace(accelerations=np.zeros((9, 3))))
    with pytest.raises(ValueError, match="at least 2 samples"):
        imu.simulate_measurements(key, random_kinematics(rng, 1, np.zeros(1)), imu.ADIS16448)

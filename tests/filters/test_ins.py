"""Tests of msjax.filters.ins (acceptance of issue "Data world"): orders, batches, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.filters import imu, increments, ins, state
from msjax.geometry import quaternion, so3

DURATION = 30.0  # s
FINE = 400  # Hz; 200 and 100 Hz are every 2nd and 4th sample of the same grid


def position(t):
    """A ground-vehicle-like loop: sums of sinusoids, speed >= 0.2 m/s, small height change."""
    return jnp.stack(
        [
            4.0 * jnp.cos(0.25 * t) + 0.5 * jnp.sin(0.9 * t),
            3.0 * jnp.sin(0.25 * t) + 0.4 * jnp.cos(0.7 * t),
            0.05 * jnp.sin(0.6 * t),
        ]
    )


def rotation(t):
    """R_wb = Rz(yaw) Ry(pitch) Rx(roll), yaw along the horizontal velocity, small roll/pitch."""
    v = jax.jacfwd(position)(t)
    yaw = jnp.arctan2(v[1], v[0])
    pitch, roll = 0.03 * jnp.sin(1.1 * t + 0.5), 0.05 * jnp.sin(0.9 * t)
    cy, sy, cp, sp, cr, sr = (f(a) for a in (yaw, pitch, roll) for f in (jnp.cos, jnp.sin))
    o, i = jnp.zeros_like(t), jnp.ones_like(t)
    rz = jnp.stack([jnp.stack([cy, -sy, o]), jnp.stack([sy, cy, o]), jnp.stack([o, o, i])])
    ry = jnp.stack([jnp.stack([cp, o, sp]), jnp.stack([o, i, o]), jnp.stack([-sp, o, cp])])
    rx = jnp.stack([jnp.stack([i, o, o]), jnp.stack([o, cr, -sr]), jnp.stack([o, sr, cr])])
    return rz @ ry @ rx


@jax.jit
def kinematics(t):
    """Exact samples at times t: derivatives by jacfwd, body rate from vee(Rᵀ Ṙ)."""

    def one(s):
        r = rotation(s)
        omega = so3.vee(r.T @ jax.jacfwd(rotation)(s))
        vel = jax.jacfwd(position)
        return quaternion.from_matrix(r), position(s), vel(s), jax.jacfwd(vel)(s), omega

    return imu.Kinematics(t, *jax.vmap(one)(t))


INTEGRATE = {
    m: jax.jit(lambda x, g, a, dt, m=m: ins.integrate_with_info(x, g, a, dt, method=m))
    for m in ins.METHODS
}
INTEGRATE_BATCH = jax.jit(
    jax.vmap(lambda x, g, a, dt: ins.integrate(x, g, a, dt, method="rk4"), (0, None, None, None))
)
IDEAL = jax.jit(imu.ideal_measurements)


def problem(kin: imu.Kinematics, step: int = 1):
    """Initial state, gyro, accel, dt for the samples kin[::step] (the last is the truth)."""
    k = imu.Kinematics(*(f[::step] for f in kin))
    meas = IDEAL(k)
    x0 = state.make_state(k.positions[0], k.quaternions[0], velocity=k.velocities[0])
    return x0, meas.gyro[:-1], meas.accel[:-1], jnp.diff(k.timestamps), k


@pytest.fixture(scope="module")
def fine():
    return kinematics(jnp.arange(DURATION * FINE + 1) / FINE)


@pytest.fixture(scope="module")
def final_errors(fine):
    """Final position error (m) per method and rate, from the exact initial state."""
    errors = {}
    for m in ins.METHODS:
        for rate in (100, 200, 400):
            x0, g, a, dt, k = problem(fine, FINE // rate)
            xs, info = INTEGRATE[m](x0, g, a, dt)
            assert int(info.num_skipped_steps) == 0 and int(info.num_invalid_samples) == 0
            errors[m, rate] = float(jnp.linalg.norm(xs.position[-1] - k.positions[-1]))
    return errors


@pytest.mark.parametrize(
    "method, low, high",
    # Observed ratios 2.00, 4.00, 16.1. Euler is first order (2 per halving of dt), midpoint
    # second (4), RK4 with cubic interpolation fourth (16); the bands exclude the neighbouring
    # orders, and RK4's is the issue's 10-22.
    [("euler", 1.8, 2.2), ("midpoint", 3.5, 4.5), ("rk4", 10.0, 22.0)],
)
@pytest.mark.slow  # 9 compilations (45 s); tests/data/test_world_ins.py checks the orders
def test_convergence_order(final_errors, method, low, high):
    for coarse, finer in ((100, 200), (200, 400)):
        ratio = final_errors[method, coarse] / final_errors[method, finer]
        assert low < ratio < high, (method, coarse, ratio)


@pytest.mark.slow  # shares `final_errors` with test_convergence_order
def test_rk4_accuracy(final_errors):
    # Issue "Data world": < 1 mm after 30 s at 200 Hz (observed ~1e-8 m); Euler at 100 Hz
    # drifts ~1 m, so the errors are not trivially zero.
    assert final_errors["rk4", 200] < 1e-3
    assert final_errors["euler", 100] > 0.1


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_vmap_over_initial_states(fine):
    x0, g, a, dt, _ = problem(fine, 4)
    ref, _ = INTEGRATE["rk4"](x0, g, a, dt)
    dp, dv = jnp.array([1.0, -2.0, 0.5]), jnp.array([0.1, 0.2, -0.05])
    batch = jax.tree.map(lambda *f: jnp.stack(f), x0, x0, x0)
    batch = batch._replace(
        position=batch.position.at[1].add(dp), velocity=batch.velocity.at[2].add(dv)
    )
    out = INTEGRATE_BATCH(batch, g, a, dt)
    assert out.position.shape == (3, g.shape[0] + 1, 3)
    # Position and velocity enter the kinematics linearly and nothing depends on them, so an
    # offset dp shifts every position by dp and dv adds dv t, exactly in every method (1e-9 m:
    # rounding over 3000 steps).
    t = jnp.concatenate([jnp.zeros(1), jnp.cumsum(dt)])
    np.testing.assert_allclose(out.position[0], ref.position, atol=1e-9)
    np.testing.assert_allclose(out.position[1], ref.position + dp[None, :], atol=1e-9)
    np.testing.assert_allclose(out.position[2], ref.position + dv[None, :] * t[:, None], atol=1e-9)
    np.testing.assert_allclose(out.quaternion[2], ref.quaternion, atol=1e-12)


def test_irregular_dt(fine, rng):
    # Jittered sample times around 400 Hz (intervals 0.75..1.25 of 2.5 ms): same shape as the
    # regular 400 Hz grid, so it reuses that compile (checked by the cache size).
    n = int(DURATION * FINE)
    steps = (1.0 + rng.uniform(-0.25, 0.25, n)) / FINE
    t = jnp.asarray(np.concatenate([[0.0], np.cumsum(steps)]))
    INTEGRATE["rk4"](*problem(fine)[:4])  # the regular 400 Hz grid (slow: `final_errors` too)
    before = INTEGRATE["rk4"]._cache_size()
    x0, g, a, dt, k = problem(kinematics(t))
    xs, _ = INTEGRATE["rk4"](x0, g, a, dt)
    assert INTEGRATE["rk4"]._cache_size() == before
    # Fourth order with irregular nodes: 7.6e-10 m observed; 1e-6 m leaves a wide margin and
    # fails badly if the per-sample dt is ignored (the mean dt gives 5.2 m).
    assert float(jnp.linalg.norm(xs.position[-1] - k.positions[-1])) < 1e-6


def test_euler_matches_design_equations(rng):
    # An independent float64 numpy loop of DESIGN.md §4, with scipy's rotation vectors for
    # Exp, on random measurements, biases and an irregular dt: agreement to 1e-10 (rounding
    # over 100 steps of O(1) quantities).
    n = 100
    gyro, accel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0, 0, 9.81]
    dt = rng.uniform(0.005, 0.02, n)
    x0 = state.make_state(
        rng.normal(size=3),
        quaternion.normalize(jnp.asarray(rng.normal(size=4))),
        velocity=rng.normal(size=3),
        accel_bias=0.1 * rng.normal(size=3),
        gyro_bias=0.1 * rng.normal(size=3),
    )
    xs, _ = INTEGRATE["euler"](x0, gyro, accel, dt)
    p, v = np.asarray(x0.position), np.asarray(x0.velocity)
    r = Rotation.from_quat(np.roll(np.asarray(x0.quaternion), -1))
    g = np.array([0.0, 0.0, -9.81])
    for k in range(n):
        acc = r.apply(accel[k] - np.asarray(x0.accel_bias)) + g
        p = p + v * dt[k] + 0.5 * acc * dt[k] ** 2
        v = v + acc * dt[k]
        r = r * Rotation.from_rotvec((gyro[k] - np.asarray(x0.gyro_bias)) * dt[k])
    np.testing.assert_allclose(xs.position[-1], p, atol=1e-10)
    np.testing.assert_allclose(xs.velocity[-1], v, atol=1e-10)
    np.testing.assert_allclose(quaternion.to_matrix(xs.quaternion[-1]), r.as_matrix(), atol=1e-10)


@pytest.mark.parametrize("method", ["euler", "rk4"])  # the ESKF's two propagations
def test_public_step_is_the_step_integrate_takes(rng, method):
    # `ins.step` (the ESKF's propagation) on constant measurements equals one step of
    # `integrate`, whose interpolant of one sample is that sample at every stage.
    x0 = state.make_state(rng.normal(size=3), quaternion.normalize(jnp.asarray(rng.normal(size=4))),
                          velocity=rng.normal(size=3), accel_bias=0.1 * rng.normal(size=3),
                          gyro_bias=0.1 * rng.normal(size=3))  # fmt: skip
    sample = np.concatenate([rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81]])
    m = len(ins.FRACTIONS[method])
    one = jax.jit(ins.step, static_argnames="method")(x0, np.tile(sample, (m, 1)), 0.01,
                                                      method=method)  # fmt: skip
    xs, _ = INTEGRATE[method](x0, sample[None, :3], sample[None, 3:], np.array([0.01]))
    for a, b in zip(one, jax.tree.map(lambda x: x[-1], xs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    with pytest.raises(ValueError, match="samples must have shape"):
        ins.step(x0, np.zeros((m + 1, 6)), 0.01, method=method)


def test_smooth_is_three_sample_moving_average(rng):
    n = 100
    meas = rng.normal(size=(n, 6))
    dt = np.full(n, 0.01)
    x0 = state.make_state(np.zeros(3), np.array([1.0, 0, 0, 0]))
    smooth = jax.jit(lambda g, a: ins.integrate(x0, g, a, dt, method="euler", smooth=True))
    padded = np.concatenate([[meas[0] * 0], meas, [meas[0] * 0]])
    count = np.full(n, 3.0)
    count[[0, -1]] = 2.0
    averaged = (padded[:-2] + padded[1:-1] + padded[2:]) / count[:, None]
    got = smooth(meas[:, :3], meas[:, 3:])
    want, _ = INTEGRATE["euler"](x0, averaged[:, :3], averaged[:, 3:], dt)
    np.testing.assert_allclose(got.position, want.position, atol=1e-12)  # same arithmetic
    plain, _ = INTEGRATE["euler"](x0, meas[:, :3], meas[:, 3:], dt)
    assert not np.allclose(plain.position, want.position)


@pytest.mark.parametrize("method", ins.METHODS)
def test_nan_samples_and_bad_dt(fine, method):
    x0, g, a, dt, k = problem(fine, 4)
    clean, _ = INTEGRATE[method](x0, g, a, dt)
    bad = [0, 500, 501, 1700]  # includes the first sample (no previous valid one)
    g_bad = g.at[jnp.array(bad[:2]), 0].set(jnp.nan).at[bad[2], 2].set(jnp.inf)
    a_bad = a.at[bad[3], 1].set(-jnp.inf)
    xs, info = INTEGRATE[method](x0, g_bad, a_bad, dt)
    assert int(info.num_invalid_samples) == len(bad)
    assert int(info.num_skipped_steps) == 0
    assert all(np.all(np.isfinite(f)) for f in xs)
    # Zero-order hold: identical to integrating with each bad sample replaced by the previous
    # valid one (the next one for sample 0), in the same compiled code (1e-12: same arithmetic
    # up to fusion rounding). An attitude error from a held gyro sample couples into gravity,
    # so closeness to the clean run is not a useful bound.
    held = np.array(jnp.concatenate([g, a], axis=1))
    for i, j in ((0, 1), (500, 499), (501, 499), (1700, 1699)):
        held[i] = held[j]
    want, _ = INTEGRATE[method](x0, held[:, :3], held[:, 3:], dt)
    np.testing.assert_allclose(xs.position, want.position, atol=1e-12)
    np.testing.assert_allclose(xs.quaternion, want.quaternion, atol=1e-12)
    assert not np.allclose(want.position[-1], clean.position[-1], atol=1e-4)
    # Non-positive and NaN dt: those steps leave the state exactly unchanged, and are counted.
    skip = np.array([10, 11, 2000])
    dt_bad = dt.at[skip[0]].set(0.0).at[skip[1]].set(-0.01).at[skip[2]].set(jnp.nan)
    xs, info = INTEGRATE[method](x0, g, a, dt_bad)
    assert int(info.num_skipped_steps) == 3
    for s in skip:
        np.testing.assert_array_equal(xs.position[s + 1], xs.position[s])
        np.testing.assert_array_equal(xs.quaternion[s + 1], xs.quaternion[s])
    assert all(np.all(np.isfinite(f)) for f in xs)
    # All samples invalid: every step is skipped, the state stays state0.
    xs, info = INTEGRATE[method](x0, g * jnp.nan, a, dt)
    assert int(info.num_invalid_samples) == g.shape[0] == int(info.num_skipped_steps)
    np.testing.assert_array_equal(xs.position[-1], x0.position)


def test_float32(fine):
    x0, g, a, dt, k = problem(fine, 4)
    to32 = jax.tree.map(lambda f: f.astype(jnp.float32), (x0, g, a, dt))
    xs, info = INTEGRATE["rk4"](*to32)
    assert xs.position.dtype == jnp.float32 and xs.quaternion.dtype == jnp.float32
    # float32 rounding (eps 6e-8) accumulates over 3000 steps on positions of ~5 m: observed
    # 2.1e-4 m; 1e-2 m bounds it and still catches a wrong method or time convention.
    assert float(np.linalg.norm(np.float64(xs.position[-1]) - k.positions[-1])) < 1e-2


def test_bad_arguments(unchecked):
    x0 = state.make_state(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]))
    z = jnp.zeros((5, 3))
    with pytest.raises(ValueError, match="method"):
        ins.integrate(x0, z, z, 0.01, method="rk45")
    with unchecked(), pytest.raises(ValueError, match="accel"):
        ins.integrate(x0, z, jnp.zeros((4, 3)), 0.01)
    with unchecked(), pytest.raises(ValueError, match="dt"):
        ins.integrate(x0, z, z, jnp.zeros(4))
    with pytest.raises(ValueError, match="vmap"):
        ins.integrate(jax.tree.map(lambda f: f[None], x0), z, z, 0.01)


@pytest.fixture(scope="module")
def long_run():
    """10^5 samples at 200 Hz (500 s) of rates and specific forces, with biases."""
    rng = np.random.default_rng(5)
    n = 100_000
    t = np.arange(n) * 0.005
    gyro = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.cos(0.5 * t), 0.1 + 0.0 * t], 1)
    accel = np.stack([np.cos(0.3 * t), 0.5 * np.sin(0.4 * t), 9.81 + 0.1 * np.sin(t)], 1)
    gyro, accel = gyro + 1e-3 * rng.normal(size=(n, 3)), accel + 1e-2 * rng.normal(size=(n, 3))
    dt = 0.005 * (1.0 + rng.uniform(-0.1, 0.1, n))
    x0 = state.make_state(rng.normal(size=3), quaternion.normalize(jnp.asarray(rng.normal(size=4))),
                          velocity=rng.normal(size=3), accel_bias=0.01 * rng.normal(size=3),
                          gyro_bias=1e-3 * rng.normal(size=3))  # fmt: skip
    return x0, jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt)


@pytest.mark.parametrize("method", ["euler", *(pytest.param(m, marks=pytest.mark.slow)
                                                 for m in ("midpoint", "rk4"))])  # fmt: skip
def test_associative_equals_sequential_over_1e5_samples(long_run, method):
    # Issue 19 item 1: the prefix product of increments gives the sequential scan's numbers to
    # 1e-9 relative over 10^5 samples (observed ~1e-12: rounding only) for every method.
    sequential = jax.jit(lambda *a: ins.integrate_with_info(*a, method=method, scan="sequential"))
    got, info = INTEGRATE[method](*long_run)
    want, want_info = sequential(*long_run)
    for name in ("position", "velocity", "quaternion"):
        g, w = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
        assert np.abs(g - w).max() <= 1e-9 * np.abs(w).max(), name
    assert int(info.num_skipped_steps) == int(want_info.num_skipped_steps) == 0


def test_increments_compose_and_apply(rng):
    # compose is associative and `apply` of a composition is applying each in turn: the
    # algebra the associative form rests on, on random (non-trivial) increments.
    def random_increment():
        return increments.Increment(quaternion.normalize(jnp.asarray(rng.normal(size=4))),
                             jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3)),
                             jnp.asarray(rng.uniform(0.1, 1.0)))  # fmt: skip

    a, b, c = random_increment(), random_increment(), random_increment()
    left = increments.compose(increments.compose(a, b), c)
    right = increments.compose(a, increments.compose(b, c))
    for x, y in zip(left, right, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
    x0 = state.make_state(rng.normal(size=3), quaternion.normalize(jnp.asarray(rng.normal(size=4))),
                          velocity=rng.normal(size=3))  # fmt: skip
    once = increments.apply(x0, increments.compose(a, b))
    twice = increments.apply(increments.apply(x0, a), b)
    for x, y in zip(once, twice, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="scan"):
        ins.integrate(x0, jnp.zeros((3, 3)), jnp.zeros((3, 3)), 0.01, scan="parallel")

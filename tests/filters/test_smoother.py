"""Tests of msjax.filters.smoother: the RTS recursion equals the batch Gaussian posterior of a
linear delayed-state model, and on the ESKF with stochastic clones it is consistent and better
than the filter (Monte-Carlo)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.data import trajectories
from msjax.eval import metrics
from msjax.filters import eskf, imu, smoother, state
from msjax.filters import measurements as ms
from msjax.geometry import quaternion

# --------------------------------------------------------------------------- linear, exact

DT_LIN = 0.1
STEPS_PER_KNOT = 3


def _linear_problem(rng, knots):
    """A 2-D constant-velocity target pushed by a known constant `g` (exactly known, like the
    ESKF's gravity: zero prior variance, no process noise), three steps per knot, a clone of
    the position at every knot; the knots measure the position relative to the clone and,
    every third knot, the absolute position; knot 2 measures nothing."""
    f = np.eye(5)
    f[0:2, 2:4] = DT_LIN * np.eye(2)
    f[2:4, 4] = DT_LIN * np.array([1.0, 0.5])
    q = np.diag([0.0, 0.0, 0.04, 0.09, 0.0]) * DT_LIN
    p0 = np.diag([0.3, 0.2, 0.5, 0.4, 0.0]) ** 2
    mu0 = np.array([0.0, 0.0, 1.0, -0.5, 0.3])
    x = mu0 + rng.multivariate_normal(np.zeros(5), p0)
    truth, ys = [x], []
    r_rel, r_abs = 0.05**2 * np.eye(2), 0.2**2 * np.eye(2)
    for j in range(1, knots + 1):
        for _ in range(STEPS_PER_KNOT):
            x = f @ x + rng.multivariate_normal(np.zeros(5), q)
        truth.append(x)
        rel = None if j == 2 else x[:2] - truth[j - 1][:2] + rng.multivariate_normal([0, 0], r_rel)
        ab = x[:2] + rng.multivariate_normal([0, 0], r_abs) if j % 3 == 0 else None
        ys.append((rel, ab))
    return f, q, p0, mu0, np.array(truth), ys, r_rel, r_abs


def _delayed_state_filter(f, q, p0, mu0, ys, r_rel, r_abs):
    """The Kalman filter on a = [x (5), clone (2)], cloning after every knot."""
    clone = np.eye(7)
    clone[5:7] = np.eye(7)[0:2]
    phi_step = np.eye(7)
    phi_step[:5, :5] = f
    q_aug = np.zeros((7, 7))
    q_aug[:5, :5] = q
    a, p = clone @ np.r_[mu0, 0.0, 0.0], clone @ np.pad(p0, ((0, 2), (0, 2))) @ clone.T
    p_filtered, p_predicted, transitions, corrections, means = [p], [], [], [], [a]
    for rel, ab in ys:
        phi = np.eye(7)
        for _ in range(STEPS_PER_KNOT):
            a, p = phi_step @ a, phi_step @ p @ phi_step.T + q_aug
            phi = phi_step @ phi
        transitions.append(phi @ clone)
        p_predicted.append(p)
        a_pred = a
        rows = []
        if rel is not None:
            rows.append((np.hstack([np.eye(2), np.zeros((2, 3)), -np.eye(2)]), rel, r_rel))
        if ab is not None:
            rows.append((np.hstack([np.eye(2), np.zeros((2, 5))]), ab, r_abs))
        for h, y, r in rows:
            s = h @ p @ h.T + r
            k = p @ h.T @ np.linalg.inv(s)
            a = a + k @ (y - h @ a)
            p = (np.eye(7) - k @ h) @ p
            p = 0.5 * (p + p.T)
        corrections.append(a - a_pred)
        p_filtered.append(p)
        means.append(a)
        a, p = clone @ a, clone @ p @ clone.T
    return (np.array(p_filtered), np.array(p_predicted), np.array(transitions),
            np.array(corrections), np.array(means))  # fmt: skip


def _batch_posterior(f, q, p0, mu0, ys, r_rel, r_abs):
    """The posterior of the unknown parts (position, velocity) of the knot states, by the
    information form over all knots at once (g known: its value enters as an input)."""
    u = slice(0, 4)
    n = len(ys) + 1
    f_acc = np.linalg.matrix_power(f, STEPS_PER_KNOT)
    q_acc = np.zeros((5, 5))
    for _ in range(STEPS_PER_KNOT):
        q_acc = f @ q_acc @ f.T + q
    offset = f_acc[u, 4] * mu0[4]  # the known g's push over one knot interval
    info = np.zeros((4 * n, 4 * n))
    vec = np.zeros(4 * n)

    def add(h, y, r):  # a residual y - h X ~ N(0, r)
        w = np.linalg.inv(r)
        info[:] += h.T @ w @ h
        vec[:] += h.T @ w @ y

    h = np.zeros((4, 4 * n))
    h[:, 0:4] = np.eye(4)
    add(h, mu0[u], p0[u, u])
    for j, (rel, ab) in enumerate(ys, start=1):
        h = np.zeros((4, 4 * n))
        h[:, 4 * j : 4 * j + 4] = np.eye(4)
        h[:, 4 * j - 4 : 4 * j] = -f_acc[u, u]
        add(h, offset, q_acc[u, u])
        if rel is not None:
            h = np.zeros((2, 4 * n))
            h[:, 4 * j : 4 * j + 2] = np.eye(2)
            h[:, 4 * j - 4 : 4 * j - 2] = -np.eye(2)
            add(h, rel, r_rel)
        if ab is not None:
            h = np.zeros((2, 4 * n))
            h[:, 4 * j : 4 * j + 2] = np.eye(2)
            add(h, ab, r_abs)
    cov = np.linalg.inv(info)
    return (cov @ vec).reshape(n, 4), cov


_RTS = jax.jit(smoother.rts)


def test_rts_equals_the_batch_posterior_of_a_linear_delayed_state_model():
    rng = np.random.default_rng(3)
    problem = _linear_problem(rng, knots=9)
    f, q, p0, mu0, _, ys, r_rel, r_abs = problem
    p_f, p_p, a, d, means = _delayed_state_filter(f, q, p0, mu0, ys, r_rel, r_abs)
    m, ps = (np.asarray(x) for x in _RTS(p_f, p_p, a, d))
    smoothed = means + m
    mean, cov = _batch_posterior(f, q, p0, mu0, ys, r_rel, r_abs)
    np.testing.assert_allclose(smoothed[:, :4], mean, rtol=0, atol=1e-9)
    for j in range(len(means)):
        np.testing.assert_allclose(ps[j, :4, :4], cov[4 * j : 4 * j + 4, 4 * j : 4 * j + 4],
                                   rtol=0, atol=1e-10)  # fmt: skip
    # The known g is not moved; the clone of knot j is the smoothed position of knot j - 1.
    np.testing.assert_allclose(smoothed[:, 4], mu0[4], atol=1e-12)
    np.testing.assert_allclose(smoothed[1:, 5:7], smoothed[:-1, 0:2], atol=1e-9)
    # The last knot is the filter's own; earlier ones are more certain than the filter's.
    np.testing.assert_allclose(m[-1], 0.0)
    assert np.all(np.trace(ps[:-1, :4, :4], axis1=1, axis2=2)
                  < np.trace(p_f[:-1, :4, :4], axis1=1, axis2=2))  # fmt: skip


# --------------------------------------------------------------------------- ESKF, Monte-Carlo

RATE = 200.0
N = 400  # 2 s
EVERY = 20  # a relative pose every 0.1 s
KNOTS = np.arange(EVERY - 1, N, EVERY)
T = np.arange(N + 1) / RATE
KIN = trajectories.kinematics("traj1", T)
KIN_N = imu.Kinematics(*(f[:N] for f in KIN))
TRUTH0 = state.make_state(KIN.positions[0], KIN.quaternions[0], velocity=KIN.velocities[0])
ADIS = eskf.NoiseParams.from_imu_noise(imu.ADIS16448)
SIG0 = jnp.concatenate([jnp.full(3, 0.01), jnp.full(3, 0.02), jnp.full(3, 0.005),
                        jnp.full(3, 0.02), jnp.full(3, 2e-3), jnp.zeros(3)])  # fmt: skip
SIG_Z = jnp.concatenate([jnp.full(3, 0.005), jnp.full(3, 0.002)])
RUNS = 24


def _one_run(key):
    k_imu, k_b, k_x, k_z = jax.random.split(key, 4)
    b = jax.random.normal(k_b, (6,))
    meas = imu.simulate_measurements(k_imu, KIN_N, imu.ADIS16448, initial_accel_bias=0.02 * b[:3],
                                     initial_gyro_bias=2e-3 * b[3:])  # fmt: skip
    truth0 = TRUTH0._replace(accel_bias=0.02 * b[:3], gyro_bias=2e-3 * b[3:])
    e = SIG0 * jax.random.normal(k_x, (18,))
    est0 = state.boxplus(truth0, -e)._replace(accel_bias=jnp.zeros(3), gyro_bias=jnp.zeros(3))
    initial = eskf.initial_state(est0, SIG0)
    # Relative poses between knots (frame k+1 in the body frame of frame k), with noise.
    idx = np.r_[0, KNOTS + 1]
    pos, quat = KIN.positions[idx], KIN.quaternions[idx]
    q_prev_inv = quaternion.conjugate(quat[:-1])
    t = quaternion.rotate(q_prev_inv, pos[1:] - pos[:-1])
    rel_q = quaternion.multiply(q_prev_inv, quat[1:])
    noise = SIG_Z[None] * jax.random.normal(k_z, (len(KNOTS), 6))
    rot = quaternion.log(quaternion.multiply(rel_q, quaternion.exp(noise[:, 3:])))
    z_rows = jnp.concatenate([t + noise[:, :3], rot], axis=-1)
    z = jnp.zeros((N, 6)).at[KNOTS].set(z_rows)
    r = jnp.broadcast_to(jnp.diag(SIG_Z**2), (N, 6, 6))
    has = jnp.zeros(N, bool).at[KNOTS].set(True)
    inputs = eskf.RunInputs(jnp.full((N,), 1.0 / RATE), meas.gyro, meas.accel, z, r, has, has)
    out = eskf.run(ADIS, inputs, initial, model=ms.RelativePose(), smoother=True)
    sm = smoother.smooth(out, jnp.asarray(KNOTS), initial, has)
    truth = jax.tree.map(lambda a: a[idx], imu_truth())
    err_s = state.boxminus(truth, sm.states)
    err_f = state.boxminus(truth, sm.filtered)
    pose = np.r_[0:3, 6:9]
    return err_s[:, pose], err_f[:, pose], sm.pose_covariance, out.pose_covariance[KNOTS]


def imu_truth():
    """The true nominal states after each step (index k + 1 after step k)."""
    return state.NominalState(
        KIN.positions, KIN.velocities, KIN.quaternions, jnp.zeros((N + 1, 3)),
        jnp.zeros((N + 1, 3)), jnp.broadcast_to(jnp.asarray(state.GRAVITY), (N + 1, 3)),
    )  # fmt: skip


@functools.cache
def monte_carlo():
    keys = jax.random.split(jax.random.key(7), RUNS)
    return jax.jit(lambda k: jax.lax.map(_one_run, k))(keys)


@pytest.mark.slow  # ~20 s: compiles the filter with the smoother's terms and 24 runs
def test_smoother_on_the_eskf_is_consistent_and_beats_the_filter():
    err_s, err_f, cov_s, cov_f = (np.asarray(x) for x in monte_carlo())
    # The last knot is the filter's estimate itself.
    np.testing.assert_allclose(err_s[:, -1], err_f[:, -1], atol=1e-12)
    np.testing.assert_allclose(cov_s[:, -1], cov_f[:, -1], atol=1e-15)
    # Relative poses leave the absolute position unobservable (its error grows like the
    # VO's), so the smoother gains most on the attitude, which the later gravity-referenced
    # IMU samples fix (measured: 3.8 mrad against the filter's 4.4, 18 mm against 18).
    def rms(err, part):
        return np.sqrt(np.mean(err[:, 1:-1, part] ** 2))

    assert rms(err_s, slice(3, 6)) < 0.9 * rms(err_f, slice(3, 6))
    assert rms(err_s, slice(0, 3)) < rms(err_f, slice(0, 3))
    # Consistency: the smoothed pose NEES, averaged over runs and knots, in the 95 % band of
    # one epoch's ANEES (knots are correlated, so this is a loose check) ...
    values = metrics.nees(jnp.asarray(err_s), jnp.asarray(cov_s))
    assert bool(jnp.all(values.valid))
    lo, hi = (float(b) for b in metrics.chi2_band(6, RUNS))
    mean = float(np.mean(np.asarray(values.values)[:, 1:]))
    assert lo < mean < hi, (mean, lo, hi)
    # ... and every smoothed covariance is at most the filter's (Loewner order).
    gap = np.linalg.eigvalsh(cov_f[:, :-1] - cov_s[:, 1:-1])
    assert gap.min() > -1e-12, gap.min()

"""Tests of msjax.filters.eskf (issue "INS and error-state EKF"): Jacobians, update, run.

Compiled functions are shared: one single-run `RUN` and one batched `BATCH` (AbsolutePose
model, N = 2000 IMU samples at 200 Hz on preset traj1), one update per model, one gradient.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msjax.data import trajectories
from msjax.eval import metrics
from msjax.filters import eskf, imu, ins, state
from msjax.filters import measurements as ms
from msjax.geometry import quaternion, so3

RATE = 200.0  # Hz
N = 2000  # IMU samples (10 s)
EVERY = 20  # a measurement every 20 samples = 10 Hz
T = np.arange(N + 1) / RATE
KIN = trajectories.kinematics("traj1", T)  # N + 1 samples: truth after step k is index k + 1
KIN_N = imu.Kinematics(*(f[:N] for f in KIN))
IDEAL = imu.ideal_measurements(KIN_N)
DT = jnp.full((N,), 1.0 / RATE)
HAS = jnp.asarray((np.arange(N) + 1) % EVERY == 0)
NO_CLONE = jnp.zeros((N,), bool)
TRUTH0 = state.make_state(KIN.positions[0], KIN.quaternions[0], velocity=KIN.velocities[0])
ZERO_NOISE = eskf.NoiseParams.from_imu_noise(imu.ImuNoise(0.0, 0.0, 0.0, 0.0))
ADIS = eskf.NoiseParams.from_imu_noise(imu.ADIS16448)
ABS = ms.AbsolutePose()


def _run(params, inputs, initial, gate):
    return eskf.run(params, inputs, initial, model=ABS, gate=gate)


def _strong(fn):
    """`fn` on numpy leaves: no weakly-typed scalars, so every call hits the one compilation."""

    def call(*args):
        return fn(*jax.tree_util.tree_map(np.asarray, args))

    call.jitted = fn  # type: ignore[attr-defined]
    return call


RUN = _strong(jax.jit(_run))
BATCH = _strong(jax.jit(jax.vmap(_run, in_axes=(None, 0, 0, None))))
POS = ms.Position()
UPDATE = _strong(jax.jit(lambda fs, z, r, gate: eskf.update(fs, POS, z, r, gate=gate)))
JACOBIANS = jax.jit(jax.vmap(lambda *a: (eskf.transition_jacobian(*a),
                                         eskf.analytic_transition_jacobian(*a))))
OFF = jnp.asarray(jnp.inf)  # no gating; an array so every call shares RUN's one compilation
INS = jax.jit(lambda x, g, a, dt: ins.integrate(x, g, a, dt, method="euler"))


def true_poses():
    """(N, 6) exact AbsolutePose measurements after each step (time t_{k+1})."""
    return jnp.concatenate([KIN.positions[1:], quaternion.log(KIN.quaternions[1:])], axis=-1)


def pose_errors(states: state.NominalState, k0: int = 1):
    """(…, N, 6) `[p_true - p̂, Log(q̂* ⊗ q_true)]`, the error in the filter's convention."""
    dp = KIN.positions[k0:] - states.position
    dth = quaternion.log(quaternion.multiply(quaternion.conjugate(states.quaternion),
                                             KIN.quaternions[k0:]))
    return jnp.concatenate([dp, dth], axis=-1)


def inputs_with(gyro, accel, z, z_cov, has=HAS, dt=DT, clone=NO_CLONE):
    return eskf.RunInputs(dt, gyro, accel, z, z_cov, has, clone)


def random_states(key, n):
    """n random nominal states, gyro, accel (specific force ~ gravity) and dt in [1 ms, 50 ms]."""
    ks = jax.random.split(key, 8)
    q = quaternion.normalize(jax.random.normal(ks[0], (n, 4)))
    x = state.NominalState(
        jax.random.normal(ks[1], (n, 3)),
        jax.random.normal(ks[2], (n, 3)),
        q,
        0.1 * jax.random.normal(ks[3], (n, 3)),
        0.05 * jax.random.normal(ks[4], (n, 3)),
        jnp.asarray(state.GRAVITY)[None] + 0.1 * jax.random.normal(ks[5], (n, 3)),
    )
    gyro = 2.0 * jax.random.normal(ks[6], (n, 3))
    accel = 9.81 * jnp.array([[0.0, 0.0, 1.0]]) + 3.0 * jax.random.normal(ks[7], (n, 3))
    dt = jax.random.uniform(ks[0], (n,), minval=1e-3, maxval=5e-2)
    return x, gyro, accel, dt


# --------------------------------------------------------------------------- Jacobians


def test_transition_jacobian_matches_analytic(key):
    x, gyro, accel, dt = random_states(key, 16)
    # One draw with w_m = w_b exactly (zero rotation: the small-angle branch of Exp/J_r).
    gyro = gyro.at[0].set(x.gyro_bias[0])
    auto, exact = JACOBIANS(x, gyro, accel, dt)
    # Entries are O(1) (I, R{w dt}ᵀ) to O(10 dt); float64 algebra: 1e-9 as the issue demands.
    np.testing.assert_allclose(auto, exact, rtol=0, atol=1e-9)
    # Solà's own θ-θ block is not the identity here (the test would see a wrong block).
    assert float(jnp.max(jnp.abs(exact[:, 6:9, 6:9] - jnp.eye(3)[None]))) > 1e-3


def test_reset_jacobian_matches_autodiff(key):
    """G of `reset_jacobian` vs jacfwd of the exact reset map `δx ↦ (x̂ ⊕ δx) ⊖ (x̂ ⊕ δx̂)`."""
    x, *_ = random_states(key, 1)
    x = state.NominalState(*(f[0] for f in x))
    fs = eskf.initial_state(x, jnp.ones(18))
    directions = jax.random.normal(key, (3, eskf.DIM))

    def reset_map(dx, dx_hat):
        a, b = eskf.inject(fs, dx), eskf.inject(fs, dx_hat)
        err = state.boxminus(a.nominal, b.nominal)
        dqc = quaternion.multiply(quaternion.conjugate(b.clone_quaternion), a.clone_quaternion)
        return jnp.concatenate([err, a.clone_position - b.clone_position, quaternion.log(dqc)])

    @jax.jit
    def jac(dx_hat):
        return jax.jacfwd(reset_map)(dx_hat, dx_hat), eskf.reset_jacobian(dx_hat)

    for scale in (1e-6, 1e-2, 0.3):
        dx_hat = scale * directions[0]
        auto, g = jac(dx_hat)
        # The exact Jacobian of the rotation reset is J_r(δθ̂): float64 algebra, 1e-12.
        np.testing.assert_allclose(auto[6:9, 6:9], so3.right_jacobian(dx_hat[6:9]), atol=1e-12)
        np.testing.assert_allclose(auto[21:, 21:], so3.right_jacobian(dx_hat[21:]), atol=1e-12)
        # Solà's G = I - [δθ/2]x is its first-order form: |J_r - G| <= |δθ|²/6 elementwise
        # (the next Taylor term is [δθ]x²/6); at |δθ| ~ 1e-6 that is far below 1e-9.
        bound = float(jnp.sum(dx_hat[6:9] ** 2) + jnp.sum(dx_hat[21:] ** 2)) / 6.0 + 1e-12
        assert float(jnp.max(jnp.abs(auto - g))) <= max(bound, 1e-9)
    np.testing.assert_allclose(*jac(1e-6 * directions[1]), atol=1e-9)


# --------------------------------------------------------------------------- run vs INS


def test_zero_noise_run_is_the_euler_ins():
    z = jnp.zeros((N, 6))
    r = jnp.broadcast_to(jnp.eye(6), (N, 6, 6))
    inputs = inputs_with(IDEAL.gyro, IDEAL.accel, z, r, has=jnp.zeros((N,), bool))
    fs0 = eskf.initial_state(TRUTH0, jnp.zeros(18))
    out = RUN(ZERO_NOISE, inputs, fs0, OFF)
    ref = INS(TRUTH0, IDEAL.gyro, IDEAL.accel, DT)
    for a, b in zip(out.states, ref, strict=True):
        # The same Euler expressions in the same order: equal up to XLA fusion, 1e-12.
        np.testing.assert_allclose(a, b[1:], rtol=0, atol=1e-12)
    assert float(jnp.max(jnp.abs(out.final.covariance))) == 0.0
    assert not bool(jnp.any(out.status))
    # Euler drift of traj1 after 10 s at 200 Hz: first order, millimetres to centimetres.
    err = jnp.linalg.norm(pose_errors(out.states)[:, :3], axis=-1)
    assert 1e-4 < float(err[-1]) < 0.5


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_zero_noise_rk4_run_reproduces_ground_truth_below_a_millimetre():
    """Issue acceptance: zero noise, no measurements, RK4 at 200 Hz: < 1 mm after 30 s."""
    n = int(30 * RATE)
    t = np.arange(n + 1) / RATE
    kin = trajectories.kinematics("traj2", t)
    meas = imu.ideal_measurements(kin)
    x0 = state.make_state(kin.positions[0], kin.quaternions[0], velocity=kin.velocities[0])
    inputs = eskf.RunInputs(
        jnp.full((n,), 1.0 / RATE), meas.gyro[:-1], meas.accel[:-1], jnp.zeros((n, 6)),
        jnp.broadcast_to(jnp.eye(6), (n, 6, 6)), jnp.zeros((n,), bool), jnp.zeros((n,), bool),
    )  # fmt: skip
    run = jax.jit(lambda i, f: eskf.run(ZERO_NOISE, i, f, model=ABS, method="rk4"))
    out = run(inputs, eskf.initial_state(x0, jnp.zeros(18)))
    err = np.linalg.norm(np.asarray(out.states.position[-1]) - np.asarray(kin.positions[-1]))
    # ins.integrate(method="rk4") ends 6.2e-9 m off on this trajectory (tests/data); the
    # filter's nominal uses the same scheme, so it must be far below the 1 mm of the issue.
    assert err < 1e-6, err
    assert not bool(jnp.any(out.status))
    with pytest.raises(ValueError, match="method must be"):
        eskf.run(ZERO_NOISE, inputs, eskf.initial_state(x0, jnp.zeros(18)), model=ABS,
                 method="midpoint")  # fmt: skip


def test_exact_measurements_stay_at_the_ins_error_level():
    zero_r = jnp.broadcast_to(jnp.eye(6), (N, 6, 6))
    ins_out = RUN(ZERO_NOISE, inputs_with(IDEAL.gyro, IDEAL.accel, true_poses(), zero_r,
                                          has=jnp.zeros((N,), bool)),
                  eskf.initial_state(TRUTH0, jnp.zeros(18)), OFF)
    ins_err = jnp.linalg.norm(pose_errors(ins_out.states)[:, :3], axis=-1)
    tiny = jnp.broadcast_to(1e-12 * jnp.eye(6), (N, 6, 6))  # (1 µm, 1 µrad)²
    sig = jnp.concatenate([jnp.full(9, 1e-3), jnp.full(9, 1e-6)])
    out = RUN(ADIS, inputs_with(IDEAL.gyro, IDEAL.accel, true_poses(), tiny),
              eskf.initial_state(TRUTH0, sig), OFF)
    err = jnp.linalg.norm(pose_errors(out.states)[:, :3], axis=-1)
    assert bool(jnp.all(out.accepted == HAS))
    # With exact poses every 0.1 s the error never exceeds the INS's own Euler error level.
    assert float(jnp.max(err)) <= float(jnp.max(ins_err))
    assert float(jnp.max(err[N // 2 :])) <= float(ins_err[-1])


# --------------------------------------------------------------------------- update


def _reference_update(p, h, r, y):
    """Textbook linear KF in numpy: K, δx, Joseph P, then the reset G of Solà eq. 287."""
    s = h @ p @ h.T + r
    k = p @ h.T @ np.linalg.inv(s)
    dx = k @ y
    a = np.eye(p.shape[0]) - k @ h
    pj = a @ p @ a.T + k @ r @ k.T
    g = np.asarray(eskf.reset_jacobian(jnp.asarray(dx)))
    return dx, g @ pj @ g.T, y @ np.linalg.solve(s, y)


def test_update_matches_linear_kalman_filter(key, rng):
    x, *_ = random_states(key, 1)
    x = state.NominalState(*(f[0] for f in x))
    a = rng.standard_normal((eskf.DIM, eskf.DIM))
    p = 0.01 * a @ a.T + 1e-4 * np.eye(eskf.DIM)
    fs = eskf.FilterState(x, x.position + 0.1, x.quaternion, jnp.asarray(p))
    z = np.asarray(x.position) + rng.standard_normal(3) * 0.1
    r = np.diag([0.01, 0.02, 0.03])
    new, info = UPDATE(fs, z, r, OFF)
    h = np.zeros((3, eskf.DIM))
    h[:, 0:3] = np.eye(3)
    dx, p_ref, nis = _reference_update(p, h, r, z - np.asarray(x.position))
    # Cholesky solves vs an explicit inverse of a well-conditioned 3x3 S: 1e-10.
    np.testing.assert_allclose(new.nominal.position - x.position, dx[0:3], atol=1e-10)
    np.testing.assert_allclose(new.nominal.velocity - x.velocity, dx[3:6], atol=1e-10)
    dth = quaternion.log(quaternion.multiply(quaternion.conjugate(x.quaternion),
                                             new.nominal.quaternion))
    np.testing.assert_allclose(dth, dx[6:9], atol=1e-10)
    np.testing.assert_allclose(new.covariance, p_ref, atol=1e-10)
    np.testing.assert_allclose(info.nis, nis, rtol=1e-10)
    assert bool(info.accepted)
    # The linear-Gaussian special case: no p-θ correlation, so δθ = 0, G = I and the
    # posterior is the closed form P - P Hᵀ S⁻¹ H P.
    p2 = p.copy()
    p2[0:3, 6:9] = p2[6:9, 0:3] = 0.0
    p2[0:3, 21:24] = p2[21:24, 0:3] = 0.0
    new2, _ = UPDATE(fs._replace(covariance=jnp.asarray(p2)), z, r, OFF)
    closed = p2 - p2 @ h.T @ np.linalg.solve(h @ p2 @ h.T + r, h @ p2)
    np.testing.assert_allclose(new2.covariance, closed, atol=1e-10)
    np.testing.assert_allclose(new2.nominal.quaternion, x.quaternion, atol=1e-14)


def test_joseph_keeps_covariance_symmetric_psd(key, rng):
    x, *_ = random_states(key, 1)
    x = state.NominalState(*(f[0] for f in x))
    a = rng.standard_normal((eskf.DIM, eskf.DIM))
    fs = eskf.FilterState(x, x.position, x.quaternion, jnp.asarray(a @ a.T))
    for i in range(6):
        # Nearly noise-free measurements of a large P (condition ~1e10): the regime where the
        # textbook P - K S Kᵀ loses symmetry and definiteness.
        z = np.asarray(fs.nominal.position) + rng.standard_normal(3)
        fs, info = UPDATE(fs, z, 1e-10 * (i + 1) * np.eye(3), OFF)
        assert bool(info.accepted)
        p = np.asarray(fs.covariance)
        assert np.array_equal(p, p.T)
        # PSD up to round-off of entries ~|P| = O(50): eigenvalues >= -1e-12 |P|.
        assert np.linalg.eigvalsh(p).min() >= -1e-12 * np.abs(p).max()
    # The position block is now known to ~1e-5 m: the updates did happen.
    assert np.abs(np.asarray(fs.covariance)[0:3, 0:3]).max() < 1e-8


def test_gating_rejects_outlier_and_accepts_good():
    fs = eskf.initial_state(TRUTH0, jnp.full(18, 0.01))
    r = 1e-4 * np.eye(3)
    gate = metrics.chi2_ppf(0.999, 3.0)
    good = np.asarray(TRUTH0.position) + 0.005
    new, info = UPDATE(fs, good, r, gate)
    assert bool(info.accepted) and float(info.nis) < float(gate)
    bad = good + np.array([1.0, 0.0, 0.0])  # 1 m off with σ ~ 1.4 cm: NIS ~ 5000
    same, info = UPDATE(fs, bad, r, gate)
    assert not bool(info.accepted) and float(info.nis) > float(gate)
    for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(fs), strict=True):
        assert np.array_equal(a, b)
    # Without a gate the outlier is used.
    _, info = UPDATE(fs, bad, r, OFF)
    assert bool(info.accepted)


def test_run_gates_and_counts_outlier():
    r = jnp.broadcast_to(1e-4 * jnp.eye(6), (N, 6, 6))
    z = true_poses()
    k = 10 * EVERY - 1
    z_bad = z.at[k, 1].add(2.0)
    fs0 = eskf.initial_state(TRUTH0, jnp.full(18, 1e-3))
    gate = metrics.chi2_ppf(0.999, 6.0)
    out = RUN(ADIS, inputs_with(IDEAL.gyro, IDEAL.accel, z_bad, r), fs0, gate)
    ref = RUN(ADIS, inputs_with(IDEAL.gyro, IDEAL.accel, z, r, has=HAS.at[k].set(False)), fs0,
              gate)
    assert int(out.status[k]) == eskf.GATED
    assert int(jnp.sum((out.status & eskf.GATED) > 0)) == 1
    assert not bool(out.accepted[k])
    assert int(jnp.sum(out.accepted)) == int(jnp.sum(HAS)) - 1
    # The rejected step leaves the filter as if there had been no measurement: identical.
    for a, b in zip(out.states, ref.states, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(out.covariance_diag, ref.covariance_diag)


# --------------------------------------------------------------------------- robustness


def test_nan_imu_samples_are_skipped_and_counted():
    bad = np.array([5, 6, 400, 1999])
    gyro = IDEAL.gyro.at[bad[:2], 0].set(jnp.nan).at[bad[2], 1].set(jnp.inf)
    accel = IDEAL.accel.at[bad[3], 2].set(-jnp.inf)
    r = jnp.broadcast_to(1e-4 * jnp.eye(6), (N, 6, 6))
    fs0 = eskf.initial_state(TRUTH0, jnp.full(18, 1e-3))
    out = RUN(ADIS, inputs_with(gyro, accel, true_poses(), r), fs0, OFF)
    # Skipping a sample is the same as a zero-length step on the clean data.
    ref = RUN(ADIS, inputs_with(IDEAL.gyro, IDEAL.accel, true_poses(), r, dt=DT.at[bad].set(0.0)),
              fs0, OFF)
    skipped = np.flatnonzero(np.asarray(out.status) & eskf.IMU_SKIPPED)
    np.testing.assert_array_equal(skipped, bad)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(ref.status)), bad)
    for a, b in zip(out.states, ref.states, strict=True):
        assert np.array_equal(a, b)
    assert np.all(np.isfinite(out.covariance_diag))


BASE_R = jnp.broadcast_to(1e-4 * jnp.eye(6), (N, 6, 6))
BAD_VALUES = st.sampled_from([np.nan, np.inf, -np.inf, 1e30, -1e300, 1e308, 0.0])


@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    imu_hits=st.lists(st.tuples(st.integers(0, N - 1), st.integers(0, 5), BAD_VALUES),
                      max_size=6),
    dt_hits=st.lists(st.tuples(st.integers(0, N - 1), st.sampled_from([0.0, -0.1, np.nan,
                                                                       np.inf, 1e6])),
                     max_size=4),
    z_hits=st.lists(st.tuples(st.integers(0, N - 1), st.integers(0, 5), BAD_VALUES), max_size=4),
    r_hits=st.lists(st.tuples(st.integers(0, N - 1), st.sampled_from(["neg", "nan", "zero",
                                                                      "asym", "huge"])),
                    max_size=4),
    drop=st.floats(0.0, 1.0),
)
def test_bad_inputs_never_give_nan(imu_hits, dt_hits, z_hits, r_hits, drop):
    imu_arr = np.concatenate([np.asarray(IDEAL.gyro), np.asarray(IDEAL.accel)], axis=1)
    for k, c, v in imu_hits:
        imu_arr[k, c] = v
    dt = np.asarray(DT).copy()
    for k, v in dt_hits:
        dt[k] = v
    z = np.asarray(true_poses()).copy()
    for k, c, v in z_hits:
        z[k, c] = v
    r = np.asarray(BASE_R).copy()
    mats = {"neg": -np.eye(6), "nan": np.full((6, 6), np.nan), "zero": np.zeros((6, 6)),
            "asym": np.triu(np.ones((6, 6))) * 5.0, "huge": 1e300 * np.eye(6)}
    for k, kind in r_hits:
        r[k] = mats[kind]
    has = np.asarray(HAS) & (np.random.default_rng(0).random(N) >= drop)
    fs0 = eskf.initial_state(TRUTH0, jnp.full(18, 1e-2))
    out = RUN(ADIS, inputs_with(imu_arr[:, :3], imu_arr[:, 3:], z, r, has=has, dt=dt), fs0,
              metrics.chi2_ppf(0.9999, 6.0))
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf)))
    status = np.asarray(out.status)
    for k, _, v in imu_hits:
        if not np.isfinite(v):
            assert status[k] & eskf.IMU_SKIPPED
    for k, v in dt_hits:
        if not (np.isfinite(v) and v > 0):
            assert status[k] & eskf.IMU_SKIPPED
    assert not np.any(np.asarray(out.accepted) & ~has)


# --------------------------------------------------------------------------- vmap, grad


def _mc_inputs(key, noise, sigma_p=0.02, sigma_th=0.01):
    """One Monte-Carlo run: noisy IMU, noisy AbsolutePose at 10 Hz, perturbed initial state."""
    k_imu, k_b, k_x, k_z = jax.random.split(key, 4)
    sig0 = jnp.concatenate([jnp.full(3, 0.01), jnp.full(3, 0.01), jnp.full(3, 0.005),
                            jnp.full(3, 0.02), jnp.full(3, 2e-3), jnp.zeros(3)])
    b = jax.random.normal(k_b, (6,))
    meas = imu.simulate_measurements(k_imu, KIN_N, noise, initial_accel_bias=0.02 * b[:3],
                                     initial_gyro_bias=2e-3 * b[3:])
    truth0 = TRUTH0._replace(accel_bias=0.02 * b[:3], gyro_bias=2e-3 * b[3:])
    # Estimate = truth ⊕ e with e ~ N(0, P0), so that truth ⊖ estimate has covariance P0.
    e = sig0 * jax.random.normal(k_x, (18,))
    est0 = state.boxplus(truth0, -e)._replace(accel_bias=jnp.zeros(3), gyro_bias=jnp.zeros(3))
    sig_z = jnp.concatenate([jnp.full(3, sigma_p), jnp.full(3, sigma_th)])
    nz = sig_z[None] * jax.random.normal(k_z, (N, 6))
    zq = quaternion.multiply(KIN.quaternions[1:], quaternion.exp(nz[:, 3:]))
    z = jnp.concatenate([KIN.positions[1:] + nz[:, :3], quaternion.log(zq)], axis=-1)
    r = jnp.broadcast_to(jnp.diag(sig_z**2), (N, 6, 6))
    inputs = inputs_with(meas.gyro, meas.accel, z, r)
    return inputs, eskf.initial_state(est0, sig0)


MC_INPUTS = jax.jit(jax.vmap(_mc_inputs, in_axes=(0, None)))


RUNS = 50  # Monte-Carlo runs of the consistency test; the vmap and grad tests reuse them


@functools.cache
def monte_carlo_inputs():
    """The 50 seeded runs' inputs and initial states (computed once)."""
    return MC_INPUTS(jax.random.split(jax.random.key(0), RUNS), imu.ADIS16448)


@functools.cache
def monte_carlo():
    """The 50 seeded runs' inputs, initial states and batched outputs (computed once)."""
    inputs, initial = monte_carlo_inputs()
    return inputs, initial, BATCH(ADIS, inputs, initial, OFF)


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_run_vmaps_over_runs():
    inputs, initial, batch = monte_carlo()
    single = RUN(ADIS, jax.tree_util.tree_map(lambda a: a[2], inputs),
                 jax.tree_util.tree_map(lambda a: a[2], initial), OFF)
    for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batch),
                    strict=True):
        # vmap batches the same float64 operations; reductions may reassociate: 1e-9.
        np.testing.assert_allclose(a, b[2], rtol=1e-9, atol=1e-12)
    # Runs differ (the batch is not one run repeated).
    assert float(jnp.max(jnp.abs(batch.states.position[0] - batch.states.position[1]))) > 1e-4
    cache = RUN.jitted._cache_size()
    RUN(ADIS, jax.tree_util.tree_map(lambda a: a[1], inputs),
        jax.tree_util.tree_map(lambda a: a[1], initial), metrics.chi2_ppf(0.99, 6.0))
    assert RUN.jitted._cache_size() == cache  # new values, same shapes: no recompilation


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_consistency_anees_in_band():
    runs = RUNS
    _, _, out = monte_carlo()
    err = jax.vmap(pose_errors)(out.states)
    values = metrics.nees(err, out.pose_covariance)
    assert bool(jnp.all(values.valid))
    ane = np.asarray(metrics.anees(values.values))  # (N,)
    lo, hi = (float(b) for b in metrics.chi2_band(6, runs))
    # Time-averaged ANEES over the last 9 s (after the initial transient) inside the 95 % band
    # of one epoch (a smoke test: averaging over correlated epochs narrows the true band).
    mean = float(np.mean(ane[int(RATE) :]))
    assert lo < mean < hi, (mean, lo, hi)
    # Per-epoch ANEES of a consistent filter is inside the band ~95 % of the time; epochs are
    # correlated, so allow 80 %.
    inside = np.mean((ane[int(RATE) :] > lo) & (ane[int(RATE) :] < hi))
    assert inside > 0.8, inside


@pytest.mark.slow  # ~40 s: compiles the gradient of a whole filter run (as test_tuning's)
def test_grad_matches_finite_differences():
    inputs, initial = monte_carlo_inputs()  # the gradient needs one run, not the batch
    inputs = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), inputs)
    initial = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), initial)

    def loss_of(out):
        # Trajectory loss: mean squared position and attitude error (m², rad²).
        return jnp.mean(jnp.sum(pose_errors(out.states) ** 2, axis=-1))

    grad = jax.jit(jax.grad(lambda p: loss_of(eskf.run(p, inputs, initial, model=ABS))))(ADIS)
    h = 1e-4
    for i in range(4):
        up = ADIS._replace(**{ADIS._fields[i]: ADIS[i] + h})
        down = ADIS._replace(**{ADIS._fields[i]: ADIS[i] - h})
        fd = loss_of(RUN(up, inputs, initial, OFF)) - loss_of(RUN(down, inputs, initial, OFF))
        fd = float(fd) / (2 * h)
        assert np.isfinite(float(grad[i]))
        # Central differences: truncation ~h² |f'''| / 6 and round-off ~eps |f| / h, both far
        # below 1e-4 relative for this smooth loss of log-parameters.
        np.testing.assert_allclose(float(grad[i]), fd, rtol=1e-4)


# --------------------------------------------------------------------------- measurement slots

SLOT_N = 200  # 1 s of the traj1 IMU, a Position measurement every EVERY samples
SLOT_RUN = _strong(jax.jit(lambda p, i, f, g: eskf.run(p, i, f, model=POS, gate=g)))


def _slot_inputs(entries_of_step):
    """Two-slot `make_inputs` over SLOT_N steps, Position measurements every EVERY-th step.

    `entries_of_step(k)` gives the two slots of step k, each `(z, R)` or None (empty). Every
    test uses two slots, so they all share SLOT_RUN's one compilation.
    """
    steps = [k for k in range(SLOT_N) if (k + 1) % EVERY == 0]
    entries = [entries_of_step(k) for k in steps]
    z = np.array([[np.zeros(3) if e is None else e[0] for e in row] for row in entries])
    r = np.array([[np.eye(3) if e is None else e[1] for e in row] for row in entries])
    mask = np.array([[e is not None for e in row] for row in entries])
    return eskf.make_inputs(
        T[: SLOT_N + 1], np.asarray(IDEAL.gyro[: SLOT_N + 1]),
        np.asarray(IDEAL.accel[: SLOT_N + 1]), step=np.array(steps), z=z, z_cov=r, mask=mask,
    )  # fmt: skip


def test_two_slots_with_double_noise_equal_one_slot():
    fs0 = eskf.initial_state(TRUTH0, jnp.full(18, 0.01))
    r = 1e-4 * np.eye(3)
    offset = np.array([0.003, -0.002, 0.001])  # a biased measurement moves the state visibly

    def z(k):
        return np.asarray(KIN.positions[k + 1]) + offset

    one = SLOT_RUN(ADIS, _slot_inputs(lambda k: [(z(k), r), None]), fs0, OFF)
    two_in = _slot_inputs(lambda k: [(z(k), 2 * r), (z(k), 2 * r)])
    assert two_in.z.shape == (SLOT_N, 2, 3) and two_in.has_measurement.shape == (SLOT_N, 2)
    two = SLOT_RUN(ADIS, two_in, fs0, OFF)
    assert two.nis.shape == (SLOT_N, 2) and two.innovations.shape == (SLOT_N, 2, 3)
    assert two.status.shape == (SLOT_N,)
    assert int(jnp.sum(two.accepted)) == 2 * int(jnp.sum(one.accepted)) == 2 * (SLOT_N // EVERY)
    assert not np.any(np.asarray(one.accepted[:, 1]))  # the empty slot is never used
    # Information adds (2 (2R)⁻¹ = R⁻¹), so for this linear model the two sequential updates
    # equal the single one up to the O(|δθ|²) difference of two resets and two rotation
    # injections instead of one (|δθ| ~ 1e-4 rad here, so ~1e-8 relative) and round-off.
    np.testing.assert_allclose(two.states.position, one.states.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(two.covariance_diag, one.covariance_diag, rtol=1e-6, atol=1e-15)


def test_gated_slot_does_not_affect_the_other():
    fs0 = eskf.initial_state(TRUTH0, jnp.full(18, 0.01))
    r = 1e-4 * np.eye(3)
    gate = np.asarray(metrics.chi2_ppf(0.999, 3.0))

    def good(k):
        return np.asarray(KIN.positions[k + 1]) + 0.002

    bad = _slot_inputs(lambda k: [(good(k) + np.array([1.0, 0.0, 0.0]), r), (good(k), r)])
    ref = _slot_inputs(lambda k: [None, (good(k), r)])
    out = SLOT_RUN(ADIS, bad, fs0, gate)
    expected = SLOT_RUN(ADIS, ref, fs0, gate)
    has = np.asarray(bad.has_measurement[:, 0])
    # 1 m off with σ ≤ 1.4 cm: the NIS is in the thousands, every outlier slot is gated.
    assert not np.any(np.asarray(out.accepted[:, 0]))
    assert np.all(np.asarray(out.nis[has, 0]) > gate)
    assert np.all(np.asarray(out.accepted[has, 1]))
    assert np.all((np.asarray(out.status[has]) & eskf.GATED) > 0)
    # A gated update leaves the state exactly as it was: bit-identical to an empty slot.
    for a, b in zip(out.states, expected.states, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(out.covariance_diag, expected.covariance_diag)


def test_initial_state_refuses_zero_nan_or_non_unit_quaternion():
    from msjax.errors import InputError

    sig = jnp.full(18, 1e-3)
    for q in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]):
        with pytest.raises(InputError, match="initial_state: nominal.quaternion"):
            eskf.initial_state(TRUTH0._replace(quaternion=jnp.asarray(q)), sig)
    with pytest.raises(InputError, match="nominal.position"):
        eskf.initial_state(TRUTH0._replace(position=jnp.array([0.0, np.inf, 0.0])), sig)
    with pytest.raises(InputError, match="sigmas"):
        eskf.initial_state(TRUTH0, sig.at[3].set(-1.0))


def test_initial_state_under_jit_with_constants_closed_over():
    # Concrete sigmas (or a concrete nominal state) closed over by a jitted function are
    # checked with numpy; an operation on them under jit is staged out and could not be bool'd.
    sig = np.full(18, 1e-3)
    a = jax.jit(lambda q: eskf.initial_state(TRUTH0._replace(quaternion=q), sig))(TRUTH0.quaternion)
    b = jax.jit(lambda s: eskf.initial_state(TRUTH0, s))(jnp.asarray(sig))
    np.testing.assert_array_equal(np.asarray(a.covariance), np.asarray(b.covariance))
    with pytest.raises(ValueError, match="sigmas"):  # InputError is a ValueError
        jax.jit(lambda q: eskf.initial_state(TRUTH0._replace(quaternion=q), -sig))(
            TRUTH0.quaternion
        )


def test_traced_zero_quaternion_initial_state_is_flagged_on_every_step():
    # Under jit nothing can raise: the quaternion becomes NaN and every step is skipped and
    # flagged IMU_SKIPPED, rather than the filter running from a made-up identity attitude.
    zero = TRUTH0._replace(quaternion=jnp.zeros(4))
    fs0 = jax.jit(eskf.initial_state)(zero, jnp.full(18, 1e-3))
    assert np.all(np.isnan(np.asarray(fs0.nominal.quaternion)))
    r = jnp.broadcast_to(1e-4 * jnp.eye(6), (N, 6, 6))
    out = RUN(ADIS, inputs_with(IDEAL.gyro, IDEAL.accel, true_poses(), r), fs0, OFF)
    assert np.all(np.asarray(out.status) & eskf.IMU_SKIPPED)
    assert not np.any(np.asarray(out.accepted))


def test_initial_state_bad_sigmas_shape_is_input_error(unchecked):
    from msjax.errors import InputError

    nominal = state.NominalState(jnp.zeros(3), jnp.zeros(3), jnp.array([1.0, 0, 0, 0]),
                                 jnp.zeros(3), jnp.zeros(3), jnp.array([0, 0, -9.81]))  # fmt: skip
    with unchecked(), pytest.raises(InputError, match=r"sigmas must have shape \(18,\)"):
        eskf.initial_state(nominal, jnp.ones(3))

"""Tests of msjax.filters.measurements: H by autodiff vs finite differences and analytic forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.filters import eskf, state
from msjax.filters import measurements as ms
from msjax.geometry import quaternion, so3

LEVER = jnp.array([0.3, -0.1, 0.2])
MODELS = (ms.AbsolutePose(), ms.RelativePose(), ms.Velocity(), ms.Position(lever_arm=LEVER),
          ms.ZeroVelocity())
H_STEP = 1e-6  # finite-difference step in the error coordinates


def random_filter_state(key, near_pi=False):
    """A FilterState with random pose, clone away from the pose, random velocity.

    With `near_pi` the attitude is a rotation by pi - 1e-3 about a random axis (where Log's
    sign canonicalisation and the rotation-vector format of z are least benign).
    """
    ks = jax.random.split(key, 6)
    q = quaternion.normalize(jax.random.normal(ks[0], (4,)))
    axis = jax.random.normal(ks[5], (3,))
    q_pi = quaternion.exp((jnp.pi - 1e-3) * axis / jnp.linalg.norm(axis))
    q = jnp.where(near_pi, q_pi, q)
    x = state.make_state(jax.random.normal(ks[1], (3,)), q,
                         velocity=jax.random.normal(ks[2], (3,)))
    qc = quaternion.normalize(jax.random.normal(ks[3], (4,)))
    return eskf.FilterState(x, jax.random.normal(ks[4], (3,)), qc, jnp.eye(eskf.DIM))


def measurement_near(model, fs, key):
    """z = h(x) ⊕ (random error of 0.1): rotation parts perturbed on the right."""
    pred = model.predict(fs)
    e = 0.1 * jax.random.normal(key, (model.dim,))
    if model.dim == 6:
        q = quaternion.multiply(quaternion.exp(pred[3:]), quaternion.exp(e[3:]))
        return jnp.concatenate([pred[:3] + e[:3], quaternion.log(q)]), e
    return pred + e, e


@jax.jit
def central_differences(model, fs, z):
    """-(r(+h e_j) - r(-h e_j)) / 2h for the 24 unit vectors, r(δx) = z ⊖ h(fs ⊕ δx)."""

    def r(dx):
        return model.residual(z, model.predict(eskf.inject(fs, dx)))

    basis = H_STEP * jnp.eye(eskf.DIM)
    return -(jax.vmap(r)(basis) - jax.vmap(r)(-basis)).T / (2 * H_STEP)


def jacobians(key):
    """Per model, for 2 states (one near pi): fs, z, y, H autodiff, H by central differences.

    H eagerly (compiling five models' jacobians costs more than running them once here).
    """
    out = []
    for model in MODELS:
        rows = []
        for i, near_pi in enumerate((False, True)):
            k1, k2 = jax.random.split(jax.random.fold_in(key, i))
            fs = random_filter_state(k1, near_pi)
            z, e = measurement_near(model, fs, k2)
            y, h = eskf.measurement_jacobian(model, fs, z)
            fd = np.asarray(central_differences(model, fs, z))
            rows.append((fs, z, y, h, fd, e))
        out.append(rows)
    return out


def analytic_h(model, fs: eskf.FilterState, y):
    """Closed-form H (dim, 24) of each model at fs, for innovation y (right rotation errors)."""
    x = fs.nominal
    r = np.asarray(quaternion.to_matrix(x.quaternion))
    h = np.zeros((model.dim, eskf.DIM))
    if isinstance(model, ms.AbsolutePose):
        h[0:3, 0:3] = np.eye(3)
        # Log(Exp(-δθ) Exp(y)) ≈ y - J_l(y)⁻¹ δθ.
        h[3:6, 6:9] = so3.left_jacobian_inv(y[3:])
    elif isinstance(model, ms.RelativePose):
        rc = np.asarray(quaternion.to_matrix(fs.clone_quaternion))
        t = rc.T @ np.asarray(x.position - fs.clone_position)
        jl = np.asarray(so3.left_jacobian_inv(y[3:]))
        h[0:3, 0:3] = rc.T
        h[0:3, 18:21] = -rc.T
        h[0:3, 21:24] = so3.hat(t)
        h[3:6, 6:9] = jl
        h[3:6, 21:24] = -jl @ (rc.T @ r).T
    elif isinstance(model, ms.Velocity | ms.ZeroVelocity):
        h[:, 3:6] = np.eye(3)
    elif isinstance(model, ms.Position):
        h[:, 0:3] = np.eye(3)
        h[:, 6:9] = -r @ np.asarray(so3.hat(LEVER))
    return h


@pytest.fixture(scope="module")
def results():
    return jacobians(jax.random.key(1))


@pytest.mark.parametrize("index", range(len(MODELS)), ids=[type(m).__name__ for m in MODELS])
def test_jacobian_autodiff_vs_finite_differences_and_analytic(results, index):
    model = MODELS[index]
    for fs, _, y, h, fd, e in results[index]:
        assert h.shape == (model.dim, eskf.DIM)
        # Central differences at step 1e-6: truncation ~1e-12 |h'''|, round-off ~eps / 1e-6.
        np.testing.assert_allclose(h, fd, rtol=0, atol=1e-8)
        # Closed forms vs autodiff: float64 algebra, 1e-9.
        np.testing.assert_allclose(h, analytic_h(model, fs, y), rtol=0, atol=1e-9)
        # The innovation is the error put into z (rotations on the right), float64 round-off.
        np.testing.assert_allclose(y, e, atol=1e-12)


def test_residual_is_zero_at_the_prediction_and_models_are_static(key):
    fs = random_filter_state(key)
    for model in MODELS:
        pred = model.predict(fs)
        assert pred.shape == (model.dim,)
        np.testing.assert_allclose(model.residual(pred, pred), np.zeros(model.dim), atol=1e-15)
    assert ms.AbsolutePose.dim == 6 and ms.Position().dim == 3
    # dim is static: not a pytree leaf (so it can size arrays under jit).
    assert len(jax.tree_util.tree_leaves(ms.AbsolutePose())) == 0
    assert [np.asarray(a).tolist() for a in jax.tree_util.tree_leaves(MODELS[3])] == [
        np.asarray(LEVER).tolist()
    ]


def test_relative_pose_is_the_pose_in_the_clone_frame(key):
    fs = random_filter_state(key)
    z = ms.RelativePose().predict(fs)
    rc = Rotation.from_quat(np.roll(np.asarray(fs.clone_quaternion), -1))  # scipy: [x, y, z, w]
    rb = Rotation.from_quat(np.roll(np.asarray(fs.nominal.quaternion), -1))
    t = rc.inv().apply(np.array(fs.nominal.position - fs.clone_position))
    np.testing.assert_allclose(z[:3], t, atol=1e-12)  # float64 algebra
    np.testing.assert_allclose(z[3:], (rc.inv() * rb).as_rotvec(), atol=1e-12)
    # Right after a clone the relative pose is the identity.
    np.testing.assert_allclose(ms.RelativePose().predict(eskf.clone(fs)), np.zeros(6),
                               atol=1e-15)


def test_static_initialization(rng, unchecked):
    roll, pitch = 0.3, -0.2
    r_wb = Rotation.from_euler("ZYX", [0.0, pitch, roll])
    n = 400
    bias = np.array([0.01, -0.02, 0.005])
    f = r_wb.inv().apply(np.array([0.0, 0.0, 9.81]))
    accel = f[None] + 0.02 * rng.standard_normal((n, 3))
    gyro = bias[None] + 1e-3 * rng.standard_normal((n, 3))
    accel[7] = np.nan  # a dropout is ignored
    q, b = ms.static_initialization(gyro, accel)
    est = Rotation.from_quat(np.roll(np.asarray(q), -1))
    # Noise 0.02 m/s² / sqrt(400) over 9.81 m/s²: ~1e-4 rad; allow 1e-3.
    assert (est.inv() * r_wb).magnitude() < 1e-3
    # 1e-3 rad/s / sqrt(400) = 5e-5 rad/s per axis; allow 3e-4.
    np.testing.assert_allclose(b, bias, atol=3e-4)
    # Degenerate input (no specific force): identity attitude, never NaN.
    q0, b0 = ms.static_initialization(np.zeros((5, 3)), np.zeros((5, 3)))
    np.testing.assert_array_equal(q0, [1.0, 0.0, 0.0, 0.0])
    assert np.all(np.isfinite(b0))
    with unchecked(), pytest.raises(ValueError, match="gyro and accel"):
        ms.static_initialization(np.zeros((5, 3)), np.zeros((4, 3)))


def test_update_rejects_wrong_shapes(key):
    fs = random_filter_state(key)
    with pytest.raises(ValueError, match="AbsolutePose needs z"):
        eskf.update(fs, ms.AbsolutePose(), jnp.zeros(3), jnp.eye(3))

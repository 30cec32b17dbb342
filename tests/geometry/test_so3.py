"""so3: agreement with scipy and jaxlie, round trips, Jacobians and NaN-safe gradients."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from msjax.geometry import quaternion, so3

from .rotations import random_axes, rotation_vectors

exp = jax.jit(so3.exp)
log = jax.jit(so3.log)
jaxlie_exp = jax.jit(jax.vmap(lambda w: jaxlie.SO3.exp(w).as_matrix()))


@pytest.fixture(scope="module")
def omegas():
    return rotation_vectors(np.random.default_rng(1), 1000)


def test_exp_matches_scipy_and_jaxlie(omegas):
    r = np.asarray(exp(omegas))
    # 1e-12: both sides are closed forms in float64; errors are a few ulps of O(1) entries.
    np.testing.assert_allclose(r, Rotation.from_rotvec(omegas).as_matrix(), atol=1e-12, rtol=0)
    np.testing.assert_allclose(r, np.asarray(jaxlie_exp(omegas)), atol=1e-12, rtol=0)


def test_exp_is_a_rotation(omegas):
    r = np.asarray(exp(omegas))
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-13)


def test_log_inverts_exp(omegas):
    back = np.asarray(log(exp(omegas)))
    angle = np.linalg.norm(omegas, axis=-1)
    far = angle < np.pi - 1e-3
    # Away from pi the round trip is exact to rounding of O(1) quantities.
    np.testing.assert_allclose(back[far], omegas[far], atol=1e-9, rtol=0)
    # Within 1e-3 of pi the axis is recovered from sqrt(1 - cos) terms: the issue asks 1e-6.
    np.testing.assert_allclose(back[~far], omegas[~far], atol=1e-6, rtol=0)


def test_log_matches_scipy(omegas):
    r = Rotation.from_rotvec(omegas).as_matrix()
    np.testing.assert_allclose(np.asarray(log(r)), Rotation.from_matrix(r).as_rotvec(),
                               atol=1e-6)


def test_log_returns_angle_at_most_pi(rng):
    w = random_axes(rng, 64) * np.pi  # exactly pi: either sign of the axis is correct
    back = np.asarray(log(exp(w)))
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), np.pi, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(back * w, axis=-1)), np.pi**2, atol=1e-7)


def test_hat_vee(rng):
    w, v = rng.normal(size=(2, 10, 3))
    h = np.asarray(so3.hat(w))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", h, v), np.cross(w, v), atol=1e-14)
    np.testing.assert_allclose(np.asarray(so3.vee(h)), w, atol=1e-15)


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batch_shapes(rng, shape):
    w = rng.normal(size=(*shape, 3))
    assert so3.exp(w).shape == (*shape, 3, 3)
    assert so3.log(so3.exp(w)).shape == (*shape, 3)
    for jac in (so3.right_jacobian, so3.left_jacobian, so3.right_jacobian_inv,
                so3.left_jacobian_inv):
        assert jac(w).shape == (*shape, 3, 3)


def test_bad_shape_raises(unchecked):
    with unchecked(), pytest.raises(ValueError, match="w must have shape"):
        so3.exp(jnp.zeros(4))
    with unchecked(), pytest.raises(ValueError, match="r must have shape"):
        so3.log(jnp.zeros((3, 4)))


def _jacobian_cases(rng):
    axes = random_axes(rng, 6)
    angles = np.array([0.0, 1e-7, 0.3, 1.7, np.pi - 1e-2, np.pi - 1e-5])
    return axes * angles[:, None]


def test_right_jacobian_second_order(rng):
    """`Exp(w + d) ≈ Exp(w) Exp(J_r(w) d)`: the error shrinks 100x when d shrinks 10x."""
    for w in _jacobian_cases(rng):
        d = random_axes(rng, 1)[0]
        errs = []
        for scale in (1e-3, 1e-4):
            lhs = so3.exp(w + scale * d)
            rhs = so3.exp(w) @ so3.exp(so3.right_jacobian(w) @ (scale * d))
            errs.append(float(jnp.max(jnp.abs(lhs - rhs))))
        # A first-order error would shrink only 10x; rounding floors the second at ~1e-15.
        assert errs[1] < max(errs[0] / 50.0, 1e-14), (w, errs)


def test_left_jacobian_second_order(rng):
    for w in _jacobian_cases(rng):
        d = random_axes(rng, 1)[0]
        errs = []
        for scale in (1e-3, 1e-4):
            lhs = so3.exp(w + scale * d)
            rhs = so3.exp(so3.left_jacobian(w) @ (scale * d)) @ so3.exp(w)
            errs.append(float(jnp.max(jnp.abs(lhs - rhs))))
        assert errs[1] < max(errs[0] / 50.0, 1e-14), (w, errs)


def test_jacobian_identities(omegas):
    w = omegas[np.linalg.norm(omegas, axis=-1) < np.pi - 1e-5]
    jr, jl = so3.right_jacobian(w), so3.left_jacobian(w)
    eye = np.broadcast_to(np.eye(3), jr.shape)
    # The inverses are closed forms; products with the Jacobians are I to rounding.
    np.testing.assert_allclose(np.asarray(jr @ so3.right_jacobian_inv(w)), eye, atol=1e-10)
    np.testing.assert_allclose(np.asarray(jl @ so3.left_jacobian_inv(w)), eye, atol=1e-10)
    np.testing.assert_allclose(np.asarray(jl), np.asarray(so3.right_jacobian(-w)), atol=1e-14)
    np.testing.assert_allclose(np.asarray(jl), np.asarray(jnp.swapaxes(jr, -1, -2)), atol=1e-14)
    # J_l(w) = Exp(w) J_r(w).
    np.testing.assert_allclose(np.asarray(so3.exp(w) @ jr), np.asarray(jl), atol=1e-12)


def test_exp_derivative_is_right_jacobian(rng):
    """d Exp(w) / dw_i = Exp(w) [J_r(w) e_i]x, checked by autodiff at 0, 1e-7 and near pi."""
    for w in _jacobian_cases(rng):
        w = jnp.asarray(w)
        d = jax.jacfwd(so3.exp)(w)  # (3, 3, 3): d R / d w_i in the last axis
        generators = so3.hat(so3.right_jacobian(w).T)  # [J_r e_i]x stacked over i
        expected = jnp.einsum("ab,ibc->aci", so3.exp(w), generators)
        np.testing.assert_allclose(np.asarray(d), np.asarray(expected), atol=1e-9)


def test_log_derivative_inverts_exp_derivative(rng):
    """d Log(Exp(w)) / dw = I for |w| < pi, including w = 0 and 1e-5 from pi."""
    for w in _jacobian_cases(rng):
        jac = jax.jacfwd(lambda x: so3.log(so3.exp(x)))(jnp.asarray(w))
        # Near pi, d log has terms ~ 1/(pi - |w|) multiplying O(eps) rounding: allow 1e-6.
        np.testing.assert_allclose(np.asarray(jac), np.eye(3), atol=1e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-7, np.pi - 1e-3])
def test_gradients_match_finite_differences(rng, angle):
    w = jnp.asarray(random_axes(rng, 1)[0] * angle)
    # check_grads uses central differences with eps 1e-4 in float64 and compares at ~1e-5.
    check_grads(so3.exp, (w,), order=1, modes=["fwd", "rev"])
    check_grads(so3.log, (so3.exp(w),), order=1, modes=["fwd", "rev"])
    for jac in (so3.right_jacobian, so3.right_jacobian_inv):
        check_grads(jac, (w,), order=1, modes=["fwd", "rev"])


def test_gradients_finite_at_exact_zero():
    g = jax.grad(lambda w: jnp.sum(so3.exp(w) ** 3))(jnp.zeros(3))
    h = jax.grad(lambda r: jnp.sum(so3.log(r)))(jnp.eye(3))
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(h))
    # d tr(Exp(w)) / dw = 0 at w = 0 (the trace is 1 + 2 cos|w|).
    np.testing.assert_allclose(jax.grad(lambda w: jnp.trace(so3.exp(w)))(jnp.zeros(3)), 0.0)


def test_float32(rng):
    w = rotation_vectors(rng, 200).astype(np.float32)
    r = so3.exp(w)
    assert r.dtype == jnp.float32
    ref = Rotation.from_rotvec(w.astype(np.float64)).as_matrix()
    # float32 eps is 6e-8; allow a few ulps of accumulation.
    np.testing.assert_allclose(np.asarray(r), ref, atol=2e-6)
    far = np.linalg.norm(w, axis=-1) < np.pi - 1e-2
    np.testing.assert_allclose(np.asarray(so3.log(r))[far], w[far], atol=1e-5)


def test_log_of_nonfinite_matrix_is_nan_not_zero():
    for bad in (jnp.full((3, 3), np.nan), jnp.eye(3).at[0, 1].set(np.inf)):
        assert np.all(np.isnan(np.asarray(so3.log(bad))))


def test_is_rotation_detects_non_rotations(rng):
    good = so3.exp(jnp.asarray(rng.normal(size=(4, 3))))
    np.testing.assert_array_equal(np.asarray(so3.is_rotation(good)), [True] * 4)
    bad = jnp.stack([
        jnp.diag(jnp.array([2.0, 1.0, 1.0])),  # not orthogonal
        2.0 * jnp.eye(3),
        -jnp.eye(3),  # orthogonal, det -1: a reflection
        jnp.zeros((3, 3)),
        jnp.full((3, 3), np.nan),
        jnp.eye(3) + 1e-4,  # drift beyond the default 1e-6
    ])
    np.testing.assert_array_equal(np.asarray(so3.is_rotation(bad)), [False] * 6)
    assert bool(so3.is_rotation(jnp.eye(3) + 1e-4, 1e-3))  # a looser, stated tolerance
    # log (through quaternion.from_matrix) refuses the same matrices as NaN, except the drift
    # inside FROM_MATRIX_TOL (1e-3), which it takes as the rotation it nearly is.
    logs = np.asarray(so3.log(bad))
    assert np.isnan(logs[:5]).all()
    np.testing.assert_allclose(logs[5], 0.0, atol=1e-9)
    assert np.isnan(np.asarray(quaternion.from_matrix(bad[:5]))).all()
    # and a rotation's own float32 rounding is no reason to refuse it.
    assert np.isfinite(np.asarray(so3.log(good.astype(jnp.float32)))).all()

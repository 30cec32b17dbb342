"""quaternion: agreement with scipy and jaxlie, algebra, Shepperd robustness, NaN-safe gradients."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from msjax.geometry import quaternion as quat
from msjax.geometry import so3

from .rotations import random_axes, rotation_vectors

to_matrix = jax.jit(quat.to_matrix)
from_matrix = jax.jit(quat.from_matrix)
qexp = jax.jit(quat.exp)
qlog = jax.jit(quat.log)


def _same_up_to_sign(a, b, atol):
    a, b = np.asarray(a), np.asarray(b)
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(a * sign, b, atol=atol, rtol=0)


@pytest.fixture(scope="module")
def omegas():
    return rotation_vectors(np.random.default_rng(2), 1000)


def test_exp_matches_scipy_and_jaxlie(omegas):
    q = qexp(omegas)
    # Closed forms in float64 on both sides: a few ulps.
    _same_up_to_sign(q, Rotation.from_rotvec(omegas).as_quat(scalar_first=True), 1e-12)
    ref = jax.vmap(lambda w: jaxlie.SO3.exp(w).wxyz)(omegas)
    _same_up_to_sign(q, ref, 1e-12)


def test_to_matrix_matches_scipy_and_so3(omegas):
    q = qexp(omegas)
    r = np.asarray(to_matrix(q))
    np.testing.assert_allclose(r, Rotation.from_rotvec(omegas).as_matrix(), atol=1e-12, rtol=0)
    np.testing.assert_allclose(r, np.asarray(so3.exp(omegas)), atol=1e-12, rtol=0)


def test_from_matrix_round_trip(omegas):
    q = qexp(omegas)
    back = from_matrix(to_matrix(q))
    assert np.all(np.asarray(back)[:, 0] >= 0.0)
    # Shepperd's branch choice keeps every component accurate, including at pi.
    _same_up_to_sign(back, q, 1e-12)
    _same_up_to_sign(back, Rotation.from_rotvec(omegas).as_quat(scalar_first=True), 1e-12)


def test_log_inverts_exp(omegas):
    back = np.asarray(qlog(qexp(omegas)))
    angle = np.linalg.norm(omegas, axis=-1)
    far = angle < np.pi - 1e-3
    np.testing.assert_allclose(back[far], omegas[far], atol=1e-9, rtol=0)
    np.testing.assert_allclose(back[~far], omegas[~far], atol=1e-6, rtol=0)
    # -q is the same rotation.
    np.testing.assert_allclose(np.asarray(qlog(-qexp(omegas)))[far], omegas[far], atol=1e-9)


def test_multiply_is_composition(rng):
    p, q = (qexp(rotation_vectors(rng, 100)) for _ in range(2))
    np.testing.assert_allclose(
        np.asarray(to_matrix(quat.multiply(p, q))),
        np.asarray(to_matrix(p) @ to_matrix(q)),
        atol=1e-13,
    )
    ref = (Rotation.from_quat(p, scalar_first=True) * Rotation.from_quat(q, scalar_first=True))
    _same_up_to_sign(quat.multiply(p, q), ref.as_quat(scalar_first=True), 1e-13)
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(quat.multiply(p, quat.conjugate(p))),
                               np.broadcast_to(identity, p.shape), atol=1e-14)


def test_rotate(rng):
    q = qexp(rotation_vectors(rng, 100))
    v = rng.normal(size=(100, 3))
    np.testing.assert_allclose(np.asarray(quat.rotate(q, v)),
                               np.einsum("nij,nj->ni", np.asarray(to_matrix(q)), v), atol=1e-13)


def test_integrate_constant_rate(rng):
    q0 = qexp(rng.normal(size=3))
    omega = jnp.asarray(rng.normal(size=3))
    q = q0
    for _ in range(10):
        q = quat.integrate(q, omega, jnp.asarray(0.01))
    # Ten steps of a constant body rate compose exactly: q0 ⊗ Exp(omega * 0.1).
    _same_up_to_sign(q, quat.multiply(q0, quat.exp(omega * 0.1)), 1e-14)


def test_slerp(rng):
    q0, q1 = qexp(rng.normal(size=3)), qexp(rng.normal(size=3))
    _same_up_to_sign(quat.slerp(q0, q1, 0.0), q0, 1e-14)
    _same_up_to_sign(quat.slerp(q0, q1, 1.0), q1, 1e-13)
    mid = quat.slerp(q0, q1, 0.5)
    # The midpoint is equidistant from both ends (geodesic angle).
    d0 = np.linalg.norm(quat.log(quat.multiply(quat.conjugate(q0), mid)))
    d1 = np.linalg.norm(quat.log(quat.multiply(quat.conjugate(mid), q1)))
    np.testing.assert_allclose(d0, d1, atol=1e-13)
    ts = np.linspace(0, 1, 5)
    ref = jax.vmap(lambda t: quat.slerp(q0, q1, t))(ts)
    from scipy.spatial.transform import Slerp

    rots = Rotation.from_quat(np.stack([q0, q1]), scalar_first=True)
    _same_up_to_sign(ref, Slerp([0, 1], rots)(ts).as_quat(scalar_first=True), 1e-12)


def test_normalize_zero_or_nonfinite_is_nan_not_identity():
    # A zero or NaN quaternion is no rotation: it must show, not become the identity.
    bad = jnp.array([[0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0], [np.inf, 0.0, 0.0, 0.0]])
    assert np.all(np.isnan(np.asarray(quat.normalize(bad))))
    q, ok = quat.normalize_checked(jnp.concatenate([bad, jnp.array([[0.0, 0.0, 0.0, 2.0]])]))
    np.testing.assert_array_equal(np.asarray(ok), [False, False, False, True])
    np.testing.assert_array_equal(np.asarray(q[3]), [0, 0, 0, 1])
    # The gradient is zero (not NaN) at an invalid input, finite and exact at valid ones.
    g0 = jax.grad(lambda x: jnp.sum(quat.normalize(x)))(jnp.zeros(4))
    np.testing.assert_array_equal(np.asarray(g0), np.zeros(4))
    x = jnp.array([1.0, 2.0, 3.0, 4.0])
    g = jax.jacfwd(quat.normalize)(x)
    n = np.linalg.norm(x)
    ref = (np.eye(4) - np.outer(x, x) / n**2) / n  # d(q/|q|)/dq
    np.testing.assert_allclose(np.asarray(g), ref, atol=1e-14)


def test_normalize_extreme_magnitudes():
    # Scaling by the largest component first: no overflow at 1e300, no underflow at 1e-150.
    for s in (1e300, 1e-150):
        q = quat.normalize(jnp.array([s, s, 0.0, 0.0]))
        np.testing.assert_allclose(np.asarray(q), [2**-0.5, 2**-0.5, 0, 0], atol=1e-15)


def test_log_of_zero_quaternion_is_nan():
    assert np.all(np.isnan(np.asarray(quat.log(jnp.zeros(4)))))
    assert np.all(np.isnan(np.asarray(quat.log(jnp.full(4, np.nan)))))
    np.testing.assert_array_equal(np.asarray(quat.log(jnp.array([1.0, 0, 0, 0]))), np.zeros(3))


def test_is_unit_tolerates_drift_only():
    q = jnp.array([[1.0, 0, 0, 0], [1.0 + 1e-7, 0, 0, 0], [1.1, 0, 0, 0], [0.0, 0, 0, 0],
                   [np.nan, 0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(quat.is_unit(q, 1e-6)),
                                  [True, True, False, False, False])


@pytest.mark.parametrize("angle", [0.0, 1e-7, np.pi - 1e-3])
def test_gradients_match_finite_differences(rng, angle):
    w = random_axes(rng, 1)[0] * angle
    q = quat.exp(w)
    check_grads(quat.exp, (jnp.asarray(w),), order=1, modes=["fwd", "rev"])
    check_grads(quat.log, (q,), order=1, modes=["fwd", "rev"])
    check_grads(quat.to_matrix, (q,), order=1, modes=["fwd", "rev"])
    check_grads(quat.from_matrix, (quat.to_matrix(q),), order=1, modes=["fwd", "rev"])


def test_from_matrix_gradient_at_pi_is_finite(rng):
    """At exactly pi `w = 0` and an off-diagonal branch is used; no NaN from the others."""
    r = so3.exp(jnp.asarray(random_axes(rng, 1)[0] * np.pi))
    jac = jax.jacrev(quat.from_matrix)(r)
    assert np.all(np.isfinite(jac))
    jac = jax.jacrev(quat.from_matrix)(jnp.eye(3))
    assert np.all(np.isfinite(jac))


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batch_shapes(rng, shape):
    q = quat.exp(rng.normal(size=(*shape, 3)))
    assert q.shape == (*shape, 4)
    assert quat.to_matrix(q).shape == (*shape, 3, 3)
    assert quat.from_matrix(quat.to_matrix(q)).shape == (*shape, 4)
    assert quat.log(q).shape == (*shape, 3)
    assert quat.multiply(q, q).shape == (*shape, 4)


def test_bad_shape_raises(unchecked):
    with unchecked(), pytest.raises(ValueError, match="q must have shape"):
        quat.to_matrix(jnp.zeros(3))
    with unchecked(), pytest.raises(ValueError, match="rotvec must have shape"):
        quat.exp(jnp.zeros((2, 4)))


def test_float32(rng):
    w = rotation_vectors(rng, 200).astype(np.float32)
    q = quat.exp(w)
    assert q.dtype == jnp.float32
    far = np.linalg.norm(w, axis=-1) < np.pi - 1e-2
    np.testing.assert_allclose(np.asarray(quat.log(q))[far], w[far], atol=1e-5)
    _same_up_to_sign(quat.from_matrix(quat.to_matrix(q)), q, 1e-6)


def test_wrong_shape_raises_input_error(unchecked):
    # The library's boundary error (msjax.errors.InputError, a ValueError), naming the argument.
    from msjax.errors import InputError

    with unchecked(), pytest.raises(
        InputError, match=r"q must have shape \(\.\.\., 4\), got \(3,\)"
    ):
        quat.normalize(jnp.zeros(3))

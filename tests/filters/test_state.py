"""Tests of msjax.filters.state: the nominal state and its retraction ⊕ / ⊖."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from msjax.filters import state
from msjax.geometry import quaternion, se3, so3


def random_state(rng: np.random.Generator, batch: tuple[int, ...]) -> state.NominalState:
    """A random nominal state with a uniformly random attitude."""
    q = rng.normal(size=(*batch, 4))
    return state.NominalState(
        position=rng.normal(size=(*batch, 3)),
        velocity=rng.normal(size=(*batch, 3)),
        quaternion=q / np.linalg.norm(q, axis=-1, keepdims=True),
        accel_bias=0.1 * rng.normal(size=(*batch, 3)),
        gyro_bias=0.01 * rng.normal(size=(*batch, 3)),
        gravity=rng.normal(size=(*batch, 3)) + np.array([0.0, 0.0, -9.81]),
    )


@jax.jit
def round_trips(x, d, z):
    """(x ⊕ d) ⊖ x, x ⊕ (z ⊖ x), and R(x ⊕ d) with R(x) Exp(δθ) from so3 (one compile each)."""
    y = state.boxplus(x, d)
    expected = quaternion.to_matrix(x.quaternion) @ so3.exp(d[..., 6:9])
    return state.boxminus(y, x), state.boxplus(x, state.boxminus(z, x)), y, expected


@jax.jit
def round_trip_jacobians(x):
    """Forward and reverse Jacobians of δ -> (x ⊕ δ) ⊖ x at δ = 0."""

    def f(d):
        return state.boxminus(state.boxplus(x, d), x)

    zero = jnp.zeros(18, x.position.dtype)
    return jax.jacfwd(f)(zero), jax.jacrev(f)(zero)


def random_delta(rng: np.random.Generator, batch: tuple[int, ...]) -> np.ndarray:
    """Random error vectors; the rotation parts mix ordinary, 1e-7 and near-pi angles."""
    d = rng.normal(size=(*batch, 18))
    axes = rng.normal(size=(*batch, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    choices = np.array([0.7, 1e-7, np.pi - 1e-4, 0.0])
    angles = choices[rng.integers(0, 4, size=batch)]
    d[..., 6:9] = axes * np.asarray(angles)[..., None]
    return d


def same_rotation(q1, q2):
    """|<q1, q2>| = 1 exactly when q1 and q2 are the same rotation (q ~ -q)."""
    return np.abs(np.sum(np.asarray(q1) * np.asarray(q2), axis=-1))


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_round_trips(rng, batch):
    x = random_state(rng, batch)
    d = random_delta(rng, batch)
    z = random_state(rng, batch)
    minus, back, y, expected = round_trips(x, d, z)
    assert y.quaternion.shape == (*batch, 4)
    # (x ⊕ d) ⊖ x = d: float64 algebra, but Log near pi loses ~sqrt(eps)/|pi - θ| relative to
    # the 1e-16 level; 1e-9 leaves room for that at pi - 1e-4 and still catches a wrong sign.
    np.testing.assert_allclose(minus, d, atol=1e-9)
    # The rotation is the local perturbation R(q) Exp(δθ), checked with so3's independent
    # Rodrigues formula (float64 products of unit quantities: 1e-12).
    np.testing.assert_allclose(quaternion.to_matrix(y.quaternion), expected, atol=1e-12)
    # x ⊕ (z ⊖ x) = z for two unrelated states (rotation up to the sign of q).
    for name in ("position", "velocity", "accel_bias", "gyro_bias", "gravity"):
        np.testing.assert_allclose(getattr(back, name), getattr(z, name), atol=1e-12)
    np.testing.assert_allclose(same_rotation(back.quaternion, z.quaternion), 1.0, atol=1e-12)


def test_broadcasting_state_against_batch_of_deltas(rng):
    x = random_state(rng, ())
    d = random_delta(rng, (4,))
    minus, _, y, _ = round_trips(x, d, x)
    assert y.position.shape == (4, 3) and y.gravity.shape == (4, 3)
    np.testing.assert_allclose(minus, d, atol=1e-9)  # as in test_round_trips


def test_jacobian_of_round_trip_at_zero_is_identity(rng):
    # The ESKF's F_x = ∂[f(x ⊕ δ) ⊖ f(x)]/∂δ relies on ∂[(x ⊕ δ) ⊖ x]/∂δ = I at δ = 0, which
    # goes through Exp and Log at exactly zero (their Taylor branches).
    jac, jac_rev = round_trip_jacobians(random_state(rng, ()))
    np.testing.assert_allclose(jac, np.eye(18), atol=1e-12)  # exact up to rounding
    np.testing.assert_allclose(jac_rev, np.eye(18), atol=1e-12)


def test_gradients_against_finite_differences(rng):
    x = state.NominalState(*(jnp.asarray(f) for f in random_state(rng, ())))
    # check_grads compares autodiff with central differences (eps 1e-6, tolerance 1e-5 in
    # float64, its defaults for order 1), at δ = 0 exactly (Exp's Taylor branch in ⊕) through
    # x ⊖ (x ⊕ δ) (Log at identity in ⊖). Jitted so the many evaluations share one compile.
    check_grads(
        jax.jit(lambda d: state.boxminus(x, state.boxplus(x, d))), (jnp.zeros(18),), order=1
    )


@jax.jit
def constructors(pose, velocity):
    x = state.from_pose(pose, velocity=velocity)
    return x, state.from_vector(state.to_vector(x)), quaternion.to_matrix(x.quaternion)


@jax.jit
def float32_states(p, q, d):
    x = state.make_state(p, q)
    return x, state.boxplus(x, d)


def test_constructors_and_vector():
    pose = se3.Pose(np.asarray(so3.exp(jnp.array([0.1, -0.2, 0.3]))), np.array([1.0, 2.0, 3.0]))
    x, back, r = constructors(pose, np.array([0.5, 0.0, 0.0]))
    np.testing.assert_allclose(r, pose.rotation, atol=1e-12)  # float64 round trip via Shepperd
    np.testing.assert_array_equal(x.position, pose.translation)
    np.testing.assert_array_equal(x.velocity, [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(x.accel_bias, np.zeros(3))
    np.testing.assert_array_equal(x.gyro_bias, np.zeros(3))
    np.testing.assert_array_equal(x.gravity, np.array(state.GRAVITY))
    for a, b in zip(back, x, strict=True):
        np.testing.assert_array_equal(a, b)
    assert state.to_vector(x).shape == (state.STATE_DIM,)
    # float32 in, float32 out (the default gravity must not promote to float64).
    q = np.array([[1.0, 0, 0, 0]] * 2, np.float32)
    x32, y32 = float32_states(np.zeros((2, 3), np.float32), q, np.ones(18, np.float32))
    assert all(f.dtype == jnp.float32 and f.shape[0] == 2 for f in (*x32, *y32))


def test_bad_shapes_raise(unchecked):
    x = state.make_state(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]))
    with unchecked(), pytest.raises(ValueError, match="dx"):
        state.boxplus(x, jnp.zeros(17))
    with unchecked(), pytest.raises(ValueError, match="x.quaternion"):
        state.boxminus(x._replace(quaternion=jnp.zeros(3)), x)
    with unchecked(), pytest.raises(ValueError, match="vector"):
        state.from_vector(jnp.zeros(18))


def test_make_state_refuses_zero_or_nonfinite_quaternion():
    from msjax.errors import InputError

    for q in ([0.0, 0.0, 0.0, 0.0], [1.0, np.nan, 0.0, 0.0]):
        with pytest.raises(InputError, match="quaternion_wb"):
            state.make_state(np.zeros(3), np.array(q))
    with pytest.raises(InputError, match=r"row 1"):
        state.make_state(np.zeros((2, 3)), np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0]]))
    # Any other nonzero quaternion is a rotation and is renormalised.
    x = state.make_state(np.zeros(3), np.array([2.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(x.quaternion), [1, 0, 0, 0])
    # Traced: no exception, the NaN shows (never the identity).
    traced = jax.jit(lambda q: state.make_state(jnp.zeros(3), q).quaternion)(jnp.zeros(4))
    assert np.all(np.isnan(np.asarray(traced)))


def test_check_nominal():
    from msjax.errors import InputError

    x = state.make_state(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    assert state.check_nominal(x) is x
    for bad in ([0.0, 0.0, 0.0, 0.0], [1.001, 0.0, 0.0, 0.0], [np.inf, 0.0, 0.0, 0.0]):
        with pytest.raises(InputError, match="nominal.quaternion"):
            state.check_nominal(x._replace(quaternion=jnp.asarray(bad)))
    with pytest.raises(InputError, match="nominal.velocity"):
        state.check_nominal(x._replace(velocity=jnp.array([np.nan, 0.0, 0.0])))

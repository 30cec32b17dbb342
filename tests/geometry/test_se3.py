"""se3: group axioms, exp/log against jaxlie, point transforms against 4x4 matrices."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
import scipy.linalg
from jax.test_util import check_grads

from msjax.geometry import se3, so3

from .rotations import rotation_vectors


def _random_poses(rng, n):
    w = rotation_vectors(rng, n)
    return se3.Pose(so3.exp(w), jnp.asarray(rng.normal(size=(n, 3))))


def _assert_pose_close(a, b, atol):
    np.testing.assert_allclose(np.asarray(a.rotation), np.asarray(b.rotation), atol=atol)
    np.testing.assert_allclose(np.asarray(a.translation), np.asarray(b.translation), atol=atol)


def test_compose_inverse_identity(rng):
    t = _random_poses(rng, 100)
    ident = se3.identity((100,))
    # Products of O(1) orthonormal matrices: rounding only.
    _assert_pose_close(se3.compose(t, se3.inverse(t)), ident, 1e-12)
    _assert_pose_close(se3.compose(se3.inverse(t), t), ident, 1e-12)
    _assert_pose_close(se3.compose(t, ident), t, 1e-15)


def test_compose_matches_matrices(rng):
    a, b = _random_poses(rng, 50), _random_poses(rng, 50)
    np.testing.assert_allclose(
        np.asarray(se3.as_matrix(se3.compose(a, b))),
        np.asarray(se3.as_matrix(a) @ se3.as_matrix(b)),
        atol=1e-13,
    )
    _assert_pose_close(se3.from_matrix(se3.as_matrix(a)), a, 0.0)


def test_relative(rng):
    a, b = _random_poses(rng, 20), _random_poses(rng, 20)
    _assert_pose_close(se3.compose(a, se3.relative(a, b)), b, 1e-12)


def test_transform_points(rng):
    t = _random_poses(rng, 7)
    pts = rng.normal(size=(7, 5, 3))
    m = np.asarray(se3.as_matrix(t))
    ref = np.einsum("bij,bnj->bni", m[:, :3, :3], pts) + m[:, None, :3, 3]
    np.testing.assert_allclose(np.asarray(se3.transform_points(t, pts)), ref, atol=1e-13)
    # One point per pose.
    np.testing.assert_allclose(np.asarray(se3.transform_points(t, pts[:, 0])), ref[:, 0],
                               atol=1e-13)
    # One pose, many points.
    single = se3.Pose(t.rotation[0], t.translation[0])
    np.testing.assert_allclose(np.asarray(se3.transform_points(single, pts[0])), ref[0],
                               atol=1e-13)
    with pytest.raises(ValueError, match="points must have shape"):
        se3.transform_points(t, pts[:3])


def test_exp_matches_matrix_exponential_and_jaxlie(rng):
    w = rotation_vectors(rng, 200)
    xi = np.concatenate([rng.normal(size=(200, 3)), w], axis=-1)
    ours = np.asarray(se3.as_matrix(se3.exp(xi)))
    twist = np.zeros((200, 4, 4))
    twist[:, :3, :3] = np.asarray(so3.hat(w))
    twist[:, :3, 3] = xi[:, :3]
    ref = np.stack([scipy.linalg.expm(m) for m in twist])
    # expm of the 4x4 twist is the exact definition; the closed form agrees to rounding.
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    # jaxlie's SE3 tangent is [v, omega] too. Its V matrix loses digits for angles below
    # ~1e-3 (closed form under cancellation), so compare only above that.
    big = np.linalg.norm(w, axis=-1) > 1e-3
    theirs = jax.vmap(lambda x: jaxlie.SE3.exp(x).as_matrix())(xi[big])
    np.testing.assert_allclose(ours[big], np.asarray(theirs), atol=1e-11)


def test_log_inverts_exp(rng):
    w = rotation_vectors(rng, 200)
    xi = np.concatenate([rng.normal(size=(200, 3)), w], axis=-1)
    back = np.asarray(se3.log(se3.exp(xi)))
    far = np.linalg.norm(w, axis=-1) < np.pi - 1e-3
    # J_l⁻¹ has a cot(theta/2) term: near pi translation error grows like eps / (pi - theta).
    np.testing.assert_allclose(back[far], xi[far], atol=1e-9)
    np.testing.assert_allclose(back[~far], xi[~far], atol=1e-5)


def test_gradients_at_identity():
    check_grads(lambda x: se3.as_matrix(se3.exp(x)), (jnp.zeros(6),), order=1,
                modes=["fwd", "rev"])
    check_grads(se3.log, (se3.identity(),), order=1, modes=["fwd", "rev"])


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batch_shapes(rng, shape):
    t = se3.exp(rng.normal(size=(*shape, 6)))
    assert t.rotation.shape == (*shape, 3, 3) and t.translation.shape == (*shape, 3)
    assert se3.log(se3.compose(t, se3.inverse(t))).shape == (*shape, 6)


def test_mismatched_batch_raises():
    bad = se3.Pose(jnp.zeros((2, 3, 3)), jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="batch shape"):
        se3.inverse(bad)


def test_bad_pose_shapes_raise_input_error():
    from msjax.errors import InputError

    with pytest.raises(InputError, match="batch shape"):
        se3.compose(se3.Pose(jnp.zeros((2, 3, 3)), jnp.zeros((3, 3))), se3.identity())


def _error(pose, ref):
    # The ESKF's pose error: [p - p̂ (world), Log(R̂ᵀ R) (right)].
    return jnp.concatenate([pose.translation - ref.translation,
                            so3.log(ref.rotation.T @ pose.rotation)])  # fmt: skip


def _random_cov(rng, scale):
    a = rng.normal(size=(6, 6)) * scale
    return a @ a.T + 1e-6 * np.eye(6)


def _via_pose(d, r_a, p_a, t, dr):
    ref = se3.Pose(r_a @ dr, p_a + r_a @ t)
    r = r_a @ so3.exp(d[3:])
    return _error(se3.Pose(r @ dr, p_a + d[:3] + r @ t), ref)


def _via_motion(d, r_a, p_a, t, dr):
    ref = se3.Pose(r_a @ dr, p_a + r_a @ t)
    m = dr @ so3.exp(d[3:])
    return _error(se3.Pose(r_a @ m, p_a + r_a @ (t + d[:3])), ref)


@jax.jit
def _jacobians(r_a, p_a, t, dr):
    zero = jnp.zeros(6, p_a.dtype)
    return (jax.jacfwd(_via_pose)(zero, r_a, p_a, t, dr),
            jax.jacfwd(_via_motion)(zero, r_a, p_a, t, dr))  # fmt: skip


def test_compose_covariance_matches_the_jacobians_by_jacfwd(rng):
    # Closed form against automatic differentiation of the composition itself: the pose
    # perturbed as (p + δp, R Exp(δθ)), the motion as (t + δt, ΔR Exp(δφ)). Batched over 4
    # random cases, which also checks the batch axes.
    n = 4
    r_a = so3.exp(jnp.asarray(rng.normal(size=(n, 3))))
    p_a, t = jnp.asarray(rng.normal(size=(n, 3))), jnp.asarray(rng.normal(size=(n, 3)))
    dr = so3.exp(jnp.asarray(rng.normal(size=(n, 3))))
    ca = jnp.asarray(np.stack([_random_cov(rng, 0.1) for _ in range(n)]))
    cm = jnp.asarray(np.stack([_random_cov(rng, 0.05) for _ in range(n)]))
    ja, jm = jax.vmap(_jacobians)(r_a, p_a, t, dr)
    tr = lambda m: jnp.swapaxes(m, -1, -2)  # noqa: E731
    want = ja @ ca @ tr(ja) + jm @ cm @ tr(jm)
    got = se3.compose_covariance(ca, r_a, t, dr, cm)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-13)
    np.testing.assert_array_equal(got, tr(got))


def test_boxminus_inverts_the_right_perturbation(rng, unchecked):
    """`(b ⊕ δ) ⊖ b = δ` for poses, and the pose-vector pair agrees with the Pose form."""
    n = 5
    rot = so3.exp(jnp.asarray(rng.normal(size=(n, 3))))
    b = se3.Pose(rot, jnp.asarray(rng.normal(size=(n, 3))))
    delta = jnp.asarray(0.4 * rng.normal(size=(n, 6)))
    a = se3.Pose(b.rotation @ so3.exp(delta[:, 3:]), b.translation + delta[:, :3])
    np.testing.assert_allclose(se3.boxminus(a, b), delta, rtol=0, atol=1e-12)
    # Pose vectors [t, Log R]: ⊕ then ⊖ round-trips, and ⊖ equals the Pose form.
    zb = jnp.concatenate([b.translation, so3.log(b.rotation)], axis=-1)
    za = se3.vector_boxplus(zb, delta)
    np.testing.assert_allclose(se3.vector_boxminus(za, zb), delta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(za[:, 3:], so3.log(a.rotation), rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3.vector_boxminus(za, zb), se3.boxminus(a, b), atol=1e-12)
    with unchecked(), pytest.raises(ValueError, match="z"):
        se3.vector_boxplus(jnp.zeros(5), jnp.zeros(6))

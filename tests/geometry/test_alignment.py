"""Tests for msjax.geometry.alignment (Umeyama / Kabsch)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from evo.core.geometry import umeyama_alignment
from scipy.spatial.transform import Rotation

from msjax.geometry import so3
from msjax.geometry.alignment import umeyama, yaw_alignment

sim = jax.jit(lambda s, d, m: umeyama(s, d, with_scale=True, mask=m))
rigid = jax.jit(lambda s, d, m: umeyama(s, d, with_scale=False, mask=m))


def _rotvecs(rng, b):
    """Random rotation vectors, including near-identity (1e-7) and near-pi angles."""
    w = rng.normal(size=(b, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    angle = rng.uniform(0, np.pi, b)
    angle[:2] = [1e-7, np.pi - 1e-7]
    return w * angle[:, None]


def test_recovers_random_similarities_exactly(rng):
    b, n = 8, 7
    rot = np.asarray(so3.exp(jnp.asarray(_rotvecs(rng, b))))
    t = rng.normal(0, 5, (b, 3))
    s = rng.uniform(0.2, 5.0, b)
    src = rng.normal(size=(b, n, 3))
    dst = s[:, None, None] * np.einsum("bij,bnj->bni", rot, src) + t[:, None]
    ones = np.ones((b, n), bool)
    out = sim(src, dst, ones)
    assert out.rotation.shape == (b, 3, 3) and out.scale.shape == (b,) and np.all(out.valid)
    # Noiseless float64: the eigen-solve is exact to ~1e-15; 1e-9 leaves margin.
    np.testing.assert_allclose(out.rotation, rot, atol=1e-9)
    np.testing.assert_allclose(out.scale, s, rtol=1e-9)
    np.testing.assert_allclose(out.translation, t, atol=1e-9)

    rig = rigid(src, np.einsum("bij,bnj->bni", rot, src) + t[:, None], ones)
    np.testing.assert_allclose(rig.rotation, rot, atol=1e-9)
    np.testing.assert_allclose(rig.translation, t, atol=1e-9)
    # Rigid on scaled data: scale is exactly 1, the rotation still exact.
    rig_scaled = rigid(src, dst, ones)
    np.testing.assert_array_equal(rig_scaled.scale, 1.0)
    np.testing.assert_allclose(rig_scaled.rotation, rot, atol=1e-9)


def test_agrees_with_evo_and_scipy_on_noisy_data(rng):
    b, n = 4, 12
    rot = np.asarray(so3.exp(jnp.asarray(_rotvecs(rng, b))))
    src = rng.normal(size=(b, n, 3))
    dst = 1.7 * np.einsum("bij,bnj->bni", rot, src) + 0.3 + rng.normal(0, 0.2, (b, n, 3))
    dst[-1] = src[-1] * np.array([1.0, 1.0, -1.0])  # a reflection: the fix must keep det +1
    ones = np.ones((b, n), bool)
    out_s, out_r = sim(src, dst, ones), rigid(src, dst, ones)
    np.testing.assert_allclose(np.linalg.det(out_s.rotation), 1.0, atol=1e-12)
    for i in range(b):
        r, t, c = umeyama_alignment(src[i].T, dst[i].T, True)
        # Same estimator by SVD (evo) and by Horn's eigenvector (ours): float64 rounding.
        np.testing.assert_allclose(out_s.rotation[i], r, atol=1e-9)
        np.testing.assert_allclose(out_s.translation[i], t, atol=1e-9)
        np.testing.assert_allclose(out_s.scale[i], c, rtol=1e-9)
        r, t, _ = umeyama_alignment(src[i].T, dst[i].T, False)
        np.testing.assert_allclose(out_r.rotation[i], r, atol=1e-9)
        np.testing.assert_allclose(out_r.translation[i], t, atol=1e-9)
        a = dst[i] - dst[i].mean(0)
        c_src = src[i] - src[i].mean(0)
        ref, _ = Rotation.align_vectors(a, c_src)  # a ≈ R c_src
        np.testing.assert_allclose(out_r.rotation[i], ref.as_matrix(), atol=1e-9)


def test_masked_points_are_ignored(rng):
    n = 10
    rot = np.asarray(so3.exp(jnp.array([0.3, -1.0, 2.0])))
    src = rng.normal(size=(n, 3))
    dst = 0.5 * src @ rot.T + 1.0 + rng.normal(0, 0.05, (n, 3))
    mask = np.arange(n) % 4 != 1
    garbage = dst.copy()
    garbage[~mask] = 1e3
    garbage[1, 0] = np.nan
    out = sim(src, garbage, mask)
    ref = sim(src[mask], dst[mask], np.ones(mask.sum(), bool))
    assert out.valid and ref.valid
    for a, b in zip(out[:3], ref[:3], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)  # same sums, different order of terms


def test_degenerate_inputs_are_invalid_and_finite(rng):
    n = 6
    src = np.broadcast_to(rng.normal(size=(n, 3)), (5, n, 3)).copy()
    dst = src + 1.0
    mask = np.ones((5, n), bool)
    src[0] = 2.0  # all source points equal
    mask[1, 2:] = False  # two points
    src[2] = np.linspace(0, 1, n)[:, None] * np.array([1.0, 2.0, 3.0])  # collinear
    dst[2] = src[2] + 1.0
    dst[3] = 4.0  # all destination points equal: no rotation information
    out = sim(src, dst, mask)
    np.testing.assert_array_equal(out.valid, [False, False, False, False, True])
    np.testing.assert_allclose(out.rotation[4], np.eye(3), atol=1e-9)
    for field in out[:3]:
        assert np.all(np.isfinite(field))
    np.testing.assert_array_equal(out.rotation[:4], np.broadcast_to(np.eye(3), (4, 3, 3)))
    np.testing.assert_array_equal(out.translation[:4], 0.0)
    np.testing.assert_array_equal(out.scale[:4], 1.0)
    g = jax.grad(lambda s: jnp.sum(sim(s, dst, mask).translation))(jnp.asarray(src))
    assert np.all(np.isfinite(g))


@jax.jit
def _ate_like_loss(src, dst):
    out = sim(src, dst, np.ones(src.shape[0], bool))
    aligned = out.scale * src @ out.rotation.T + out.translation[None]
    return jnp.sum((aligned - dst) ** 2) + jnp.sum(jnp.arange(9.0).reshape(3, 3) * out.rotation)


_ate_grad = jax.jit(jax.grad(_ate_like_loss, argnums=(0, 1)))


@pytest.mark.parametrize("symmetric", [False, True])
def test_gradients_match_finite_differences(rng, symmetric):
    if symmetric:
        # A cube: the cross-covariance has three equal singular values, where SVD/eigh built-in
        # derivatives divide by zero; the optimum is still unique.
        src = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    else:
        src = rng.normal(size=(8, 3))
    rot = np.asarray(so3.exp(jnp.array([0.4, 0.2, -0.7])))
    dst = 1.3 * src @ rot.T + 0.5 + rng.normal(0, 0.1 * (not symmetric), src.shape)
    grad = _ate_grad(jnp.asarray(src), jnp.asarray(dst))
    h = 1e-6
    for k, x in enumerate((src, dst)):
        assert np.all(np.isfinite(grad[k]))
        d = rng.normal(size=x.shape)
        args_p = [src, dst]
        args_m = [src, dst]
        args_p[k], args_m[k] = x + h * d, x - h * d
        fd = (_ate_like_loss(*args_p) - _ate_like_loss(*args_m)) / (2 * h)
        # Central differences, h = 1e-6: truncation ~h^2, rounding ~eps |loss| / h ~ 1e-9.
        np.testing.assert_allclose(np.sum(grad[k] * d), fd, rtol=1e-6, atol=1e-7)


def test_float32_and_errors(rng, unchecked):
    src = rng.normal(size=(10, 3)).astype(np.float32)
    rot = np.asarray(so3.exp(jnp.array([0.4, 0.2, -0.7])), np.float32)
    dst = 2.0 * src @ rot.T + 1.0
    out = umeyama(src, dst, with_scale=True)
    assert out.rotation.dtype == np.float32 and out.valid
    # float32 rounding (eps 1.2e-7) through a 4x4 eigenproblem of O(1) numbers: ~1e-6.
    np.testing.assert_allclose(out.rotation, rot, atol=1e-5)
    np.testing.assert_allclose(out.scale, 2.0, rtol=1e-5)
    with unchecked(), pytest.raises(ValueError, match="dst"):
        umeyama(src, dst[:, :2], with_scale=True)
    with unchecked(), pytest.raises(ValueError, match="mask"):
        umeyama(src, dst, with_scale=True, mask=np.ones(3, bool))


def test_yaw_alignment_recovers_a_known_yaw_and_offset(rng):
    # dst = Rz(psi) src + t exactly: the closed form gives psi and t to rounding, and equals
    # the 6-DoF Umeyama fit (which has the same optimum here).
    src = rng.normal(size=(30, 3)) * [5.0, 3.0, 0.5]
    psi, t = 2.5, np.array([10.0, -4.0, 1.5])
    rz = Rotation.from_euler("z", psi).as_matrix()
    dst = src @ rz.T + t
    s = yaw_alignment(src, dst)
    assert bool(s.valid) and float(s.scale) == 1.0
    np.testing.assert_allclose(s.rotation, rz, atol=1e-12)
    np.testing.assert_allclose(s.translation, t, atol=1e-12)
    full = umeyama(src, dst, with_scale=False)
    np.testing.assert_allclose(s.rotation, full.rotation, atol=1e-9)
    # A roll between the frames is not removed (4 DoF): the residual stays, where SE(3) fits.
    tilted = dst @ Rotation.from_euler("x", 0.2).as_matrix().T
    four = yaw_alignment(src, tilted)
    res = tilted - (src @ np.asarray(four.rotation).T + np.asarray(four.translation))
    assert np.abs(res).max() > 0.1
    six = umeyama(src, tilted, with_scale=False)
    res6 = tilted - (src @ np.asarray(six.rotation).T + np.asarray(six.translation))
    assert np.abs(res6).max() < 1e-9
    # Least squares with noise: psi within the noise, better than any nearby yaw.
    noisy = dst + 0.01 * rng.normal(size=dst.shape)
    fit = yaw_alignment(src, noisy)
    cost = lambda r, tr: np.sum((noisy - src @ r.T - tr) ** 2)  # noqa: E731
    best = cost(np.asarray(fit.rotation), np.asarray(fit.translation))
    for d in (-1e-3, 1e-3):
        r = Rotation.from_euler("z", psi + d).as_matrix()
        assert cost(r, noisy.mean(0) - src.mean(0) @ r.T) > best
    # Mask and degenerate cases: one point, or all points on the z axis, are invalid.
    masked = yaw_alignment(src, np.where(np.arange(30)[:, None] < 20, dst, 1e6),
                           mask=np.arange(30) < 20)  # fmt: skip
    np.testing.assert_allclose(masked.rotation, rz, atol=1e-12)
    assert not bool(yaw_alignment(src[:1], dst[:1]).valid)
    vertical = np.stack([np.zeros(5), np.zeros(5), np.arange(5.0)], 1)
    bad = yaw_alignment(vertical, vertical + 1.0)
    assert not bool(bad.valid) and np.allclose(bad.rotation, np.eye(3))

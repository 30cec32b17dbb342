"""Tests for msjax.geometry.epipolar (E, F, 8-point, decomposition, cheirality)."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.geometry import epipolar, so3
from msjax.geometry.camera import PinholeCamera, project

K1 = PinholeCamera(520.0, 515.0, 320.5, 241.0)
K2 = PinholeCamera(610.0, 600.0, 300.0, 250.0)

eight_point = jax.jit(epipolar.eight_point)
recover_pose = jax.jit(epipolar.recover_pose)
decompose_essential = jax.jit(epipolar.decompose_essential)


def _weighted(x1, x2, mask, w):
    return jnp.sum(w * epipolar.eight_point(x1, x2, mask=mask)[0])


_loss = jax.jit(_weighted)
_grad_loss = jax.jit(jax.grad(_weighted))


def _canonical(m):
    """Unit Frobenius norm, largest-magnitude entry positive (eight_point's convention)."""
    m = np.asarray(m)
    flat = m.reshape(*m.shape[:-2], 9)
    big = np.take_along_axis(flat, np.abs(flat).argmax(-1)[..., None], -1)[..., 0]
    return m * (np.sign(big) / np.linalg.norm(flat, axis=-1))[..., None, None]


def _scene(rng, batch, n, *, t_scale=1.0):
    """Random relative poses x_2 = R x_1 + t and points in front of both cameras."""
    rot = np.asarray(so3.exp(jnp.asarray(rng.normal(0, 0.2, (*batch, 3)))))
    t = rng.normal(0, 1, (*batch, 3))
    t = t_scale * t / np.linalg.norm(t, axis=-1, keepdims=True)
    xy = rng.uniform(-0.5, 0.5, (*batch, n, 2))
    z = rng.uniform(3.0, 10.0, (*batch, n, 1))
    x1 = np.concatenate([xy * z, z], -1)
    x2 = np.einsum("...ij,...nj->...ni", rot, x1) + t[..., None, :]
    assert np.all(x2[..., 2] > 0.5)
    n1 = x1[..., :2] / x1[..., 2:]
    n2 = x2[..., :2] / x2[..., 2:]
    return rot, t, n1, n2, x1, x2


def test_essential_and_fundamental_satisfy_the_epipolar_constraint(rng):
    rot, t, n1, n2, x1, x2 = _scene(rng, (5,), 10)
    e = epipolar.essential_from_pose(rot, t)
    # E x = t x (R x), by definition of [t]x R.
    v = rng.normal(size=(5, 3))
    np.testing.assert_allclose(
        np.einsum("bij,bj->bi", e, v), np.cross(t, np.einsum("bij,bj->bi", rot, v)), atol=1e-14
    )
    h1 = np.concatenate([n1, np.ones_like(n1[..., :1])], -1)
    h2 = np.concatenate([n2, np.ones_like(n2[..., :1])], -1)
    # float64 algebra on O(1) quantities.
    np.testing.assert_allclose(np.einsum("bni,bij,bnj->bn", h2, e, h1), 0.0, atol=1e-13)

    f = epipolar.fundamental_from_essential(e, K1, K2.matrix)
    ref = (
        np.linalg.inv(np.asarray(K2.matrix)).T
        @ np.asarray(e)
        @ np.linalg.inv(np.asarray(K1.matrix))
    )
    np.testing.assert_allclose(f, ref, rtol=1e-12, atol=1e-18)  # triangular solves vs inv
    p1 = np.asarray(project(K1, x1))
    p2 = np.asarray(project(K2, x2))
    q1 = np.concatenate([p1, np.ones_like(p1[..., :1])], -1)
    q2 = np.concatenate([p2, np.ones_like(p2[..., :1])], -1)
    # |F| ~ 1e-6 and pixels ~ 500: the residual's scale is ~1e-6 * 500^2 * eps.
    np.testing.assert_allclose(np.einsum("bni,bij,bnj->bn", q2, f, q1), 0.0, atol=1e-12)
    np.testing.assert_allclose(epipolar.essential_from_fundamental(f, K1, K2), e, atol=1e-12)
    # Sampson distance: zero on exact matches, and the H&Z formula on perturbed ones.
    np.testing.assert_allclose(epipolar.sampson_distance(f, p1, p2), 0.0, atol=1e-18)
    p2n = p2 + rng.normal(0, 1.0, p2.shape)
    q2n = np.concatenate([p2n, np.ones_like(p2n[..., :1])], -1)
    l2 = np.einsum("bij,bnj->bni", f, q1)
    l1 = np.einsum("bji,bnj->bni", f, q2n)
    want = np.einsum("bni,bni->bn", q2n, l2) ** 2 / (
        l2[..., 0] ** 2 + l2[..., 1] ** 2 + l1[..., 0] ** 2 + l1[..., 1] ** 2
    )
    np.testing.assert_allclose(epipolar.sampson_distance(f, p1, p2n), want, rtol=1e-10)


def test_eight_point_recovers_e_and_f_and_the_pose(rng):
    rot, t, n1, n2, x1, x2 = _scene(rng, (4,), 12)
    e_est, valid = eight_point(n1, n2)
    assert np.all(valid)
    # Noiseless float64; Hartley normalisation keeps the 9x9 system well conditioned: 1e-9.
    np.testing.assert_allclose(e_est, _canonical(epipolar.essential_from_pose(rot, t)), atol=1e-9)
    p1, p2 = np.asarray(project(K1, x1)), np.asarray(project(K2, x2))
    f_est, valid = eight_point(p1, p2)
    assert np.all(valid)
    f_true = epipolar.fundamental_from_essential(epipolar.essential_from_pose(rot, t), K1, K2)
    np.testing.assert_allclose(f_est, _canonical(f_true), atol=1e-9)  # as above

    pose = recover_pose(e_est, n1, n2)
    assert np.all(pose.valid) and np.all(pose.num_in_front == 12) and np.all(pose.in_front)
    np.testing.assert_allclose(pose.rotation, rot, atol=1e-9)  # noiseless float64
    np.testing.assert_allclose(
        pose.translation, t / np.linalg.norm(t, axis=-1, keepdims=True), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.norm(pose.translation, axis=-1), 1.0, atol=1e-12)


def test_agrees_with_opencv_find_essential_and_recover_pose(rng):
    rot, t, n1, n2, _, _ = _scene(rng, (), 30)
    e_cv, _ = cv2.findEssentialMat(n1, n2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-6)
    e_cv = e_cv[:3]  # the first of possibly several solutions
    _, r_cv, t_cv, _ = cv2.recoverPose(e_cv, n1, n2, np.eye(3))
    e_est, valid = eight_point(n1, n2)
    pose = recover_pose(e_est, n1, n2)
    assert valid and pose.valid
    # OpenCV's 5-point solver (polynomial roots) is accurate to ~1e-8 on noiseless data.
    np.testing.assert_allclose(_canonical(e_cv), e_est, atol=1e-6)
    np.testing.assert_allclose(pose.rotation, r_cv, atol=1e-6)
    np.testing.assert_allclose(pose.translation, t_cv[:, 0], atol=1e-6)
    # And our recover_pose on OpenCV's E gives OpenCV's pose.
    pose_cv = recover_pose(jnp.asarray(e_cv), n1, n2)
    np.testing.assert_allclose(pose_cv.rotation, r_cv, atol=1e-9)  # same E: float64 rounding
    np.testing.assert_allclose(pose_cv.translation, t_cv[:, 0], atol=1e-9)


def test_decompose_essential_gives_four_proper_candidates(rng):
    rot, t, _, _, _, _ = _scene(rng, (6,), 1)
    e = 3.7 * np.asarray(epipolar.essential_from_pose(rot, t))  # any scale
    rs, ts = decompose_essential(e)
    assert rs.shape == (6, 4, 3, 3) and ts.shape == (6, 4, 3)
    eye = np.broadcast_to(np.eye(3), rs.shape)
    # Orthonormality and determinants from SVD factors: float64 rounding.
    np.testing.assert_allclose(np.swapaxes(rs, -1, -2) @ rs, eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rs), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ts, axis=-1), 1.0, atol=1e-12)
    cand = np.asarray(epipolar.essential_from_pose(rs, ts))
    c, ref = _canonical(cand), _canonical(e)[:, None]
    np.testing.assert_allclose(np.minimum(np.abs(c - ref), np.abs(c + ref)), 0.0, atol=1e-12)
    # The true pose is among the four.
    t_unit = t / np.linalg.norm(t, axis=-1, keepdims=True)
    err = np.abs(rs - rot[:, None]).max((-1, -2)) + np.abs(ts - t_unit[:, None]).max(-1)
    assert np.all(err.min(-1) < 1e-12)
    # project_to_essential: singular values (1, 1, 0), the same E direction.
    pe = epipolar.project_to_essential(e + 1e-3 * rng.normal(size=e.shape))
    np.testing.assert_allclose(
        np.linalg.svd(pe, compute_uv=False), [[1.0, 1.0, 0.0]] * 6, atol=1e-12
    )
    np.testing.assert_allclose(_canonical(pe), _canonical(e), atol=1e-2)  # noise 1e-3 / |E|


def test_masks_degenerate_inputs_and_float32(rng):
    rot, t, n1, n2, _, _ = _scene(rng, (), 16)
    # Masked correspondences carry garbage (and a NaN) and must not matter.
    mask = np.arange(16) % 3 != 0
    g1, g2 = n1.copy(), n2.copy()
    g1[~mask] = rng.normal(0, 10, g1[~mask].shape)
    g1[0, 0] = np.nan
    e_m, v_m = eight_point(g1, g2, mask=mask)
    assert v_m
    # Noiseless: the 11 used points give the true E (1e-9 as in the noiseless test); any leak
    # of the garbage rows would not.
    np.testing.assert_allclose(e_m, _canonical(epipolar.essential_from_pose(rot, t)), atol=1e-9)
    pose = recover_pose(e_m, g1, g2, mask=mask)
    assert pose.valid and pose.num_in_front == mask.sum()
    np.testing.assert_array_equal(pose.in_front, mask)

    # Degenerate: 7 points, pure rotation (t = 0, E = 0), and E = 0 itself.
    few = np.arange(16) < 7
    e7, v7 = eight_point(n1, n2, mask=few)
    n2_rot = np.einsum("ij,nj->ni", rot, np.concatenate([n1, np.ones((16, 1))], -1))
    n2_rot = n2_rot[:, :2] / n2_rot[:, 2:]
    e0, v0 = eight_point(n1, n2_rot)
    assert not v7 and not v0
    np.testing.assert_array_equal(e7, 0.0)
    np.testing.assert_array_equal(e0, 0.0)
    everything = np.ones(16, bool)
    for e, m in ((e7, few), (jnp.zeros((3, 3)), everything), (jnp.full((3, 3), jnp.nan), mask)):
        bad = recover_pose(e, g1, g2, mask=m)
        assert not bad.valid
        np.testing.assert_array_equal(bad.rotation, np.eye(3))
        np.testing.assert_array_equal(bad.translation, 0.0)
        assert not np.any(bad.in_front)
    g = _grad_loss(jnp.asarray(n1), n2, few, jnp.ones((3, 3)))
    assert np.all(np.isfinite(g))

    # float32: eps 1.2e-7 amplified by the 9x9 system's conditioning (~1e3 after Hartley
    # normalisation) leaves ~1e-4 rotation error.
    e32, v32 = eight_point(n1.astype(np.float32), n2.astype(np.float32))
    p32 = recover_pose(e32, n1.astype(np.float32), n2.astype(np.float32))
    assert e32.dtype == np.float32 and p32.rotation.dtype == np.float32
    assert v32 and p32.valid
    np.testing.assert_allclose(p32.rotation, rot, atol=1e-3)


def test_eight_point_gradients_match_finite_differences(rng):
    _, _, n1, n2, _, _ = _scene(rng, (), 16)
    n2 = n2 + rng.normal(0, 1e-3, n2.shape)  # generic, over-determined
    w = jnp.asarray(rng.normal(size=(3, 3)))
    mask = np.ones(16, bool)
    direction = rng.normal(size=n1.shape)
    h = 1e-6
    fd = (_loss(n1 + h * direction, n2, mask, w) - _loss(n1 - h * direction, n2, mask, w)) / (2 * h)
    ad = jnp.sum(_grad_loss(jnp.asarray(n1), n2, mask, w) * direction)
    # Central differences with h = 1e-6: truncation ~h^2, rounding ~eps / h ~ 1e-10.
    np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-8)


def test_structural_errors_name_the_argument(unchecked):
    with unchecked(), pytest.raises(ValueError, match="x2"):
        epipolar.eight_point(np.zeros((8, 2)), np.zeros((8, 3)))
    with unchecked(), pytest.raises(ValueError, match="mask"):
        epipolar.eight_point(np.zeros((8, 2)), np.zeros((8, 2)), mask=np.ones(7, bool))
    with unchecked(), pytest.raises(ValueError, match="k2"):
        epipolar.fundamental_from_essential(np.eye(3), np.eye(3), np.eye(4))

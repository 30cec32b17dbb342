"""Tests of msjax.vio.visual: body-frame measurement conversion, trajectory composition, the
chained covariance and the two-slot VO fusion."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.data import synthetic
from msjax.eval import metrics
from msjax.filters import measurements
from msjax.geometry import se3, so3
from msjax.vio import visual


def _matrix(pose: se3.Pose) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = np.asarray(pose.rotation), np.asarray(pose.translation)
    return m


def _random_spd(rng, sigmas):
    a = rng.normal(size=(6, 6))
    q, _ = np.linalg.qr(a)
    c = q @ np.diag(rng.uniform(0.5, 1.5, 6)) @ q.T
    d = np.diag(sigmas)
    return d @ c @ d


def test_body_measurement_is_the_conjugated_motion_and_its_covariance_is_calibrated(rng):
    t_bc = synthetic.rig()["thermal_left"][3]
    motion = se3.Pose(so3.exp(jnp.array([0.02, -0.05, 0.03])), jnp.array([0.1, -0.02, 0.4]))
    cov = _random_spd(rng, [0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
    z, r = jax.jit(visual.body_measurement)(motion, cov, t_bc)
    # The mean: T_b = T_bc T_c T_bc⁻¹ with 4x4 matrices (independent of se3).
    tb = _matrix(t_bc) @ _matrix(motion) @ np.linalg.inv(_matrix(t_bc))
    np.testing.assert_allclose(z[:3], tb[:3, 3], atol=1e-12)
    np.testing.assert_allclose(so3.exp(z[3:]), tb[:3, :3], atol=1e-12)
    # Monte Carlo: δ ~ N(0, C), T_c = T̂_c Exp(δ), T_b = T_bc T_c T_bc⁻¹, and the residual
    # z(δ) ⊖ ẑ in RelativePose's terms (translation difference, right rotation error).
    n = 40000
    deltas = rng.multivariate_normal(np.zeros(6), cov, size=n)
    model = measurements.RelativePose()

    def exact(d):
        tb_d = se3.compose(se3.compose(t_bc, se3.compose(motion, se3.exp(d))), se3.inverse(t_bc))
        return model.residual(jnp.concatenate([tb_d.translation, so3.log(tb_d.rotation)]), z)

    # The closed-form covariance equals jacfwd of the exact map δ -> z(T̂_c Exp(δ)) ⊖ ẑ.
    jac = np.asarray(jax.jacfwd(exact)(jnp.zeros(6)))
    np.testing.assert_allclose(np.asarray(r), jac @ cov @ jac.T, rtol=1e-10, atol=1e-16)
    res = np.asarray(jax.jit(jax.vmap(exact))(deltas))
    emp = np.cov(res.T)
    scale = np.sqrt(np.outer(np.diag(r), np.diag(r)))
    # Sampling error of a covariance entry ~ sqrt(2 / n) ≈ 0.7% of sqrt(R_ii R_jj); the
    # first-order map adds O(|δ|) ≈ 1% relative (δ ~ 1e-2): 4% bounds both with margin.
    np.testing.assert_array_less(np.abs(emp - np.asarray(r)) / scale, 0.04)
    assert np.allclose(r, np.asarray(r).T) and np.all(np.linalg.eigvalsh(r) > 0)


def test_compose_trajectory_matches_matrix_chain_and_fills_failures(rng):
    start = se3.Pose(so3.exp(jnp.array([0.1, 0.2, -0.3])), jnp.array([1.0, 2.0, 0.5]))
    zs = np.concatenate([rng.normal(0, 0.1, (5, 3)), rng.normal(0, 0.05, (5, 3))], axis=1)
    poses = visual.compose_trajectory(start, zs)
    m = _matrix(start)
    np.testing.assert_allclose(poses.translation[0], m[:3, 3], atol=1e-12)
    for k in range(5):
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = np.asarray(so3.exp(zs[k, 3:])), zs[k, :3]
        m = m @ step  # p_t = p_{t-1} + R_{t-1} T_vo, R_t = R_{t-1} R_vo
        np.testing.assert_allclose(poses.translation[k + 1], m[:3, 3], atol=1e-12)
        np.testing.assert_allclose(poses.rotation[k + 1], m[:3, :3], atol=1e-12)
    ok = np.array([False, True, False, False, True])
    filled = visual.fill_constant_velocity(zs, ok)
    np.testing.assert_array_equal(filled[0], np.zeros(6))  # identity before any measurement
    np.testing.assert_array_equal(filled[2], zs[1])
    np.testing.assert_array_equal(filled[3], zs[1])
    np.testing.assert_array_equal(filled[4], zs[4])


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_chained_covariance_is_the_first_order_covariance_of_the_whole_chain(rng):
    # Independent of `se3.compose_covariance`: differentiate the final chained pose with
    # respect to every motion's perturbation at once (jacfwd over the whole chain) and sum
    # J_k C_k J_kᵀ; the chain's recursion must give the same covariance at every step.
    m = 4
    zs = jnp.asarray(np.concatenate([rng.normal(size=(m, 3)), 0.3 * rng.normal(size=(m, 3))], 1))
    a = rng.normal(size=(m, 6, 6)) * 0.05
    covs = jnp.asarray(a @ np.swapaxes(a, 1, 2) + 1e-6 * np.eye(6))
    start = se3.exp(jnp.asarray(rng.normal(size=6)))
    z_abs, cov_abs = visual.chain_with_covariance(start, zs, covs)

    def chained(ds):
        poses, pose = [], start
        for i in range(m):
            z = zs[i]
            r = so3.exp(z[3:]) @ so3.exp(ds[i, 3:])
            t = pose.translation + pose.rotation @ (z[:3] + ds[i, :3])
            pose = se3.Pose(pose.rotation @ r, t)
            poses.append(pose)
        return poses

    refs = chained(jnp.zeros((m, 6)))

    def errors(ds):  # (m, 6): every step's pose error in the ESKF's convention
        return jnp.stack([jnp.concatenate([p.translation - q.translation,
                                           so3.log(q.rotation.T @ p.rotation)])
                          for p, q in zip(chained(ds), refs, strict=True)])  # fmt: skip

    j = jax.jit(jax.jacfwd(errors))(jnp.zeros((m, 6)))  # (m, 6, m, 6)
    for k in range(m):
        np.testing.assert_allclose(z_abs[k, :3], refs[k].translation, atol=1e-12)
        want = sum(j[k, :, i] @ covs[i] @ j[k, :, i].T for i in range(k + 1))
        np.testing.assert_allclose(cov_abs[k], want, rtol=1e-9, atol=1e-14)


def test_fuse_vo_weights_by_information_gates_disagreement_and_keeps_the_single_ones(rng):
    # Four pairs: both measured and agreeing (translation-only difference, so the fused motion
    # is the exact Gaussian product), both measured and 100 sigma apart (the smaller
    # covariance wins), one measured in each slot, neither.
    za = np.tile([0.1, 0.0, 0.0, 0.0, 0.02, 0.0], (5, 1))
    zb = za.copy()
    zb[0, :3] += [0.003, -0.002, 0.001]
    zb[1, :3] += 1.0
    ca = np.broadcast_to(np.diag([1e-4, 4e-4, 1e-4, 1e-6, 1e-6, 1e-6]), (5, 6, 6)).copy()
    cb = np.broadcast_to(np.diag([3e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]), (5, 6, 6)).copy()
    cb[1] *= 4.0  # b is the less certain one where they disagree
    a = visual.from_body_motions(za, ca, np.array([True, True, True, False, False]))
    b = visual.from_body_motions(zb, cb, np.array([True, True, False, True, False]))
    gate = float(metrics.chi2_ppf(0.999, 6.0))
    z, ok = visual.fuse_vo([a, b], gate)
    np.testing.assert_array_equal(ok, [True, True, True, True, False])
    va, vb = np.diagonal(ca[0])[:3], np.diagonal(cb[0])[:3]
    product = (vb * za[0, :3] + va * zb[0, :3]) / (va + vb)
    np.testing.assert_allclose(z[0, :3], product, rtol=0, atol=1e-12)
    np.testing.assert_allclose(z[0, 3:], za[0, 3:], atol=1e-12)  # equal rotations stay
    np.testing.assert_array_equal(z[1], za[1])  # gated: the smaller covariance trace
    np.testing.assert_array_equal(z[2], za[2])
    np.testing.assert_array_equal(z[3], zb[3])
    # One slot passes through; three are refused.
    z1, ok1 = visual.fuse_vo([a], gate)
    np.testing.assert_array_equal(z1, za)
    np.testing.assert_array_equal(ok1, a.ok)
    with pytest.raises(ValueError, match="one or two slots"):
        visual.fuse_vo([a, a, b], gate)

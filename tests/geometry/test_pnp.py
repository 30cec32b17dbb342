"""Tests of msjax.geometry.pnp: Lambda Twist P3P, the linear DLT and Gauss-Newton refinement.

Compiled functions are module-level and shared; many trials go through one vmapped call.
"""

from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera, normalize_pixels
from msjax.geometry.pnp import (
    P3PSolutions,
    dlt_pnp,
    p3p,
    refine_gauss_newton,
    with_implicit_gradient,
)

CAM = PinholeCamera(500.0, 500.0, 320.0, 240.0)
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])

_P3P_BATCH = 1000
_p3p_jit = jax.jit(p3p)


def _p3p(pw, bear) -> P3PSolutions:
    """`p3p` on a batch padded to _P3P_BATCH problems, so that every test shares one compile."""
    b = len(pw)
    pad = [(0, _P3P_BATCH - b), (0, 0), (0, 0)]
    sol = _p3p_jit(np.pad(pw, pad), np.pad(bear, pad))
    return P3PSolutions(*(np.asarray(x)[:b] for x in sol))


_dlt = jax.jit(jax.vmap(dlt_pnp))
_refine = jax.jit(jax.vmap(partial(refine_gauss_newton, num_steps=8), in_axes=(0, 0, 0, None, 0)))


def _world_from_camera(rot, t, xc):
    """World points x_w = Rᵀ (x_c - t) for batched (b, 3, 3), (b, 3), (b, m, 3)."""
    return np.einsum("bji,bmj->bmi", rot, xc - t[:, None, :])


def _random_p3p(rng, count, *, near_degenerate=False):
    """`count` noiseless P3P problems: (points_w, bearings, R, t)."""
    rot = Rotation.random(count, random_state=rng.integers(1 << 31)).as_matrix()
    t = rng.normal(size=(count, 3)) * 3.0
    xc = np.empty((count, 3, 3))
    xc[..., :2] = rng.uniform(-1.0, 1.0, (count, 3, 2))
    xc[..., 2] = rng.uniform(0.5, 10.0, (count, 3))
    if near_degenerate:
        q = count // 4
        # (a) world points nearly collinear (1e-3 relative offset from a line).
        d = rng.normal(size=(q, 3))
        xc[:q] = xc[:q, :1] + np.linspace(0.0, 1.0, 3)[None, :, None] * d[:, None, :]
        xc[:q, 1] += 1e-3 * rng.normal(size=(q, 3))
        xc[:q, 2] = np.abs(xc[:q, 2]) + 0.5
        # (b) a small triangle far away (narrow field of view, ~1e-2 rad between the rays).
        xc[q : 2 * q] = np.array([0.0, 0.0, 50.0]) + 0.5 * rng.normal(size=(q, 3, 3))
        # (c) points at very different depths (0.5 m and 200 m).
        xc[2 * q : 3 * q, 0, 2] = 0.5
        xc[2 * q : 3 * q, 1, 2] = 200.0
    dist = np.linalg.norm(xc, axis=-1, keepdims=True)
    return _world_from_camera(rot, t, xc), xc / dist, rot, t, dist.mean(axis=(-2, -1))


def _pose_errors(sol: P3PSolutions, rot, t, depth=None):
    """Per problem, the smallest error of a valid solution to (rot, t); inf if none.

    The error is the max-abs rotation-matrix error plus the max-abs translation error divided
    by max(1, depth) (translation is only as well determined as the scene is far).
    """
    scale = np.ones(len(t)) if depth is None else np.maximum(1.0, depth)
    err = np.max(np.abs(np.asarray(sol.rotation) - rot[:, None]), axis=(-2, -1))
    err = err + np.max(np.abs(np.asarray(sol.translation) - t[:, None]), axis=-1) / scale[:, None]
    return np.where(np.asarray(sol.valid), err, np.inf).min(axis=1)


def test_p3p_true_pose_among_solutions(rng):
    # 1000 noiseless problems (a quarter of them near-degenerate) in one call. 1e-9 is the
    # float64 algebra tolerance: Lambda Twist with Newton-polished depths reaches ~1e-11. (At
    # 1e-3 rad between the rays the problem itself has a condition number ~1e8, so rounding the
    # inputs alone moves the exact solution by ~1e-8; 1e-2 rad keeps that below 1e-10.)
    pw, bear, rot, t, depth = _random_p3p(rng, 1000, near_degenerate=True)
    sol = _p3p(pw, bear)
    assert sol.rotation.shape == (1000, 4, 3, 3) and sol.valid.shape == (1000, 4)
    err = _pose_errors(sol, rot, t, depth)
    assert np.all(err < 1e-9), np.sort(err)[-5:]
    # Invalid slots carry the identity.
    inv = ~np.asarray(sol.valid)
    np.testing.assert_array_equal(
        np.asarray(sol.rotation)[inv], np.broadcast_to(np.eye(3), (inv.sum(), 3, 3))
    )
    np.testing.assert_array_equal(np.asarray(sol.translation)[inv], 0.0)


def _brute_force_depths(pw, bear, grid=40000):
    """All positive depth triples of one P3P problem by a dense scan over lambda1 + bisection.

    lambda2 = lambda1 b12 ± sqrt(a12 - lambda1² (1 - b12²)) (and likewise lambda3) reduce the
    problem to four 1-D residuals of the third distance equation, whose sign changes are roots.
    """
    a12 = np.sum((pw[0] - pw[1]) ** 2)
    a13 = np.sum((pw[0] - pw[2]) ** 2)
    a23 = np.sum((pw[1] - pw[2]) ** 2)
    b12, b13, b23 = bear[0] @ bear[1], bear[0] @ bear[2], bear[1] @ bear[2]
    hi = min(np.sqrt(a12 / (1 - b12**2)), np.sqrt(a13 / (1 - b13**2)))

    def branches(l1, s2, s3):
        l2 = l1 * b12 + s2 * np.sqrt(np.maximum(a12 - l1**2 * (1 - b12**2), 0.0))
        l3 = l1 * b13 + s3 * np.sqrt(np.maximum(a13 - l1**2 * (1 - b13**2), 0.0))
        return l2, l3, l2**2 + l3**2 - 2 * b23 * l2 * l3 - a23

    sols = []
    lam = np.linspace(hi * 1e-9, hi * (1 - 1e-12), grid)
    for s2 in (1.0, -1.0):
        for s3 in (1.0, -1.0):
            f = branches(lam, s2, s3)[2]
            for i in np.nonzero(np.sign(f[:-1]) != np.sign(f[1:]))[0]:
                lo, up = lam[i], lam[i + 1]
                for _ in range(200):
                    mid = 0.5 * (lo + up)
                    if np.sign(branches(mid, s2, s3)[2]) == np.sign(branches(lo, s2, s3)[2]):
                        lo = mid
                    else:
                        up = mid
                l2, l3, _ = branches(lo, s2, s3)
                if l2 > 0 and l3 > 0:
                    sols.append((lo, l2, l3))
    return np.array(sols).reshape(-1, 3)


def test_p3p_matches_brute_force(rng):
    # Every depth triple the scan finds is a valid p3p solution and vice versa. Tolerance 1e-7
    # relative: the bisection is exact to rounding, but depth errors are amplified by the
    # conditioning of each root (~1e2 here) over float64 rounding of the residuals.
    pw, bear, *_ = _random_p3p(rng, 30)
    sol = _p3p(pw, bear)
    for i in range(30):
        ref = _brute_force_depths(pw[i], bear[i])
        v = np.asarray(sol.valid[i])
        xc = np.einsum("kij,mj->kmi", np.asarray(sol.rotation[i]), pw[i])
        xc = xc + np.asarray(sol.translation[i])[:, None]
        depths = np.linalg.norm(xc, axis=-1)[v]
        # Remove duplicate slots (a double root of the quadratic gives two equal solutions).
        uniq = [
            d for j, d in enumerate(depths) if all(np.abs(d - e).max() > 1e-9 for e in depths[:j])
        ]
        assert len(uniq) == len(ref), (i, uniq, ref)
        for d in ref:
            assert min(np.abs(e - d).max() / d.max() for e in uniq) < 1e-7


def test_p3p_matches_opencv(rng):
    # cv2.solveP3P (Ding et al. 2023) solutions with positive depths all appear among ours.
    # 1e-6: OpenCV's closed-form solver is not Newton-polished, so it is less exact than ours.
    pw, bear, *_ = _random_p3p(rng, 8)
    sol = _p3p(pw, bear)
    for i in range(8):
        pix = bear[i][:, :2] / bear[i][:, 2:] * 500.0 + np.array([320.0, 240.0])
        n, rvecs, tvecs = cv2.solveP3P(pw[i], pix, K, None, flags=cv2.SOLVEPNP_P3P)
        assert n >= 1
        for rv, tv in zip(rvecs, tvecs, strict=True):
            rc = cv2.Rodrigues(rv)[0]
            err = np.max(np.abs(np.asarray(sol.rotation[i]) - rc), axis=(-2, -1))
            err = err + np.max(np.abs(np.asarray(sol.translation[i]) - tv.ravel()), axis=-1)
            assert np.min(np.where(np.asarray(sol.valid[i]), err, np.inf)) < 1e-6


def test_p3p_degenerate_inputs_are_invalid_and_finite():
    line = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 6.0], [2.0, 0.0, 7.0]])
    coincident = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 5.0], [1.0, 0.5, 6.0]])
    generic = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 6.0], [0.0, 1.0, 4.0]])
    unit = generic / np.linalg.norm(generic, axis=-1, keepdims=True)
    same_ray = np.stack([unit[0], unit[0], unit[2]])
    pw = np.stack([line, coincident, generic, np.zeros((3, 3)), np.full((3, 3), np.nan), generic])
    br = np.stack([line / np.linalg.norm(line, axis=-1, keepdims=True),
                   coincident / np.linalg.norm(coincident, axis=-1, keepdims=True),
                   same_ray, np.zeros((3, 3)), unit, np.full((3, 3), np.inf)])  # fmt: skip
    sol = _p3p(pw, br)
    assert not np.asarray(sol.valid).any()
    assert all(np.isfinite(np.asarray(x)).all() for x in sol)
    np.testing.assert_array_equal(
        np.asarray(sol.rotation), np.broadcast_to(np.eye(3), (6, 4, 3, 3))
    )


def test_p3p_never_returns_negative_depths(rng):
    # Point 0 lies behind the camera; its pixel is that of the flipped ray. The true pose needs
    # a negative depth, so it must not be returned; any valid solution has positive depths.
    pw, bear, rot, t, _ = _random_p3p(rng, 200)
    xc = np.einsum("bij,bmj->bmi", rot, pw) + t[:, None]
    xc[:, 0] *= -1.0
    pw = _world_from_camera(rot, t, xc)
    sol = _p3p(pw, bear)
    xs = np.einsum("bkij,bmj->bkmi", np.asarray(sol.rotation), pw)
    xs = xs + np.asarray(sol.translation)[:, :, None]
    along = np.sum(xs * bear[:, None], axis=-1)  # signed depth along each bearing
    v = np.asarray(sol.valid)
    assert np.all(along[v] > 0.0)
    assert np.all(_pose_errors(sol, rot, t) > 1e-3)


def test_p3p_shapes_and_float32(rng, unchecked):
    for batch in [(), (1,), (3, 2)]:
        out = jax.eval_shape(p3p, jnp.zeros((*batch, 3, 3)), jnp.zeros((*batch, 3, 3)))
        assert out.rotation.shape == (*batch, 4, 3, 3)
        assert out.translation.shape == (*batch, 4, 3) and out.valid.shape == (*batch, 4)
    with unchecked(), pytest.raises(ValueError, match="points_w"):
        p3p(jnp.zeros((4, 3)), jnp.zeros((3, 3)))
    # float32: 1e-3 is ~1e4 float32 eps, the loss of a few digits on ill-conditioned problems;
    # a small fraction of random problems is too ill-conditioned for float32 and is rejected.
    pw, bear, rot, t, _ = _random_p3p(rng, 1000)
    sol = _p3p(pw.astype(np.float32), bear.astype(np.float32))
    assert sol.rotation.dtype == jnp.float32
    assert np.mean(_pose_errors(sol, rot, t) < 1e-3) > 0.97
    assert all(np.isfinite(np.asarray(x)).all() for x in sol)


def _pnp_problems(rng, count, n, noise_px=0.0):
    """`count` problems of n points 2-20 m in front of CAM: (points_w, pixels, R, t)."""
    rot = Rotation.random(count, random_state=rng.integers(1 << 31)).as_matrix()
    t = rng.normal(size=(count, 3))
    uv = rng.uniform([0.0, 0.0], [640.0, 480.0], (count, n, 2))
    z = rng.uniform(2.0, 20.0, (count, n))
    xc = np.stack([(uv[..., 0] - 320.0) / 500.0 * z, (uv[..., 1] - 240.0) / 500.0 * z, z], -1)
    return _world_from_camera(rot, t, xc), uv + noise_px * rng.normal(size=uv.shape), rot, t


def test_dlt_exact_on_noiseless_data_and_invalid_when_degenerate(rng):
    pw, px, rot, t = _pnp_problems(rng, 40, 20)
    mask = np.ones((40, 20), bool)
    mask[:, 15:] = False
    px[:, 15:] += 100.0  # masked-out garbage must not matter
    mask[30, 5:] = False  # 5 valid points: too few
    pw[31, :, 2] = 0.0  # planar
    pw[32] = pw[32, :1]  # all points identical
    pw[33, 3] = np.nan  # a non-finite point is dropped, 14 valid remain
    pose, valid = _dlt(pw, normalize_pixels(CAM, px), mask)
    v = np.asarray(valid)
    assert v[:30].all() and v[33] and not v[30:33].any()
    # 1e-9: a linear solve (SVD) on Hartley-normalised, well-conditioned data in float64.
    good = np.r_[0:30, 33]
    np.testing.assert_allclose(np.asarray(pose.rotation)[good], rot[good], atol=1e-9)
    np.testing.assert_allclose(np.asarray(pose.translation)[good], t[good], atol=1e-9)
    np.testing.assert_array_equal(
        np.asarray(pose.rotation)[30:33], np.broadcast_to(np.eye(3), (3, 3, 3))
    )
    assert np.isfinite(np.asarray(pose.translation)).all()


def _cost(rot, t, pw, px):
    xc = pw @ rot.T + t
    return np.sum((xc[:, :2] / xc[:, 2:] * 500.0 + np.array([320.0, 240.0]) - px) ** 2)


def test_refine_matches_opencv_iterative(rng):
    # Noisy (1 px) problems: DLT then Gauss-Newton must reach the same least-squares optimum as
    # cv2.solvePnP(SOLVEPNP_ITERATIVE) (its own LM). 1e-6 relative is the precision of OpenCV's
    # LM stopping rule (FLT_EPSILON on the step); our damped GN converges to ~1e-12.
    pw, px, _, _ = _pnp_problems(rng, 6, 50, noise_px=1.0)
    mask = np.ones((6, 50), bool)
    init, valid = _dlt(pw, normalize_pixels(CAM, px), mask)
    assert np.asarray(valid).all()
    pose = _refine(init, pw, px, CAM, mask)
    for i in range(6):
        ok, rvec, tvec = cv2.solvePnP(pw[i], px[i], K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        r_cv, t_cv = cv2.Rodrigues(rvec)[0], tvec.ravel()
        r_ms, t_ms = np.asarray(pose.rotation[i]), np.asarray(pose.translation[i])
        np.testing.assert_allclose(r_ms, r_cv, atol=1e-6)
        np.testing.assert_allclose(t_ms, t_cv, atol=1e-6 * np.linalg.norm(t_cv))
        # And ours is at least as good an optimum (to rounding).
        assert _cost(r_ms, t_ms, pw[i], px[i]) <= _cost(r_cv, t_cv, pw[i], px[i]) * (1 + 1e-9)


def test_refine_converges_and_never_worsens(rng):
    pw, px, rot, t = _pnp_problems(rng, 6, 50)
    mask = np.ones((6, 50), bool)
    delta = np.concatenate([0.05 * rng.normal(size=(6, 3)), 0.03 * rng.normal(size=(6, 3))], -1)
    init = se3.compose(se3.Pose(jnp.asarray(rot), jnp.asarray(t)), se3.exp(jnp.asarray(delta)))
    # Rows 4-5: a hopeless start (camera rotated by pi, everything behind it), and no points.
    init = se3.Pose(
        init.rotation.at[4].set(jnp.diag(jnp.array([1.0, -1.0, -1.0]))),
        init.translation.at[4].set(0.0),
    )
    mask[5] = False
    pose = _refine(init, pw, px, CAM, mask)
    # Noiseless data from a 3-degree perturbation: the Jacobian is right iff GN converges
    # (quadratically) to the exact pose, 1e-9 in float64 after 8 steps.
    np.testing.assert_allclose(np.asarray(pose.rotation[:4]), rot[:4], atol=1e-9)
    np.testing.assert_allclose(np.asarray(pose.translation[:4]), t[:4], atol=1e-9)
    for i in (4, 5):
        r0, t0 = np.asarray(init.rotation[i]), np.asarray(init.translation[i])
        r1, t1 = np.asarray(pose.rotation[i]), np.asarray(pose.translation[i])
        assert np.isfinite(r1).all() and np.isfinite(t1).all()
        if i == 5:  # nothing to fit: unchanged
            np.testing.assert_array_equal(r1, r0)
        front0 = (pw[i] @ r0.T + t0)[:, 2] > 0
        front1 = (pw[i] @ r1.T + t1)[:, 2] > 0
        assert front1.sum() >= front0.sum()


def test_refine_converges_to_rounding_not_to_sqrt_eps(rng):
    # Noisy (1 px) problems: the cost is flat to rounding within ~1e-8 relative of the optimum,
    # so a refinement that keeps only cost-decreasing steps stalls there (it did, at ~1e-10 m,
    # at a point that depends on the processor's rounding). Steps below sqrt(eps) are kept, so
    # eight more steps from the result move it by rounding only: 1e-13 m is ~500 eps at the
    # poses' ~2 m scale, and the old stall point (1e-10 m) fails it.
    pw, px, _, _ = _pnp_problems(rng, 6, 50, noise_px=1.0)
    mask = np.ones((6, 50), bool)
    init, _ = _dlt(pw, normalize_pixels(CAM, px), mask)
    pose = _refine(init, pw, px, CAM, mask)
    again = _refine(pose, pw, px, CAM, mask)
    np.testing.assert_allclose(np.asarray(again.translation), np.asarray(pose.translation),
                               rtol=0, atol=1e-13)  # fmt: skip
    np.testing.assert_allclose(np.asarray(again.rotation), np.asarray(pose.rotation),
                               rtol=0, atol=1e-13)  # fmt: skip


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_implicit_gradient_is_the_derivative_of_the_optimum(rng):
    # The refined pose's derivative w.r.t. pixels and points is -H⁻¹ ∂²c/∂ξ∂θ at the optimum,
    # whatever iterations found it: compared with central differences of the converged
    # refinement (8 steps from DLT, to rounding as the test above shows). With the optimum
    # known to ~1e-15 m, a step of 1e-4 (px or m) adds rounding ~1e-11 and truncation ~1e-8
    # relative, so 1e-6 relative is a margin of 100 over both, while the unrolled iterations'
    # own derivative (or a GN Hessian in place of the exact one) would be off by ~1e-3.
    pw, px, _, _ = _pnp_problems(rng, 1, 30, noise_px=1.0)
    pw, px = pw[0], px[0]
    mask = np.ones(30, bool)
    mask[:5] = False  # not fitted: zero derivative

    def solve(pw_, px_):
        # The iterations see constants (their path carries no gradient anyway), so nothing but
        # the implicit step is differentiated and compiled twice.
        cpw, cpx = jax.lax.stop_gradient((pw_, px_))
        init, _ = dlt_pnp(cpw, normalize_pixels(CAM, cpx), mask)
        pose = refine_gauss_newton(init, cpw, cpx, CAM, mask, num_steps=8)
        return with_implicit_gradient(pose, pw_, px_, CAM, mask).translation

    jac_pw, jac_px = jax.jit(jax.jacrev(solve, argnums=(0, 1)))(pw, px)
    jac_px, jac_pw = np.asarray(jac_px), np.asarray(jac_pw)
    f = jax.jit(solve)
    np.testing.assert_array_equal(jac_px[:, :5], 0.0)
    np.testing.assert_array_equal(jac_pw[:, :5], 0.0)
    eps = 1e-4
    for which, jac, base in ((1, jac_px, px), (0, jac_pw, pw)):
        for i, c in [(7, 0), (19, 1), (29, 1)]:
            d = np.zeros_like(base)
            d[i, c] = eps
            args_p = (pw + d, px) if which == 0 else (pw, px + d)
            args_m = (pw - d, px) if which == 0 else (pw, px - d)
            fd = (np.asarray(f(*args_p)) - np.asarray(f(*args_m))) / (2 * eps)
            np.testing.assert_allclose(jac[:, i, c], fd, rtol=1e-6, atol=1e-12)

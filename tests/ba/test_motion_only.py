"""Tests of msjax.ba.motion_only: recovery, robustness, calibrated covariance, gradients.

Compile budget: `solve` compiles one solver per (n, dtype, max_steps, backend) that serves
mono and stereo problems and every kernel, so this module compiles four programs: the batch
of DRAWS problems, one problem, one problem with the jaxopt backend, and the gradient.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.ba import motion_only as mo
from msjax.ba import motion_problem as mp
from msjax.geometry import se3, so3
from msjax.geometry.camera import PinholeCamera

CAM = PinholeCamera(500.0, 500.0, 320.0, 240.0)
BASELINE = 0.5
N, DRAWS = 60, 500
# Without the IRLS warm start LM on square-rooted robust residuals converges linearly and
# took 50-87 steps from the 10 deg / 0.5 m starts (measured); 200 leaves room. The same value
# everywhere keeps one compiled solver per batch shape.
MAX_STEPS = 200
TRUE = se3.Pose(so3.exp(jnp.array([0.1, -0.2, 0.05])), jnp.array([0.3, -0.1, 0.5]))


def _batched(stereo, robust, **options):
    """vmap of `solve` over DRAWS problems (no outer jit: the compiled solver is shared)."""
    return jax.vmap(
        partial(
            mo.solve, stereo=stereo, baseline=BASELINE if stereo else None, robust=robust,
            max_steps=MAX_STEPS, **options,
        ),
        in_axes=(0, 0, 0, 0, None),
    )  # fmt: skip


_single = partial(mo.solve, max_steps=MAX_STEPS)


def _scene(seed=0):
    """N points 3-15 m in front of the true camera, their exact left pixels and depths."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0.0, 0.0], [640.0, 480.0], (N, 2))
    z = rng.uniform(3.0, 15.0, N)
    xc = np.stack([(uv[:, 0] - 320.0) / 500.0 * z, (uv[:, 1] - 240.0) / 500.0 * z, z], -1)
    r, t = np.asarray(TRUE.rotation), np.asarray(TRUE.translation)
    return (xc - t) @ r, uv, z  # x_w = Rᵀ (x_c - t)


def _observations(stereo, draws, seed, outliers=0):
    """(draws, N, d) noisy (1 px) observations; the last `outliers` replaced by uniform pixels."""
    pw, uv, z = _scene()
    exact = np.stack([uv[:, 0], uv[:, 0] - 500.0 * BASELINE / z, uv[:, 1]], -1) if stereo else uv
    rng = np.random.default_rng(seed)
    obs = exact + rng.normal(size=(draws, *exact.shape))
    if outliers:
        bad = rng.uniform(0.0, 480.0, (draws, outliers, exact.shape[1])) + 100.0
        obs[:, N - outliers :] = bad
    return np.broadcast_to(pw, (draws, N, 3)), obs


def _broadcast(pose, draws):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (draws, *a.shape)), pose)


def _perturbed_starts(draws, seed):
    """TRUE · Exp(δ0) with a 10 deg rotation and a 0.5 m translation about random axes."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(draws, 2, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    d0 = np.concatenate([0.5 * axes[:, 0], np.radians(10.0) * axes[:, 1]], -1)
    return se3.compose(_broadcast(TRUE, draws), se3.exp(jnp.asarray(d0)))


def _errors(pose):
    """δ with TRUE = pose · Exp(δ), per draw (the convention of BAResult.covariance)."""
    batch = pose.rotation.shape[:-2]
    truth = jax.tree.map(lambda a: jnp.broadcast_to(a, batch + a.shape), TRUE)
    return np.asarray(se3.log(se3.relative(pose, truth)))


def _first(tree):
    return jax.tree.map(lambda a: a[0], tree)


@pytest.mark.parametrize(
    # The mono problem compiles its own BA (27 s): slow pass; the stereo one stays by default.
    "stereo", [pytest.param(False, marks=pytest.mark.slow), True], ids=["mono", "stereo"],
)
def test_recovery_and_calibrated_covariance(stereo):
    pw, obs = _observations(stereo, DRAWS, seed=1)
    mask = np.ones((DRAWS, N), bool)
    # Plain least squares: its Gauss-Newton covariance (JᵀJ)⁻¹ is the estimator's covariance.
    # (Huber at 1 sigma down-weights ~60% of Gaussian inliers; (JᵀWJ)⁻¹ then overstates the
    # spread by ~10-16%, measured; a sandwich estimate would be needed there.) Huber's and
    # Cauchy's recovery from the same kind of starts is checked in the outlier test.
    solve = _batched(stereo, None)
    res = solve(_perturbed_starts(DRAWS, 2), pw, obs, mask, CAM)
    assert np.all(res.status == mo.BAStatus.ok)
    # Recovery to the noise floor: from the 10 deg / 0.5 m start BA reaches the optimum it
    # reaches from the true pose. 1e-6 rad / m: the LM step tolerance (default 1e-6), ~1e-3
    # of the noise floor here (pose standard deviations 2e-4 rad .. 5e-3 m).
    ref = solve(_broadcast(TRUE, DRAWS), pw, obs, mask, CAM)
    err = _errors(res.pose)
    np.testing.assert_allclose(err, _errors(ref.pose), atol=1e-6)
    # Calibration over 500 draws: empirical covariance of the errors vs the mean returned one.
    # 15% (the acceptance bound) is 2.4 sampling standard deviations of a variance from 500
    # draws (sqrt(2/500) = 6.3%).
    emp = np.cov(err.T)
    pred = np.asarray(res.covariance).mean(axis=0)
    np.testing.assert_allclose(np.trace(emp), np.trace(pred), rtol=0.15)
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=0.15)


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_outliers_stay_within_twice_the_inlier_only_error(robust):
    outliers = N // 10
    pw, obs = _observations(False, DRAWS, seed=3, outliers=outliers)
    starts = _perturbed_starts(DRAWS, 4)
    mask = np.ones((DRAWS, N), bool)
    inl_mask = mask.copy()
    inl_mask[:, N - outliers :] = False
    robust_res = _batched(False, robust)(starts, pw, obs, mask, CAM)
    clean = _batched(False, "huber")(starts, pw, obs, inl_mask, CAM)
    for res in (robust_res, clean):
        assert np.all(res.status == mo.BAStatus.ok)
    e_rob = np.linalg.norm(_errors(robust_res.pose), axis=-1)
    e_in = np.linalg.norm(_errors(clean.pose), axis=-1)
    # The acceptance bound: mean error with 10% outliers <= 2x the inlier-only error.
    assert e_rob.mean() <= 2.0 * e_in.mean()
    # And the outliers are found: their residuals exceed 3 sigma (at most 2 Gaussian inliers
    # of 54 beyond 3 sigma: P = 1.1% each for a 2-d residual).
    assert np.all(np.asarray(robust_res.num_inliers) <= N - outliers + 2)


@pytest.mark.slow  # the reverse-mode compile of the solver alone is ~25 s on 2 cores
def test_implicit_gradients_match_finite_differences():
    pw, obs = _observations(False, 1, seed=5)
    pw, obs = jnp.asarray(pw[0]), jnp.asarray(obs[0])
    mask = jnp.ones(N, bool)
    start = _first(_perturbed_starts(1, 6))
    w = jnp.asarray(np.random.default_rng(7).normal(size=6))

    # Tolerances 1e-12 so the solve error (~1e-12 for Huber, measured as the spread over
    # starts) is far below the difference quotient's resolution; traced, so no extra compile.
    def loss(o):
        res = _single(start, pw, o, mask, CAM, robust="huber", rtol=1e-12, atol=1e-12)
        return jnp.dot(w, se3.log(res.pose))

    g = jax.grad(loss)(obs)
    v = jnp.asarray(np.random.default_rng(8).normal(size=obs.shape))
    # h = 1e-3 px: solve error ~1e-12 / h = 1e-9 absolute on a quotient of ~2e-4 (5e-6
    # relative); larger h lets residuals cross Huber's kink (measured 3e-4 off at h = 1e-2).
    h = 1e-3
    fd = (loss(obs + h * v) - loss(obs - h * v)) / (2 * h)
    # rtol 1e-4: the acceptance bound (measured agreement 4e-6).
    np.testing.assert_allclose(jnp.vdot(g, v), fd, rtol=1e-4)
    # The derivative is not trivially zero (so the check can fail).
    assert abs(float(fd)) > 1e-5


def _tile(*arrays):
    """Each (n, ...) array repeated DRAWS times, so one-off problems reuse the batch compile."""
    return [np.broadcast_to(np.asarray(a), (DRAWS, *np.shape(a))) for a in arrays]


@pytest.mark.slow  # compiles the jaxopt solver (~20 s on 2 cores)
def test_jaxopt_backend_agrees():
    pw, obs = _observations(False, DRAWS, seed=9, outliers=N // 10)
    starts = _perturbed_starts(DRAWS, 10)
    mask = np.ones((DRAWS, N), bool)
    # Two independent LM implementations from the same 10 deg / 0.5 m start, no warm start,
    # step tolerance 1e-8 (rad, m): measured agreement <= 6e-9, so 1e-7 (4e-4 of the noise
    # floor) is a real check that both reach the same robust optimum.
    tight = dict(warm_steps=0, rtol=1e-8, atol=1e-8)
    a = _first(_batched(False, "huber", **tight)(starts, pw, obs, mask, CAM))
    b = _single(
        _first(starts), pw[0], obs[0], mask[0], CAM, robust="huber", backend="jaxopt", **tight
    )
    assert a.status == mo.BAStatus.ok and b.status == mo.BAStatus.ok
    assert int(a.num_steps) > 5 and int(b.num_steps) > 5  # both really iterated
    np.testing.assert_allclose(se3.log(se3.relative(a.pose, b.pose)), np.zeros(6), atol=1e-7)
    # And the default path (IRLS warm start + LM) lands on the same optimum (1e-6: its tol).
    c = _first(_batched(False, "huber")(starts, pw, obs, mask, CAM))
    np.testing.assert_allclose(se3.log(se3.relative(a.pose, c.pose)), np.zeros(6), atol=1e-6)


@pytest.mark.slow  # compiles the unbatched solver (shared with the gradient test)
def test_vmap_matches_single():
    pw, obs = _observations(True, DRAWS, seed=16, outliers=N // 10)
    starts = _perturbed_starts(DRAWS, 17)
    mask = np.ones((DRAWS, N), bool)
    batched = _batched(True, "cauchy")(starts, pw, obs, mask, CAM)
    for k in (0, DRAWS - 1):
        one = _single(
            _first(jax.tree.map(lambda a, k=k: a[k:], starts)), pw[k], obs[k], mask[k], CAM,
            stereo=True, baseline=BASELINE, robust="cauchy",
        )  # fmt: skip
        assert one.status == _first(jax.tree.map(lambda a, k=k: a[k:], batched)).status
        assert one.status == mo.BAStatus.ok
        # The same computation per problem (1e-9: float64, same iterations).
        np.testing.assert_allclose(batched.pose.translation[k], one.pose.translation, atol=1e-9)
        np.testing.assert_allclose(batched.covariance[k], one.covariance, rtol=1e-6)


def test_stereo_without_right_pixels_equals_mono():
    pw, obs = _observations(True, 1, seed=14)
    pw, obs, ones = _tile(pw[0], obs[0], np.ones(N, bool))
    starts = _perturbed_starts(DRAWS, 15)
    for robust in ("huber", None):
        mono = _batched(False, robust)(starts, pw, obs[..., [0, 2]], ones, CAM)
        no_right = jax.vmap(
            lambda p0, x, o, m, mr, r=robust: mo.solve(
                p0, x, o, m, CAM, stereo=True, baseline=BASELINE, mask_right=mr, robust=r,
                max_steps=MAX_STEPS,
            )
        )(starts, pw, obs, ones, ~ones)  # fmt: skip
        assert np.all(mono.status == mo.BAStatus.ok) and np.all(no_right.status == mo.BAStatus.ok)
        # Masked right pixels contribute nothing: the mono problem (1e-12: same arithmetic).
        np.testing.assert_allclose(no_right.pose.translation, mono.pose.translation, atol=1e-12)
        np.testing.assert_allclose(no_right.covariance, mono.covariance, rtol=1e-9)
    # Least squares: the right pixels add information JᵣᵀJᵣ >= 0, so every variance shrinks.
    full = _batched(True, None)(starts, pw, obs, ones, CAM)
    assert np.all(full.status == mo.BAStatus.ok)
    assert np.all(np.diagonal(full.covariance, axis1=-2, axis2=-1)
                  < np.diagonal(mono.covariance, axis1=-2, axis2=-1))  # fmt: skip


def test_bad_input_gives_status_and_finite_pose0():
    pw, obs = _observations(False, 1, seed=11)
    pw, obs = pw[0], obs[0]
    start = _first(_perturbed_starts(1, 12))
    cases = {
        "all masked": (obs, np.zeros(N, bool), mo.BAStatus.too_few_points),
        "two points": (obs, np.arange(N) < 2, mo.BAStatus.too_few_points),
        "all outliers": (
            np.random.default_rng(13).uniform(0, 480, (N, 2)),
            np.ones(N, bool),
            mo.BAStatus.too_few_inliers,
        ),
        "nan observations": (np.full((N, 2), np.nan), np.ones(N, bool), mo.BAStatus.too_few_points),
    }
    # All cases in one batch of DRAWS (the rest repeat the last case): the batch compile.
    obs_b = np.stack([c[0] for c in cases.values()])
    mask_b = np.stack([c[1] for c in cases.values()])
    idx = np.minimum(np.arange(DRAWS), len(cases) - 1)
    res = _batched(False, "huber")(
        _broadcast(start, DRAWS), *_tile(pw), obs_b[idx], mask_b[idx], CAM
    )
    for k, (name, (_, _, want)) in enumerate(cases.items()):
        one = jax.tree.map(lambda a, k=k: a[k], res)
        assert one.status == want, name
        for leaf in jax.tree.leaves(one):
            assert np.all(np.isfinite(np.asarray(leaf, float))), name
        np.testing.assert_array_equal(one.pose.translation, start.translation)
        np.testing.assert_array_equal(one.pose.rotation, start.rotation)
    with pytest.raises(ValueError, match="observations"):
        mo.solve(start, pw, obs[:, :1], np.ones(N, bool), CAM)
    with pytest.raises(ValueError, match="baseline"):
        mo.solve(start, pw, np.zeros((N, 3)), np.ones(N, bool), CAM, stereo=True)
    with pytest.raises(ValueError, match="robust"):
        mo.solve(start, pw, obs, np.ones(N, bool), CAM, robust="tukey")
    with pytest.raises(ValueError, match="backend"):
        mo.solve(start, pw, obs, np.ones(N, bool), CAM, backend="ceres")


def test_invalid_pose0_or_scale_is_flagged_not_solved():
    # pose0 that is no rotation (or not finite) gives invalid_input in jit, never ok; the same
    # batch program as test_bad_input_gives_status_and_finite_pose0 (no new compile).
    pw, obs = _observations(False, 1, seed=11)
    start = _first(_perturbed_starts(1, 12))
    r0 = np.asarray(start.rotation)
    bad_rotations = {
        "2 I": 2.0 * np.eye(3),
        "diag(2, 1, 1)": np.diag([2.0, 1.0, 1.0]),
        "reflection": -r0,
        "nan": np.full((3, 3), np.nan),
        "drift 1e-4": r0 + 1e-4,
    }
    rot = np.broadcast_to(r0, (DRAWS, 3, 3)).copy()
    rot[: len(bad_rotations)] = np.stack(list(bad_rotations.values()))
    trans = np.broadcast_to(np.asarray(start.translation), (DRAWS, 3)).copy()
    trans[len(bad_rotations)] = np.nan  # a valid rotation with a NaN translation
    solve = _batched(False, "huber")
    mask = np.ones((DRAWS, N), bool)
    res = solve(se3.Pose(jnp.asarray(rot), jnp.asarray(trans)), *_tile(pw[0]),
                np.broadcast_to(obs[0], (DRAWS, N, 2)), mask, CAM)
    invalid = np.asarray(res.status == mo.BAStatus.invalid_input)
    k = len(bad_rotations) + 1
    assert np.all(invalid[:k]), dict(zip([*bad_rotations, "nan"], invalid[:k], strict=True))
    assert np.all(np.asarray(res.status == mo.BAStatus.ok)[k:])
    np.testing.assert_array_equal(np.asarray(res.pose.rotation[:k]), rot[:k])  # pose0 back
    # A Python scale <= 0 is refused at the call; a traced (array) one is a status.
    for scale in (-1.0, 0.0, float("nan")):
        with pytest.raises(ValueError, match="scale"):
            mo.solve(start, pw[0], obs[0], np.ones(N, bool), CAM, scale=scale)
    neg = _batched(False, "huber", scale=jnp.asarray(-1.0))(
        _broadcast(start, DRAWS), *_tile(pw[0]), np.broadcast_to(obs[0], (DRAWS, N, 2)), mask, CAM
    )
    assert np.all(neg.status == mo.BAStatus.invalid_input)


def test_bad_arguments_raise_input_error():
    # Concrete bad arguments are the library's boundary error (InputError, a ValueError).
    from msjax.errors import InputError

    pose = se3.Pose(jnp.eye(3), jnp.zeros(3))
    pts, obs, mask = np.ones((5, 3)), np.ones((5, 2)), np.ones(5, bool)
    with pytest.raises(InputError, match="scale must be a finite number"):
        mo.solve(pose, pts, obs, mask, CAM, scale=-1.0)
    with pytest.raises(InputError, match="backend"):
        mo.solve(pose, pts, obs, mask, CAM, backend="ceres")


def test_depth_sigma_whitening_is_the_inverse_square_root_of_the_residual_covariance():
    """`whitened` with depth_sigma: e = C^(-1/2) r, C = σ² I + s² g gᵀ, g the pixel motion of
    a depth scaling of the point (by jax.jacfwd); s = 0 gives r / σ."""
    pw, uv, z = _scene()
    obs = np.stack([uv[:, 0], uv[:, 0] - 500.0 * BASELINE / z, uv[:, 1]], -1) + 0.7
    sigma, s = 1.5, np.linspace(0.0, 0.2, N)
    valid = np.ones((N, 3), bool)
    valid[::7, 1] = False  # some points without their right pixel

    def problem(ds):
        return mp.Problem(TRUE, jnp.asarray(pw), jnp.asarray(obs), jnp.asarray(valid),
                           tuple(jnp.asarray(c) for c in CAM), jnp.asarray(BASELINE),
                           jnp.asarray(sigma), jnp.asarray(0), jnp.asarray(ds))  # fmt: skip

    e0, _ = mp.whitened(TRUE, problem(np.zeros(N)))
    e, _ = mp.whitened(TRUE, problem(s))

    def pred(x):
        xc = se3.transform_points(TRUE, x[None])[0]
        u = CAM.fx * xc[0] / xc[2] + CAM.cx
        return jnp.stack([u, u - CAM.fx * BASELINE / xc[2], CAM.fy * xc[1] / xc[2] + CAM.cy])

    for i in range(N):
        x = jnp.asarray(pw[i])
        r = np.where(valid[i], np.asarray(pred(x)) - obs[i], 0.0)
        np.testing.assert_allclose(np.asarray(e0[i]), r / sigma, rtol=1e-13, atol=1e-14)
        g = jax.jacfwd(lambda eps, x=x: pred(x * (1.0 + eps)))(0.0)
        g = np.where(valid[i], np.asarray(g), 0.0)
        cov = sigma**2 * np.eye(3) + s[i] ** 2 * np.outer(g, g)
        w, v = np.linalg.eigh(cov)
        np.testing.assert_allclose(np.asarray(e[i]), v @ ((v.T @ r) / np.sqrt(w)), rtol=1e-10,
                                   atol=1e-12)  # fmt: skip


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_depth_sigma_weights_uncertain_points_and_keeps_the_covariance_calibrated():
    """Points whose depth is off by N(0, s²) relative (s = 2-12 %, growing with depth as for
    stereo): with `depth_sigma` BA is the maximum-likelihood estimate, so its errors are
    smaller than with exact points, and its covariance matches their spread; without it the
    covariance is overconfident. Measured (500 draws, seed 3): error covariance trace 4.4e-5
    with depth_sigma against 6.9e-5 without (0.64); predicted / empirical trace 1.00 with it,
    0.49 without."""
    pw, uv, z = _scene()
    exact = np.stack([uv[:, 0], uv[:, 0] - 500.0 * BASELINE / z, uv[:, 1]], -1)
    rng = np.random.default_rng(3)
    s = 0.02 + 0.1 * (z - 3.0) / 12.0
    # Scaled about the origin of the points' frame (in the VO: the camera at frame k).
    noisy = pw[None] * (1.0 + s[None, :, None] * rng.normal(size=(DRAWS, N, 1)))
    obs = exact + rng.normal(size=(DRAWS, *exact.shape))
    mask = np.ones((DRAWS, N), bool)
    solve = _batched(True, None)
    start = _broadcast(TRUE, DRAWS)
    plain = solve(start, noisy, obs, mask, CAM)
    weighted = solve(start, noisy, obs, mask, CAM, depth_sigma=np.broadcast_to(s, (DRAWS, N)))
    assert np.all(weighted.status == mo.BAStatus.ok)
    err_w, err_p = _errors(weighted.pose), _errors(plain.pose)
    emp_w, emp_p = np.trace(np.cov(err_w.T)), np.trace(np.cov(err_p.T))
    assert emp_w < 0.75 * emp_p
    np.testing.assert_allclose(np.trace(np.asarray(weighted.covariance).mean(0)), emp_w, rtol=0.15)
    assert np.trace(np.asarray(plain.covariance).mean(0)) < 0.6 * emp_p

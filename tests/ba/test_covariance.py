"""Tests of msjax.ba.covariance: Gauss-Newton inverse, s² scaling, eigenvalue status, Hessian."""

import jax.numpy as jnp
import numpy as np

from msjax.ba import covariance as cv


def test_gauss_newton_matches_numpy_and_scaling(rng):
    j = rng.normal(size=(40, 6))
    e = rng.normal(size=40)
    w = rng.uniform(0.2, 1.0, 40)
    mask = np.ones(40, bool)
    mask[-5:] = False
    cov, st = cv.gauss_newton(j, e, weights=w, mask=mask)
    jm, wm, em = j[:35], w[:35], e[:35]
    ref = np.linalg.inv(jm.T @ (wm[:, None] * jm))
    assert st == cv.CovarianceStatus.ok
    # 1e-10 relative: Cholesky vs LU inverse of a well-conditioned 6x6 in float64.
    np.testing.assert_allclose(cov, ref, rtol=1e-10, atol=1e-14)
    cov_s, _ = cv.gauss_newton(j, e, weights=w, mask=mask, scale_by_residuals=True)
    s2 = np.sum(wm * em**2) / (35 - 6)
    np.testing.assert_allclose(cov_s, s2 * ref, rtol=1e-10, atol=1e-14)


def test_singular_and_nonfinite_give_status_never_nan(rng):
    j = rng.normal(size=(20, 6))
    j[:, 5] = j[:, 4]  # two identical columns: rank 5
    cov, st = cv.gauss_newton(j, np.zeros(20))
    assert st == cv.CovarianceStatus.singular
    np.testing.assert_array_equal(cov, cv.INVALID_VARIANCE * np.eye(6))
    cov, st = cv.from_information(np.full((6, 6), np.nan))
    assert st == cv.CovarianceStatus.not_symmetric and np.all(np.isfinite(cov))
    a = np.eye(3)
    a[0, 1] = 0.5
    assert cv.from_information(a)[1] == cv.CovarianceStatus.not_symmetric
    # Everything masked: zero information -> singular, finite.
    cov, st = cv.gauss_newton(j, np.zeros(20), mask=np.zeros(20, bool))
    assert st == cv.CovarianceStatus.singular and np.all(np.isfinite(cov))


def test_hessian_equals_gauss_newton_for_linear_residuals(rng):
    a = rng.normal(size=(30, 4))
    b = rng.normal(size=30)

    def cost(x):
        r = a @ x - b
        return 0.5 * jnp.sum(r * r)

    x = np.linalg.lstsq(a, b, rcond=None)[0]
    cov_h, st_h = cv.from_hessian(cost, x)
    cov_g, st_g = cv.gauss_newton(a, a @ x - b)
    assert st_h == st_g == cv.CovarianceStatus.ok
    # Linear residuals: the Hessian is exactly JᵀJ (1e-10: float64 autodiff + Cholesky).
    np.testing.assert_allclose(cov_h, cov_g, rtol=1e-10)


def test_conditioning_is_judged_after_jacobi_scaling():
    """Mixed units do not make a well-posed information singular: diag(1e4, 1e8) in float32
    (unscaled condition 1e4 > 1 / sqrt(eps32)) is valid and inverted to float32 accuracy; a
    rank-deficient matrix stays singular whatever its scaling."""
    a = np.diag([1e4, 1e8, 3e5]).astype(np.float32)
    a[0, 2] = a[2, 0] = 1e4  # correlation 0.18
    cov, st = cv.from_information(jnp.asarray(a))
    assert st == cv.CovarianceStatus.ok
    np.testing.assert_allclose(np.asarray(cov), np.linalg.inv(a.astype(np.float64)), rtol=1e-5)
    b = np.array([[1e4, 1e6, 0.0], [1e6, 1e8, 0.0], [0.0, 0.0, 1.0]])  # rows 1, 2 parallel
    assert cv.from_information(jnp.asarray(b))[1] == cv.CovarianceStatus.singular

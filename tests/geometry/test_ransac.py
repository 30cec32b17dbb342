"""Tests of msjax.geometry.ransac: eq. 13 and the batched P3P-RANSAC.

All RANSAC runs go through one compiled, vmapped function on batches of the same shape
(`_BATCH` problems of `_N` points), so the module compiles `pnp_ransac` once.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.geometry import so3
from msjax.geometry.camera import PinholeCamera
from msjax.geometry.ransac import (
    RansacResult,
    RansacStatus,
    achieved_confidence,
    pnp_ransac,
    required_iterations,
)

CAM = PinholeCamera(500.0, 500.0, 320.0, 240.0)
_BATCH, _N = 200, 200
# At most 128 hypotheses: at the measured inlier ratio (~0.43: 50% outliers, and 86% of 1 px
# noise inliers fall inside 2 px) eq. 13 asks for ~120 samples at p = 0.9999.
_HYP = 128


def _run(key, pw, px, cam, mask, thr, conf):
    return pnp_ransac(
        key, pw, px, cam, mask, num_hypotheses=_HYP, threshold_px=thr, confidence=conf
    )


_batched = jax.jit(jax.vmap(_run, in_axes=(0, 0, 0, None, 0, None, None)))


def _ransac(seed, pw, px, mask, thr=2.0, conf=0.9999) -> RansacResult:
    keys = jax.random.split(jax.random.key(seed), _BATCH)
    return _batched(keys, pw, px, CAM, mask, thr, conf)


def _problems(seed, *, outlier_ratio=0.5, noise_px=1.0):
    """`_BATCH` problems: points 2-20 m in front of CAM, the first `outlier_ratio` of each row
    replaced by pixels uniform over the 640x480 image. Returns (pw, px, R, t, mean depth)."""
    rng = np.random.default_rng(seed)
    rot = Rotation.random(_BATCH, random_state=seed).as_matrix()
    t = rng.normal(size=(_BATCH, 3)) * 2.0
    uv = rng.uniform([0.0, 0.0], [640.0, 480.0], (_BATCH, _N, 2))
    z = rng.uniform(2.0, 20.0, (_BATCH, _N))
    xc = np.stack([(uv[..., 0] - 320.0) / 500.0 * z, (uv[..., 1] - 240.0) / 500.0 * z, z], -1)
    pw = np.einsum("bji,bnj->bni", rot, xc - t[:, None, :])
    px = uv + noise_px * rng.normal(size=uv.shape)
    k = int(round(outlier_ratio * _N))
    px[:, :k] = rng.uniform([0.0, 0.0], [640.0, 480.0], (_BATCH, k, 2))
    return pw, px, rot, t, z.mean(axis=1)


def _errors(res: RansacResult, rot, t, depth):
    """Rotation error (deg) and translation error (% of the mean depth) per problem."""
    r = np.asarray(res.pose.rotation)
    rel = np.einsum("bji,bjk->bik", r, rot)
    rot_deg = np.degrees(np.linalg.norm(np.asarray(so3.log(rel)), axis=-1))
    trans_pct = 100.0 * np.linalg.norm(np.asarray(res.pose.translation) - t, axis=-1) / depth
    return rot_deg, trans_pct


def _succeeded(res: RansacResult):
    return np.asarray(res.status == RansacStatus.successful)


def _assert_failure_unmistakable(res: RansacResult, rows):
    np.testing.assert_array_equal(
        np.asarray(res.pose.rotation)[rows], np.broadcast_to(np.eye(3), (len(rows), 3, 3))
    )
    np.testing.assert_array_equal(np.asarray(res.pose.translation)[rows], 0.0)
    assert not np.asarray(res.inliers)[rows].any()
    np.testing.assert_array_equal(np.asarray(res.num_inliers)[rows], 0)


def _assert_finite(res: RansacResult):
    """No NaN anywhere; only `required_iterations` may be +inf (zero inliers)."""
    for leaf in jax.tree.leaves((res.pose, res.num_inliers, res.inlier_ratio, res.confidence)):
        assert np.isfinite(np.asarray(leaf)).all()
    req = np.asarray(res.required_iterations)
    assert not np.isnan(req).any() and np.all(np.isfinite(req) | (np.asarray(res.num_inliers) == 0))


def test_required_iterations_hand_values_and_edges():
    # ln(1 - 0.9999) / ln(1 - 0.5^3) = ln(1e-4) / ln(0.875) = -9.2103404 / -0.1335314 = 68.97509
    # (by hand, 7 digits, hence rel_tol 1e-6).
    assert math.isclose(float(required_iterations(0.5, 3, 0.9999)), 68.97509, rel_tol=1e-6)
    w = jnp.array([0.1, 0.3, 0.5, 0.7, 0.9])
    ref = np.log(1 - 0.99) / np.log(1 - np.asarray(w) ** 4)
    np.testing.assert_allclose(required_iterations(w, 4, 0.99), ref, rtol=1e-12)  # same formula
    assert float(required_iterations(1.0, 3, 0.9999)) == 1.0
    assert float(required_iterations(0.0, 3, 0.9999)) == np.inf
    assert float(required_iterations(0.5, 3, 1.0)) == np.inf
    # Batched over a (2, 3) grid, and jit-safe.
    grid = jnp.linspace(0.2, 0.9, 6).reshape(2, 3)
    out = jax.jit(required_iterations, static_argnums=1)(grid, 3, 0.9999)
    assert out.shape == (2, 3) and np.all(np.diff(np.asarray(out).ravel()) < 0)


def test_achieved_confidence_inverts_eq13():
    w = jnp.array([0.2, 0.5, 0.8])
    n = required_iterations(w, 3, 0.9999)
    np.testing.assert_allclose(achieved_confidence(w, 3, n), 0.9999, rtol=1e-12)
    assert float(achieved_confidence(1.0, 3, 1)) == 1.0
    assert float(achieved_confidence(0.0, 3, 100)) == 0.0
    assert float(achieved_confidence(0.5, 3, 0)) == 0.0
    # 1 - (7/8)^256 by hand.
    assert math.isclose(float(achieved_confidence(0.5, 3, 256)), 1 - 0.875**256, rel_tol=1e-12)


def test_status_enumeration_messages():
    assert RansacStatus.successful.message == ""
    assert "min_inliers" in RansacStatus.no_consensus.message
    assert "valid" in RansacStatus.too_few_points.message


@pytest.mark.slow  # ~25 s: the acceptance study (many seeded problems)
def test_acceptance_50pct_outliers():
    # The acceptance bar: rotation < 0.5 deg and translation < 1% of the mean depth in > 99%
    # of 200 seeded trials (1 px noise, 50% outliers, 200 points).
    pw, px, rot, t, depth = _problems(1)
    res = _ransac(0, pw, px, np.ones((_BATCH, _N), bool))
    rot_deg, trans_pct = _errors(res, rot, t, depth)
    good = _succeeded(res) & (rot_deg < 0.5) & (trans_pct < 1.0)
    assert good.mean() > 0.99, (good.mean(), np.sort(rot_deg)[-3:], np.sort(trans_pct)[-3:])
    # Inliers are mostly the true inliers (outliers are the first half); a uniform outlier lands
    # within 2 px of its prediction with probability pi 2² / (640 480) ~ 4e-5.
    inl = np.asarray(res.inliers)
    assert inl[:, : _N // 2].sum() <= 5
    # At sigma = 1 px, |e|² < 4 px² holds for 1 - exp(-2) = 86% of true inliers.
    assert 0.80 < inl[:, _N // 2 :].mean() < 0.92
    np.testing.assert_array_equal(np.asarray(res.num_inliers), inl.sum(1))
    ratio = inl.sum(1) / _N
    np.testing.assert_allclose(np.asarray(res.inlier_ratio), ratio, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(res.required_iterations), np.log(1e-4) / np.log(1 - ratio**3), rtol=1e-9
    )
    drawn = np.asarray(res.num_samples)
    np.testing.assert_allclose(np.asarray(res.confidence), 1 - (1 - ratio**3) ** drawn, rtol=1e-9)
    # Adaptive termination in chunks of 32: eq. 13 asks for ~120 samples here, so most
    # problems draw all 128.
    assert np.all(drawn % 32 == 0) and drawn.min() >= 32 and drawn.max() == _HYP
    assert np.median(drawn) >= 96
    # With 10% outliers the search stops early. Termination uses the best minimal-sample
    # pose's inliers, before refinement: a pose from 3 noisy points keeps fewer points within
    # 2 px than the refined one, so eq. 13 asks for 20-60 samples rather than the ~15 of the
    # final ratio.
    pw10, px10, rot10, t10, depth10 = _problems(4, outlier_ratio=0.1)
    res10 = _ransac(0, pw10, px10, np.ones((_BATCH, _N), bool))
    drawn10 = np.asarray(res10.num_samples)
    assert np.median(drawn10) <= 64 and drawn10.max() < _HYP
    rot_deg, trans_pct = _errors(res10, rot10, t10, depth10)
    assert np.all(_succeeded(res10) & (rot_deg < 0.5) & (trans_pct < 1.0))
    # A different threshold and confidence are traced values: same compiled function.
    _ransac(0, pw, px, np.ones((_BATCH, _N), bool), thr=3.0, conf=0.99)
    assert _batched._cache_size() == 1


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_all_outliers_fail():
    pw, px, *_ = _problems(2, outlier_ratio=1.0)
    res = _ransac(1, pw, px, np.ones((_BATCH, _N), bool))
    assert not _succeeded(res).any()
    assert np.all(np.asarray(res.status == RansacStatus.no_consensus))
    _assert_failure_unmistakable(res, np.arange(_BATCH))


def test_masks_too_few_points_degenerate_and_nan_inputs():
    pw, px, rot, t, depth = _problems(3, outlier_ratio=0.2, noise_px=0.5)
    mask = np.ones((_BATCH, _N), bool)
    # Rows 0-2: fewer than 4 valid points (0, 1, 3).
    for row, valid in enumerate([0, 1, 3]):
        mask[row] = False
        mask[row, _N - valid :] = True
    # Rows 3-5: 9 valid points (< min_inliers = 10) is also too few.
    mask[3:6] = False
    mask[3:6, -9:] = True
    # Rows 10-49: the good second half of the points is masked out; they would all fit.
    mask[10:50, _N // 2 + 20 :] = False
    # Row 50: all points identical. Row 51: all points on one line (pixels consistent with it).
    pw[50] = pw[50, :1]
    line = np.linspace(-1.0, 1.0, _N)[:, None] * np.array([[1.0, 0.5, 0.2]])
    pw[51] = line + pw[51, :1]
    xc = pw[51] @ rot[51].T + t[51]
    px[51] = xc[:, :2] / xc[:, 2:] * 500.0 + np.array([320.0, 240.0])
    # Row 52: NaN and inf inputs in some slots are treated as invalid.
    pw[52, :5] = np.nan
    px[52, 5:10] = np.inf
    res = _ransac(2, pw, px, mask)
    _assert_finite(res)
    status = np.asarray(res.status)
    too_few = RansacStatus.too_few_points
    assert np.all(status[:6] == too_few)
    _assert_failure_unmistakable(res, np.arange(6))
    assert np.all(np.asarray(res.num_samples)[:6] == 0)  # nothing drawn for them
    inl = np.asarray(res.inliers)
    assert not (inl & ~mask).any()  # masked-out points are never inliers
    assert _succeeded(res)[10:50].all()
    assert not _succeeded(res)[50:52].any()
    _assert_failure_unmistakable(res, np.array([50, 51]))
    assert _succeeded(res)[52] and not inl[52, :10].any()
    # The untouched rows still meet the accuracy bar.
    rot_deg, trans_pct = _errors(res, rot, t, depth)
    rows = np.r_[10:50, 52:_BATCH]
    assert np.mean((rot_deg[rows] < 0.5) & (trans_pct[rows] < 1.0)) > 0.99


def test_argument_errors(unchecked):
    with unchecked(), pytest.raises(ValueError, match="pixels"):
        pnp_ransac(jax.random.key(0), jnp.zeros((5, 3)), jnp.zeros((5, 3)), CAM, jnp.ones(5, bool))
    with unchecked(), pytest.raises(ValueError, match="mask"):
        pnp_ransac(jax.random.key(0), jnp.zeros((5, 3)), jnp.zeros((5, 2)), CAM, jnp.ones(4, bool))


def test_minimal_samples_are_distinct_valid_and_uniform():
    from msjax.geometry.ransac import _minimal_samples

    mask = np.zeros(_N, bool)
    valid = np.array([3, 17, 18, 40, 99, 100, 150, 151, 152, 199])
    mask[valid] = True
    idx = np.asarray(jax.jit(_minimal_samples, static_argnums=2)(jax.random.key(0), mask, 30000))
    assert mask[idx].all()
    assert np.all((idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2]))
    # Each of the 10 valid points is in a triple with probability 3/10; 90000 picks give a
    # binomial standard deviation of sqrt(9e4 * 0.1 * 0.9) / 9e4 = 1e-3 on each frequency 0.1,
    # so 5e-3 is a 5-sigma band.
    freq = np.bincount(idx.ravel(), minlength=_N)[valid] / idx.size
    np.testing.assert_allclose(freq, 0.1, atol=5e-3)
    # Each ordered position is uniform too (no bias from the skip-past-earlier-picks mapping).
    for k in range(3):
        np.testing.assert_allclose(
            np.bincount(idx[:, k], minlength=_N)[valid] / len(idx), 0.1, atol=1e-2
        )


@pytest.mark.slow  # ~20 s: the acceptance study again in float32 (its own compiles)
def test_float32_acceptance():
    # float32 inputs give float32 outputs and still meet the acceptance bar (the bar is ~10x
    # looser than the float64 errors, so float32 rounding in P3P and GN does not matter).
    pw, px, rot, t, depth = _problems(4)
    res = _ransac(3, pw.astype(np.float32), px.astype(np.float32), np.ones((_BATCH, _N), bool))
    assert res.pose.rotation.dtype == jnp.float32
    rot_deg, trans_pct = _errors(res, rot, t, depth)
    assert np.mean(_succeeded(res) & (rot_deg < 0.5) & (trans_pct < 1.0)) > 0.99


@pytest.mark.slow  # 29 s of compilation: the default suite keeps under its 8-minute target
def test_gradient_flows_through_the_refinement_not_the_search():
    # The hypothesis search and the refinement's iterations are discrete or carry no gradient;
    # the pose's derivative w.r.t. the pixels is that of the least-squares optimum on the
    # (locally fixed) inlier set (implicit function theorem). It is the derivative of the whole
    # function where that optimum is what the function returns: its refinement converges to
    # rounding (tests/geometry/test_pnp.py, test_refine_converges_to_rounding_not_to_sqrt_eps),
    # so central differences at 1e-5 px see rounding ~1e-15 m / 1e-5 = 1e-10 m/px and truncation
    # ~(1e-5)² relative, against derivatives of ~1e-3 m/px: 1e-5 relative is a margin of ~100.
    # (Before the refinement kept its sub-sqrt(eps) steps it stalled at ~1e-10 m, a point set by
    # the processor's rounding, and this comparison was off by up to 0.3 %.)
    pw, px, *_ = _problems(5, outlier_ratio=0.2, noise_px=0.5)
    pw, px = pw[0, :60], px[0, :60]
    mask = np.ones(60, bool)

    def f(p):
        res = pnp_ransac(jax.random.key(0), pw, p, CAM, mask, num_hypotheses=64)
        return res.pose.translation, res.inliers

    jac, inliers = jax.jit(jax.jacrev(f, has_aux=True))(jnp.asarray(px))
    jac, inliers = np.asarray(jac), np.asarray(inliers)  # (3, 60, 2), (60,)
    assert np.all(np.isfinite(jac)) and np.abs(jac).max() > 0
    # Outliers (the first 40 of these 60 points) are not fitted: exactly zero derivative.
    assert inliers[40:].sum() >= 15 and not inliers[:40].any()
    np.testing.assert_array_equal(jac[:, :40], 0.0)
    f_jit = jax.jit(lambda p: f(p)[0])
    eps = 1e-5
    for i, c in [(30, 0), (45, 1), (50, 1), (59, 0)]:
        d = np.zeros_like(px)
        d[i, c] = eps
        fd = (np.asarray(f_jit(px + d)) - np.asarray(f_jit(px - d))) / (2 * eps)
        np.testing.assert_allclose(jac[:, i, c], fd, rtol=1e-5, atol=1e-10)

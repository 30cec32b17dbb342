"""Tests of msjax.nets.losses against float64 numpy references, at the degenerate points too."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.nets import losses

# Module-level jitted entry points: one compile per shape, shared by the tests (eager dispatch
# compiles every primitive separately and costs seconds on this CPU).
_ssim = jax.jit(losses.ssim, static_argnames=("data_range", "window", "sigma"))
_ssim_grad = jax.jit(jax.grad(losses.ssim, argnums=(0, 1)))
_pose_loss = jax.jit(losses.pose_loss)
_pose_grad = jax.jit(jax.grad(losses.pose_loss))
_bce = jax.jit(losses.balanced_bce)
_bce_grad = jax.jit(jax.grad(losses.balanced_bce))
_epe = jax.jit(jax.value_and_grad(losses.endpoint_error))


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree_util.tree_leaves(tree))


# ---------------------------------------------------------------- pose loss


def test_pose_loss_value_and_gradient(rng):
    pred = rng.normal(size=(5, 6))
    target = rng.normal(size=(5, 6))
    d = pred - target
    ref = np.mean(np.linalg.norm(d[:, :3], axis=1) + 2.0 * np.linalg.norm(d[:, 3:], axis=1))
    value = _pose_loss(pred, target, 2.0)
    assert value.dtype == jnp.float32 and value.shape == ()
    # float32 evaluation of O(1) numbers: 1e-6 relative.
    np.testing.assert_allclose(float(value), ref, rtol=1e-6)
    # Analytic gradient: unit error directions / n, the rotation part scaled by λ.
    g = np.asarray(_pose_grad(pred, target, 2.0))
    gt = d[:, :3] / np.linalg.norm(d[:, :3], axis=1, keepdims=True) / 5
    gr = 2.0 * d[:, 3:] / np.linalg.norm(d[:, 3:], axis=1, keepdims=True) / 5
    np.testing.assert_allclose(g, np.concatenate([gt, gr], axis=1), atol=1e-6)


def test_pose_loss_gradient_at_zero_error(unchecked):
    target = jnp.array([[0.1, -0.2, 0.3, 0.01, 0.0, -0.02]], jnp.float32)
    # Exactly zero error in the translation, nonzero in rotation, and both zero.
    half = target.at[0, 3].add(0.5)
    g_zero = _pose_grad(target, target, 2.0)
    g_half = _pose_grad(half, target, 2.0)
    assert float(_pose_loss(target, target, 2.0)) == 0.0
    np.testing.assert_array_equal(np.asarray(g_zero), 0.0)
    assert _finite(g_half)
    np.testing.assert_allclose(np.asarray(g_half[0]), [0, 0, 0, 2.0, 0, 0], atol=1e-7)
    et, er = losses.vector_errors(half, target)
    np.testing.assert_allclose([float(et[0]), float(er[0])], [0.0, 0.5], atol=1e-7)
    with unchecked(), pytest.raises(ValueError, match="pred and target"):
        losses.pose_loss(jnp.zeros((2, 6)), jnp.zeros((2, 3)), 2.0)


def test_pose_terms_and_metrics(rng):
    pred = rng.normal(size=(4, 6))
    target = rng.normal(size=(4, 6))
    d = pred - target
    et, er = np.linalg.norm(d[:, :3], axis=1), np.linalg.norm(d[:, 3:], axis=1)
    total, terms = losses.pose_terms(pred, target, 15.0)
    assert float(total) == float(losses.pose_loss(pred, target, 15.0)) == float(terms["pose"])
    metrics = losses.pose_metrics(pred, target)
    got = [terms["pose_t"], terms["pose_r"], metrics["pose_error_t"], metrics["pose_error_r"],
           metrics["zero_motion_t"], metrics["zero_motion_r"]]  # fmt: skip
    want = [et.mean(), er.mean(), et.mean(), er.mean(),
            np.linalg.norm(target[:, :3], axis=1).mean(),
            np.linalg.norm(target[:, 3:], axis=1).mean()]  # fmt: skip
    # float32 evaluation of O(1) numbers: 1e-6 relative.
    np.testing.assert_allclose([float(g) for g in got], want, rtol=1e-6)
    assert all(g.dtype == jnp.float32 and g.shape == () for g in got)
    with_loss = losses.pose_metrics(pred, target, 15.0)
    assert set(with_loss) == {"pose", *metrics} and float(with_loss["pose"]) == float(total)


def test_motion_baselines(rng):
    # Zero motion and the training set's mean motion, on held-out targets: the errors of those
    # two constant predictions, as pose_metrics measures errors.
    train, valid = rng.normal(size=(20, 6)) + 1.0, rng.normal(size=(5, 6))
    got = losses.motion_baselines(train, valid)
    mean = train.mean(axis=0)
    want = {"zero_motion_t": np.linalg.norm(valid[:, :3], axis=1).mean(),
            "zero_motion_r": np.linalg.norm(valid[:, 3:], axis=1).mean(),
            "mean_motion_t": np.linalg.norm(valid[:, :3] - mean[:3], axis=1).mean(),
            "mean_motion_r": np.linalg.norm(valid[:, 3:] - mean[3:], axis=1).mean()}  # fmt: skip
    assert set(got) == set(want)
    for k, v in want.items():
        assert isinstance(got[k], float)
        np.testing.assert_allclose(got[k], v, rtol=1e-6)
    metrics = losses.pose_metrics(np.zeros((5, 6)), valid)
    np.testing.assert_allclose(got["zero_motion_t"], float(metrics["pose_error_t"]), rtol=1e-6)


# ---------------------------------------------------------------- SSIM


def _box_mean(a: np.ndarray, k: int) -> np.ndarray:
    """Valid-region box filter mean by explicit window sums (independent of any convolution)."""
    h, w = a.shape
    out = np.empty((h - k + 1, w - k + 1))
    for i in range(h - k + 1):
        for j in range(w - k + 1):
            out[i, j] = a[i : i + k, j : j + k].mean()
    return out


def _ssim_reference(x: np.ndarray, y: np.ndarray, k: int = 7, data_range: float = 1.0):
    """scikit-image's default SSIM (uniform window, sample covariance), cropped, in float64."""
    n = k * k
    cov = n / (n - 1)
    ux, uy = _box_mean(x, k), _box_mean(y, k)
    vx = cov * (_box_mean(x * x, k) - ux**2)
    vy = cov * (_box_mean(y * y, k) - uy**2)
    vxy = cov * (_box_mean(x * y, k) - ux * uy)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux**2 + uy**2 + c1) * (vx + vy + c2))
    return s.mean()


def test_ssim_matches_reference(rng):
    x = rng.uniform(size=(12, 14))
    y = np.clip(x + 0.2 * rng.normal(size=x.shape), 0.0, 1.0)
    # float32 moments of [0, 1] data over 49-pixel windows: 1e-5 absolute on SSIM in [-1, 1].
    np.testing.assert_allclose(float(_ssim(x, y)), _ssim_reference(x, y), atol=1e-5)
    np.testing.assert_allclose(
        float(_ssim(x * 255, y * 255, data_range=255.0, window=5)),
        _ssim_reference(x * 255, y * 255, k=5, data_range=255.0),
        atol=1e-5,
    )
    # Leading axes: a (C, h, w) stack averages the per-channel maps.
    both = losses.ssim_map(np.stack([x, y]), np.stack([y, y]))
    assert both.shape == (2, 6, 8)
    np.testing.assert_allclose(float(jnp.mean(both[0])), _ssim_reference(x, y), atol=1e-5)
    np.testing.assert_allclose(np.asarray(both[1]), 1.0, atol=1e-5)


def test_ssim_gaussian_window_identity_and_range(rng):
    x = rng.uniform(size=(12, 14))
    # Gaussian window (Wang et al. 2004: sigma 1.5, 11 px): identity gives 1 up to float32.
    np.testing.assert_allclose(float(_ssim(x, x, window=11, sigma=1.5)), 1.0, atol=1e-6)
    s = float(_ssim(x, 1.0 - x, window=11, sigma=1.5))
    assert -1.0 <= s < 0.0  # anti-correlated images


def test_ssim_stable_on_constant_and_zero_images():
    grad = _ssim_grad
    zero = jnp.zeros((12, 14))
    a, b = 0.3 * jnp.ones((12, 14)), 0.7 * jnp.ones((12, 14))
    assert float(_ssim(zero, zero)) == pytest.approx(1.0, abs=1e-6)
    assert _finite(grad(zero, zero))
    assert _finite(grad(a, b))
    # Constant images: zero variances, so SSIM = (2ab + C1) / (a² + b² + C1) exactly.
    c1 = 0.01**2
    expect = (2 * 0.3 * 0.7 + c1) / (0.3**2 + 0.7**2 + c1)
    assert float(_ssim(a, b)) == pytest.approx(expect, abs=1e-6)
    assert float(_ssim(zero, b)) == pytest.approx(c1 / (0.49 + c1), abs=1e-6)
    assert _finite(grad(zero, b))


def test_ssim_gradient_matches_finite_difference(rng):
    x = jnp.asarray(rng.uniform(size=(12, 14)), jnp.float32)
    y = jnp.asarray(rng.uniform(size=(12, 14)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(12, 14)), jnp.float32)
    g = _ssim_grad(x, y)[0]
    h = 1e-2
    fd = (_ssim(x + h * v, y) - _ssim(x - h * v, y)) / (2 * h)
    # Central difference: O(h²) truncation plus float32 rounding ~1e-7 / h: 2 % relative.
    np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=2e-2)


def test_ssim_bad_arguments(unchecked):
    with pytest.raises(ValueError, match="window"):
        losses.ssim(jnp.zeros((5, 5)), jnp.zeros((5, 5)), window=7)
    with pytest.raises(ValueError, match="window"):
        losses.ssim(jnp.zeros((8, 8)), jnp.zeros((8, 8)), window=4)
    with unchecked(), pytest.raises(ValueError, match="same shape"):
        losses.ssim(jnp.zeros((8, 8)), jnp.zeros((8, 9)))
    with pytest.raises(ValueError, match="data_range"):
        losses.ssim(jnp.zeros((8, 8)), jnp.zeros((8, 8)), data_range=0.0)


# ---------------------------------------------------------------- balanced BCE


def test_balanced_bce_matches_hed_formula(rng):
    logits = rng.normal(size=(6, 7)) * 3
    labels = rng.uniform(size=(6, 7)) < 0.15
    mask = rng.uniform(size=(6, 7)) < 0.9
    lv, yv = logits[mask], labels[mask]
    beta = np.sum(~yv) / yv.size
    p = 1 / (1 + np.exp(-lv))
    ref = -(beta * np.sum(np.log(p[yv])) + (1 - beta) * np.sum(np.log(1 - p[~yv]))) / yv.size
    # float32 log-sigmoids of |logit| < 15: 1e-5 relative.
    np.testing.assert_allclose(float(_bce(logits, labels, mask)), ref, rtol=1e-5)
    full = float(losses.balanced_bce(logits, labels.astype(np.float64)))
    assert np.isfinite(full) and full > 0


def test_balanced_bce_stable_and_degenerate(unchecked):
    labels = jnp.array([[True, False], [False, False]])
    huge = jnp.array([[100.0, -100.0], [-100.0, -100.0]])
    # Confident and right: loss ~ exp(-100), finite, gradient finite.
    assert 0.0 <= float(_bce(huge, labels)) < 1e-30
    assert _finite(_bce_grad(-huge, labels))
    # Confident and wrong: ~100 per element, no overflow (log-sigmoid, not log(sigmoid)).
    wrong = float(_bce(-huge, labels))
    assert 30.0 < wrong < 100.0
    # Only one class present: HED's weight of that class is 0; no valid element: 0.
    assert float(_bce(huge, jnp.zeros((2, 2), bool))) == 0.0
    none = jnp.zeros((2, 2), bool)
    assert float(_bce(huge, labels, none)) == 0.0
    assert _finite(_bce_grad(huge, labels, none))
    with unchecked(), pytest.raises(ValueError, match="mask"):
        losses.balanced_bce(huge, labels, jnp.ones((2,), bool))


# ---------------------------------------------------------------- KL


def test_gaussian_kl_closed_form_vs_monte_carlo(rng):
    mu = np.array([0.5, -1.0, 0.0])
    logvar = np.array([0.2, -0.5, 0.7])
    kl = float(losses.gaussian_kl(mu, logvar))
    std = np.exp(0.5 * logvar)
    z = mu + std * rng.normal(size=(200_000, 3))
    log_q = -0.5 * (((z - mu) / std) ** 2 + logvar + np.log(2 * np.pi))
    log_p = -0.5 * (z**2 + np.log(2 * np.pi))
    samples = np.sum(log_q - log_p, axis=1)
    # Monte-Carlo estimate within 4 standard errors (false-failure odds ~6e-5).
    se = samples.std() / np.sqrt(samples.size)
    assert abs(kl - samples.mean()) < 4 * se
    assert float(losses.gaussian_kl(np.zeros(4), np.zeros(4))) == 0.0
    # batch_dims=1 averages per-sample sums over the batch.
    both = losses.gaussian_kl(np.stack([mu, 0 * mu]), np.stack([logvar, 0 * logvar]), batch_dims=1)
    np.testing.assert_allclose(float(both), kl / 2, rtol=1e-6)
    with pytest.raises(ValueError, match="batch_dims"):
        losses.gaussian_kl(mu, logvar, batch_dims=2)


# ---------------------------------------------------------------- end-point error and MSE


def test_endpoint_error_masked(rng):
    pred = rng.normal(size=(2, 2, 4, 5))
    flow = rng.normal(size=(2, 2, 4, 5))
    valid = rng.uniform(size=(2, 4, 5)) < 0.6
    err = np.linalg.norm(pred - flow, axis=1)
    # float32 norms of O(1) values: 1e-6 relative.
    np.testing.assert_allclose(
        float(losses.endpoint_error(pred, flow, valid)), err[valid].mean(), rtol=1e-6
    )
    np.testing.assert_allclose(float(losses.endpoint_error(pred, flow)), err.mean(), rtol=1e-6)


def test_endpoint_error_degenerate(unchecked):
    flow = jnp.ones((2, 3, 3))
    none = jnp.zeros((3, 3), bool)
    epe = _epe
    value, g = epe(flow + 1.0, flow, none)
    assert float(value) == 0.0 and _finite(g) and not np.any(np.asarray(g))
    value, g = epe(flow, flow, jnp.ones((3, 3), bool))
    assert float(value) == 0.0 and _finite(g)
    with unchecked(), pytest.raises(ValueError, match="valid"):
        losses.endpoint_error(flow, flow, jnp.ones((2, 3, 3), bool))
    with unchecked(), pytest.raises(ValueError, match="flow"):
        losses.endpoint_error(jnp.ones((3, 3, 3)), jnp.ones((3, 3, 3)))


def test_mse(rng):
    x, y = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
    np.testing.assert_allclose(float(losses.mse(x, y)), np.mean((x - y) ** 2), rtol=1e-6)

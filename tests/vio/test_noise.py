"""Tests of msjax/vio/noise.py (the VO measurement-noise models) and of their place in
`VioParams` and `msjax.vio.tune` (no BA here: the graph's own tests are in test_graph.py)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.vio import noise, tune
from msjax.vio import params as vp


def _spd(rng, scale=1e-4):
    a = rng.normal(size=(6, 6))
    return scale * (a @ a.T + 6 * np.eye(6))


def _features(rng, m):
    f = rng.normal(size=(m, noise.NUM_FEATURES))
    f[:, -4:] = 0.0
    f[:, -4] = 1.0  # all visible: the one-hot columns have zero spread
    return f


def test_an_initialised_model_is_the_hessian_covariance_and_stays_positive_definite():
    """Zero last layer: R' = R exactly. After a random change of every weight R' = D R D with D
    diagonal and positive: symmetric, positive definite, correlations kept, the log factors
    bounded by max_log_factor."""
    rng = np.random.default_rng(0)
    feats = _features(rng, 50)
    model = noise.HeteroscedasticNoise.init(jax.random.key(1), feats, width=8, depth=2)
    r = jnp.asarray(_spd(rng))
    np.testing.assert_array_equal(model(jnp.asarray(feats[0]), r), r)
    # Constant columns keep scale 1 (no division by zero); the others are standardised.
    np.testing.assert_array_equal(np.asarray(model.feature_std)[-4:], 1.0)
    np.testing.assert_allclose(np.asarray(model.feature_mean)[:4], feats[:, :4].mean(0))
    big = jax.tree.map(lambda x: x + 50.0 * jnp.ones_like(x) if eqx.is_inexact_array(x) else x,
                       model.layers)  # fmt: skip
    changed = eqx.tree_at(lambda m: m.layers, model, big)
    u = np.asarray(changed.log_factors(jnp.asarray(feats[0])))
    assert np.all(np.abs(u) <= noise.MAX_LOG_FACTOR) and np.all(np.abs(u) > 1.0)
    out = np.asarray(changed(jnp.asarray(feats[0]), r))
    np.testing.assert_allclose(out, out.T, rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(out) > 0)
    d = np.exp(0.5 * np.repeat(u, 3))
    np.testing.assert_allclose(out, np.asarray(r) * np.outer(d, d), rtol=1e-12)
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    np.testing.assert_allclose(corr(out), corr(np.asarray(r)), rtol=1e-10)
    # Inflation only: the same factors floored at 1 (u >= 0).
    import dataclasses

    down = eqx.tree_at(lambda m: m.layers[-1].bias, model, jnp.asarray([-3.0, -1.0]))
    floored = dataclasses.replace(down, inflate_only=True)
    f0 = jnp.asarray(feats[0])
    assert np.all(np.asarray(down.log_factors(f0)) < 0)
    np.testing.assert_array_equal(np.asarray(floored.log_factors(f0)), 0.0)
    np.testing.assert_array_equal(floored(f0, r), r)


def test_features_are_finite_named_and_differentiable():
    """`pair_features` gives NUM_FEATURES finite values in FEATURES' order (the modality as
    one-hot, the covariance diagonal as logs) and a finite gradient w.r.t. the covariance,
    even with two equal eigenvalues (why the features hold no eigenvalues)."""
    rng = np.random.default_rng(1)
    r = jnp.asarray(np.diag([1e-4, 1e-4, 2e-4, 1e-6, 1e-6, 3e-6]))  # repeated eigenvalues
    z = jnp.asarray(rng.normal(size=6) * 1e-2)
    pts = jnp.asarray(np.c_[rng.normal(size=(40, 2)), rng.uniform(2, 8, size=40)])
    inl = jnp.asarray(np.arange(40) < 30)
    mask = jnp.ones(40, bool)

    def f(cov):
        return noise.pair_features(z, cov, inl, mask, pts, jnp.asarray(12.0), jnp.asarray(28),
                                   jnp.asarray([0.05, 0.2]), "thermal")  # fmt: skip

    out = np.asarray(f(r))
    assert out.shape == (noise.NUM_FEATURES,) and np.all(np.isfinite(out))
    named = dict(zip(noise.FEATURES, out, strict=True))
    assert named["is_thermal"] == 1.0 and named["is_visible"] == 0.0
    np.testing.assert_allclose(named["log_inliers"], np.log(31.0))
    np.testing.assert_allclose(named["inlier_ratio"], 30 / 40)
    np.testing.assert_allclose(named["ba_inlier_ratio"], 28 / 30)
    np.testing.assert_allclose(named["log_var_tz"], np.log(2e-4))
    np.testing.assert_allclose(named["log_det"], np.mean(np.log(np.diag(r))), rtol=1e-12)
    g = jax.grad(lambda c: jnp.sum(f(c) ** 2))(r)
    assert np.all(np.isfinite(np.asarray(g)))


def test_image_statistics_do_not_depend_on_the_dtype_scale():
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 1, size=(240, 320))
    a = noise.image_statistics((img * 255).astype(np.uint8))
    b = noise.image_statistics((img * 255).astype(np.uint16) * 256)
    np.testing.assert_allclose(a, b, rtol=1e-9)
    flat = noise.image_statistics(np.full((240, 320), 7, np.uint8))
    assert flat == (0.0, 0.0)


def test_params_with_a_noise_model_save_load_and_describe_it(tmp_path):
    """The network travels in the parameter file: `load` rebuilds its structure from the
    header and gives bit-identical weights; `as_dict` names it."""
    rng = np.random.default_rng(3)
    model = noise.HeteroscedasticNoise.init(jax.random.key(2), _features(rng, 20), width=4)
    model = eqx.tree_at(lambda m: m.layers[-1].bias, model, jnp.asarray([0.3, -0.2]))
    p = vp.for_source("msjax.data.synthetic").replace(vo_noise=model)
    path = vp.save(tmp_path / "p.eqx", p)
    q = vp.load(path)
    assert q.vo_noise is not None and q.vo_noise.config() == model.config()
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(q), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert p.as_dict()["vo_noise"] == {"model": "heteroscedastic", "width": 4, "depth": 2,
                                       "max_log_factor": noise.MAX_LOG_FACTOR,
                                       "inflate_only": False}  # fmt: skip
    # The floor travels too.
    floor = noise.HeteroscedasticNoise.init(jax.random.key(2), width=4, inflate_only=True)
    q = vp.load(vp.save(tmp_path / "floor.eqx", p.replace(vo_noise=floor)))
    assert q.vo_noise is not None and q.vo_noise.inflate_only
    assert vp.for_source("msjax.data.synthetic").as_dict()["vo_noise"] is None
    # Without a model the file is as before and loads without one.
    assert vp.load(vp.save(tmp_path / "plain.eqx", vp.for_source("euroc"))).vo_noise is None


def test_trainable_marks_exactly_the_chosen_groups():
    rng = np.random.default_rng(4)
    model = noise.HeteroscedasticNoise.init(jax.random.key(3), _features(rng, 10), width=4)
    p = vp.for_source("msjax.data.synthetic").replace(vo_noise=model)
    spec = tune.trainable(p, ("network", "scale"))
    assert spec.log_vo_variance_scale is True and spec.log_initial_sigma is False
    assert not any(jax.tree.leaves(spec.imu_noise))
    # Every weight and bias of the network (all its leaves are arrays).
    marks = jax.tree.leaves(spec.vo_noise.layers)
    arrays = [eqx.is_inexact_array(x) for x in jax.tree.leaves(model.layers)]
    assert marks == arrays and all(arrays) and len(arrays) == 6
    assert spec.vo_noise.feature_mean is False and spec.vo_noise.feature_std is False
    with pytest.raises(ValueError, match="groups must be among"):
        tune.trainable(p, ("gate",))
    with pytest.raises(ValueError, match="needs params.vo_noise"):
        tune.trainable(vp.for_source("euroc"), ("network",))


def test_vo_nll_is_the_gaussian_likelihood_of_the_errors_against_the_true_motions():
    """`graph.vo_nll` on a straight 3-frame path: the true body motions from the ground truth,
    a known error and covariance give 0.5 (eᵀR⁻¹e + log det R) per measured row, and an
    unmeasured row counts for nothing."""
    from msjax.filters.state import make_state
    from msjax.geometry import quaternion
    from msjax.vio import graph

    yaw = jnp.asarray([0.0, 0.1, 0.3])
    quats = quaternion.exp(jnp.stack([jnp.zeros(3), jnp.zeros(3), yaw], axis=-1))
    pos = jnp.asarray([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.5, 0.0]])
    batch = graph.VioBatch(
        jnp.full(4, 0.1), jnp.zeros((4, 3)), jnp.zeros((4, 3)), jnp.asarray([1, 3]), (),
        make_state(pos[0], quats[0]), pos, quats, jnp.asarray([0.0, 0.2, 0.4]),
    )  # fmt: skip
    truth = np.asarray(graph.true_motions(batch))
    np.testing.assert_allclose(truth[0], [1.0, 0, 0, 0, 0, 0.1], atol=1e-12)
    r1 = np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    np.testing.assert_allclose(truth[1, :2], r1.T @ [1.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(truth[1, 3:], [0, 0, 0.2], atol=1e-12)
    err = np.array([0.01, -0.02, 0.0, 0.0, 0.0, 0.003])
    z = jnp.asarray((truth + err)[:, None])  # (2, 1, 6): the same error on both pairs
    sig = np.array([0.02, 0.02, 0.02, 0.01, 0.01, 0.01])
    cov = jnp.asarray(np.broadcast_to(np.diag(sig**2), (2, 1, 6, 6)))
    measured = jnp.asarray([[True], [False]])
    want = 0.5 * (np.sum((err / sig) ** 2) + np.sum(np.log(sig**2)))
    np.testing.assert_allclose(float(graph.vo_nll(z, cov, measured, batch)), want, rtol=1e-9)

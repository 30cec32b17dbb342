"""Tests of msjax/vio/graph.py: the one differentiable graph, parameters → BA → ESKF → loss.

All in the slow pass: preparing the batch and compiling the graph take about 75 s of one core
(BA's while loops under `lax.map`), which the default suite's 8-minute budget cannot hold.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.data import synthetic
from msjax.filters import eskf
from msjax.vio import graph, noise, pipeline, tune
from msjax.vio import params as vp

_ESTIMATE = jax.jit(graph.estimate)
_LOSS = jax.jit(graph.loss, static_argnames=("kind",))
_GRAD = jax.jit(jax.grad(graph.loss), static_argnames=("kind",))


@pytest.fixture(scope="module")
def seq():
    # The sequence of tests/vio/test_pipeline.py (its front-end and VO compile are shared).
    return synthetic.sequence("traj1-none-empty", duration=1.5, resolution=(320, 240))


@pytest.fixture(scope="module")
def visible(seq):
    return graph.prepare_batch(seq, "visible")


@pytest.mark.slow
def test_estimate_is_msjax_runs_ekf(seq, visible):
    """At the default parameters the graph is `msjax run`'s EKF: the same BA from the same
    RANSAC pose and inliers, the same measurements and filter (observed: equal to 4e-16 m)."""
    params = vp.for_sequence(seq)
    est = _ESTIMATE(params, visible)
    ekf = pipeline.run_sequence(seq, ["visible"], progress=False)["trajectories"]["visible"]["ekf"]
    np.testing.assert_allclose(est.positions, ekf.positions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est.quaternions, ekf.quaternions, rtol=0, atol=1e-9)
    # 29 of the 29 pairs measure here, and the filter takes them all.
    assert int(est.measured.sum()) == int(est.accepted.sum()) == visible.steps.shape[0]
    assert est.pose_covariance.shape == (visible.times.shape[0], 6, 6)
    # The loss kinds: finite scalars; the mapping is the weighted sum.
    # The loss kinds of one estimate (each `graph.loss` would compile the graph again).
    ate, rpe, nll = (float(graph.estimate_loss(est, visible, k)) for k in ("ate", "rpe", "nll"))
    assert 0 < ate < 0.05 and 0 < rpe < 0.01 and np.isfinite(nll)
    both = float(graph.estimate_loss(est, visible, {"ate": 1.0, "nll": 0.5}))
    np.testing.assert_allclose(both, ate + 0.5 * nll, rtol=1e-12)
    with pytest.raises(ValueError, match="loss kinds"):
        graph.estimate_loss(est, visible, "ape")


def _random_noise_model(features, key=0, size=0.5):
    """A heteroscedastic model normalised on `features` with every weight moved off zero."""
    model = noise.HeteroscedasticNoise.init(jax.random.key(key), features, width=8)
    rng = np.random.default_rng(key)
    moved = jax.tree.map(
        lambda x: x + size * jnp.asarray(rng.normal(size=x.shape)) if eqx.is_inexact_array(x)
        else x, model.layers)  # fmt: skip
    return eqx.tree_at(lambda m: m.layers, model, moved)


@pytest.mark.slow
def test_a_learned_noise_model_runs_the_same_in_msjax_run_and_the_graph(seq, visible):
    """With a heteroscedastic noise model, `run_sequence(params=...)` (the back-end's features,
    `scale_measurements`) and `graph.estimate` give the same covariances and trajectory; the
    back-end's features are the graph's."""
    meas = jax.jit(graph.measure)(visible)
    ok = np.asarray(meas.measured[:, 0])
    model = _random_noise_model(np.asarray(meas.features[:, 0])[ok])
    params = vp.for_sequence(seq).replace(vo_noise=model)
    est = _ESTIMATE(params, visible)
    vm = pipeline.visual_measurements(seq, "visible", visible.times.shape[0], progress=False)
    np.testing.assert_allclose(vm.features[ok], np.asarray(meas.features[ok, 0]), rtol=1e-9,
                               atol=1e-9)  # fmt: skip
    scaled = pipeline.scale_measurements(vm, params, "visible")
    np.testing.assert_allclose(scaled.z_cov[ok], np.asarray(est.measurement_covariance[ok, 0]),
                               rtol=1e-8)  # fmt: skip
    # The model changed the covariances (by factors of e^±u), and the trajectory follows.
    ratio = scaled.z_cov[ok][:, 0, 0] / vm.z_cov[ok][:, 0, 0]
    assert np.abs(np.log(ratio)).max() > 0.1
    ekf = pipeline.run_sequence(seq, ["visible"], progress=False, params=params)
    traj = ekf["trajectories"]["visible"]["ekf"]
    np.testing.assert_allclose(est.positions, traj.positions, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_fit_learns_a_noise_model_and_keeps_the_best_holdout(seq, visible):
    """`tune.fit` of the network on the NLL: the training loss falls, the hold-out set picks
    the parameters kept, and the feature statistics stay fixed."""
    meas = jax.jit(graph.measure)(visible)
    ok = np.asarray(meas.measured[:, 0])
    start = vp.for_sequence(seq).replace(
        vo_noise=noise.HeteroscedasticNoise.init(jax.random.key(0), meas.features[ok, 0]))
    hold = graph.prepare_batch(seq, "visible", seed=1)
    res = tune.fit(start, [visible], [hold], kind="nll", groups=("network",), steps=6,
                   learning_rate=0.05, eval_every=2)  # fmt: skip
    assert [e["step"] for e in res.history] == [0, 2, 4, 6]
    best = min(res.history, key=lambda e: e["holdout"])
    assert res.best_step == best["step"] and res.holdout_final == best["holdout"]
    assert res.history[-1]["train"] < res.initial_loss
    np.testing.assert_array_equal(res.params.vo_noise.feature_mean, start.vo_noise.feature_mean)
    np.testing.assert_array_equal(res.params.imu_noise, start.imu_noise)
    if res.best_step:
        moved = np.asarray(res.params.vo_noise.layers[-1].weight)
        assert np.abs(moved).max() > 0


@pytest.mark.slow
def test_noise_parameters_change_the_estimate(seq, visible):
    """The VO variance scale reaches the filter: a 100x larger covariance for the visible VO
    moves the trajectory (the IMU weighs more) and lowers the NIS by the same factor."""
    params = vp.for_sequence(seq)
    base = _ESTIMATE(params, visible)
    scaled = _ESTIMATE(params.replace(vo_variance_scale={"visible": 100.0}), visible)
    used = np.asarray(base.accepted & scaled.accepted)
    assert used.sum() > 20
    np.testing.assert_allclose(scaled.measurement_covariance[used],
                               100.0 * base.measurement_covariance[used], rtol=1e-12)  # fmt: skip
    assert np.abs(np.asarray(scaled.positions - base.positions)).max() > 1e-4
    assert float(np.mean(scaled.nis[used])) < 0.1 * float(np.mean(base.nis[used]))


def _directional_check(fn, grad_fn, params, direction, h: float):
    """`grad · v` against the central difference of `fn` along v (float64)."""
    g = grad_fn(params)
    along = sum(float(jnp.vdot(a, b)) for a, b in
                zip(jax.tree.leaves(g), jax.tree.leaves(direction), strict=True))  # fmt: skip
    plus = jax.tree.map(lambda p, v: p + h * v, params, direction)
    minus = jax.tree.map(lambda p, v: p - h * v, params, direction)
    fd = (float(fn(plus)) - float(fn(minus))) / (2 * h)
    return along, fd


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ate", "nll"])
def test_gradient_of_the_loss_is_its_central_difference(seq, visible, kind):
    """d loss / d (IMU noise, initial sigmas, VO scales) by autodiff through the ESKF and the
    noise model equals central differences of the loss along each parameter group (float64,
    h = 1e-4 on log parameters: truncation error ~h² ≈ 1e-8 relative; observed agreement to
    better than 1e-6; rtol 1e-4 as the issue asks). No measurement is near the gate here, so
    the loss is smooth in these parameters."""
    params = vp.for_sequence(seq)

    def fn(p):
        return _LOSS(p, visible, kind=kind)

    def grad_fn(p):
        return _GRAD(p, visible, kind=kind)

    g = grad_fn(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))
    rng = np.random.default_rng(0)
    zero = jax.tree.map(jnp.zeros_like, params)
    directions = {
        "imu_noise": eqx.tree_at(lambda p: p.imu_noise, zero,
                                 eskf.NoiseParams(*jnp.asarray(rng.normal(size=4)))),
        "initial_sigma": eqx.tree_at(lambda p: p.log_initial_sigma, zero,
                                     jnp.asarray(rng.normal(size=6))),
        "vo_scale": eqx.tree_at(lambda p: p.log_vo_variance_scale, zero,
                                jnp.asarray(rng.normal(size=4))),
    }  # fmt: skip
    for name, direction in directions.items():
        along, fd = _directional_check(fn, grad_fn, params, direction, 1e-4)
        assert abs(along) > 0, name
        np.testing.assert_allclose(along, fd, rtol=1e-4, err_msg=name)


_SMOOTHED_ATE = jax.jit(lambda p, b: graph.loss(p, b, "ate", smooth=True))
_SMOOTHED_ATE_GRAD = jax.jit(jax.grad(lambda p, b: graph.loss(p, b, "ate", smooth=True)))


@pytest.mark.slow
def test_the_smoothed_estimate_ends_at_the_filter_and_is_better_before(seq, visible):
    """`estimate(..., smooth=True)`: the RTS smoother over the error state and the clone (its
    exactness is tested on a linear model in tests/filters/test_smoother.py). Its last pose
    and covariance are the filter's, every pose covariance is at most the filter's, its
    frame-to-frame error (RPE) is below the filter's, and the gradient of its ATE w.r.t. the
    IMU noise is the central difference. (Its ATE here, 1.5 s: 2.8 mm against the filter's
    2.3; the filter's first pose is the ground truth, which the smoother moves. Over the
    4-second grid it is below the filter's in nearly every sequence, README.)"""
    params = vp.for_sequence(seq)
    est = _ESTIMATE(params, visible)
    smoothed = jax.jit(lambda p, b: graph.estimate(p, b, smooth=True))(params, visible)
    np.testing.assert_allclose(smoothed.positions[-1], est.positions[-1], atol=1e-12)
    np.testing.assert_allclose(smoothed.pose_covariance[-1], est.pose_covariance[-1],
                               atol=1e-15)  # fmt: skip
    np.testing.assert_array_equal(smoothed.nis, est.nis)
    assert float(jnp.max(jnp.abs(smoothed.positions - est.positions))) > 1e-6
    gap = np.linalg.eigvalsh(np.asarray(est.pose_covariance - smoothed.pose_covariance))
    assert gap.min() > -1e-12 * float(jnp.max(est.pose_covariance))
    rpe_f = float(graph.estimate_loss(est, visible, "rpe"))
    rpe_s = float(graph.estimate_loss(smoothed, visible, "rpe"))
    assert rpe_s < rpe_f, (rpe_s, rpe_f)
    ate_s = float(graph.estimate_loss(smoothed, visible, "ate"))
    np.testing.assert_allclose(float(_SMOOTHED_ATE(params, visible)), ate_s, rtol=1e-12)
    rng = np.random.default_rng(1)
    zero = jax.tree.map(jnp.zeros_like, params)
    direction = eqx.tree_at(lambda p: p.imu_noise, zero,
                            eskf.NoiseParams(*jnp.asarray(rng.normal(size=4))))  # fmt: skip
    along, fd = _directional_check(lambda p: _SMOOTHED_ATE(p, visible),
                                   lambda p: _SMOOTHED_ATE_GRAD(p, visible), params,
                                   direction, 1e-4)  # fmt: skip
    assert abs(along) > 0
    np.testing.assert_allclose(along, fd, rtol=1e-4)


@pytest.mark.slow
def test_gradient_wrt_the_pixels_and_the_noise_network_is_the_central_difference(seq, visible):
    """d ate / d pixels through BA (`ImplicitAdjoint`) and the filter, and d ate / d weights of a
    heteroscedastic noise network, equal central differences along random directions (rtol
    1e-4; h = 1e-3 px moves each pose by ~1e-6, well above BA's converged error, which is
    quadratic in its 1e-6 step tolerance)."""
    meas = jax.jit(graph.measure)(visible)
    ok = np.asarray(meas.measured[:, 0])
    params = vp.for_sequence(seq).replace(
        vo_noise=_random_noise_model(np.asarray(meas.features[:, 0])[ok], key=1, size=0.3))
    rng = np.random.default_rng(5)
    slot = visible.slots[0]
    used = np.asarray(slot.inliers & slot.mask & slot.measured[:, None])
    v_px = jnp.asarray(rng.normal(size=slot.pixels.shape) * used[..., None])

    def with_pixels(t):
        return eqx.tree_at(lambda b: b.slots[0].pixels, visible, slot.pixels + t * v_px)

    def loss_px(t):
        return graph.loss(params, with_pixels(t), "ate")

    # d/dt loss(pixels + t v) at 0 by reverse mode is grad · v (the batch's int leaves keep
    # `jax.grad` off the whole batch).
    along = float(jax.jit(jax.grad(loss_px))(jnp.zeros(())))
    fn = jax.jit(loss_px)
    h = 1e-3
    fd = (float(fn(h)) - float(fn(-h))) / (2 * h)
    assert np.isfinite(along) and abs(along) > 0
    np.testing.assert_allclose(along, fd, rtol=1e-4)
    # The noise network's weights, through the filter (BA is fixed: `measurements=`).
    zero = jax.tree.map(jnp.zeros_like, params)
    leaves = jax.tree.leaves(params.vo_noise.layers)
    direction = eqx.tree_at(lambda p: p.vo_noise.layers, zero, jax.tree.unflatten(
        jax.tree.structure(params.vo_noise.layers),
        [jnp.asarray(rng.normal(size=x.shape)) for x in leaves]))  # fmt: skip
    loss_net = jax.jit(lambda p: graph.estimate_loss(graph.estimate(p, visible, meas), visible,
                                                     "ate"))  # fmt: skip
    along, fd = _directional_check(loss_net, jax.jit(jax.grad(loss_net)), params, direction, 1e-5)
    assert abs(along) > 0
    np.testing.assert_allclose(along, fd, rtol=1e-4)


@pytest.mark.slow
def test_union_and_a_stacked_batch_run_in_one_vmap(seq):
    """"union" feeds one slot per part and equals `msjax run`'s union EKF; two batches (RANSAC
    seeds 0 and 1) stacked run in one `vmap` and give each batch's own estimate."""
    params = vp.for_sequence(seq)
    b0 = graph.prepare_batch(seq, "union", seed=0)
    b1 = graph.prepare_batch(seq, "union", seed=1)
    assert len(b0.slots) == 2
    ekf = pipeline.run_sequence(seq, ["union"], progress=False)["trajectories"]["union"]["ekf"]
    one = _ESTIMATE(params, b0)
    np.testing.assert_allclose(one.positions, ekf.positions, rtol=0, atol=1e-9)
    both = jax.jit(jax.vmap(graph.estimate, in_axes=(None, 0)))(params, graph.stack([b0, b1]))
    other = _ESTIMATE(params, b1)
    np.testing.assert_allclose(both.positions[0], one.positions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(both.positions[1], other.positions, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_the_readme_example_runs():
    """The README's "Differentiable graph" example, as written: one gradient step moves the
    parameters and keeps them valid."""
    import pathlib
    import re

    readme = (pathlib.Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme[readme.index("## Differentiable graph"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    # A user's session has standard dtype promotion (optax's Adam is not strict-clean).
    with jax.numpy_dtype_promotion("standard"):
        exec(compile(code, "README.md", "exec"), scope)  # noqa: S102
    assert np.isfinite(float(scope["value"]))
    assert isinstance(scope["params"], vp.VioParams)
    # A zero initial sigma is stored as log 0 = -inf and stays so; every other entry is finite
    # and some move.
    new = np.concatenate([np.ravel(x) for x in jax.tree.leaves(scope["params"])])
    old = np.concatenate([np.ravel(x) for x in jax.tree.leaves(vp.for_sequence(scope["seq"]))])
    finite = np.isfinite(old)
    np.testing.assert_array_equal(new[~finite], old[~finite])
    assert np.all(np.isfinite(new[finite])) and np.abs(new[finite] - old[finite]).max() > 0

"""Tests of msjax/nets/fusion.py: FuseNet VAE, product of Gaussians, fused-image flow."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from msjax.nets import data, fusion, layers, recipes, train
from tests.nets.helpers import fusenet_count


@eqx.filter_jit
def _value_and_grad(model, state, visible, thermal, key):
    def f(m):
        return fusion.fusion_terms(m, state, visible, thermal, key=key)

    return eqx.filter_value_and_grad(f, has_aux=True)(model)


def _all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


# --------------------------------------------------------------------------- product of Gaussians


def test_product_of_gaussians_closed_form(rng):
    mu = rng.normal(size=(2, 7))
    logvar = rng.normal(size=(2, 7)) * 3.0
    m, lv = fusion.product_of_gaussians(mu, logvar)
    prec = np.exp(-logvar)
    var = 1.0 / prec.sum(0)
    # float64 algebra of the same closed form: agreement to rounding (1e-12 relative).
    np.testing.assert_allclose(np.exp(np.asarray(lv)), var, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m), var * (prec * mu).sum(0), rtol=1e-12, atol=1e-12)
    # Three experts and precisions 1e26 apart: no overflow, the sharp expert dominates.
    mu3 = np.array([[1.0], [-2.0], [5.0]])
    lv3 = np.array([[-30.0], [30.0], [0.0]])
    m3, l3 = fusion.product_of_gaussians(mu3, lv3)
    assert np.isfinite(float(m3[0])) and np.isfinite(float(l3[0]))
    # The mean moves from 1 by the ratio of precisions, exp(-30) * 4 ~ 4e-13: 1e-9 is loose.
    np.testing.assert_allclose(float(m3[0]), 1.0, atol=1e-9)
    np.testing.assert_allclose(float(l3[0]), -30.0, atol=1e-9)


def test_product_of_gaussians_matches_grid_density():
    # 1-D brute force: multiply the two densities on a fine grid, normalise, take moments.
    m1, s1, m2, s2 = 0.7, 0.5, -1.2, 1.3
    x = np.linspace(-12.0, 12.0, 240001)
    dens = np.exp(-0.5 * ((x - m1) / s1) ** 2) * np.exp(-0.5 * ((x - m2) / s2) ** 2)
    dens /= np.trapezoid(dens, x)
    mean = np.trapezoid(x * dens, x)
    var = np.trapezoid((x - mean) ** 2 * dens, x)
    m, lv = fusion.product_of_gaussians(
        np.array([[m1], [m2]]), np.log(np.array([[s1**2], [s2**2]]))
    )
    # The trapezoid rule on a Gaussian with step 1e-4 (> 30 steps per std) and tails cut at
    # > 20 std is accurate far below 1e-8; 1e-8 leaves room for the float64 sums.
    np.testing.assert_allclose(float(m[0]), mean, atol=1e-8)
    np.testing.assert_allclose(float(jnp.exp(lv[0])), var, rtol=1e-8)


def test_product_of_gaussians_rejects_mismatch(unchecked):
    with unchecked(), pytest.raises(ValueError, match="mu"):
        fusion.product_of_gaussians(np.zeros((2, 3)), np.zeros((2, 4)))


# --------------------------------------------------------------------------- faithful tables


@pytest.fixture(scope="module")
def faithful_fusenet():
    key = jax.random.key(0)
    return eqx.filter_eval_shape(fusion.make_fusenet, "faithful", key=key)[0]


def test_faithfulfusenet_count(faithful_fusenet):
    # 320 x 384 (height x width): third blocks 256 x 40 x 48.
    assert faithful_fusenet.resolution == (384, 320)
    assert layers.count_params(faithful_fusenet) == fusenet_count(320, 384)
    assert faithful_fusenet.gaussian_visible.w_mu.shape == (256, 40, 48)


def test_small_shapes(key):
    batch = data.random_pairs(3, key=key)
    fused = eqx.filter_eval_shape(
        lambda: fusion.fuse(*fusion.make_fusenet(key=key), batch.visible[:, 0], batch.thermal[:, 0])
    )
    assert fused.image.shape == (3, 1, 72, 96)
    assert fused.mu.shape == fused.z.shape == (3, 32)
    assert fused.block3.shape == (3, 2, 32, 9, 12)


def test_bad_arguments(key, tiny_fusenet):
    with pytest.raises(ValueError, match="resolution"):
        fusion.make_fusenet(key=key, resolution=(90, 72))
    with pytest.raises(ValueError, match="config"):
        fusion.make_fusenet("large", key=key)
    model, state = tiny_fusenet
    with pytest.raises(ValueError, match="x must have shape"):
        model(jnp.zeros((2, 8, 16)), state, inference=True)
    with pytest.raises(ValueError, match="key"):
        model(jnp.zeros((2, 16, 16)), state)


# --------------------------------------------------------------------------- loss and freezing


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_loss_finite_on_all_zero_thermal(key, tiny_fusenet):
    # The thesis's SSIM divided by zero on dark thermal images (5.2.3); ours must give a finite
    # loss and finite gradients for all-zero thermal, and for all-zero inputs of both bands.
    model, state = tiny_fusenet
    zeros = jnp.zeros((4, 16, 16), jnp.float32)
    visible = jax.random.uniform(key, (4, 16, 16), jnp.float32)
    for vis in (visible, zeros):
        (loss, (_, terms)), grads = _value_and_grad(model, state, vis, zeros, key)
        assert np.isfinite(float(loss)), terms
        assert _all_finite(terms) and _all_finite(eqx.filter(grads, eqx.is_inexact_array))
        # The gradient is not identically zero: the net can learn from such a batch.
        assert any(float(jnp.max(jnp.abs(g))) > 0 for g in jax.tree_util.tree_leaves(grads))


# --------------------------------------------------------------------------- training (slow)


@pytest.mark.slow
def test_fusenet_training_lowers_loss(fusenet_run):
    res = fusenet_run
    first, last = res.history["loss"][0], float(np.mean(res.history["loss"][-5:]))
    print("FuseNet synthetic: loss", first, "->", last, "valid", res.history["valid_loss"][0],
          "->", res.validation["loss"])  # fmt: skip
    # 60 Adam steps take the objective below a third of its start (measured 3.56 -> 0.60, a
    # factor 5.9), so a factor 3 fails only on a real regression.
    assert last < first / 3, (first, last)
    assert res.validation["loss"] < res.history["valid_loss"][0]


@pytest.mark.slow
def test_fusenet_on_tno_beats_average_and_single_inputs(shared_data):
    visible, thermal = data.tno_pairs(shared_data / "tno_vis_lwir", resolution=(96, 72))
    # Held out by time: the last 8 of 32 frames (the camera pans, so they show new content).
    vt, tt, vv, tv = visible[:24], thermal[:24], visible[24:], thermal[24:]
    model, state = fusion.make_fusenet(key=jax.random.key(4))  # 96 x 72, the small default
    opt = optax.adam(3e-3)
    opt_state = opt.init(eqx.filter(model, eqx.is_inexact_array))

    @eqx.filter_jit
    def step(model, state, opt_state, v, t, key):
        def f(m):
            return fusion.fusion_terms(m, state, v, t, key=key)

        (loss, (state, _)), grads = eqx.filter_value_and_grad(f, has_aux=True)(model)
        params = eqx.filter(model, eqx.is_inexact_array)
        updates, opt_state = train.optimizer_update(opt, grads, opt_state, params)
        return eqx.apply_updates(model, updates), state, opt_state, loss

    rng = np.random.default_rng(0)
    for i in range(200):
        sel = rng.choice(24, 8, replace=False)
        model, state, opt_state, _ = step(model, state, opt_state, vt[sel], tt[sel],
                                          jax.random.fold_in(jax.random.key(5), i))  # fmt: skip
    fused = fusion.fuse(model, state, vv, tv)
    net = fusion.reconstruction_terms(fused.image[:, 0], vv, tv)
    baselines = {
        "average": fusion.reconstruction_terms((vv + tv) / 2, vv, tv),
        "thermal": fusion.reconstruction_terms(tv, vv, tv),
        "visible": fusion.reconstruction_terms(vv, vv, tv),
    }
    report = {k: {t: round(float(x), 4) for t, x in d.items()} for k, d in
              {"fusenet": net, **baselines}.items()}  # fmt: skip
    _, (_, held_out) = fusion.fusion_terms(model, state, vv, tv, inference=True)
    print("TNO held-out reconstruction terms (λa = 20, λb = 1, KL excluded):", report,
          "FuseNet KL (nats, z = μ):", float(held_out["kl"]))  # fmt: skip
    for name, base in baselines.items():
        assert float(net["reconstruction"]) < float(base["reconstruction"]), (name, report)


@pytest.mark.slow
def test_finetune_flow_on_fused_images(synthetic_pairs, pretrained_fusenet):
    from msjax.nets import flow

    train_pairs, valid = synthetic_pairs
    fusenet, fstate = pretrained_fusenet
    fused = eqx.filter_jit(fusion.fused_pairs)(fusenet, fstate, valid)
    assert fused.visible.shape == valid.visible.shape
    assert float(jnp.min(fused.visible)) > 0 and float(jnp.max(fused.visible)) < 1  # sigmoid
    np.testing.assert_array_equal(fused.flow_visible, valid.flow_visible)
    model, state = flow.make(key=jax.random.key(6))
    res = recipes.finetune_flow(model, state, fusenet, fstate, train_pairs, steps=40,
                                key=jax.random.key(7), valid=valid)  # fmt: skip
    first, last = res.history["loss"][0], float(np.mean(res.history["loss"][-5:]))
    print("flow on fused images: loss", first, "->", last, "valid epe",
          res.history["valid_epe"][0], "->", res.validation["epe"])  # fmt: skip
    # 40 Adam steps on the fused images lower the multi-scale EPE (pixels) by a fifth at least.
    assert last < 0.8 * first, (first, last)
    assert res.validation["epe"] < res.history["valid_epe"][0]
    thermal_flow = flow.make(key=jax.random.key(6), modality="thermal")[0]
    with pytest.raises(ValueError, match="visible"):
        recipes.finetune_flow(thermal_flow, state, fusenet, fstate, train_pairs, steps=1,
                              key=jax.random.key(7))  # fmt: skip

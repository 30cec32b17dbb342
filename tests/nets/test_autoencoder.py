"""Tests of msjax/nets/autoencoder.py: AlexNet / Inception autoencoders and their odometry."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from msjax.nets import autoencoder as ae
from msjax.nets import data, layers, train


def _conv(k, c_in, c_out, bn=True):
    """Parameters of a k x k (transposed) convolution: no bias with batch norm (2 c_out)."""
    return k * k * c_in * c_out + (2 * c_out if bn else c_out)


def _dense(widths):
    return sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))


# Table 6: Dense 1-7 of the pose head.
_TABLE6 = [4000, 3000, 2000, 1500, 1000, 500, 6]

# AlexNet's convolutions at 224 x 224 (in channels 4): 224 -> 55 -> 28 -> 14 -> 14 -> 7.
_ALEX_CONVS = (
    _conv(11, 4, 96) + _conv(5, 96, 256) + _conv(3, 256, 384) + _conv(3, 384, 384)
    + _conv(3, 384, 256)
)  # fmt: skip
_ALEX_CODE = _dense([256 * 7 * 7, 4096])


def _inception(c_in, w1, w3r, w3, w5r, w5, wp):
    return (_conv(1, c_in, w1) + _conv(1, c_in, w3r) + _conv(3, w3r, w3) + _conv(1, c_in, w5r)
            + _conv(5, w5r, w5) + _conv(1, c_in, wp))  # fmt: skip


# GoogLeNet stem, 3a, 3b, reduction, 4a, reduction at 224 x 224 (224 -> 112 -> 56 -> 28 -> 14 -> 7).
_INCEPTION_ENCODER = (
    _conv(7, 4, 64) + _conv(3, 64, 64) + _conv(1, 64, 64) + _conv(3, 64, 192) + _conv(3, 192, 192)
    + _inception(192, 64, 96, 128, 16, 32, 32) + _inception(256, 128, 128, 192, 32, 96, 64)
    + _conv(3, 480, 480) + _inception(480, 192, 96, 208, 16, 48, 64) + _conv(3, 512, 512)
    + _dense([512 * 7 * 7, 1024])
)  # fmt: skip


@pytest.fixture(scope="module")
def faithful():
    key = jax.random.key(0)
    makers = {
        "alexnet": ae.make_alexnet, "inception": ae.make_inception,
        "pre_alexnet": ae.make_pretrain_alexnet, "pre_inception": ae.make_pretrain_inception,
    }  # fmt: skip
    return {k: eqx.filter_eval_shape(f, "faithful", key=key)[0] for k, f in makers.items()}


def test_faithful_alexnet_counts(faithful):
    odo = faithful["alexnet"]
    assert odo.encoder.feature_shape == (256, 7, 7)
    assert [lin.in_features for lin in odo.head.layers] == [4096, *_TABLE6[:-1]]
    assert layers.count_params(odo) == _ALEX_CONVS + _ALEX_CODE + _dense([4096, *_TABLE6])
    # The decoder mirrors every layer: dense 4096 -> 12544, then transposed convolutions
    # 256->384, 384->384, 384->256, 256->96 (batch norm) and 96->4 (bias, no norm).
    decoder = (
        _dense([4096, 12544]) + _conv(3, 256, 384) + _conv(3, 384, 384) + _conv(3, 384, 256)
        + _conv(5, 256, 96) + _conv(11, 96, 4, bn=False)
    )  # fmt: skip
    assert layers.count_params(faithful["pre_alexnet"]) == _ALEX_CONVS + _ALEX_CODE + decoder


def test_faithful_inception_counts(faithful):
    odo = faithful["inception"]
    assert odo.encoder.feature_shape == (512, 7, 7)
    assert layers.count_params(odo) == _INCEPTION_ENCODER + _dense([1024, *_TABLE6])


@pytest.mark.parametrize("config", ["small", "faithful"])
def test_autoencoders_reconstruct_the_input_shape(config, key):
    w, h = ae.RESOLUTION[config]
    x = jax.ShapeDtypeStruct((3, 4, h, w), jnp.float32)
    for make in (ae.make_pretrain_alexnet, ae.make_pretrain_inception):

        def run(x, make=make):
            model, state = make(config, key=key)
            return layers.vmap_batch(model, state, x, None, True)[0]

        assert eqx.filter_eval_shape(run, x).shape == (3, 4, h, w)


def test_small_evaluate_metrics(key):
    batch = data.random_pairs(2, key=key)
    for name, (make, _, evaluate) in ae.MODELS.items():
        out = eqx.filter_eval_shape(lambda make=make, ev=evaluate: ev(*make(key=key), batch))
        want = {"pose", "pose_error_t", "pose_error_r", "zero_motion_t", "zero_motion_r"}
        assert want <= set(out), name
    out = eqx.filter_eval_shape(lambda: ae.evaluate_pretrain(*ae.make_pretrain_alexnet(key=key),
                                                             batch))  # fmt: skip
    assert set(out) == {"ssim_loss", "ssim", "mse"}


def test_stack_frames_order(key):
    batch = data.random_pairs(2, key=key)
    x = ae.stack_frames(batch)
    for c, (field, k) in enumerate(
        [("visible", 0), ("thermal", 0), ("visible", 1), ("thermal", 1)]
    ):
        np.testing.assert_array_equal(x[:, c], getattr(batch, field)[:, k])


def _arrays(tree) -> list:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array))]


def _same(a, b) -> bool:
    la, lb = _arrays(a), _arrays(b)
    return len(la) == len(lb) > 0 and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_to_odometry_keeps_encoder_and_statistics(key):
    k1, k2 = jax.random.split(key)
    # 32 x 32: the smallest size AlexNet's stride-4 11x11 stem leaves a 1 x 1 map at.
    auto, state = ae.make_pretrain_alexnet(key=k1, resolution=(32, 32))
    assert auto.encoder.feature_shape == (32, 1, 1)
    # Running statistics that differ from the initial ones, as after pretraining.
    state = jax.tree_util.tree_map(
        lambda x: x - 0.25 if jnp.issubdtype(x.dtype, jnp.inexact) else x, state
    )
    odo, odo_state = ae.to_odometry(auto, state, key=k2)
    assert _same(odo.encoder, auto.encoder)
    assert _same(odo_state.substate(odo.encoder), state.substate(auto.encoder))
    # The untrained head starts near zero motion (output layer weights / 100, zero bias).
    assert float(jnp.max(jnp.abs(odo.head.layers[-1].bias))) == 0.0


def test_bad_arguments(key):
    with pytest.raises(ValueError, match="config"):
        ae.make_alexnet("medium", key=key)
    with pytest.raises(ValueError, match="too small"):
        # 4 px: AlexNet's 11x11 stride-4 padding-2 stem has no output, (4 + 4 - 11) // 4 + 1 = 0.
        eqx.filter_eval_shape(ae.make_pretrain_alexnet, key=key, resolution=(4, 4))
    auto, state = eqx.filter_eval_shape(ae.make_pretrain_alexnet, key=key)
    with pytest.raises(ValueError, match="autoencoder_state"):
        ae.make_alexnet(key=key, autoencoder=auto)
    with pytest.raises(ValueError, match="faithful"):
        ae.make_alexnet("faithful", key=key, autoencoder=auto, autoencoder_state=state)
    with pytest.raises(ValueError, match="x must have shape"):
        eqx.filter_eval_shape(lambda: auto.encoder(jnp.zeros((2, 72, 96)), state, inference=True))
    with pytest.raises(ValueError, match="does not match"):
        layers.transplant(auto, state, lambda m: m.encoder, auto.decoder, state)


# --------------------------------------------------------------------------- training (slow)


@pytest.fixture(scope="module")
def synthetic_pairs():
    # The first 80 % of each sequence for training, the rest held out (as in test_fusion).
    parts = [data.split(data.pairs([n]), 0.8) for n in ("traj1-none-empty", "traj2-none-empty")]
    return tuple(
        data.Pairs(*(np.concatenate(f) for f in zip(*(p[i] for p in parts), strict=True)))
        for i in range(2)
    )


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["alexnet", "inception"])
def test_pretrain_then_finetune(arch, synthetic_pairs):
    train_pairs, valid = synthetic_pairs
    make_pre, loss_pre, _ = ae.PRETRAIN[f"autoencoder-{arch}"]
    auto, state = make_pre(key=jax.random.key(1))
    pre = train.fit(auto, state, loss_pre, train_pairs, steps=60, optimizer=optax.adam(3e-3),
                    key=jax.random.key(2), progress=False)  # fmt: skip
    first, last = pre.history["loss"][0], float(np.mean(pre.history["loss"][-5:]))
    # 1 - SSIM starts near 0.85 (random sigmoid output); 60 steps must remove a fifth of it
    # (AlexNet measured 0.83 -> 0.63 after 40 steps already).
    assert last < 0.8 * first, (first, last)

    make, loss, evaluate = ae.MODELS[f"autoencoder-{arch}"]
    odo, odo_state = make(key=jax.random.key(3), autoencoder=pre.model, autoencoder_state=pre.state)
    res = train.fit(odo, odo_state, loss, train_pairs, steps=80, optimizer=optax.adam(1e-3),
                    key=jax.random.key(4), valid=valid, evaluate_fn=evaluate, every=80,
                    progress=False)  # fmt: skip
    first, last = res.history["loss"][0], float(np.mean(res.history["loss"][-5:]))
    v = res.validation
    pre_last = float(np.mean(pre.history["loss"][-5:]))
    print(arch, "pretrain", pre.history["loss"][0], "->", pre_last, "pose loss", first, "->",
          last, {k: round(float(x), 5) for k, x in v.items()})  # fmt: skip
    # Factor 2 on the pose loss in 80 steps.
    assert last < first / 2, (first, last)
    assert v["pose_error_t"] < v["zero_motion_t"], v
    assert v["pose_error_r"] < v["zero_motion_r"], v

"""Tests of msjax.nets.flow: Table 2 parameter counts and shapes, loss, a short training (slow)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from msjax.nets import data, flow, layers, losses, train
from tests.nets.helpers import flownet_faithful_count


def test_faithful_parameter_count(key):
    model, _ = eqx.filter_eval_shape(flow.make, "faithful", key=key)
    # 29 435 354 = encoder 14 809 600 + predict 61 210 + deconv 14 564 288 + upflow 256.
    assert flownet_faithful_count() == 29_435_354
    assert layers.count_params(model) == flownet_faithful_count()
    assert [b.conv.kernel_size for b in model.encoder] == [(k, k) for k in flow.KERNELS]
    assert [b.conv.padding for b in model.encoder] == [((p, p), (p, p)) for p in flow.PADDINGS]
    assert [b.conv.out_channels for b in model.encoder] == list(flow.CHANNELS["faithful"])
    assert model.flow_scale == 20.0


def test_faithful_layer_shapes(key):
    model, state = eqx.filter_eval_shape(flow.make, "faithful", key=key)
    h, w = 384, 512  # FlowNet's training crop
    frames = jax.ShapeDtypeStruct((2, h, w), jnp.float32)
    preds, _ = eqx.filter_eval_shape(
        lambda m, s, x: m.multiscale(x, s, inference=True), model, state, frames
    )
    sizes = [(h, w)]
    for k, s, p in zip(flow.KERNELS, flow.STRIDES, flow.PADDINGS, strict=True):
        sizes.append(tuple(layers.conv_output_size(n, k, s, p) for n in sizes[-1]))
    # Predictions live at conv6, conv5_1, conv4_1, conv3_1, conv2 (sizes[9], [8], [6], [4], [2]).
    assert [p.shape[1:] for p in preds] == [sizes[i] for i in (9, 8, 6, 4, 2)]
    # conv1: (384 + 6 - 11) // 2 + 1 = 190; conv2: (190 + 4 - 7) // 2 + 1 = 94 (and 254, 126).
    assert sizes[2] == (94, 126)
    out, _ = eqx.filter_eval_shape(lambda m, s, x: m(x, s, inference=True), model, state, frames)
    assert out.shape == (2, h, w) and out.dtype == jnp.float32


def test_fit_crops_and_pads():
    x = jnp.arange(12.0).reshape(1, 3, 4)
    np.testing.assert_array_equal(np.asarray(flow._fit(x, (2, 2))), [[[0, 1], [4, 5]]])
    padded = np.asarray(flow._fit(x, (4, 5)))
    assert padded.shape == (1, 4, 5)
    np.testing.assert_array_equal(padded[:, :3, :4], np.asarray(x))
    assert not padded[:, 3:, :].any() and not padded[:, :, 4:].any()


def test_make_rejects_bad_arguments(key, unchecked):
    with pytest.raises(ValueError, match="config"):
        flow.make("huge", key=key)
    with pytest.raises(ValueError, match="overrides"):
        flow.make("small", key=key, width=3)
    with unchecked(), pytest.raises(ValueError, match="modality"):
        eqx.filter_eval_shape(flow.make, "small", key=key, modality="radar")
    model, state = eqx.filter_eval_shape(flow.make, "small", key=key)
    with pytest.raises(ValueError, match="frames"):  # three channels instead of two frames
        eqx.filter_eval_shape(
            lambda m, s: m(jnp.zeros((3, 48, 64)), s, inference=True), model, state
        )


_evaluate = eqx.filter_jit(flow.evaluate)


def test_small_evaluate_and_modality(key):
    model, state = flow.make("small", key=key, modality="thermal")
    batch = data.random_pairs(2, key=jax.random.key(1), resolution=(64, 48))
    out = _evaluate(model, state, batch)
    assert set(out) == {"epe_multiscale", "epe", "zero_flow_epe"}
    assert all(v.shape == () and v.dtype == jnp.float32 for v in out.values())
    # The thermal instance reads the thermal fields: its zero-flow baseline is theirs.
    zero = losses.endpoint_error(0 * batch.flow_thermal, batch.flow_thermal,
                                 batch.flow_valid_thermal)  # fmt: skip
    np.testing.assert_allclose(float(out["zero_flow_epe"]), float(zero), rtol=1e-6)
    # The loss traces with the trainer's contract (abstractly: no compile).
    value, (new_state, metrics) = eqx.filter_eval_shape(
        lambda m, s, b: flow.loss(m, s, b, key=jax.random.key(0)), model, state, batch
    )
    assert value.shape == () and value.dtype == jnp.float32
    assert set(metrics) == {"epe_multiscale", "epe"}
    assert flow.MODELS["flow"] == (flow.make, flow.loss, flow.evaluate)


@pytest.mark.slow
def test_small_training_beats_zero_flow(key):
    pairs = data.pairs(["traj1-none-empty"], resolution=(64, 48))
    tr, va = data.split(pairs, 0.8)
    model, state = flow.make("small", key=key)
    result = train.fit(
        model, state, flow.loss, tr, steps=60, optimizer=optax.adam(1e-3), batch_size=8,
        key=jax.random.key(1), progress=False,
    )  # fmt: skip
    losses_ = result.history["loss"]
    ev = _evaluate(result.model, result.state, va)
    # Measured (64x48, seed 0): loss 1.0 -> ~0.15 px, held-out EPE ~0.2 px vs ~1.2 px for zero
    # flow. The factors 3 and 2 leave room for other BLAS / compilers.
    assert np.mean(losses_[-5:]) < losses_[0] / 3
    assert float(ev["epe"]) < float(ev["zero_flow_epe"]) / 2

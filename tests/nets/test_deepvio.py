"""Tests of msjax.nets.deepvio: Tables 2-4 parameter counts, stage filters, stage-2 training."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.nets import data, deepvio, layers, recipes
from tests.nets.helpers import flownet_conv as _conv
from tests.nets.helpers import flownet_faithful_count as _flow_count


def _dense(a, b):
    return a * b + b


@pytest.fixture(scope="module")
def faithful():
    model, _ = eqx.filter_eval_shape(deepvio.make, "faithful", key=jax.random.key(0))
    return model


def test_faithful_motion_removal_matches_table_3(faithful):
    mr = faithful.motion_removal
    chans = (4, 1024, 2048, 4500, 5000, 5500, 5750, 5820)
    kernels = (11, 7, 5, 3, 3, 3, 3)
    # Convs without bias + batch norm (2 c); Dense 1: 5820 -> 3000 with bias.
    convs = sum(
        _conv(a, b, k, False) + 2 * b
        for a, b, k in zip(chans[:-1], chans[1:], kernels, strict=True)
    )
    assert layers.count_params(mr) == convs + _dense(5820, 3000)
    assert [b.conv.kernel_size for b in mr.convs.blocks] == [(k, k) for k in kernels]
    assert all(b.conv.padding == ((1, 1), (1, 1)) for b in mr.convs.blocks)
    assert all(b.conv.stride == (1, 1) for b in mr.convs.blocks)
    # 15 -> 7 -> 3 -> 1 -> 1 -> 1 -> 1 -> 1: Dense 1 reads exactly 5820 = 5820 x 1 x 1.
    side = deepvio.POOL
    for k in kernels:
        side = layers.conv_output_size(side, k, 1, 1)
    assert side == 1
    assert (mr.dense.in_features, mr.dense.out_features) == (5820, 3000)
    _, state = eqx.filter_eval_shape(deepvio.make, "faithful", key=jax.random.key(0))
    out, _ = eqx.filter_eval_shape(
        lambda m, s, f: m(f, s, inference=True),
        mr, state, jax.ShapeDtypeStruct((4, 96, 128), jnp.float32),
    )  # fmt: skip
    assert out.shape == (1, 50, 60)  # the 3000 units as a coarse image


def test_faithful_head_imu_and_total(faithful):
    # Table 4 after the SRCNN output (1 x 100 x 120 = 12000) and the six IMU neurons.
    widths = (12006, 4000, 3000, 2000, 1500, 1000, 500, 6)
    head = sum(_dense(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
    assert layers.count_params(faithful.head) == head
    assert [(d.in_features, d.out_features) for d in faithful.head.layers] == list(
        zip(widths[:-1], widths[1:], strict=True)
    )
    assert faithful.head.dropout.p == 0.2
    # Three LSTMs of hidden 1000 (weights ih, hh and one bias of 4 h each) and Linear 1000 -> 6.
    h = 1000
    lstm = 4 * h * (6 + h + 1) + 2 * 4 * h * (h + h + 1)
    assert layers.count_params(faithful.imu_encoder) == lstm + _dense(h, 6)
    # SRCNN 9-1-5: 1 -> 64 -> 32 -> 1, all with bias.
    sr = _conv(1, 64, 9, True) + _conv(64, 32, 1, True) + _conv(32, 1, 5, True)
    assert layers.count_params(faithful.super_resolution) == sr
    mr = layers.count_params(faithful.motion_removal)
    total = 2 * _flow_count() + mr + sr + lstm + _dense(h, 6) + head
    assert layers.count_params(faithful) == total == 1_536_948_197


def test_imu_hidden_is_a_parameter(key, unchecked):
    # The thesis gives both 1000 and 100 (DESIGN.md §16).
    model, _ = eqx.filter_eval_shape(deepvio.make, "faithful", key=key, imu_hidden=100)
    assert all(c.hidden_size == 100 for c in model.imu_encoder.lstm.cells)
    assert len(model.imu_encoder.lstm.cells) == 3
    with pytest.raises(ValueError, match="overrides"):
        deepvio.make("small", key=key, lstm=3)
    with pytest.raises(ValueError, match="config"):
        deepvio.make("medium", key=key)
    small, state = eqx.filter_eval_shape(deepvio.make, "small", key=key)
    frames = jnp.zeros((2, 48, 64))
    with unchecked(), pytest.raises(ValueError, match="imu"):  # gyro only, no accelerometer
        eqx.filter_eval_shape(
            lambda m, s: m(frames, frames, jnp.zeros((10, 3)), s, inference=True), small, state
        )


def _leaves(tree):
    # Parameters of a concrete or an abstract (`filter_eval_shape`) model.
    kinds = jax.Array | jax.ShapeDtypeStruct
    return [
        x
        for x in jax.tree_util.tree_leaves(tree)
        if isinstance(x, kinds) and jnp.issubdtype(x.dtype, jnp.inexact)
    ]


def _flow_leaves(model):
    return _leaves((model.flow_visible, model.flow_thermal))


def _rest_leaves(model):
    return _leaves(eqx.tree_at(lambda m: (m.flow_visible, m.flow_thermal), model, (None, None)))


def test_stage_filter_specs_split_the_model(faithful):
    total = layers.count_params(faithful)
    flows = 2 * _flow_count()
    stage1 = eqx.filter(faithful, deepvio.flow_filter_spec(faithful))
    stage2 = eqx.filter(faithful, deepvio.joint_filter_spec(faithful))
    assert layers.count_params(stage1) == flows
    assert layers.count_params(stage2) == total - flows
    # Stage 2's spec selects nothing inside the flow networks, stage 1's nothing outside.
    assert not _flow_leaves(stage2) and not _rest_leaves(stage1)
    assert len(_leaves(stage1)) + len(_leaves(stage2)) == len(_leaves(faithful))


def test_small_loss_and_evaluate_trace(key):
    model, state = eqx.filter_eval_shape(deepvio.make, "small", key=key)
    batch = data.random_pairs(3, key=jax.random.key(1), resolution=(64, 48))
    value, (_, metrics) = eqx.filter_eval_shape(
        lambda m, s, b: deepvio.loss(m, s, b, key=jax.random.key(0)), model, state, batch
    )
    assert value.shape == () and value.dtype == jnp.float32
    assert set(metrics) == {"pose", "pose_error_t", "pose_error_r"}
    out = eqx.filter_eval_shape(deepvio.evaluate, model, state, batch)
    assert set(out) == {"pose", "pose_error_t", "pose_error_r", "zero_motion_t", "zero_motion_r"}
    stage1, (_, m1) = eqx.filter_eval_shape(
        lambda m, s, b: deepvio.loss_flow_stage(m, s, b, key=jax.random.key(0)),
        model, state, batch,
    )  # fmt: skip
    assert stage1.shape == () and set(m1) == {"epe_visible", "epe_thermal"}
    assert deepvio.MODELS["deepvio"] == (deepvio.make, deepvio.loss, deepvio.evaluate)


@pytest.mark.slow
def test_stage_2_training_beats_zero_motion_and_freezes_flows(key):
    pairs = data.pairs(["traj1-none-empty"], resolution=(64, 48))
    tr, va = data.split(pairs, 0.8)
    model, state = deepvio.make("small", key=key)
    result = recipes.fit_joint(model, state, tr, steps=120, key=jax.random.key(1))
    hist = result.history["loss"]
    ev = eqx.filter_jit(deepvio.evaluate)(result.model, result.state, va)
    # Measured (64x48, seed 0, untrained flow nets): loss ~0.1 -> ~0.03, held-out errors
    # ~6 mm / 3.5 mrad vs 22 mm / 13 mrad for zero motion; factor 2 on the loss and the
    # baseline itself as the bounds leave margin for other BLAS / compilers.
    assert np.mean(hist[-5:]) < hist[0] / 2
    assert float(ev["pose_error_t"]) < float(ev["zero_motion_t"])
    assert float(ev["pose_error_r"]) < float(ev["zero_motion_r"])
    # Stage 2 never touches the flow networks, leaf by leaf; every other part trained.
    for before, after in zip(_flow_leaves(model), _flow_leaves(result.model), strict=True):
        np.testing.assert_array_equal(np.asarray(before), np.asarray(after))
    for part in ("motion_removal", "super_resolution", "imu_encoder", "head"):
        b = jax.tree_util.tree_leaves(eqx.filter(getattr(model, part), eqx.is_inexact_array))
        a = jax.tree_util.tree_leaves(eqx.filter(getattr(result.model, part), eqx.is_inexact_array))
        assert any(
            not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(b, a, strict=True)
        )

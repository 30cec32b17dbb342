"""Tests of msjax/nets/fusion_pose.py: VoNet / LatentNet / ConvNet on a frozen FuseNet."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from msjax.nets import data, fusion_pose, layers, train
from tests.nets.helpers import dense_chain, fusenet_conv, fusenet_count, same_arrays

_HEAD = [4000, 3500, 3000, 2000, 1500, 500, 6]  # Tables 7-9, Dense 1-7


def _assert_convs(blocks, rows):
    """Each conv block has the weight shape, stride and padding of its table row."""
    for block, (k, s, p, ci, co) in zip(blocks, rows, strict=True):
        assert block.conv.weight.shape == (co, ci, k, k)
        assert block.conv.stride == (s, s) and block.conv.padding == ((p, p), (p, p))


# --------------------------------------------------------------------------- faithful tables


@pytest.fixture(scope="module")
def faithful_pose():
    key = jax.random.key(0)
    return {
        name: eqx.filter_eval_shape(make, "faithful", key=key)[0]
        for name, (make, _, _) in fusion_pose.MODELS.items()
    }


def test_faithful_vonet_is_table7(faithful_pose):
    m = faithful_pose["vonet"]
    # Table 7 convs: (kernel, stride, padding, in, out).
    rows = [(5, 4, 0, 2, 64), (3, 4, 0, 64, 128), (3, 4, 0, 128, 256)]
    _assert_convs(m.convs.blocks, rows)
    # Flatten 7680 = 256 x 5 x 6 at 320 x 384: 320 -> 79 -> 20 -> 5, 384 -> 95 -> 24 -> 6.
    assert [lin.in_features for lin in m.head.layers] == [7680, *_HEAD[:-1]]
    assert m.head.layers[-1].out_features == 6
    convs = fusenet_conv(5, 2, 64) + fusenet_conv(3, 64, 128) + fusenet_conv(3, 128, 256)
    expected = convs + dense_chain([7680, *_HEAD]) + fusenet_count(320, 384)
    assert layers.count_params(m) == expected


def test_faithful_latentnet_is_table8(faithful_pose):
    m = faithful_pose["latentnet"]
    # Flatten 512 = two fused 256-dimensional latents.
    assert [lin.in_features for lin in m.dense] == [512, *_HEAD[:-1]]
    assert layers.count_params(m) == dense_chain([512, *_HEAD]) + fusenet_count(320, 384)


def test_faithful_convnet_is_table9_as_read(faithful_pose):
    m = faithful_pose["convnet"]
    # Input 4 x 256 third-block channels; kernels 5, 3, 3, stride 2, padding 2, 1, 1:
    # 40 x 48 -> 20 x 24 -> 10 x 12 -> 5 x 6, flatten 7680 as in Table 9.
    rows = [(5, 2, 2, 1024, 64), (3, 2, 1, 64, 128), (3, 2, 1, 128, 256)]
    _assert_convs(m.convs.blocks, rows)
    assert m.head.layers[0].in_features == 7680
    convs = fusenet_conv(5, 1024, 64) + fusenet_conv(3, 64, 128) + fusenet_conv(3, 128, 256)
    assert layers.count_params(m) == convs + dense_chain([7680, *_HEAD]) + fusenet_count(320, 384)


def test_pose_net_embeds_pretrained_fusenet(key, tiny_fusenet):
    # The three pose nets share `_make_pose`; LatentNet is the cheapest to build. VoNet and
    # ConvNet are covered by the slow training test.
    fusenet, fstate = tiny_fusenet
    # Running statistics that differ from the initial ones, as after training.
    fstate = jax.tree_util.tree_map(
        lambda x: x + 0.5 if jnp.issubdtype(x.dtype, jnp.inexact) else x, fstate
    )
    model, state = fusion_pose.make_latentnet(key=key, fusenet=fusenet, fusenet_state=fstate)
    assert same_arrays(model.fusenet, fusenet)
    assert same_arrays(state.substate(model.fusenet), fstate)
    spec = fusion_pose.trainable(model)
    assert not any(jax.tree_util.tree_leaves(spec.fusenet))
    assert all(jax.tree_util.tree_leaves(eqx.tree_at(lambda m: m.fusenet, spec, None)))


def test_small_shapes(key):
    batch = data.random_pairs(3, key=key)
    for name in ("vonet", "latentnet", "convnet"):
        make, _, evaluate = fusion_pose.MODELS[name]
        out = eqx.filter_eval_shape(lambda make=make, ev=evaluate: ev(*make(key=key), batch))
        want = {"pose", "pose_error_t", "pose_error_r", "zero_motion_t", "zero_motion_r"}
        assert want <= set(out)


def test_bad_arguments(key, tiny_fusenet):
    model, state = tiny_fusenet
    with pytest.raises(ValueError, match="fusenet_state"):
        fusion_pose.make_vonet(key=key, fusenet=model)
    with pytest.raises(ValueError, match="differs"):
        fusion_pose.make_vonet(key=key, fusenet=model, fusenet_state=state, resolution=(96, 72))


# --------------------------------------------------------------------------- training (slow)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "steps", "lr", "factor"),
    # LatentNet (an affine map of 64 latent values, Table 8) overfits the 62 training pairs:
    # its held-out rotation error is lowest after ~60 steps at 3e-4 and exceeds the zero-motion
    # baseline after ~120 steps at 1e-3 (measured), so it gets the shorter, gentler schedule
    # and a smaller required training-loss factor (measured 1.9; the others 3.9 and more).
    [("vonet", 80, 1e-3, 2.0), ("latentnet", 60, 3e-4, 1.5), ("convnet", 80, 1e-3, 2.0)],
)
def test_pose_nets_learn_with_frozen_fusenet(name, steps, lr, factor, synthetic_pairs,
                                             pretrained_fusenet):  # fmt: skip
    train_pairs, valid = synthetic_pairs
    fusenet, fstate = pretrained_fusenet
    make, loss, evaluate = fusion_pose.MODELS[name]
    model, state = make(key=jax.random.key(2), fusenet=fusenet, fusenet_state=fstate)
    res = train.fit(model, state, loss, train_pairs, steps=steps, optimizer=optax.adam(lr),
                    key=jax.random.key(3), valid=valid, evaluate_fn=evaluate, every=steps,
                    filter_spec=fusion_pose.trainable(model), progress=False)  # fmt: skip
    # Frozen FuseNet: bit-identical leaves (filter spec) and untouched running statistics.
    assert same_arrays(res.model.fusenet, fusenet)
    assert same_arrays(res.state.substate(res.model.fusenet), fstate)
    first, last = res.history["loss"][0], float(np.mean(res.history["loss"][-5:]))
    v = res.validation
    print(name, "loss", first, "->", last, "valid", {k: round(float(x), 5) for k, x in v.items()})
    # The training pose loss falls by `factor` (mean of the last 5 steps against the first).
    assert last < first / factor, (first, last)
    assert v["pose_error_t"] < v["zero_motion_t"], v
    assert v["pose_error_r"] < v["zero_motion_r"], v

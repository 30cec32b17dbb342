"""Tests of msjax.nets.layers: shapes, float32, batch-norm state under vmap, dropout modes."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.nets import layers


def _vmapped(block):
    """Block vmapped over a batch with one shared (pmean-reduced) state, as the models do."""
    return jax.vmap(block, in_axes=(0, None), out_axes=(0, None), axis_name=layers.BATCH_AXIS)


@pytest.mark.parametrize(
    ("kernel", "stride", "padding", "size"), [(3, 1, 1, 12), (7, 2, 3, 13), (5, 2, 0, 12)]
)
def test_conv_block_shape_and_dtype(key, kernel, stride, padding, size):
    block, state = eqx.nn.make_with_state(layers.ConvBlock)(
        2, 4, kernel, stride, padding, batch_norm=False, key=key
    )
    # float64 input (x64 test config) must not promote the float32 weights.
    x = jnp.ones((2, size, size + 1), jnp.float64)
    y, _ = block(x, state)
    expect = (
        4,
        layers.conv_output_size(size, kernel, stride, padding),
        layers.conv_output_size(size + 1, kernel, stride, padding),
    )
    assert y.shape == expect
    assert y.dtype == jnp.float32
    # The closed form itself, checked once by hand: (13 + 6 - 7) // 2 + 1 = 7.
    assert layers.conv_output_size(13, 7, 2, 3) == 7


def test_deconv_block_doubles_size(key):
    block, state = eqx.nn.make_with_state(layers.DeconvBlock)(3, 2, 4, 2, 1, key=key)
    y, _ = _vmapped(block)(jnp.ones((2, 3, 5, 7), jnp.float32), state)
    assert y.shape == (2, 2, 10, 14)
    assert y.dtype == jnp.float32


def test_deconv_block_per_axis_output_padding(key):
    # The autoencoders' decoders restore odd sizes: (H - 1) s - 2 p + k + op per axis,
    # (5 - 1) 2 - 2 + 3 + 1 = 10 rows and (7 - 1) 2 - 2 + 3 + 0 = 13 columns.
    block, state = eqx.nn.make_with_state(layers.DeconvBlock)(
        3, 2, 3, 2, 1, output_padding=(1, 0), batch_norm=False, activation=False, key=key
    )
    assert block.norm is None and block.conv.bias is not None  # no norm: the conv has a bias
    y, _ = _vmapped(block)(jnp.ones((2, 3, 5, 7), jnp.float32), state)
    assert y.shape == (2, 2, 10, 13)


def test_leaky_relu_slope():
    np.testing.assert_array_equal(
        np.asarray(layers.leaky_relu(jnp.array([-2.0, 0.0, 3.0]))), [-0.2, 0.0, 3.0]
    )


def test_batch_norm_state_under_vmap(key):
    block, state = eqx.nn.make_with_state(layers.ConvBlock)(
        1, 3, 3, 1, 1, activation=False, key=key
    )
    x = 2.0 + 3.0 * jax.random.normal(jax.random.key(1), (6, 1, 8, 8), jnp.float32)
    y, new_state = _vmapped(block)(x, state)
    # Training mode normalises with the batch statistics over (batch, h, w): per-channel mean 0
    # and variance 1 up to float32 rounding and eps = 1e-5 in the denominator.
    np.testing.assert_allclose(np.asarray(jnp.mean(y, axis=(0, 2, 3))), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jnp.var(y, axis=(0, 2, 3))), 1.0, rtol=1e-3)
    # The running statistics moved away from their initial (0, 1).
    before = jax.tree_util.tree_leaves(state)
    after = jax.tree_util.tree_leaves(new_state)
    assert any(
        not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(before, after, strict=True)
    )
    # Inference uses the running statistics and leaves the state untouched.
    y_inf, inf_state = _vmapped(lambda a, s: block(a, s, inference=True))(x, new_state)
    leaves = zip(
        jax.tree_util.tree_leaves(new_state), jax.tree_util.tree_leaves(inf_state), strict=True
    )
    for a, b in leaves:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(y_inf), np.asarray(y))


def _lstm_reference(cells, xs: np.ndarray) -> np.ndarray:
    """Stacked LSTM in float64 numpy (gates i, f, g, o as equinox's LSTMCell)."""

    def sigmoid(z):
        return 1 / (1 + np.exp(-z))

    seq = xs.astype(np.float64)
    for cell in cells:
        wi, wh, b = (np.asarray(a, np.float64) for a in (cell.weight_ih, cell.weight_hh, cell.bias))
        h = c = np.zeros(wh.shape[1])
        out = []
        for x in seq:
            i, f, g, o = np.split(wi @ x + wh @ h + b, 4)
            c = sigmoid(f) * c + sigmoid(i) * np.tanh(g)
            h = sigmoid(o) * np.tanh(c)
            out.append(h)
        seq = np.stack(out)
    return seq


# One compiled call per module structure, shared by the LSTM tests.
_apply = eqx.filter_jit(lambda m, x, s, k, inf: m(x, s, key=k, inference=inf))


def test_lstm_stack_matches_reference(key):
    stack, state = eqx.nn.make_with_state(layers.LSTMStack)(6, 5, 3, return_sequence=True, key=key)
    xs = np.random.default_rng(2).normal(size=(7, 6)).astype(np.float32)
    ys, _ = _apply(stack, xs, state, None, True)
    assert ys.shape == (7, 5)
    assert ys.dtype == jnp.float32
    # float32 against float64 over 7 steps of 3 layers of O(1) activations: 1e-5 absolute.
    np.testing.assert_allclose(np.asarray(ys), _lstm_reference(stack.cells, xs), atol=1e-5)
    last = layers.LSTMStack(6, 5, 3, key=key)  # same key: same weights
    np.testing.assert_array_equal(np.asarray(last.cells[0].weight_ih),
                                  np.asarray(stack.cells[0].weight_ih))  # fmt: skip
    np.testing.assert_allclose(np.asarray(_apply(last, xs, state, None, True)[0]),
                               np.asarray(ys[-1]), atol=1e-6)  # fmt: skip


def test_lstm_stack_dropout_modes(key, unchecked):
    stack, state = eqx.nn.make_with_state(layers.LSTMStack)(6, 8, 2, dropout=0.5, key=key)
    xs = np.random.default_rng(3).normal(size=(4, 6)).astype(np.float32)
    y_inf = _apply(stack, xs, state, None, True)[0]
    # Inference: no dropout, the plain stack.
    np.testing.assert_allclose(np.asarray(y_inf), _lstm_reference(stack.cells, xs)[-1], atol=1e-5)
    y_train = _apply(stack, xs, state, jax.random.key(4), False)[0]
    assert not np.allclose(np.asarray(y_train), np.asarray(y_inf))
    with unchecked(), pytest.raises(ValueError, match="xs"):
        stack(xs[0], state, inference=True)
    with pytest.raises(ValueError, match="num_layers"):
        layers.LSTMStack(6, 8, 0, key=key)


def test_mlp_shapes_and_dropout(key, unchecked):
    mlp, state = eqx.nn.make_with_state(layers.MLP)(10, [16, 8], 6, dropout=0.5, key=key)
    x = jnp.linspace(-1.0, 1.0, 10)
    assert [(lay.in_features, lay.out_features) for lay in mlp.layers] == [
        (10, 16),
        (16, 8),
        (8, 6),
    ]
    y_inf, _ = _apply(mlp, x, state, None, True)
    assert y_inf.shape == (6,) and y_inf.dtype == jnp.float32
    # Inference equals the plain Linear -> leaky ReLU chain (on the float32 input it casts to).
    ref = x.astype(jnp.float32)
    for lay in mlp.layers[:-1]:
        ref = layers.leaky_relu(lay(ref))
    np.testing.assert_allclose(np.asarray(y_inf), np.asarray(mlp.layers[-1](ref)), atol=1e-6)
    y1, _ = _apply(mlp, x, state, jax.random.key(5), False)
    y2, _ = _apply(mlp, x, state, jax.random.key(6), False)
    assert not np.allclose(np.asarray(y1), np.asarray(y2))
    with pytest.raises(RuntimeError, match="key"):
        mlp(x, state)  # training with dropout needs a key
    with unchecked(), pytest.raises(ValueError, match="flat"):
        mlp(x[None], state, inference=True)


def test_sequential_and_count_params(key):
    k1, k2 = jax.random.split(key)

    def make():
        return layers.Sequential(
            [
                layers.ConvBlock(2, 8, 3, 2, 1, key=k1),
                layers.ConvBlock(8, 4, 3, 1, 1, batch_norm=False, activation=False, key=k2),
            ]
        )

    seq, state = eqx.nn.make_with_state(make)()
    x = jnp.ones((3, 2, 8, 8), jnp.float32)
    y, _ = _vmapped(seq)(x, state)
    feats, _ = _vmapped(seq.features)(x, state)
    manual = _vmapped(seq.blocks[0])(x, state)[0]
    manual = _vmapped(seq.blocks[1])(manual, state)[0]
    np.testing.assert_array_equal(np.asarray(y), np.asarray(manual))
    assert [f.shape for f in feats] == [(3, 8, 4, 4), (3, 4, 4, 4)]
    # conv 2->8 3x3 without bias + BN gamma/beta: 2*8*9 + 2*8 = 160; conv 8->4 3x3 with bias:
    # 8*4*9 + 4 = 292. The abstract tree (no allocation) counts the same.
    assert layers.count_params(seq) == 160 + 292
    abstract, _ = eqx.filter_eval_shape(eqx.nn.make_with_state(make))
    assert layers.count_params(abstract) == 452


def test_init_matches_equinox_distribution(key):
    lin = layers.init(eqx.nn.Linear, 400, 300, dtype=jnp.float32, key=key)
    ref = eqx.nn.Linear(400, 300, dtype=jnp.float32, key=key)
    assert jax.tree_util.tree_structure(lin) == jax.tree_util.tree_structure(ref)
    assert lin.weight.shape == (300, 400) and lin.weight.dtype == jnp.float32
    w = np.asarray(lin.weight)
    lim = 1 / np.sqrt(400)
    assert np.abs(w).max() <= lim
    # U(-lim, lim) has std lim / sqrt(3); 120 000 draws estimate it to ~0.2 %: 1 % tolerance.
    np.testing.assert_allclose(w.std(), lim / np.sqrt(3), rtol=1e-2)
    # Deterministic in the key, different for another key.
    again = layers.init(eqx.nn.Linear, 400, 300, dtype=jnp.float32, key=key)
    np.testing.assert_array_equal(np.asarray(again.weight), w)
    other = layers.init(eqx.nn.Linear, 400, 300, dtype=jnp.float32, key=jax.random.key(9))
    assert not np.array_equal(np.asarray(other.weight), w)
    # LSTM cells use ±1/sqrt(hidden) for every weight, as equinox.
    cell = layers.init(eqx.nn.LSTMCell, 6, 16, dtype=jnp.float32, key=key)
    assert np.abs(np.asarray(cell.weight_ih)).max() <= 0.25
    assert np.abs(np.asarray(cell.weight_ih)).max() > 0.2  # 384 draws reach near the bound
    # Traced keys (abstract instantiation) fall back to equinox's constructor.
    abstract = eqx.filter_eval_shape(
        lambda k: layers.init(eqx.nn.Conv2d, 3, 5, 3, dtype=jnp.float32, key=k), key
    )
    assert abstract.weight.shape == (5, 3, 3, 3)


def test_split_gives_distinct_keys(key):
    keys = layers.split(key, 4)
    data = [tuple(np.asarray(jax.random.key_data(k)).tolist()) for k in keys]
    assert len(set(data)) == 4
    assert [np.asarray(jax.random.key_data(k)).tolist() for k in layers.split(key, 4)] == [
        list(d) for d in data
    ]
    legacy = layers.split(jax.random.PRNGKey(0), 3)
    assert all(k.shape == (2,) and k.dtype == jnp.uint32 for k in legacy)

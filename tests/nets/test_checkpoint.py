"""Tests of `msjax.nets.checkpoint`: bit-exact round trip, corrupt and mismatched files."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from msjax.nets import checkpoint, train
from tests.nets.helpers import make_tiny

OPT = optax.adam(1e-3)


@pytest.fixture(scope="module")
def trees():
    """A tiny model with batch norm and dropout, its state and a non-trivial Adam state."""
    model, state = make_tiny(key=jax.random.key(0))
    params = eqx.filter(model, eqx.is_inexact_array)
    grads = jax.tree.map(lambda x: jnp.full_like(x, 0.25), params)
    opt_state = OPT.init(params)
    _, opt_state = train.optimizer_update(OPT, grads, opt_state, params)
    # Values that must survive bit for bit: a negative zero, a subnormal and NaN-free noise.
    w = np.asarray(model.head.weight).copy()
    w[0, 0], w[0, 1] = -0.0, np.float32(1e-42)
    model = eqx.tree_at(lambda m: m.head.weight, model, jnp.asarray(w))
    return model, state, opt_state


def arrays(tree):
    return [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def test_round_trip_bit_exact(trees, tmp_path):
    model, state, opt_state = trees
    path = checkpoint.save(tmp_path / "sub" / "a.eqx", model, state, opt_state, 7,
                           {"note": "x", "history": {"loss": [1.0, 0.5]}}, name="flow",
                           config="small")  # fmt: skip
    out = checkpoint.load(path, model, state, opt_state, name="flow", config="small")
    assert out.step == 7 and out.meta["history"] == {"loss": [1.0, 0.5]}
    for a, b in zip(arrays(out[:3]), arrays((model, state, opt_state)), strict=True):
        # Bit-exact: compare the raw bytes (distinguishes -0.0 from 0.0), and the dtype.
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    assert out.model.head.weight[0, 1] == np.float32(1e-42)
    assert np.signbit(np.asarray(out.model.head.weight)[0, 0])
    # Static fields and the tree structure come back too.
    assert jax.tree.structure(out.model) == jax.tree.structure(model)
    header = checkpoint.read_header(path)
    assert header["model"] == "flow" and header["config"] == "small" and header["step"] == 7
    assert header["format"] == checkpoint.FORMAT_VERSION
    # Weak types follow the `like` tree (the fresh batch-norm counter is a weak scalar).
    weak = [x.weak_type for x in jax.tree.leaves(state) if isinstance(x, jax.Array)]
    assert any(weak)
    assert [x.weak_type for x in jax.tree.leaves(out.state) if isinstance(x, jax.Array)] == weak
    # Abstract `like` trees are enough to load (no allocation of a second model).
    like = eqx.filter_eval_shape(lambda: (model, state, opt_state))
    again = checkpoint.load(path, *like)
    assert arrays(again.model)[0].tobytes() == arrays(model)[0].tobytes()
    # Saving over an existing checkpoint replaces it and leaves no temporary file behind.
    checkpoint.save(path, model, state, opt_state, 8)
    assert checkpoint.read_header(path)["step"] == 8
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.eqx"]


def test_corrupt_files_raise(trees, tmp_path):
    model, state, opt_state = trees
    path = checkpoint.save(tmp_path / "a.eqx", model, state, opt_state, 1)
    raw = path.read_bytes()
    cases = {
        "truncated": raw[: len(raw) - 10],
        "header": raw[:40],
        "magic": b"PK" + raw[2:],
        "flipped": raw[:-5] + bytes([raw[-5] ^ 0xFF]) + raw[-4:],
        "empty": b"",
    }
    expected = {
        "truncated": "truncated",
        "header": "truncated header",
        "magic": "not an msjax checkpoint",
        "flipped": "checksum",
        "empty": "not an msjax checkpoint",
    }
    for case, content in cases.items():
        bad = tmp_path / f"{case}.eqx"
        bad.write_bytes(content)
        with pytest.raises(ValueError, match=expected[case]) as info:
            checkpoint.load(bad, model, state, opt_state)
        assert str(bad) in str(info.value), case
    with pytest.raises(ValueError, match="no such file"):
        checkpoint.load(tmp_path / "missing.eqx", model, state, opt_state)


def test_mismatches_raise(trees, tmp_path):
    model, state, opt_state = trees
    path = checkpoint.save(tmp_path / "a.eqx", model, state, opt_state, 3, name="flow",
                           config="small")  # fmt: skip
    with pytest.raises(ValueError, match="model 'flow', expected 'vonet'"):
        checkpoint.load(path, model, state, opt_state, name="vonet")
    with pytest.raises(ValueError, match="config 'small', expected 'faithful'"):
        checkpoint.load(path, model, state, opt_state, config="faithful")
    # Another architecture: a wider head. The message names the first differing leaf.
    wide = eqx.tree_at(lambda m: m.head, model, eqx.nn.Linear(8, 7, key=jax.random.key(1)))
    with pytest.raises(ValueError, match=r"\['model'\]\.head\.weight shape \(6, 8\)") as info:
        checkpoint.load(path, wide, state, opt_state)
    assert str(path) in str(info.value)
    # Another optimiser: a different state tree (SGD has no moments).
    sgd = optax.sgd(1e-3).init(eqx.filter(model, eqx.is_inexact_array))
    with pytest.raises(ValueError, match="does not match"):
        checkpoint.load(path, model, state, sgd)
    # A float64 model where the file holds float32.
    f64 = jax.tree.map(lambda x: x.astype(jnp.float64) if eqx.is_inexact_array(x) else x, model)
    with pytest.raises(ValueError, match="float32.*float64"):
        checkpoint.load(path, f64, state, opt_state)


def test_bad_save_arguments(trees, tmp_path):
    model, state, opt_state = trees
    with pytest.raises(ValueError, match="meta is not JSON"):
        checkpoint.save(tmp_path / "a.eqx", model, state, opt_state, 0, {"x": object()})
    with pytest.raises(ValueError, match="step must be >= 0"):
        checkpoint.save(tmp_path / "a.eqx", model, state, opt_state, -1)
    assert not (tmp_path / "a.eqx").exists()

"""Tests of msjax/nets/registry.py: the `msjax train` keys, their stages and the memory estimate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.nets import registry


def test_registry_resolves_every_model():
    assert set(registry.REGISTRY) == {
        "flow", "deepvio", "abstraction", "autoencoder-alexnet", "autoencoder-inception",
        "fusenet", "vonet", "latentnet", "convnet",
    }  # fmt: skip
    for name, entry in registry.REGISTRY.items():
        assert set(entry.recipes) == {"small", "faithful"}, name
        for stage in entry.stages:
            make, loss, evaluate = registry.stage_functions(stage, name)
            assert callable(make) and callable(loss) and callable(evaluate)
    missing = registry.Stage("x", "no_such_module", "MODELS:x")
    with pytest.raises(ModuleNotFoundError, match=r"'demo' needs the module msjax\.nets\.no_such"):
        registry.stage_functions(missing, "demo")
    with pytest.raises(ValueError, match="has no MODELS"):
        registry.stage_functions(registry.Stage("x", "flow", "MODELS:nope"), "demo")


def test_memory_estimate_counts_intermediates():
    def f(x):
        return jnp.sin(x) * 2.0  # two (1000,) float32 intermediates

    jaxpr = jax.make_jaxpr(f)(jnp.zeros(1000, jnp.float32)).jaxpr
    assert registry._jaxpr_bytes(jaxpr) == 2 * 4000

    def g(x):
        return jax.lax.scan(lambda c, _: (jnp.cos(c), None), x, length=5)[0]

    # The body's one (1000,) intermediate, kept once per iteration, plus the scan's output.
    jaxpr = jax.make_jaxpr(g)(jnp.zeros(1000, jnp.float32)).jaxpr
    assert registry._jaxpr_bytes(jaxpr) == 5 * 4000 + 4000


def test_load_pairs_holds_out_the_end_of_every_sequence(monkeypatch):
    # Stand-in for the renderer: sequence i's pairs carry pose[:, 0] = 100 i + time index.
    from msjax.nets import data

    def fake_pairs(names, *, seed, duration, resolution):
        (name,) = names
        i = ("a", "b").index(name)
        p = data.random_pairs(10, key=jax.random.key(i), resolution=(16, 12))
        pose = np.array(p.pose)
        pose[:, 0] = 100 * i + np.arange(10)
        return p._replace(pose=pose)

    monkeypatch.setattr(data, "pairs", fake_pairs)
    recipe = registry.Recipe(("a", "b"), 1.0, (16, 12), 4, 1e-3, 10, split=0.8)
    train, valid = registry.load_pairs(recipe)
    np.testing.assert_array_equal(train.pose[:, 0], [*range(8), *range(100, 108)])
    np.testing.assert_array_equal(valid.pose[:, 0], [8, 9, 108, 109])

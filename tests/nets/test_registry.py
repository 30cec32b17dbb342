"""Tests of msjax/nets/registry.py: the `msjax train` keys, their stages and the memory estimate."""

import jax
import jax.numpy as jnp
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

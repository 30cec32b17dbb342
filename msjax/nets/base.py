"""Conventions every building block of `msjax.nets.layers` shares, and its fast initialisation.

Float32 parameters (`DTYPE`), the leaky ReLU of slope `NEGATIVE_SLOPE`, the name of the vmapped
batch axis (`BATCH_AXIS`), and `split` / `init`, which draw initial weights by numpy for concrete
keys (the "Initialisation" note of `msjax.nets.layers`).
"""

import math
from typing import Any, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

BATCH_AXIS = "batch"
"""Name of the vmapped batch axis that every `eqx.nn.BatchNorm` here reduces over."""

NEGATIVE_SLOPE = 0.1
"""Slope of the leaky ReLU for negative inputs."""

DTYPE = jnp.float32

_M = TypeVar("_M", bound=eqx.Module)


def check_config(config: str) -> None:
    """Raise `ValueError` naming `config` unless it is "small" or "faithful"."""
    if config not in ("small", "faithful"):
        raise ValueError(f"config must be 'small' or 'faithful', got {config!r}")


def leaky_relu(x: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """Leaky ReLU with slope `NEGATIVE_SLOPE` (0.1) for negative inputs."""
    return jax.nn.leaky_relu(jnp.asarray(x), NEGATIVE_SLOPE)


def split_or_none(key: PRNGKeyArray | None, n: int) -> list[PRNGKeyArray | None]:
    """`n` sub-keys of `key`, or `n` Nones when there is no key (inference / no dropout)."""
    if key is None:
        return [None] * n
    return list(jax.random.split(key, n))


def _key_bits(key: PRNGKeyArray) -> Array:
    return jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key


def _is_concrete(key: PRNGKeyArray) -> bool:
    """True outside any trace: inside `jit` / `eval_shape` even a closed-over key's bits trace."""
    return not isinstance(jnp.asarray(_key_bits(key)), jax.core.Tracer)


def _numpy_rng(key: PRNGKeyArray) -> np.random.Generator:
    """A numpy generator seeded by the bits of a concrete (typed or legacy uint32) key."""
    return np.random.default_rng(np.asarray(_key_bits(key), np.uint32).ravel().tolist())


def split(key: PRNGKeyArray, n: int) -> list[PRNGKeyArray]:
    """`n` independent initialisation sub-keys of `key`, cheap for concrete keys.

    Concrete keys: the sub-keys' bits are drawn by numpy from a generator seeded by `key`
    (eager `jax.random.split` compiles a threefry kernel per `n`, seconds each on a loaded
    CPU). Traced keys (inside `jit` / `filter_eval_shape`): `jax.random.split`.
    """
    if not _is_concrete(key):
        return list(jax.random.split(key, n))
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        shape = jax.random.key_data(key).shape
        bits = _numpy_rng(key).integers(0, 2**32, (n, *shape), dtype=np.uint32)
        return list(jax.random.wrap_key_data(jnp.asarray(bits), impl=jax.random.key_impl(key)))
    bits = _numpy_rng(key).integers(0, 2**32, (n, *np.shape(key)), dtype=np.uint32)
    return [jnp.asarray(b) for b in bits]


def init(cls: type[_M], *args: Any, key: PRNGKeyArray, **kwargs: Any) -> _M:
    """Build an equinox layer (`Conv*`, `ConvTranspose*`, `Linear`, `LSTMCell`) quickly.

    The result has equinox's own default initialisation distribution - every weight and bias
    uniform in `±1/sqrt(fan_in)` (`fan_in` = input channels x kernel size, or input features;
    `±1/sqrt(hidden)` for `LSTMCell`) - but for a concrete key the values are drawn by numpy
    from a generator seeded by the key, not by eager `jax.random` (which compiles one threefry
    kernel per weight shape: tens of seconds for a network on this CPU). With a traced key
    (`jit`, `filter_eval_shape`) it calls `cls(*args, key=key, **kwargs)` unchanged.
    """
    if not _is_concrete(key):
        return cls(*args, key=key, **kwargs)
    abstract = eqx.filter_eval_shape(cls, *args, key=key, **kwargs)
    if isinstance(abstract, eqx.nn.LSTMCell):
        lim = 1.0 / math.sqrt(abstract.hidden_size)
    else:
        fan_in = math.prod(abstract.weight.shape[1:])
        lim = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 1.0
    rng = _numpy_rng(key)

    def draw(leaf: Any) -> Any:
        if isinstance(leaf, jax.ShapeDtypeStruct):
            return jnp.asarray(rng.uniform(-lim, lim, leaf.shape).astype(leaf.dtype))
        return leaf

    return jax.tree.map(draw, abstract)


def as_f32(x: ArrayLike) -> Array:
    """`x` as a float32 (`DTYPE`) array: the blocks cast their inputs on entry."""
    return jnp.asarray(x, dtype=DTYPE)

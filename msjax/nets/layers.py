"""Building blocks of the thesis's networks (chapters 4-5): conv / deconv blocks, LSTM stack, MLP.

Every block is a frozen `equinox.Module` on UNBATCHED inputs with one calling convention,

    block(x, state, *, key=None, inference=False) -> (y, state)

so that blocks with batch norm (`eqx.nn.State`) and blocks with dropout (a key) compose in
`Sequential` without special cases; blocks without state pass `state` through unchanged. Callers
`jax.vmap(..., axis_name="batch")` over the batch: `eqx.nn.BatchNorm` reduces its statistics over
the named axis `BATCH_AXIS`. Build a model with `eqx.nn.make_with_state(Cls)(...)` to get its
initial state.

Parameters are float32 (networks run in float32, DESIGN.md §2); inputs are cast to float32 on
entry, so float64 callers (the x64 test configuration) do not promote the weights. The
activation is the leaky ReLU with slope 0.1 used throughout the thesis (FlowNet convention).

Initialisation: equinox's default distributions (uniform in `±1/sqrt(fan_in)`), but drawn by
numpy from a generator seeded by the key when the key is concrete (`init`, `split`): eager
`jax.random` compiles one threefry kernel per weight shape, which made building a small network
take tens of seconds on the 2-core CI machine. Under `jit` / `eqx.filter_eval_shape` (traced
keys) the layers fall back to equinox's own `jax.random` initialisation (same distribution,
other values), so `faithful` models still instantiate abstractly without allocating.

The blocks live in `base` (conventions, `init`, `split`), `conv` (`ConvBlock`, `DeconvBlock`) and
`dense` (`LSTMStack`, `MLP`); this module re-exports them and composes them (`Sequential`,
`vmap_batch`, `transplant`, `count_params`).
"""

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets.base import (
    BATCH_AXIS,
    DTYPE,
    NEGATIVE_SLOPE,
    as_f32,
    check_config,
    init,
    leaky_relu,
    split,
    split_or_none,
)
from msjax.nets.conv import ConvBlock, DeconvBlock, conv_output_size
from msjax.nets.dense import (
    GRAVITY,
    MLP,
    DenseHead,
    LSTMStack,
    normalise_imu,
    quiet_head,
    quiet_output,
)


class Sequential(eqx.Module):
    """Blocks applied in order, threading `(x, state)` and one sub-key per block."""

    blocks: tuple[eqx.Module, ...]

    def __init__(self, blocks: Sequence[eqx.Module]):
        """Args: `blocks`, each with the `(x, state, *, key, inference) -> (y, state)` call."""
        self.blocks = tuple(blocks)

    def __call__(
        self,
        x: Float[ArrayLike, "..."],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "..."], eqx.nn.State]:
        """Apply every block in turn; returns the last output and the updated state."""
        keys = split_or_none(key, len(self.blocks))
        y = as_f32(x)
        for block, k in zip(self.blocks, keys, strict=True):
            y, state = block(y, state, key=k, inference=inference)  # type: ignore[operator]
        return y, state

    def features(
        self,
        x: Float[ArrayLike, "..."],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[list[Float[Array, "..."]], eqx.nn.State]:
        """Like `__call__` but returns every block's output (for skip connections)."""
        keys = split_or_none(key, len(self.blocks))
        y = as_f32(x)
        outs = []
        for block, k in zip(self.blocks, keys, strict=True):
            y, state = block(y, state, key=k, inference=inference)  # type: ignore[operator]
            outs.append(y)
        return outs, state


def vmap_batch(
    model: Callable[..., Any],
    state: eqx.nn.State,
    x: Float[ArrayLike, "n ..."],
    key: PRNGKeyArray | None,
    inference: bool,
) -> tuple[Any, eqx.nn.State]:
    """Apply an unbatched `model(x, state, *, key, inference)` over the leading axis of `x`.

    Batch norm reduces over `BATCH_AXIS`; the state is shared (`out_axes=None`). With a key
    (training with dropout / sampling) each sample gets its own sub-key
    `jax.random.split(key, n)`; without one the model is called without a key.

    Returns:
        `(outputs stacked on a leading n axis, state)`.
    """
    if key is None:
        return jax.vmap(lambda xi: model(xi, state, inference=inference),
                        axis_name=BATCH_AXIS, out_axes=(0, None))(x)  # fmt: skip
    keys = jax.random.split(key, jnp.shape(x)[0])
    return jax.vmap(lambda xi, ki: model(xi, state, key=ki, inference=inference),
                    axis_name=BATCH_AXIS, out_axes=(0, None))(x, keys)  # fmt: skip


def transplant(
    model: Any,
    state: eqx.nn.State,
    where: Callable[[Any], Any],
    part: Any,
    part_state: eqx.nn.State,
) -> tuple[Any, eqx.nn.State]:
    """Put a trained sub-network `part` into `model` at `where`, with its batch-norm statistics.

    `eqx.nn.make_with_state` names each state by its path in the model it built, so a part
    trained inside another model cannot simply be inserted: its parameters are copied into the
    same-structured sub-network `where(model)` (built with the same hyper-parameters) and the
    values of its states are copied from `part_state` to the slots of `model`'s `state`.

    Args:
        model, state: the new model (from `make_with_state`) and its state.
        where: selects the sub-network to replace, e.g. `lambda m: m.encoder`.
        part, part_state: the trained sub-network and a state holding its statistics.

    Returns:
        `(model, state)` with `where(model)` equal to `part` in every parameter and state value.

    Raises:
        ValueError: `part` and `where(model)` differ in structure (other hyper-parameters).
    """

    def is_index(x):
        return isinstance(x, eqx.nn.StateIndex)

    target = where(model)
    new_leaves, treedef = jax.tree_util.tree_flatten(target, is_leaf=is_index)
    old_leaves, old_def = jax.tree_util.tree_flatten(part, is_leaf=is_index)
    if treedef != old_def:  # type: ignore[operator]
        raise ValueError(f"part {type(part).__name__} does not match the model's sub-network "
                         "(different hyper-parameters)")  # fmt: skip
    leaves = []
    for new, old in zip(new_leaves, old_leaves, strict=True):
        if is_index(new):
            state = state.set(new, part_state.get(old))
            leaves.append(new)
        else:
            leaves.append(old)
    merged = jax.tree_util.tree_unflatten(treedef, leaves)
    return eqx.tree_at(where, model, merged), state


def count_params(tree: object) -> int:
    """Number of scalar parameters (inexact array leaves) of a model, concrete or abstract.

    Works on `eqx.filter_eval_shape` results (`jax.ShapeDtypeStruct` leaves), so `faithful`
    configurations are counted without allocating them. Batch-norm running statistics live in
    the `eqx.nn.State`, not the model, and are not counted.
    """
    total = 0
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, jax.ShapeDtypeStruct | jax.Array) and jnp.issubdtype(
            leaf.dtype, jnp.inexact
        ):
            size = 1
            for d in leaf.shape:
                size *= int(d)
            total += size
    return total


__all__ = [
    "BATCH_AXIS",
    "DTYPE",
    "GRAVITY",
    "MLP",
    "NEGATIVE_SLOPE",
    "ConvBlock",
    "DeconvBlock",
    "DenseHead",
    "LSTMStack",
    "Sequential",
    "check_config",
    "conv_output_size",
    "count_params",
    "init",
    "leaky_relu",
    "normalise_imu",
    "quiet_head",
    "quiet_output",
    "split",
    "transplant",
    "vmap_batch",
]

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
"""

import math
from collections.abc import Callable, Sequence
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
_Padding = int | str | Sequence[int] | Sequence[tuple[int, int]]


def check_config(config: str) -> None:
    """Raise `ValueError` naming `config` unless it is "small" or "faithful"."""
    if config not in ("small", "faithful"):
        raise ValueError(f"config must be 'small' or 'faithful', got {config!r}")


def leaky_relu(x: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """Leaky ReLU with slope `NEGATIVE_SLOPE` (0.1) for negative inputs."""
    return jax.nn.leaky_relu(jnp.asarray(x), NEGATIVE_SLOPE)


def _split(key: PRNGKeyArray | None, n: int) -> list[PRNGKeyArray | None]:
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


def _as_f32(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=DTYPE)


def _batch_norm(channels: int, momentum: float) -> eqx.nn.BatchNorm:
    """The blocks' batch norm: statistics over the vmapped `BATCH_AXIS`, float32."""
    return eqx.nn.BatchNorm(channels, BATCH_AXIS, momentum=momentum, mode="batch", dtype=DTYPE)


class _ConvBase(eqx.Module):
    """Fields and call of `ConvBlock` / `DeconvBlock`: conv, optional batch norm, leaky ReLU."""

    conv: eqx.nn.Conv2d | eqx.nn.ConvTranspose2d
    norm: eqx.nn.BatchNorm | None
    activation: bool = eqx.field(static=True)

    def __call__(
        self,
        x: Float[ArrayLike, "c_in h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "c_out h_out w_out"], eqx.nn.State]:
        """Apply the block; returns the feature map and the updated batch-norm state."""
        del key
        y = self.conv(_as_f32(x))
        if self.norm is not None:
            y, state = self.norm(y, state, inference=inference)
        if self.activation:
            y = leaky_relu(y)
        return y, state


class ConvBlock(_ConvBase):
    """Conv2d, then optional batch norm, then optional leaky ReLU, on a `(C, H, W)` image.

    With batch norm the convolution has no bias (the norm's shift replaces it). The output size
    per spatial axis is `floor((H + 2 p - k) / s) + 1` for an integer padding `p`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: _Padding = 0,
        *,
        batch_norm: bool = True,
        activation: bool = True,
        momentum: float = 0.9,
        key: PRNGKeyArray,
    ):
        """Args:
        in_channels, out_channels: channels before / after.
        kernel_size, stride, padding: as `eqx.nn.Conv2d` (square kernel; padding an int, pairs
            or "SAME"/"VALID").
        batch_norm: add `eqx.nn.BatchNorm(axis_name="batch", mode="batch")`.
        activation: apply the leaky ReLU (False for a linear prediction layer).
        momentum: running-statistics momentum of the batch norm.
        key: initialisation key.
        """
        self.conv = init(
            eqx.nn.Conv2d,
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=padding,
            use_bias=not batch_norm,
            dtype=DTYPE,
            key=key,
        )
        self.norm = _batch_norm(out_channels, momentum) if batch_norm else None
        self.activation = activation


class DeconvBlock(_ConvBase):
    """ConvTranspose2d, then optional batch norm, then optional leaky ReLU, on `(C, H, W)`.

    The output size per spatial axis is `(H - 1) s - 2 p + k + output_padding`; FlowNetS's
    upsampling deconvolutions use `k = 4, s = 2, p = 1`, which doubles the size exactly.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: _Padding = 0,
        *,
        output_padding: int | tuple[int, int] = 0,
        batch_norm: bool = True,
        activation: bool = True,
        momentum: float = 0.9,
        key: PRNGKeyArray,
    ):
        """Args as `ConvBlock`, plus `output_padding`: extra rows/columns on one side, one int
        for both axes or `(rows, columns)` (the autoencoders' decoders restore odd sizes)."""
        self.conv = init(
            eqx.nn.ConvTranspose2d,
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=padding,
            output_padding=output_padding,
            use_bias=not batch_norm,
            dtype=DTYPE,
            key=key,
        )
        self.norm = _batch_norm(out_channels, momentum) if batch_norm else None
        self.activation = activation


class LSTMStack(eqx.Module):
    """`num_layers` stacked `eqx.nn.LSTMCell`s run over a `(T, input_size)` sequence.

    Layer `i + 1` reads the hidden outputs of layer `i` at every time step; each layer is one
    `lax.scan` from zero initial hidden and cell states. Dropout (rate `dropout`) is applied
    between layers in training, never after the last one and never in inference.
    """

    cells: tuple[eqx.nn.LSTMCell, ...]
    dropout: eqx.nn.Dropout
    hidden: int = eqx.field(static=True)
    return_sequence: bool = eqx.field(static=True)

    def __init__(
        self,
        input_size: int,
        hidden: int,
        num_layers: int = 3,
        *,
        dropout: float = 0.0,
        return_sequence: bool = False,
        key: PRNGKeyArray,
    ):
        """Args:
        input_size: features per time step (6 for `[gyro, accel]` IMU samples).
        hidden: hidden size of every layer (thesis: 1000 or 100, DESIGN.md §16).
        num_layers: number of stacked cells (thesis 4.1: 3).
        dropout: dropout rate between layers.
        return_sequence: return all `(T, hidden)` outputs of the last layer instead of the
            last one `(hidden,)`.
        key: initialisation key.
        """
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        keys = split(key, num_layers)
        sizes = [input_size] + [hidden] * (num_layers - 1)
        self.cells = tuple(
            init(eqx.nn.LSTMCell, n_in, hidden, dtype=DTYPE, key=k)
            for n_in, k in zip(sizes, keys, strict=True)
        )
        self.dropout = eqx.nn.Dropout(dropout)
        self.hidden = hidden
        self.return_sequence = return_sequence

    def __call__(
        self,
        xs: Float[ArrayLike, "t n_in"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "t hidden"] | Float[Array, " hidden"], eqx.nn.State]:
        """Run the stack; returns the last layer's outputs (all steps or the last) and `state`.

        A key is needed only in training with `dropout > 0`.
        """
        ys = _as_f32(xs)
        if ys.ndim != 2:
            raise ValueError(f"xs must have shape (T, input_size), got {ys.shape}")
        keys = _split(key, len(self.cells))
        for i, cell in enumerate(self.cells):
            if i > 0:
                ys = self.dropout(ys, key=keys[i], inference=inference)
            zero = jnp.zeros((self.hidden,), DTYPE)

            def step(carry, x, cell=cell):
                h, c = cell(x, carry)
                return (h, c), h

            _, ys = jax.lax.scan(step, (zero, zero), ys)
        return (ys if self.return_sequence else ys[-1]), state


class MLP(eqx.Module):
    """Dense head: `Linear -> leaky ReLU -> dropout` per hidden width, then a final `Linear`.

    `MLP(n_in, [4000, 3000, 2000, 1500, 1000, 500], 6)` is thesis Table 4's pose head.
    """

    layers: tuple[eqx.nn.Linear, ...]
    dropout: eqx.nn.Dropout

    def __init__(
        self,
        in_features: int,
        widths: Sequence[int],
        out_features: int = 6,
        *,
        dropout: float = 0.0,
        key: PRNGKeyArray,
    ):
        """Args:
        in_features: size of the flat input vector.
        widths: hidden layer widths (may be empty: a single linear layer).
        out_features: size of the output (6 for a pose `[t, r]`).
        dropout: dropout rate after every hidden activation.
        key: initialisation key.
        """
        sizes = [in_features, *widths, out_features]
        keys = split(key, len(sizes) - 1)
        self.layers = tuple(
            init(eqx.nn.Linear, a, b, dtype=DTYPE, key=k)
            for a, b, k in zip(sizes[:-1], sizes[1:], keys, strict=True)
        )
        self.dropout = eqx.nn.Dropout(dropout)

    def __call__(
        self,
        x: Float[ArrayLike, " n_in"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, " n_out"], eqx.nn.State]:
        """Apply the head to a flat vector; a key is needed in training when `dropout > 0`."""
        y = _as_f32(x)
        if y.ndim != 1:
            raise ValueError(f"x must be a flat vector, got shape {y.shape}")
        keys = _split(key, len(self.layers))
        for layer, k in zip(self.layers[:-1], keys, strict=False):
            y = self.dropout(leaky_relu(layer(y)), key=k, inference=inference)
        return self.layers[-1](y), state


DenseHead = MLP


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
        keys = _split(key, len(self.blocks))
        y = _as_f32(x)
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
        keys = _split(key, len(self.blocks))
        y = _as_f32(x)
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


def quiet_output(layer: eqx.nn.Linear) -> eqx.nn.Linear:
    """A pose output layer with its weights divided by 100 and a zero bias.

    Frame-to-frame poses are centimetres and milliradians; a default-initialised output layer
    predicts O(0.1-1), so training would first spend its steps shrinking it. Starting near
    zero motion (the baseline every pose net must beat) is the usual regression practice.
    """
    bias = jnp.zeros((layer.weight.shape[0],), layer.weight.dtype)
    return eqx.tree_at(lambda m: (m.weight, m.bias), layer, (0.01 * layer.weight, bias))


def quiet_head(head: MLP) -> MLP:
    """`head` with its output layer passed through `quiet_output`."""
    return eqx.tree_at(lambda m: m.layers[-1], head, quiet_output(head.layers[-1]))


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


def conv_output_size(size: int, kernel: int, stride: int = 1, padding: int = 0) -> int:
    """Spatial output size of a convolution: `floor((size + 2 padding - kernel) / stride) + 1`."""
    return (size + 2 * padding - kernel) // stride + 1

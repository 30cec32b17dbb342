"""Building blocks on feature vectors: the stacked LSTM over a sequence, the dense (MLP) head.

The calling convention and the initialisation are those of `msjax.nets.layers`; `quiet_head`
starts a pose head near zero motion, `normalise_imu` scales IMU samples for the LSTM encoders.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets.base import DTYPE, as_f32, init, leaky_relu, split, split_or_none

GRAVITY = 9.81
"""Accelerometer normalisation (m/s^2): the IMU encoders read accel / g, so both halves are O(1)."""


def normalise_imu(imu: Float[ArrayLike, "m 6"]) -> Float[Array, "m 6"]:
    """`[gyro (rad/s), accel / GRAVITY]` in float32 from `[gyro (rad/s), accel (m/s^2)]` samples."""
    scale = jnp.asarray([1.0, 1.0, 1.0] + [1.0 / GRAVITY] * 3, DTYPE)
    return as_f32(imu) * scale[None, :]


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
        ys = as_f32(xs)
        if ys.ndim != 2:
            raise ValueError(f"xs must have shape (T, input_size), got {ys.shape}")
        keys = split_or_none(key, len(self.cells))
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
        y = as_f32(x)
        if y.ndim != 1:
            raise ValueError(f"x must be a flat vector, got shape {y.shape}")
        keys = split_or_none(key, len(self.layers))
        for layer, k in zip(self.layers[:-1], keys, strict=False):
            y = self.dropout(leaky_relu(layer(y)), key=k, inference=inference)
        return self.layers[-1](y), state


DenseHead = MLP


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

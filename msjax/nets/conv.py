"""Convolutional building blocks: `ConvBlock` and `DeconvBlock` (conv, batch norm, leaky ReLU).

The calling convention and the initialisation are those of `msjax.nets.layers`.
"""

from collections.abc import Sequence
from typing import Any

import equinox as eqx
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets.base import BATCH_AXIS, DTYPE, as_f32, init, leaky_relu

_Padding = int | str | Sequence[int] | Sequence[tuple[int, int]]


def _batch_norm(channels: int, momentum: float) -> eqx.nn.BatchNorm:
    """The blocks' batch norm: statistics over the vmapped `BATCH_AXIS`, float32."""
    return eqx.nn.BatchNorm(channels, BATCH_AXIS, momentum=momentum, mode="batch", dtype=DTYPE)


def _conv_and_norm(
    cls: type[eqx.nn.Conv2d] | type[eqx.nn.ConvTranspose2d],
    in_channels: int,
    out_channels: int,
    kernel_size: int,
    stride: int,
    padding: _Padding,
    *,
    batch_norm: bool,
    momentum: float,
    key: PRNGKeyArray,
    **conv_kwargs: Any,
) -> tuple[eqx.nn.Conv2d | eqx.nn.ConvTranspose2d, eqx.nn.BatchNorm | None]:
    """The blocks' (transposed) convolution, without bias under batch norm, then their norm."""
    conv = init(
        cls,
        in_channels,
        out_channels,
        kernel_size,
        stride=stride,
        padding=padding,
        **conv_kwargs,
        use_bias=not batch_norm,
        dtype=DTYPE,
        key=key,
    )
    return conv, (_batch_norm(out_channels, momentum) if batch_norm else None)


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
        y = self.conv(as_f32(x))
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
        self.conv, self.norm = _conv_and_norm(
            eqx.nn.Conv2d, in_channels, out_channels, kernel_size, stride, padding,
            batch_norm=batch_norm, momentum=momentum, key=key,
        )  # fmt: skip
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
        self.conv, self.norm = _conv_and_norm(
            eqx.nn.ConvTranspose2d, in_channels, out_channels, kernel_size, stride, padding,
            batch_norm=batch_norm, momentum=momentum, key=key, output_padding=output_padding,
        )  # fmt: skip
        self.activation = activation


def conv_output_size(size: int, kernel: int, stride: int = 1, padding: int = 0) -> int:
    """Spatial output size of a convolution: `floor((size + 2 padding - kernel) / stride) + 1`."""
    return (size + 2 * padding - kernel) // stride + 1

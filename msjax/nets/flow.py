"""FlowNetS-style optical-flow network (thesis 4.1, Table 2; Dosovitskiy et al. 2015).

Input: the two grey frames k, k+1 of one modality stacked as channels, `(2, h, w)` in [0, 1].
Output: the flow `(du, dv)` from frame k to k+1 in pixels of the input, `(2, h, w)`.

Encoder (thesis Table 2): nine `ConvBlock`s (conv, batch norm, leaky ReLU 0.1) named conv1,
conv2, conv3, conv3_1, conv4, conv4_1, conv5, conv5_1, conv6 with kernels 11, 7, 5, 3, 3, 3, 3,
3, 3, paddings 3, 2, 2, 1, 1, 1, 1, 1, 1 and (`faithful`) channels 64, 128, 256, 256, 512, 512,
512, 512, 1024. Table 2's stride column says 1 everywhere; that reading leaves a 1024-channel
convolution at full resolution and nothing for FlowNetS's refinement decoder to upsample, and
the thesis says the flow component "is identical to that of the original paper". We therefore
take the strides of FlowNetS: 2 on conv1, conv2, conv3, conv4, conv5, conv6 and 1 on the `_1`
layers (`STRIDES`), and keep the table's kernels and paddings. With those paddings the sizes are
not exact halves (`layers.conv_output_size`), so the decoder fits every upsampled map to its skip
connection by cropping or zero-padding at the bottom / right (FlowNet's Caffe `crop`).

Refinement decoder (FlowNetS): from conv6 down to conv2, at each level a 3x3 conv predicts a flow
(`predict_flow6..3`), a `k4 s2 p1` transposed conv upsamples the features (`deconv5..2`, 512,
256, 128, 64 channels, leaky ReLU, no batch norm as in FlowNetS) and another upsamples the flow
(`upflow6..3`, 2 -> 2, no bias); features, skip and flow are concatenated for the next level;
`predict_flow2` at the conv2 resolution (about 1/4) is resized bilinearly to the input size.
Predictions are in input pixels divided by `flow_scale` (FlowNet's 20; `small`: 2, since the
synthetic 96x72 flows are a few pixels).

Loss (FlowNet's multi-scale EPE): every prediction flow6..flow2, bilinearly resized to the input
size, against the ground truth with its valid mask, weighted 0.005, 0.01, 0.02, 0.08, 0.32 and
normalised by the weights' sum, so the loss is in pixels (we resize predictions up rather than
targets down so the valid mask applies exactly).

`small` (the test / CPU configuration) keeps the topology and divides every channel count by 8.
"""

from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from msjax.nets import layers, losses
from msjax.nets.pairs import Pairs

KERNELS = (11, 7, 5, 3, 3, 3, 3, 3, 3)
"""Encoder kernels conv1 ... conv6 (thesis Table 2)."""
PADDINGS = (3, 2, 2, 1, 1, 1, 1, 1, 1)
"""Encoder paddings (thesis Table 2)."""
STRIDES = (2, 2, 2, 1, 2, 1, 2, 1, 2)
"""Encoder strides (FlowNetS; Table 2's all-ones column is inconsistent, module docstring)."""
LAYER_NAMES = (
    "conv1",
    "conv2",
    "conv3",
    "conv3_1",
    "conv4",
    "conv4_1",
    "conv5",
    "conv5_1",
    "conv6",
)

CHANNELS = {
    "faithful": (64, 128, 256, 256, 512, 512, 512, 512, 1024),
    "small": (8, 16, 32, 32, 64, 64, 64, 64, 128),
}
"""Encoder channels per configuration (faithful: thesis Table 2; small: / 8)."""
DECODER_CHANNELS = {"faithful": (512, 256, 128, 64), "small": (64, 32, 16, 8)}
"""Channels of deconv5, deconv4, deconv3, deconv2 (FlowNetS; small: / 8)."""
FLOW_SCALE = {"faithful": 20.0, "small": 2.0}

LOSS_WEIGHTS = (0.005, 0.01, 0.02, 0.08, 0.32)
"""Multi-scale loss weights of flow6, flow5, flow4, flow3, flow2 (FlowNet training)."""

# Encoder outputs used as skip connections by the decoder levels 5, 4, 3, 2.
_SKIPS = (7, 5, 3, 1)

Modality = Literal["visible", "thermal"]


def _fit(x: Float[Array, "c h w"], hw: Sequence[int]) -> Float[Array, "c h2 w2"]:
    """Crop or zero-pad `x` at the bottom / right to spatial size `hw` (static shapes)."""
    h, w = hw
    x = x[:, :h, :w]
    return jnp.pad(x, ((0, 0), (0, h - x.shape[1]), (0, w - x.shape[2])))


def _resize(flow: Float[Array, "2 h w"], hw: Sequence[int]) -> Float[Array, "2 h2 w2"]:
    """Bilinear resize of a flow map; values stay in input pixels (no rescaling)."""
    return jax.image.resize(flow, (flow.shape[0], *hw), "linear")


class FlowNetS(eqx.Module):
    """FlowNetS: Table 2 encoder + refinement decoder, `(2, h, w)` frames -> `(2, h, w)` flow."""

    encoder: tuple[layers.ConvBlock, ...]
    predict: tuple[layers.ConvBlock, ...]
    deconv: tuple[layers.DeconvBlock, ...]
    upflow: tuple[eqx.nn.ConvTranspose2d, ...]
    modality: Modality = eqx.field(static=True)
    flow_scale: float = eqx.field(static=True)
    in_channels: int = eqx.field(static=True)

    def __init__(
        self,
        channels: Sequence[int],
        decoder_channels: Sequence[int],
        *,
        modality: Modality = "visible",
        flow_scale: float = 20.0,
        in_channels: int = 2,
        key: PRNGKeyArray,
    ):
        """Args:
        channels: the nine encoder widths conv1 ... conv6.
        decoder_channels: the four widths deconv5 ... deconv2.
        modality: which `Pairs` fields `loss` / `evaluate` read ("visible" or "thermal").
        flow_scale: predictions are flow / flow_scale (FlowNet: 20).
        in_channels: input channels (2: two grey frames).
        key: initialisation key.
        """
        if len(channels) != 9 or len(decoder_channels) != 4:
            raise ValueError(
                f"channels needs 9 and decoder_channels 4 widths, got {len(channels)} and "
                f"{len(decoder_channels)}"
            )
        if modality not in ("visible", "thermal"):
            raise ValueError(f"modality must be 'visible' or 'thermal', got {modality!r}")
        keys = iter(layers.split(key, 9 + 5 + 4 + 4))
        ins = [in_channels, *channels[:-1]]
        self.encoder = tuple(
            layers.ConvBlock(a, b, k, s, p, key=next(keys))
            for a, b, k, s, p in zip(ins, channels, KERNELS, STRIDES, PADDINGS, strict=True)
        )
        # Decoder level inputs: conv6, then concat(skip, deconv, upflow) per level.
        level_in = [channels[8]]
        for skip, dec in zip(_SKIPS, decoder_channels, strict=True):
            level_in.append(channels[skip] + dec + 2)
        self.predict = tuple(
            layers.ConvBlock(c, 2, 3, 1, 1, batch_norm=False, activation=False, key=next(keys))
            for c in level_in
        )
        self.deconv = tuple(
            layers.DeconvBlock(c, d, 4, 2, 1, batch_norm=False, key=next(keys))
            for c, d in zip(level_in[:4], decoder_channels, strict=True)
        )
        # A transposed conv without bias or norm is linear in the flow, as FlowNetS's upflow.
        self.upflow = tuple(
            layers.init(
                eqx.nn.ConvTranspose2d,
                2,
                2,
                4,
                2,
                padding=1,
                use_bias=False,
                dtype=layers.DTYPE,
                key=next(keys),
            )
            for _ in range(4)
        )
        self.modality = modality
        self.flow_scale = float(flow_scale)
        self.in_channels = in_channels

    def multiscale(
        self,
        frames: Float[ArrayLike, "c h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[tuple[Float[Array, "2 _ _"], ...], eqx.nn.State]:
        """The five predictions flow6, ..., flow2 (coarse to fine) in pixels / `flow_scale`.

        `frames` has `c = in_channels` channels (2: frames k and k+1).
        """
        del key
        x = jnp.asarray(frames, layers.DTYPE)
        if x.ndim != 3 or x.shape[0] != self.in_channels:
            raise ValueError(f"frames must be ({self.in_channels}, h, w), got {x.shape}")
        # Centre the [0, 1] images; the batch norm after conv1 does the rest.
        x = x - 0.5
        feats = []
        for block in self.encoder:
            x, state = block(x, state, inference=inference)
            feats.append(x)
        preds = []
        for level, skip in enumerate(_SKIPS):
            flow, state = self.predict[level](x, state, inference=inference)
            preds.append(flow)
            hw = feats[skip].shape[1:]
            up = _fit(self.upflow[level](flow), hw)
            de, state = self.deconv[level](x, state, inference=inference)
            x = jnp.concatenate([feats[skip], _fit(de, hw), up], axis=0)
        flow, state = self.predict[4](x, state, inference=inference)
        preds.append(flow)
        return tuple(preds), state

    def __call__(
        self,
        frames: Float[ArrayLike, "c h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "2 h w"], eqx.nn.State]:
        """Flow from frame k to k+1 in input pixels at the input resolution."""
        preds, state = self.multiscale(frames, state, key=key, inference=inference)
        hw = jnp.shape(frames)[1:]
        return _resize(preds[-1], hw) * self.flow_scale, state


def make(
    config: str = "small", *, key: PRNGKeyArray, modality: Modality = "visible", **overrides
) -> tuple[FlowNetS, eqx.nn.State]:
    """A FlowNetS of configuration `config` ("small" or "faithful") and its batch-norm state.

    Args:
        config: "faithful" (thesis Table 2 widths) or "small" (widths / 8).
        key: initialisation key.
        modality: "visible" or "thermal" (which `Pairs` fields the loss reads).
        overrides: `channels`, `decoder_channels`, `flow_scale`, `in_channels`.

    Raises:
        ValueError: an unknown config or override.
    """
    if config not in CHANNELS:
        raise ValueError(f"config must be 'small' or 'faithful', got {config!r}")
    allowed = {"channels", "decoder_channels", "flow_scale", "in_channels"}
    unknown = set(overrides) - allowed
    if unknown:
        raise ValueError(f"unknown overrides {sorted(unknown)}; allowed: {sorted(allowed)}")
    kwargs = {
        "channels": CHANNELS[config],
        "decoder_channels": DECODER_CHANNELS[config],
        "flow_scale": FLOW_SCALE[config],
        **overrides,
    }
    return eqx.nn.make_with_state(FlowNetS)(modality=modality, key=key, **kwargs)


def _fields(model: FlowNetS, batch: Pairs):
    if model.modality == "visible":
        return batch.visible, batch.flow_visible, batch.flow_valid_visible
    return batch.thermal, batch.flow_thermal, batch.flow_valid_thermal


def multiscale_epe(
    model: FlowNetS,
    preds: Sequence[Float[Array, "n 2 _ _"]],
    flow: Float[ArrayLike, "n 2 h w"],
    valid: Bool[ArrayLike, "n h w"],
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """FlowNet's weighted multi-scale EPE (px) and the EPE (px) of the finest prediction.

    Args:
        model: the network (for `flow_scale`).
        preds: batched predictions flow6 ... flow2 from `FlowNetS.multiscale`.
        flow, valid: ground-truth flow (input pixels) and its mask.
    """
    hw = jnp.shape(flow)[-2:]
    epes = []
    for p in preds:
        full = jax.vmap(lambda f: _resize(f, hw))(p) * model.flow_scale
        epes.append(losses.endpoint_error(full, flow, valid))
    total = sum(w * e for w, e in zip(LOSS_WEIGHTS, epes, strict=True)) / sum(LOSS_WEIGHTS)
    return jnp.asarray(total, layers.DTYPE), epes[-1]


def loss(
    model: FlowNetS, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray
) -> tuple[Float[Array, ""], tuple[eqx.nn.State, dict[str, Float[Array, ""]]]]:
    """Training loss: multi-scale EPE against the synthetic ground-truth flow of the modality.

    Returns `(loss, (state, {"epe_multiscale", "epe"}))`, both in pixels; batch norm in
    training mode (batch statistics, running statistics updated).
    """
    del key
    frames, flow, valid = _fields(model, batch)
    preds, state = jax.vmap(
        model.multiscale, in_axes=(0, None), out_axes=(0, None), axis_name=layers.BATCH_AXIS
    )(frames, state)
    total, epe = multiscale_epe(model, preds, flow, valid)
    return total, (state, {"epe_multiscale": total, "epe": epe})


def evaluate(model: FlowNetS, state: eqx.nn.State, batch: Pairs) -> dict[str, Float[Array, ""]]:
    """Inference-mode metrics "epe_multiscale", "epe" and "zero_flow_epe" (predicting 0), px."""
    frames, flow, valid = _fields(model, batch)
    preds, _ = jax.vmap(
        lambda f: model.multiscale(f, state, inference=True), axis_name=layers.BATCH_AXIS
    )(frames)
    total, epe = multiscale_epe(model, preds, flow, valid)
    zero = losses.endpoint_error(jnp.zeros_like(jnp.asarray(flow)), flow, valid)
    return {"epe_multiscale": total, "epe": epe, "zero_flow_epe": zero}


MODELS = {"flow": (make, loss, evaluate)}

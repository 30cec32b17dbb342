"""Autoencoder odometry (thesis 5.1): AlexNet- and Inception-style autoencoders, then a pose head.

Input (our reading, thesis 5.1.2 "concatenate the two images of different modalities"; odometry
needs two time steps): one `(4, h, w)` tensor per frame pair, channels `[visible_k, thermal_k,
visible_k+1, thermal_k+1]`, grey images in [0, 1]. The autoencoder is pretrained to reconstruct
that tensor with the SSIM loss `1 - SSIM(x, x̂)` (Wang et al. 2004; `losses.ssim`, mean over the
four channels); then the decoder is replaced by the pose head of Table 6 (dense 4000, 3000,
2000, 1500, 1000, 500, 6 with leaky ReLU) on the code, and the encoder + head are fine-tuned
with the pose loss `||t̂ - t|| + λ ||r̂ - r||`, λ = 15 (eq. 56).

Encoders (the thesis's Figs. 124-126 are not reproducible from its text; the faithful
configurations follow the papers it cites):
- AlexNet-style (Krizhevsky et al. 2012, the thesis's [184]: "a series of convolutional layers
  based on the dimensions and stride values of the original paper", each with batch norm and
  leaky ReLU, "the central portion ... a dense layer which acts as the code"): AlexNet's five
  convolutions 11x11/4 96, 5x5 256, 3x3 384, 3x3 384, 3x3 256 (paddings 2, 2, 1, 1, 1), its three
  3x3 stride-2 max-pools folded into the strides of convolutions 2, 3 and 5 (stride 2) so that
  the decoder can mirror every layer; flatten; dense code of 4096 (AlexNet's dense width). At
  224 x 224 the conv output is 256 x 7 x 7.
- Inception-style (Szegedy et al. 2015, the thesis's [186]): GoogLeNet's stem (7x7/2 64,
  3x3/2 64 in place of the max-pool, 1x1 64, 3x3 192, 3x3/2 192 in place of the max-pool), its
  blocks 3a (1x1 64 | 1x1 96 -> 3x3 128 | 1x1 16 -> 5x5 32 | max-pool 3x3/1 -> 1x1 32 = 256)
  and 3b (128 | 128 -> 192 | 32 -> 96 | 64 = 480), a 3x3/2 480 reduction, block 4a (192 |
  96 -> 208 | 16 -> 48 | 64 = 512), a 3x3/2 512 reduction; flatten; dense code of 1024
  (GoogLeNet's feature width). At 224 x 224: 512 x 7 x 7.
Decoders: "the encoder reversed". A dense layer back to the conv output, then every encoder
layer mirrored in reverse order: a convolution `c_in -> c_out` by a transposed convolution
`c_out -> c_in` with the same kernel, stride and padding and the output padding that restores
the encoder's size exactly; an Inception block `c_in -> c_out` by an Inception block
`c_out -> c_in` with the branch widths rescaled to sum to `c_in`. The last layer has no batch
norm or activation and a sigmoid maps it to [0, 1].

`small` configurations: channels / 8 (AlexNet 12, 32, 48, 48, 32; Inception widths / 8),
codes 64, the pose head's widths / 50 (80, 60, 40, 30, 20, 10), 96 x 72 (width x height)
inputs. Faithful: 224 x 224.

Trainer contract (DESIGN.md §11): `MODELS["autoencoder-alexnet"]`,
`MODELS["autoencoder-inception"]` hold `(make, loss, evaluate)` of the ODOMETRY model (encoder +
pose head; `make` takes a pretrained autoencoder as `autoencoder=..., autoencoder_state=...`,
else its encoder is fresh). The pretraining stage has its own triple in `PRETRAIN` (same keys):
`make_pretrain_<m>` builds the autoencoder, `loss_pretrain` / `evaluate_pretrain` are the SSIM
reconstruction loss; `to_odometry` swaps the decoder for the pose head keeping the encoder
(parameters and batch-norm statistics).
"""

from collections.abc import Callable, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from msjax.nets import layers, losses
from msjax.nets.pairs import Pairs

Config = Literal["small", "faithful"]

POSE_LAMBDA = 15.0
"""Rotation weight λ of the fine-tuning pose loss (thesis 5.1, eq. 56)."""

RESOLUTION: dict[str, tuple[int, int]] = {"small": (96, 72), "faithful": (224, 224)}
"""Default input (width, height) per configuration."""

HEAD_WIDTHS: dict[str, tuple[int, ...]] = {
    "small": (80, 60, 40, 30, 20, 10),
    "faithful": (4000, 3000, 2000, 1500, 1000, 500),
}
"""Hidden widths of the pose head, thesis Table 6 (Dense 1-6; Dense 7 is the 6-vector pose)."""

IN_CHANNELS = 4
"""Input channels: [visible_k, thermal_k, visible_k+1, thermal_k+1]."""

# A conv layer spec: (kernel, stride, padding, out channels). An Inception spec: the branch
# widths (1x1, 3x3 reduce, 3x3, 5x5 reduce, 5x5, pool projection) of Szegedy et al. Table 1.
_Conv = tuple[int, int, int, int]
_Incept = tuple[int, int, int, int, int, int]

ALEXNET: dict[str, tuple[_Conv, ...]] = {
    "faithful": ((11, 4, 2, 96), (5, 2, 2, 256), (3, 2, 1, 384), (3, 1, 1, 384), (3, 2, 1, 256)),
    "small": ((11, 4, 2, 12), (5, 2, 2, 32), (3, 2, 1, 48), (3, 1, 1, 48), (3, 2, 1, 32)),
}
INCEPTION: dict[str, tuple[_Conv | _Incept, ...]] = {
    "faithful": (
        (7, 2, 3, 64), (3, 2, 1, 64), (1, 1, 0, 64), (3, 1, 1, 192), (3, 2, 1, 192),
        (64, 96, 128, 16, 32, 32), (128, 128, 192, 32, 96, 64), (3, 2, 1, 480),
        (192, 96, 208, 16, 48, 64), (3, 2, 1, 512),
    ),
    "small": (
        (7, 2, 3, 8), (3, 2, 1, 8), (1, 1, 0, 8), (3, 1, 1, 24), (3, 2, 1, 24),
        (8, 12, 16, 2, 4, 4), (16, 16, 24, 4, 12, 8), (3, 2, 1, 60),
        (24, 12, 26, 2, 6, 8), (3, 2, 1, 64),
    ),
}  # fmt: skip
CODE: dict[str, dict[str, int]] = {
    "alexnet": {"faithful": 4096, "small": 64},
    "inception": {"faithful": 1024, "small": 64},
}


# --------------------------------------------------------------------------- blocks


class Inception(eqx.Module):
    """GoogLeNet block: 1x1 | 1x1 -> 3x3 | 1x1 -> 5x5 | max-pool 3x3/1 -> 1x1, concatenated.

    Every convolution has batch norm and leaky ReLU; output channels `b1 + b3 + b5 + bp`,
    spatial size unchanged (Szegedy et al. 2015, Fig. 2b).
    """

    b1: layers.ConvBlock
    b3: layers.Sequential
    b5: layers.Sequential
    bp: layers.ConvBlock
    pool: eqx.nn.MaxPool2d

    def __init__(self, in_channels: int, widths: _Incept, *, key: PRNGKeyArray):
        """Args: `in_channels`; `widths` = (1x1, 3x3 reduce, 3x3, 5x5 reduce, 5x5, pool proj)."""
        w1, w3r, w3, w5r, w5, wp = widths
        ks = jax.random.split(key, 6)
        self.b1 = layers.ConvBlock(in_channels, w1, 1, key=ks[0])
        self.b3 = layers.Sequential([layers.ConvBlock(in_channels, w3r, 1, key=ks[1]),
                                     layers.ConvBlock(w3r, w3, 3, 1, 1, key=ks[2])])  # fmt: skip
        self.b5 = layers.Sequential([layers.ConvBlock(in_channels, w5r, 1, key=ks[3]),
                                     layers.ConvBlock(w5r, w5, 5, 1, 2, key=ks[4])])  # fmt: skip
        self.bp = layers.ConvBlock(in_channels, wp, 1, key=ks[5])
        self.pool = eqx.nn.MaxPool2d(3, 1, 1)

    def __call__(self, x, state, *, key=None, inference=False):
        """`(c_in, h, w) -> (b1 + b3 + b5 + bp, h, w)`; returns `(y, state)`."""
        del key
        y1, state = self.b1(x, state, inference=inference)
        y3, state = self.b3(x, state, inference=inference)
        y5, state = self.b5(x, state, inference=inference)
        yp, state = self.bp(self.pool(x), state, inference=inference)
        return jnp.concatenate([y1, y3, y5, yp]), state


def _mirror_widths(widths: _Incept, out: int) -> _Incept:
    """Branch widths of the decoder block that maps back to `out` channels (same proportions)."""
    w1, w3r, w3, w5r, w5, wp = widths
    total = w1 + w3 + w5 + wp
    m1, m3, m5 = (max(1, v * out // total) for v in (w1, w3, w5))
    mr3, mr5 = (max(1, v * out // total) for v in (w3r, w5r))
    return (m1, mr3, m3, mr5, m5, out - m1 - m3 - m5)


def _is_conv(spec: Sequence[int]) -> bool:
    return len(spec) == 4


# --------------------------------------------------------------------------- networks


class Encoder(eqx.Module):
    """Convolutional encoder (AlexNet- or Inception-style layers) and the dense code."""

    blocks: layers.Sequential
    code: eqx.nn.Linear
    feature_shape: tuple[int, int, int] = eqx.field(static=True)
    resolution: tuple[int, int] = eqx.field(static=True)
    config: str = eqx.field(static=True)
    specs: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    def __init__(self, specs, code: int, resolution: tuple[int, int], config: str, *, key):
        """Args: layer `specs` (`ALEXNET` / `INCEPTION` rows); `code` size; (width, height);
        the config name (it selects the pose head's widths)."""
        w, h = resolution
        ks = jax.random.split(key, len(specs) + 1)
        blocks: list[eqx.Module] = []
        c = IN_CHANNELS
        for spec, k in zip(specs, ks[:-1], strict=True):
            if _is_conv(spec):
                kk, s, p, c_out = spec
                blocks.append(layers.ConvBlock(c, c_out, kk, s, p, key=k))
                h, w = layers.conv_output_size(h, kk, s, p), layers.conv_output_size(w, kk, s, p)
                c = c_out
            else:
                blocks.append(Inception(c, spec, key=k))
                c = spec[0] + spec[2] + spec[4] + spec[5]
            if h < 1 or w < 1:
                raise ValueError(f"resolution {resolution} is too small for the encoder")
        self.blocks = layers.Sequential(blocks)
        self.code = eqx.nn.Linear(c * h * w, code, dtype=layers.DTYPE, key=ks[-1])
        self.feature_shape = (c, h, w)
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.config = config
        self.specs = tuple(tuple(int(v) for v in spec) for spec in specs)

    def __call__(self, x, state, *, key=None, inference=False):
        """`(4, h, w)` -> `(code (d,), state)`."""
        x = jnp.asarray(x, layers.DTYPE)
        w, h = self.resolution
        if x.shape != (IN_CHANNELS, h, w):
            raise ValueError(f"x must have shape ({IN_CHANNELS}, {h}, {w}) = [visible_k, "
                             f"thermal_k, visible_k+1, thermal_k+1], got {x.shape}")  # fmt: skip
        y, state = self.blocks(x, state, key=key, inference=inference)
        return layers.leaky_relu(self.code(y.reshape(-1))), state


class Decoder(eqx.Module):
    """The encoder reversed (module docstring); sigmoid output `(4, h, w)` in (0, 1)."""

    expand: eqx.nn.Linear
    blocks: layers.Sequential
    feature_shape: tuple[int, int, int] = eqx.field(static=True)

    def __init__(self, specs, code: int, resolution: tuple[int, int], *, key):
        """Args: the ENCODER's layer `specs`, `code` size and input (width, height)."""
        w, h = resolution
        sizes, channels = [(h, w)], [IN_CHANNELS]
        for spec in specs:
            if _is_conv(spec):
                kk, s, p, c_out = spec
                h, w = layers.conv_output_size(h, kk, s, p), layers.conv_output_size(w, kk, s, p)
                channels.append(c_out)
            else:
                channels.append(spec[0] + spec[2] + spec[4] + spec[5])
            sizes.append((h, w))
        ks = jax.random.split(key, len(specs) + 1)
        blocks: list[eqx.Module] = []
        for i in reversed(range(len(specs))):
            spec, last = specs[i], i == 0
            c_in, c_out = channels[i + 1], channels[i]
            if _is_conv(spec):
                kk, s, p, _ = spec
                # Restore the encoder's input size exactly: (o - 1) s - 2p + k + op = i.
                (hi, wi), (ho, wo) = sizes[i], sizes[i + 1]
                op = (hi - ((ho - 1) * s - 2 * p + kk), wi - ((wo - 1) * s - 2 * p + kk))
                blocks.append(layers.DeconvBlock(c_in, c_out, kk, s, p, output_padding=op,
                                                 batch_norm=not last, activation=not last,
                                                 key=ks[i]))  # fmt: skip
            elif last:
                raise ValueError("the first encoder layer must be a convolution")
            else:
                blocks.append(Inception(c_in, _mirror_widths(spec, c_out), key=ks[i]))
        c, fh, fw = channels[-1], *sizes[-1]
        self.expand = eqx.nn.Linear(code, c * fh * fw, dtype=layers.DTYPE, key=ks[-1])
        self.blocks = layers.Sequential(blocks)
        self.feature_shape = (c, fh, fw)

    def __call__(self, code, state, *, key=None, inference=False):
        """`code (d,)` -> `(reconstruction (4, h, w), state)`."""
        y = layers.leaky_relu(self.expand(code)).reshape(self.feature_shape)
        y, state = self.blocks(y, state, key=key, inference=inference)
        return jax.nn.sigmoid(y), state


class Autoencoder(eqx.Module):
    """Pretraining model: encoder, code, decoder; `(4, h, w)` -> reconstruction `(4, h, w)`."""

    encoder: Encoder
    decoder: Decoder

    def __init__(self, specs, code: int, resolution: tuple[int, int], config: str, *, key):
        """Args: layer `specs`, `code` size, input (width, height), config name, key."""
        k1, k2 = jax.random.split(key)
        self.encoder = Encoder(specs, code, resolution, config, key=k1)
        self.decoder = Decoder(specs, code, resolution, key=k2)

    def __call__(self, x, state, *, key=None, inference=False):
        """Reconstruct `x`; returns `(x̂, state)`."""
        code, state = self.encoder(x, state, inference=inference)
        return self.decoder(code, state, inference=inference)


class Odometry(eqx.Module):
    """Fine-tuning model: the (pretrained) encoder and the Table 6 pose head; -> pose (6,)."""

    encoder: Encoder
    head: layers.MLP

    def __init__(self, specs, code: int, resolution: tuple[int, int], config: str, *,
                 dropout: float = 0.0, key: PRNGKeyArray):  # fmt: skip
        """Args: as `Encoder` (a fresh one; `to_odometry` transplants a pretrained one);
        dropout after each hidden dense layer of the head; key."""
        k1, k2 = jax.random.split(key)
        self.encoder = Encoder(specs, code, resolution, config, key=k1)
        head = layers.MLP(code, HEAD_WIDTHS[config], 6, dropout=dropout, key=k2)
        self.head = layers.quiet_head(head)

    def __call__(self, x, state, *, key=None, inference=False):
        """`(4, h, w)` -> `(pose [t (m), r (rad)], state)`; a key for dropout in training."""
        code, state = self.encoder(x, state, inference=inference)
        return self.head(code, state, key=key, inference=inference)


# --------------------------------------------------------------------------- make / loss


def _resolution(config: str, resolution: tuple[int, int] | None) -> tuple[int, int]:
    w, h = RESOLUTION[config] if resolution is None else resolution
    if int(w) != w or int(h) != h or w < 1 or h < 1:
        raise ValueError(f"resolution must be positive (width, height), got {resolution}")
    return int(w), int(h)


def _make_pretrain(arch: str, config: str, key, resolution) -> tuple[Autoencoder, eqx.nn.State]:
    layers.check_config(config)
    specs = ALEXNET[config] if arch == "alexnet" else INCEPTION[config]
    res = _resolution(config, resolution)
    return eqx.nn.make_with_state(Autoencoder)(specs, CODE[arch][config], res, config, key=key)


def make_pretrain_alexnet(config: str = "small", *, key: PRNGKeyArray,
                          resolution: tuple[int, int] | None = None,
                          ) -> tuple[Autoencoder, eqx.nn.State]:  # fmt: skip
    """The AlexNet-style autoencoder (pretraining stage) and its state; resolution (w, h)."""
    return _make_pretrain("alexnet", config, key, resolution)


def make_pretrain_inception(config: str = "small", *, key: PRNGKeyArray,
                            resolution: tuple[int, int] | None = None,
                            ) -> tuple[Autoencoder, eqx.nn.State]:  # fmt: skip
    """The Inception-style autoencoder (pretraining stage) and its state; resolution (w, h)."""
    return _make_pretrain("inception", config, key, resolution)


def to_odometry(
    autoencoder: Autoencoder,
    state: eqx.nn.State,
    *,
    key: PRNGKeyArray,
    dropout: float = 0.0,
) -> tuple[Odometry, eqx.nn.State]:
    """Replace the decoder by a fresh Table 6 pose head, keeping the encoder (thesis 5.1.2).

    Args:
        autoencoder: a (pretrained) `Autoencoder`.
        state: its state; the encoder's batch-norm statistics are carried over.
        key: initialisation key of the head; dropout: the head's dropout rate.

    Returns:
        `(Odometry, state)`; the encoder's parameters are the autoencoder's, unchanged.
    """
    enc = autoencoder.encoder
    model, new_state = eqx.nn.make_with_state(Odometry)(
        enc.specs, int(enc.code.out_features), enc.resolution, enc.config, dropout=dropout, key=key
    )
    return layers.transplant(model, new_state, lambda m: m.encoder, enc, state)


def _make_odometry(arch, config, key, autoencoder, autoencoder_state, resolution, dropout):
    layers.check_config(config)
    if autoencoder is None:
        if autoencoder_state is not None:
            raise ValueError("autoencoder_state given without autoencoder")
        specs = ALEXNET[config] if arch == "alexnet" else INCEPTION[config]
        return eqx.nn.make_with_state(Odometry)(
            specs, CODE[arch][config], _resolution(config, resolution), config, dropout=dropout,
            key=key,
        )  # fmt: skip
    if autoencoder_state is None:
        raise ValueError("autoencoder given without autoencoder_state")
    elif autoencoder.encoder.config != config:
        raise ValueError(f"autoencoder is {autoencoder.encoder.config!r}, config is {config!r}")
    return to_odometry(autoencoder, autoencoder_state, key=key, dropout=dropout)


def make_alexnet(config: str = "small", *, key: PRNGKeyArray,
                 autoencoder: Autoencoder | None = None,
                 autoencoder_state: eqx.nn.State | None = None,
                 resolution: tuple[int, int] | None = None, dropout: float = 0.0,
                 ) -> tuple[Odometry, eqx.nn.State]:  # fmt: skip
    """AlexNet-style odometry model: `to_odometry` of `autoencoder` (fresh when None)."""
    return _make_odometry("alexnet", config, key, autoencoder, autoencoder_state, resolution,
                          dropout)  # fmt: skip


def make_inception(config: str = "small", *, key: PRNGKeyArray,
                   autoencoder: Autoencoder | None = None,
                   autoencoder_state: eqx.nn.State | None = None,
                   resolution: tuple[int, int] | None = None, dropout: float = 0.0,
                   ) -> tuple[Odometry, eqx.nn.State]:  # fmt: skip
    """Inception-style odometry model: `to_odometry` of `autoencoder` (fresh when None)."""
    return _make_odometry("inception", config, key, autoencoder, autoencoder_state, resolution,
                          dropout)  # fmt: skip


def stack_frames(batch: Pairs) -> Float[Array, "n 4 h w"]:
    """The autoencoders' input: `[visible_k, thermal_k, visible_k+1, thermal_k+1]` per pair."""
    vis, thr = jnp.asarray(batch.visible, layers.DTYPE), jnp.asarray(batch.thermal, layers.DTYPE)
    n, _, h, w = vis.shape
    return jnp.stack([vis, thr], axis=2).reshape(n, IN_CHANNELS, h, w)


def loss_pretrain(model: Autoencoder, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray):
    """SSIM reconstruction loss `1 - SSIM(x, x̂)` of either autoencoder (pretraining stage).

    Returns `(loss, (state, {"ssim_loss", "ssim", "mse"}))`.
    """
    x = stack_frames(batch)
    rec, state = layers.vmap_batch(model, state, x, key, False)
    sim = losses.ssim(x, rec)
    return 1.0 - sim, (state, {"ssim_loss": 1.0 - sim, "ssim": sim, "mse": losses.mse(rec, x)})


def evaluate_pretrain(model: Autoencoder, state: eqx.nn.State, batch: Pairs) -> dict[str, Array]:
    """Inference-mode reconstruction metrics `{"ssim_loss", "ssim", "mse"}`."""
    x = stack_frames(batch)
    rec, _ = layers.vmap_batch(model, state, x, None, True)
    sim = losses.ssim(x, rec)
    return {"ssim_loss": 1.0 - sim, "ssim": sim, "mse": losses.mse(rec, x)}


def loss_odometry(model: Odometry, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray):
    """Fine-tuning pose loss (eq. 56, λ = 15) of either odometry model.

    Returns `(loss, (state, {"pose", "pose_t", "pose_r"}))` (mean translation / rotation error).
    """
    pred, state = layers.vmap_batch(model, state, stack_frames(batch), key, False)
    total, metrics = losses.pose_terms(pred, batch.pose, POSE_LAMBDA)
    return total, (state, metrics)


def evaluate_odometry(model: Odometry, state: eqx.nn.State, batch: Pairs) -> dict[str, Array]:
    """Inference-mode pose loss and `losses.pose_metrics` (errors, zero-motion baseline)."""
    pred, _ = layers.vmap_batch(model, state, stack_frames(batch), None, True)
    return losses.pose_metrics(pred, batch.pose, POSE_LAMBDA)


loss_alexnet = loss_inception = loss_odometry
evaluate_alexnet = evaluate_inception = evaluate_odometry
loss_pretrain_alexnet = loss_pretrain_inception = loss_pretrain
evaluate_pretrain_alexnet = evaluate_pretrain_inception = evaluate_pretrain

_Triple = tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]
MODELS: dict[str, _Triple] = {
    "autoencoder-alexnet": (make_alexnet, loss_alexnet, evaluate_alexnet),
    "autoencoder-inception": (make_inception, loss_inception, evaluate_inception),
}
"""Trainer registry of the odometry (fine-tuning) stage, DESIGN.md §11 contract."""

PRETRAIN: dict[str, _Triple] = {
    "autoencoder-alexnet": (make_pretrain_alexnet, loss_pretrain, evaluate_pretrain),
    "autoencoder-inception": (make_pretrain_inception, loss_pretrain, evaluate_pretrain),
}
"""The SSIM pretraining stage's `(make, loss, evaluate)` per trainer key."""

"""The pose networks on FuseNet's outputs: VoNet, LatentNet, ConvNet (thesis 5.2, Tables 7-9).

All three use the `λ = 15` pose loss (eq. 56) and hold a FROZEN FuseNet (`fusion.FuseNet`) as
their field `fusenet`; it runs in inference mode (batch-norm running statistics, `z = μ`,
state untouched) and its outputs pass through `lax.stop_gradient`, so the pose loss's
gradient with respect to every FuseNet leaf is exactly zero; `trainable(model)` is the
`eqx.filter` spec that excludes it (for `train.fit(filter_spec=...)`), which makes it
bit-identical after training. `make_vonet` etc. take a pretrained FuseNet as
`fusenet=..., fusenet_state=...` (e.g. from `recipes.pretrain_fusenet` or a checkpoint);
without it they build a fresh, untrained one (the trainer's default: pose nets then see random
fusions).
- VoNet (Table 7): the fused images of frames k and k+1 as 2 channels; convolutions 5/3/3,
  padding 0, stride 4, 64/128/256 channels, batch norm + leaky ReLU; flatten; dense 4000,
  3500, 3000, 2000, 1500, 500, 6. The flatten of 7680 = 256 x 5 x 6 fixes the input size:
  heights 301-364 and widths 365-428 px give 5 x 6; we use 320 x 384 (height x width) for every
  faithful model here (the text's 128 x 128 first-block output, i.e. 256 x 256 inputs, would
  give 256 x 4 x 4 = 4096).
- LatentNet (Table 8): the fused latent means of frames k and k+1 concatenated (2 x 256 = 512),
  dense 4000, 3500, 3000, 2000, 1500, 500, 6 with NO activation ("does not employ batch
  normalisation or the relu/leaky relu"): as written, an affine map factorised in 7 layers.
- ConvNet (Table 9): the third encoder blocks of both modalities of frames k and k+1,
  concatenated on channels (4 C3 = 1024 channels at h/8 x w/8). Table 9 repeats Table 7
  verbatim, including 2 input channels and stride 4, which cannot apply to the third block
  (40 x 48 at 320 x 384: stride 4 three times exhausts it). We keep its kernels (5, 3, 3),
  channels (64, 128, 256) and dense widths and use stride 2 with padding (2, 1, 1): at
  320 x 384, 40 x 48 -> 20 x 24 -> 10 x 12 -> 5 x 6, which reproduces the table's flatten
  7680 = 256 x 5 x 6.

`small` configurations: the FuseNet's (`fusion`: channels 8, 16, 32, latent 32, 96 x 72
inputs), pose convolutions 8, 16, 32 and dense widths / 50 (80, 70, 60, 40, 30, 10).

Every model follows the trainer contract (DESIGN.md §11): `make_<m>`, `loss_<m>`,
`evaluate_<m>` and `MODELS[m]` for `m` in vonet, latentnet, convnet. Input of the networks
(unbatched): `(2, 2, h, w)` = frames (k, k+1) x [visible, thermal].
"""

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Key, PRNGKeyArray, UInt32

from msjax.nets import layers, losses
from msjax.nets.fusion import ENCODER_CHANNELS, Fused, FuseNet, input_resolution
from msjax.nets.pairs import Pairs

POSE_CHANNELS: dict[str, tuple[int, int, int]] = {"small": (8, 16, 32), "faithful": (64, 128, 256)}
"""Convolution channels of VoNet (Table 7) and ConvNet (Table 9)."""
DENSE_WIDTHS: dict[str, tuple[int, ...]] = {
    "small": (80, 70, 60, 40, 30, 10),
    "faithful": (4000, 3500, 3000, 2000, 1500, 500),
}
"""Hidden widths of the pose heads of Tables 7-9 (the final width, 6, is the pose)."""

POSE_LAMBDA = 15.0
"""Rotation weight λ of the pose loss (thesis 5.1, eq. 56; also used for the 5.2 pose nets)."""

# Table 7 (VoNet): kernel, stride, padding per convolution.
_VONET_CONVS = ((5, 4, 0), (3, 4, 0), (3, 4, 0))
# Table 9 (ConvNet) as read in the module docstring: same kernels, stride 2, padding (2, 1, 1).
_CONVNET_CONVS = ((5, 2, 2), (3, 2, 1), (3, 2, 1))


def _frozen_fuse(fusenet: FuseNet, state: eqx.nn.State, x: Array) -> Fused:
    """The frozen FuseNet on frames (k, k+1): inference mode, outputs without gradient."""
    x = jnp.asarray(x, layers.DTYPE)
    w, h = fusenet.resolution
    if x.shape != (2, 2, h, w):
        raise ValueError(f"x must have shape (2, 2, {h}, {w}) = frames x [visible, thermal], "
                         f"got {x.shape}")  # fmt: skip
    # Per frame, unbatched: the frozen net's batch norm uses running statistics, so no batch
    # axis is needed and the two frames are independent.
    outs = [fusenet(x[i], state, inference=True)[0] for i in range(2)]
    out = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), *outs)
    return jax.lax.stop_gradient(out)


def _conv_stack(
    convs: Sequence[tuple[int, int, int]],
    channels: Sequence[int],
    shape: tuple[int, int, int],
    keys: Key[Array, " n"] | UInt32[Array, "n _"],
) -> tuple[layers.Sequential, tuple[int, int, int]]:
    """Conv blocks `(kernel, stride, padding)` x `channels` on `shape = (c, h, w)` inputs;
    `keys` holds one initialisation key per block, stacked (`jax.random.split`: typed keys
    `(n,)` or legacy uint32 key data `(n, 2)` or `(n, 4)`).

    Returns the blocks and their output shape `(c, h, w)` (sizes by `conv_output_size`).
    """
    c_in, h, w = shape
    blocks = []
    for (k, s, p), c, kk in zip(convs, channels, keys, strict=True):
        blocks.append(layers.ConvBlock(c_in, c, k, s, p, key=kk))
        h, w, c_in = layers.conv_output_size(h, k, s, p), layers.conv_output_size(w, k, s, p), c
    return layers.Sequential(blocks), (c_in, h, w)


class _ConvPoseNet(eqx.Module):
    """Fields and regression of VoNet / ConvNet: frozen FuseNet, conv blocks, dense head."""

    fusenet: FuseNet
    convs: layers.Sequential
    head: layers.MLP

    def _regress(self, maps, state, key, inference):
        """Conv blocks, flatten, head: `(c, h, w)` maps -> `(pose (6,), state)`."""
        k1, k2 = (None, None) if key is None else jax.random.split(key)
        y, state = self.convs(maps, state, key=k1, inference=inference)
        return self.head(y.reshape(-1), state, key=k2, inference=inference)


class VoNet(_ConvPoseNet):
    """Table 7: pose of frame k+1 in frame k from the two fused images (module docstring)."""

    def __init__(self, resolution, fuse_channels, channels, widths, *, dropout: float = 0.0,
                 fuse_options: dict[str, float] | None = None, key):  # fmt: skip
        """Args: input (width, height), channels and loss weights (`fuse_options`) of a fresh
        FuseNet (`make_vonet` transplants a pretrained one into it); conv `channels` (3); dense
        `widths`; dropout; key."""
        w, h = resolution
        ks = jax.random.split(key, 5)
        fusenet = FuseNet(resolution, fuse_channels, **(fuse_options or {}), key=ks[4])
        self.convs, (c, h, w) = _conv_stack(_VONET_CONVS, channels, (2, h, w), ks[:3])
        if h < 1 or w < 1:
            raise ValueError(f"resolution {fusenet.resolution} is too small for VoNet's convs")
        self.fusenet = fusenet
        head = layers.MLP(c * h * w, widths, 6, dropout=dropout, key=ks[3])
        self.head = layers.quiet_head(head)

    def __call__(self, x, state, *, key=None, inference=False):
        """`x` (2, 2, h, w) frames x [visible, thermal] -> (pose (6,), state)."""
        fused = _frozen_fuse(self.fusenet, state, x).image[:, 0]
        return self._regress(fused, state, key, inference)


class LatentNet(eqx.Module):
    """Table 8: pose from the two fused latent means, dense layers without activation."""

    fusenet: FuseNet
    dense: tuple[eqx.nn.Linear, ...]

    def __init__(self, resolution, fuse_channels, widths, *,
                 fuse_options: dict[str, float] | None = None, key):  # fmt: skip
        """Args: input (width, height) and channels of a fresh FuseNet (as `VoNet`); dense
        `widths` (the final 6 is added); key."""
        sizes = [2 * fuse_channels[2], *widths, 6]
        ks = jax.random.split(key, len(sizes))
        self.fusenet = FuseNet(resolution, fuse_channels, **(fuse_options or {}), key=ks[-1])
        dense = [
            eqx.nn.Linear(a, b, dtype=layers.DTYPE, key=k)
            for a, b, k in zip(sizes[:-1], sizes[1:], ks[:-1], strict=True)
        ]
        self.dense = (*dense[:-1], layers.quiet_output(dense[-1]))

    def __call__(self, x, state, *, key=None, inference=False):
        """`x` (2, 2, h, w) frames x [visible, thermal] -> (pose (6,), state)."""
        del key, inference
        y = _frozen_fuse(self.fusenet, state, x).mu.reshape(-1)
        for layer in self.dense:
            y = layer(y)
        return y, state


class ConvNet(_ConvPoseNet):
    """Table 9 as read in the module docstring: pose from the third encoder blocks."""

    def __init__(self, resolution, fuse_channels, channels, widths, *, dropout: float = 0.0,
                 fuse_options: dict[str, float] | None = None, key):  # fmt: skip
        """Args: as `VoNet`."""
        w, h = resolution
        ks = jax.random.split(key, 5)
        fusenet = FuseNet(resolution, fuse_channels, **(fuse_options or {}), key=ks[4])
        maps = (4 * fuse_channels[2], h // 8, w // 8)
        self.convs, (c, h, w) = _conv_stack(_CONVNET_CONVS, channels, maps, ks[:3])
        self.fusenet = fusenet
        head = layers.MLP(c * h * w, widths, 6, dropout=dropout, key=ks[3])
        self.head = layers.quiet_head(head)

    def __call__(self, x, state, *, key=None, inference=False):
        """`x` (2, 2, h, w) frames x [visible, thermal] -> (pose (6,), state)."""
        b3 = _frozen_fuse(self.fusenet, state, x).block3  # (frame, modality, C3, h8, w8)
        return self._regress(b3.reshape(-1, *b3.shape[-2:]), state, key, inference)


PoseNet = VoNet | LatentNet | ConvNet


def trainable(model: PoseNet) -> Any:
    """`eqx.filter` spec of a pose net's trainable leaves: every inexact array but the FuseNet's."""
    spec = jax.tree_util.tree_map(eqx.is_inexact_array, model)
    frozen = jax.tree_util.tree_map(lambda _: False, model.fusenet)
    return eqx.tree_at(lambda m: m.fusenet, spec, frozen)


def _make_pose(cls: type, config: str, key: PRNGKeyArray, fusenet: FuseNet | None,
               fusenet_state: eqx.nn.State | None, resolution, **kwargs):  # fmt: skip
    layers.check_config(config)
    if fusenet is None:
        if fusenet_state is not None:
            raise ValueError("fusenet_state given without fusenet")
        res, ch = input_resolution(config, resolution), ENCODER_CHANNELS[config]
    else:
        if fusenet_state is None:
            raise ValueError("fusenet given without fusenet_state (its batch-norm statistics)")
        if resolution is not None and tuple(resolution) != fusenet.resolution:
            raise ValueError(f"resolution {resolution} differs from the fusenet's "
                             f"{fusenet.resolution}")  # fmt: skip
        res, ch = fusenet.resolution, fusenet.channels
        kwargs["fuse_options"] = {
            "lambda_mse": fusenet.lambda_mse,
            "lambda_ssim": fusenet.lambda_ssim,
            "beta": fusenet.beta,
        }
    model, state = eqx.nn.make_with_state(cls)(res, ch, key=key, **kwargs)
    if fusenet is None or fusenet_state is None:
        return model, state
    return layers.transplant(model, state, lambda m: m.fusenet, fusenet, fusenet_state)


def make_vonet(config: str = "small", *, key: PRNGKeyArray, fusenet: FuseNet | None = None,
               fusenet_state: eqx.nn.State | None = None,
               resolution: tuple[int, int] | None = None, dropout: float = 0.0,
               ) -> tuple[VoNet, eqx.nn.State]:  # fmt: skip
    """A VoNet (Table 7) around `fusenet` (pretrained; a fresh one if None) and its state.

    Args:
        config: "small" or "faithful"; key: initialisation key.
        fusenet, fusenet_state: the pretrained FuseNet and its state (running statistics).
        resolution: input (width, height) when a fresh FuseNet is made.
        dropout: rate after each hidden dense layer.
    """
    return _make_pose(VoNet, config, key, fusenet, fusenet_state, resolution,
                      channels=POSE_CHANNELS[config], widths=DENSE_WIDTHS[config],
                      dropout=dropout)  # fmt: skip


def make_latentnet(config: str = "small", *, key: PRNGKeyArray, fusenet: FuseNet | None = None,
                   fusenet_state: eqx.nn.State | None = None,
                   resolution: tuple[int, int] | None = None,
                   ) -> tuple[LatentNet, eqx.nn.State]:  # fmt: skip
    """A LatentNet (Table 8) around `fusenet` (as `make_vonet`) and its state."""
    return _make_pose(LatentNet, config, key, fusenet, fusenet_state, resolution,
                      widths=DENSE_WIDTHS[config])  # fmt: skip


def make_convnet(config: str = "small", *, key: PRNGKeyArray, fusenet: FuseNet | None = None,
                 fusenet_state: eqx.nn.State | None = None,
                 resolution: tuple[int, int] | None = None, dropout: float = 0.0,
                 ) -> tuple[ConvNet, eqx.nn.State]:  # fmt: skip
    """A ConvNet (Table 9, module docstring's reading) around `fusenet` and its state."""
    return _make_pose(ConvNet, config, key, fusenet, fusenet_state, resolution,
                      channels=POSE_CHANNELS[config], widths=DENSE_WIDTHS[config],
                      dropout=dropout)  # fmt: skip


def _pose_inputs(batch: Pairs) -> Array:
    """(n, 2, 2, h, w) frames x [visible, thermal] from a `Pairs` batch."""
    return jnp.stack([jnp.asarray(batch.visible), jnp.asarray(batch.thermal)], axis=2)


def loss_pose(model: PoseNet, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray):
    """Pose loss (eq. 56, λ = 15) of any of the three pose nets; FuseNet gradients are zero.

    Returns `(loss, (state, {"pose", "pose_t", "pose_r"}))` (mean translation / rotation error).
    """
    pred, state = layers.vmap_batch(model, state, _pose_inputs(batch), key, False)
    total, metrics = losses.pose_terms(pred, batch.pose, POSE_LAMBDA)
    return total, (state, metrics)


def evaluate_pose(model: PoseNet, state: eqx.nn.State, batch: Pairs) -> dict[str, Array]:
    """Inference-mode pose loss and `losses.pose_metrics` (errors, zero-motion baseline)."""
    pred, _ = layers.vmap_batch(model, state, _pose_inputs(batch), None, True)
    return losses.pose_metrics(pred, batch.pose, POSE_LAMBDA)


loss_vonet = loss_latentnet = loss_convnet = loss_pose
evaluate_vonet = evaluate_latentnet = evaluate_convnet = evaluate_pose

MODELS: dict[str, tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]] = {
    "vonet": (make_vonet, loss_vonet, evaluate_vonet),
    "latentnet": (make_latentnet, loss_latentnet, evaluate_latentnet),
    "convnet": (make_convnet, loss_convnet, evaluate_convnet),
}
"""Trainer registry: `MODELS[name] = (make, loss, evaluate)` (DESIGN.md §11 contract)."""

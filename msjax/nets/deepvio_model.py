"""The DeepVIO network of thesis 4.1 (Fig. 51, Tables 2-4): its stages and `make`.

Flow networks, motion removal (Table 3), super-resolution (SRCNN), IMU encoder and pose head;
the data flow, the configurations and the training are described in `msjax.nets.deepvio`.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets import flow, layers

POOL = 15
"""Side of the flow maps fed to the motion-removal network (`msjax.nets.deepvio` docstring)."""
GRAVITY = layers.GRAVITY
"""Accelerometer normalisation (m/s^2): the IMU encoder reads accel / g."""

MR_KERNELS = (11, 7, 5, 3, 3, 3, 3)
"""Motion-removal kernels (thesis Table 3); padding 1 and stride 1 throughout."""
MR_CHANNELS = {
    "faithful": (1024, 2048, 4500, 5000, 5500, 5750, 5820),
    "small": (32, 64, 140, 156, 172, 180, 182),
}
MR_IMAGE = {"faithful": (1, 50, 60), "small": (1, 10, 12)}
"""Shape the motion-removal `Dense 1` output is reshaped to (faithful: 3000 units)."""
SR_CHANNELS = {"faithful": (64, 32), "small": (16, 8)}
SR_SCALE = 2
IMU_HIDDEN = {"faithful": 1000, "small": 32}
HEAD_WIDTHS = {
    "faithful": (4000, 3000, 2000, 1500, 1000, 500),
    "small": (100, 75, 50, 38, 25, 12),
}
"""Table 4 Dense 1-6 (Dense 7 is the 6-vector pose)."""
DROPOUT = 0.2


class MotionRemoval(eqx.Module):
    """Thesis Table 3: `(c, h, w)` flows -> 15 x 15 -> seven convs -> Dense -> coarse image."""

    convs: layers.Sequential
    dense: eqx.nn.Linear
    pool: int = eqx.field(static=True)
    image: tuple[int, int, int] = eqx.field(static=True)

    def __init__(
        self,
        in_channels: int,
        channels: Sequence[int],
        image: tuple[int, int, int],
        *,
        pool: int = POOL,
        key: PRNGKeyArray,
    ):
        """Args:
        in_channels: stacked flow channels (4: two flows).
        channels: the seven conv widths (Table 3).
        image: `(c, h, w)` the Dense output is reshaped to; `c h w` is Dense 1's width.
        pool: side of the resized input; with Table 3's kernels 15 gives a 1 x 1 last map.
        key: initialisation key.
        """
        if len(channels) != len(MR_KERNELS):
            raise ValueError(f"channels needs {len(MR_KERNELS)} widths, got {len(channels)}")
        k_conv, k_dense = layers.split(key, 2)
        keys = layers.split(k_conv, len(channels))
        ins = [in_channels, *channels[:-1]]
        self.convs = layers.Sequential(
            [
                layers.ConvBlock(a, b, k, 1, 1, key=kk)
                for a, b, k, kk in zip(ins, channels, MR_KERNELS, keys, strict=True)
            ]
        )
        side = pool
        for k in MR_KERNELS:
            side = layers.conv_output_size(side, k, 1, 1)
        if side < 1:
            raise ValueError(f"pool {pool} is too small for kernels {MR_KERNELS}")
        c, h, w = image
        self.dense = layers.init(
            eqx.nn.Linear, channels[-1] * side * side, c * h * w, dtype=layers.DTYPE, key=k_dense
        )
        self.pool = pool
        self.image = (int(c), int(h), int(w))

    def __call__(
        self,
        flows: Float[ArrayLike, "c h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "c_r h_r w_r"], eqx.nn.State]:
        """Motion-removed coarse image `image` from stacked flows (any spatial size)."""
        del key
        x = jnp.asarray(flows, layers.DTYPE)
        # Antialiased linear resizing averages over each output cell when shrinking.
        x = jax.image.resize(x, (x.shape[0], self.pool, self.pool), "linear", antialias=True)
        x, state = self.convs(x, state, inference=inference)
        y = layers.leaky_relu(self.dense(x.reshape(-1)))
        return y.reshape(self.image), state


class SuperResolution(eqx.Module):
    """SRCNN 9-1-5 (Dong et al. 2014) after bilinear upsampling by `scale`, `(c, h, w)` maps."""

    convs: layers.Sequential
    scale: int = eqx.field(static=True)

    def __init__(
        self, channels: int, widths: Sequence[int], *, scale: int = SR_SCALE, key: PRNGKeyArray
    ):
        """Args: image `channels`, the two hidden `widths` (SRCNN: 64, 32), `scale`, `key`."""
        k1, k2, k3 = layers.split(key, 3)
        n1, n2 = widths
        self.convs = layers.Sequential(
            [
                layers.ConvBlock(channels, n1, 9, 1, 4, batch_norm=False, key=k1),
                layers.ConvBlock(n1, n2, 1, 1, 0, batch_norm=False, key=k2),
                layers.ConvBlock(n2, channels, 5, 1, 2, batch_norm=False, activation=False, key=k3),
            ]
        )
        self.scale = scale

    def __call__(
        self,
        x: Float[ArrayLike, "c h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "c h2 w2"], eqx.nn.State]:
        """Upsampled `(c, scale h, scale w)` image."""
        x = jnp.asarray(x, layers.DTYPE)
        c, h, w = x.shape
        up = jax.image.resize(x, (c, self.scale * h, self.scale * w), "linear")
        return self.convs(up, state, key=key, inference=inference)


class IMUEncoder(eqx.Module):
    """Three stacked LSTMs over the IMU window, last hidden state -> six neurons (thesis 4.1)."""

    lstm: layers.LSTMStack
    out: eqx.nn.Linear

    def __init__(self, hidden: int, *, num_layers: int = 3, key: PRNGKeyArray):
        """Args: LSTM `hidden` size, `num_layers` (3), initialisation `key`."""
        k1, k2 = layers.split(key, 2)
        self.lstm = layers.LSTMStack(6, hidden, num_layers, key=k1)
        self.out = layers.init(eqx.nn.Linear, hidden, 6, dtype=layers.DTYPE, key=k2)

    def __call__(
        self,
        imu: Float[ArrayLike, "m 6"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, " 6"], eqx.nn.State]:
        """Six-neuron encoding of `[gyro (rad/s), accel (m/s^2)]` samples."""
        x = jnp.asarray(imu, layers.DTYPE)
        if x.ndim != 2 or x.shape[1] != 6:
            raise ValueError(f"imu must be (m, 6) [gyro, accel] samples, got {x.shape}")
        h, state = self.lstm(layers.normalise_imu(x), state, key=key, inference=inference)
        return self.out(h), state


class DeepVIO(eqx.Module):
    """Thesis Fig. 51: flows -> motion removal -> super-resolution, + IMU LSTMs -> pose head."""

    flow_visible: flow.FlowNetS
    flow_thermal: flow.FlowNetS
    motion_removal: MotionRemoval
    super_resolution: SuperResolution
    imu_encoder: IMUEncoder
    head: layers.MLP
    output_scale: float = eqx.field(static=True)
    config: str = eqx.field(static=True)

    def __init__(
        self,
        config: str = "small",
        *,
        key: PRNGKeyArray,
        mr_channels: Sequence[int] | None = None,
        mr_image: tuple[int, int, int] | None = None,
        sr_channels: Sequence[int] | None = None,
        imu_hidden: int | None = None,
        head_widths: Sequence[int] | None = None,
        dropout: float = DROPOUT,
        output_scale: float = 0.1,
    ):
        """Args: `config` ("small" / "faithful") and overrides of its widths (`deepvio` doc)."""
        if config not in MR_CHANNELS:
            raise ValueError(f"config must be 'small' or 'faithful', got {config!r}")
        kv, kt, km, ks, ki, kh = layers.split(key, 6)
        self.flow_visible = flow.FlowNetS(
            flow.CHANNELS[config],
            flow.DECODER_CHANNELS[config],
            modality="visible",
            flow_scale=flow.FLOW_SCALE[config],
            key=kv,
        )
        self.flow_thermal = flow.FlowNetS(
            flow.CHANNELS[config],
            flow.DECODER_CHANNELS[config],
            modality="thermal",
            flow_scale=flow.FLOW_SCALE[config],
            key=kt,
        )
        image = MR_IMAGE[config] if mr_image is None else mr_image
        self.motion_removal = MotionRemoval(
            4, MR_CHANNELS[config] if mr_channels is None else mr_channels, image, key=km
        )
        self.super_resolution = SuperResolution(
            image[0], SR_CHANNELS[config] if sr_channels is None else sr_channels, key=ks
        )
        self.imu_encoder = IMUEncoder(
            IMU_HIDDEN[config] if imu_hidden is None else imu_hidden, key=ki
        )
        flat = image[0] * (SR_SCALE * image[1]) * (SR_SCALE * image[2])
        self.head = layers.MLP(
            flat + 6,
            HEAD_WIDTHS[config] if head_widths is None else head_widths,
            6,
            dropout=dropout,
            key=kh,
        )
        self.output_scale = float(output_scale)
        self.config = config

    def flows(
        self,
        visible: Float[ArrayLike, "2 h w"],
        thermal: Float[ArrayLike, "2 h w"],
        state: eqx.nn.State,
    ) -> Float[Array, "4 h w"]:
        """Both flow networks in inference mode, stacked and divided by their `flow_scale`."""
        fv, _ = self.flow_visible(visible, state, inference=True)
        ft, _ = self.flow_thermal(thermal, state, inference=True)
        return jnp.concatenate(
            [fv / self.flow_visible.flow_scale, ft / self.flow_thermal.flow_scale], axis=0
        )

    def pose_from_flows(
        self,
        flows: Float[ArrayLike, "4 h w"],
        imu: Float[ArrayLike, "m 6"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, " 6"], eqx.nn.State]:
        """Stages 2-5: pose `[t (m), so3.log (rad)]` from the stacked flows and the IMU window."""
        k_imu, k_head = (None, None) if key is None else jax.random.split(key)
        coarse, state = self.motion_removal(flows, state, inference=inference)
        fine, state = self.super_resolution(coarse, state, inference=inference)
        enc, state = self.imu_encoder(imu, state, key=k_imu, inference=inference)
        z = jnp.concatenate([fine.reshape(-1), enc])
        out, state = self.head(z, state, key=k_head, inference=inference)
        return out * self.output_scale, state

    def __call__(
        self,
        visible: Float[ArrayLike, "2 h w"],
        thermal: Float[ArrayLike, "2 h w"],
        imu: Float[ArrayLike, "m 6"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, " 6"], eqx.nn.State]:
        """Relative pose of body k+1 in body k from frames k, k+1 of both modalities and IMU."""
        flows = self.flows(visible, thermal, state)
        return self.pose_from_flows(flows, imu, state, key=key, inference=inference)


def make(config: str = "small", *, key: PRNGKeyArray, **overrides) -> tuple[DeepVIO, eqx.nn.State]:
    """A DeepVIO of configuration "small" or "faithful" and its batch-norm state.

    Args:
        config: "faithful" (thesis Tables 2-4) or "small" (`msjax.nets.deepvio` docstring).
        key: initialisation key.
        overrides: `mr_channels`, `mr_image`, `sr_channels`, `imu_hidden`, `head_widths`,
            `dropout`, `output_scale`.

    Raises:
        ValueError: an unknown config or override.
    """
    allowed = {
        "mr_channels",
        "mr_image",
        "sr_channels",
        "imu_hidden",
        "head_widths",
        "dropout",
        "output_scale",
    }
    unknown = set(overrides) - allowed
    if unknown:
        raise ValueError(f"unknown overrides {sorted(unknown)}; allowed: {sorted(allowed)}")
    return eqx.nn.make_with_state(DeepVIO)(config, key=key, **overrides)

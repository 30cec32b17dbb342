"""DeepVIO, the multi-spectral deep visual-inertial odometry model of thesis 4.1 (Fig. 51).

Data flow of one frame pair (k, k+1), every stage a frozen `equinox.Module` on unbatched input:

1. per-modality flow networks (`msjax.nets.flow.FlowNetS`, Table 2): visible frames -> visible
   flow, thermal frames -> thermal flow, each `(2, h, w)` in pixels;
2. motion-removal network (Table 3): the two flows stacked `(4, h, w)` (divided by the flow
   nets' `flow_scale`) are average-resized to `POOL x POOL = 15 x 15`, then seven `ConvBlock`s
   with kernels 11, 7, 5, 3, 3, 3, 3, padding 1 and stride 1 (faithful channels 1024, 2048, 4500,
   5000, 5500, 5750, 5820), flattened, and `Dense 1` to 3000 units. Table 3's `Dense 1` reads
   5820 inputs, i.e. the last conv map must be 1 x 1: with the table's kernels and paddings the
   sizes go 15 -> 7 -> 3 -> 1 -> 1 -> 1 -> 1 -> 1, so 15 x 15 is the (only) input size that makes
   the table consistent, and the flows are resized to it. The 3000 units are reshaped to a
   coarse single-channel image `(1, 50, 60)` - the "pixelated" output the thesis describes;
3. super-resolution CNN: the thesis gives no table, so we use SRCNN (Dong et al. 2014, 9-1-5:
   bilinear x2 upsampling, conv 9x9 -> 64, conv 1x1 -> 32, conv 5x5 -> 1, "same" padding) with
   leaky ReLUs, giving `(1, 100, 120)`, flattened (12000);
4. IMU encoder: three stacked LSTMs (`layers.LSTMStack`, hidden size a parameter: the thesis
   says both 1000 and 100, DESIGN.md §16; faithful 1000) over the `m` samples
   `[gyro (rad/s), accel / 9.81]` between the frames, last hidden state -> `Linear` to the "six
   dense neurons";
5. pose head (Table 4): the SR features and the six IMU neurons concatenated, Dense 4000, 3000,
   2000, 1500, 1000, 500 (leaky ReLU, dropout 0.2 - the thesis's "0.2%" read as a rate of 0.2)
   and Dense 6, scaled by `output_scale` (0.1: frame-to-frame motion is centimetres and
   centiradians) to the pose `[t (m), so3.log (rad)]` of body k+1 in body k.

Staged training (thesis 4.1.3): stage 1 trains the two flow networks on the synthetic
ground-truth flow (`loss_flow_stage`, multi-scale EPE, `pretrain_flow`); stage 2 (`loss`, the
model's `MODELS["deepvio"]` loss) trains motion removal, super-resolution, IMU encoder and head
jointly on the pose loss with lambda = 2, with the flow networks FROZEN (not a lower learning
rate): their outputs pass through `lax.stop_gradient`, their batch norm runs in inference mode,
and `joint_filter_spec` excludes their leaves from the optimiser so they stay bit-identical.
`optimizer` is the stage-2 optimiser: gradient clipping to global norm 1 ("when the gradient
exceeded unity"), Adam with a learning rate decaying tenfold over the run (the thesis lowers
0.01 to 0.001 for its unnamed optimiser; with Adam we start at 1e-3). `fit_staged` runs both.

`small` keeps the topology: flow nets of `flow.make("small")`, Table 3 channels / 32, a
`(1, 10, 12)` coarse image (dense 120), SRCNN widths 16 / 8, LSTM hidden 32, Table 4 widths / 40.
"""

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets import flow, layers, losses
from msjax.nets.data import Pairs

LAMBDA = 2.0
"""Rotation weight of the pose loss in thesis 4.1 (eq. 55-56)."""
POOL = 15
"""Side of the flow maps fed to the motion-removal network (module docstring)."""
GRAVITY = 9.81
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
        scale = jnp.array([1.0, 1.0, 1.0, 1 / GRAVITY, 1 / GRAVITY, 1 / GRAVITY], layers.DTYPE)
        h, state = self.lstm(x * scale[None, :], state, key=key, inference=inference)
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
        """Args: `config` ("small" / "faithful") and overrides of its widths (module doc)."""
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
        config: "faithful" (thesis Tables 2-4) or "small" (module docstring).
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


def _vmap_flows(model: DeepVIO, state: eqx.nn.State, batch: Pairs) -> Float[Array, "n 4 h w"]:
    return jax.vmap(lambda v, t: model.flows(v, t, state), axis_name=layers.BATCH_AXIS)(
        batch.visible, batch.thermal
    )


def _pose_metrics(pred: Float[Array, "n 6"], target: ArrayLike) -> dict[str, Float[Array, ""]]:
    et, er = losses.pose_errors(pred, target)
    return {
        "pose": losses.pose_loss(pred, target, LAMBDA),
        "pose_error_t": jnp.mean(et),
        "pose_error_r": jnp.mean(er),
    }


def loss(
    model: DeepVIO, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray
) -> tuple[Float[Array, ""], tuple[eqx.nn.State, dict[str, Float[Array, ""]]]]:
    """Stage-2 loss: pose loss (lambda = 2) with the flow networks frozen.

    The flows are computed in inference mode behind `lax.stop_gradient`, so the gradient
    with respect to the flow networks is exactly zero (pair with `joint_filter_spec` so that
    no optimiser touches them); dropout is active (one key per pair).

    Returns `(loss, (state, {"pose", "pose_error_t", "pose_error_r"}))`.
    """
    flows = jax.lax.stop_gradient(_vmap_flows(model, state, batch))
    keys = jax.random.split(key, flows.shape[0])
    pred, state = jax.vmap(
        lambda f, m, k, s: model.pose_from_flows(f, m, s, key=k),
        in_axes=(0, 0, 0, None),
        out_axes=(0, None),
        axis_name=layers.BATCH_AXIS,
    )(flows, jnp.asarray(batch.imu), keys, state)
    metrics = _pose_metrics(pred, batch.pose)
    return metrics["pose"], (state, metrics)


def predict(model: DeepVIO, state: eqx.nn.State, batch: Pairs) -> Float[Array, "n 6"]:
    """Inference-mode poses `[t (m), so3.log (rad)]` of a batch of pairs."""
    flows = _vmap_flows(model, state, batch)
    pred, _ = jax.vmap(
        lambda f, m: model.pose_from_flows(f, m, state, inference=True),
        axis_name=layers.BATCH_AXIS,
    )(flows, jnp.asarray(batch.imu))
    return pred


def evaluate(model: DeepVIO, state: eqx.nn.State, batch: Pairs) -> dict[str, Float[Array, ""]]:
    """Inference-mode pose metrics and the zero-motion baseline.

    Returns "pose" (the loss), "pose_error_t" (mean m), "pose_error_r" (mean rad),
    "zero_motion_t", "zero_motion_r" (the same errors for predicting no motion).
    """
    pred = predict(model, state, batch)
    return losses.pose_metrics(pred, batch.pose, LAMBDA)


def loss_flow_stage(
    model: DeepVIO, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray
) -> tuple[Float[Array, ""], tuple[eqx.nn.State, dict[str, Float[Array, ""]]]]:
    """Stage-1 loss: the sum of both flow networks' multi-scale EPEs (`flow.loss`), px.

    Train it with `flow_filter_spec` (only the flow networks' leaves change). Returns
    `(loss, (state, {"epe_visible", "epe_thermal"}))`.
    """
    k1, k2 = jax.random.split(key)
    lv, (state, mv) = flow.loss(model.flow_visible, state, batch, key=k1)
    lt, (state, mt) = flow.loss(model.flow_thermal, state, batch, key=k2)
    return lv + lt, (state, {"epe_visible": mv["epe"], "epe_thermal": mt["epe"]})


def evaluate_flow_stage(
    model: DeepVIO, state: eqx.nn.State, batch: Pairs
) -> dict[str, Float[Array, ""]]:
    """Inference-mode flow metrics of both networks, keys suffixed `_visible` / `_thermal`."""
    out = {}
    for name, net in (("visible", model.flow_visible), ("thermal", model.flow_thermal)):
        for k, v in flow.evaluate(net, state, batch).items():
            out[f"{k}_{name}"] = v
    return out


def _spec(model: DeepVIO, flows_trainable: bool) -> Any:
    def trainable(x: Any) -> bool:
        # Concrete parameters, or their `filter_eval_shape` stand-ins.
        if isinstance(x, jax.ShapeDtypeStruct):
            return bool(jnp.issubdtype(x.dtype, jnp.inexact))
        return eqx.is_inexact_array(x)

    def mark(tree: Any, value: bool) -> Any:
        return jax.tree.map(lambda x: value and trainable(x), tree)

    spec = mark(model, not flows_trainable)
    return eqx.tree_at(
        lambda m: (m.flow_visible, m.flow_thermal),
        spec,
        (mark(model.flow_visible, flows_trainable), mark(model.flow_thermal, flows_trainable)),
    )


def flow_filter_spec(model: DeepVIO) -> Any:
    """`eqx.filter` spec selecting the two flow networks' parameters (stage 1)."""
    return _spec(model, True)


def joint_filter_spec(model: DeepVIO) -> Any:
    """`eqx.filter` spec selecting everything except the flow networks (stage 2)."""
    return _spec(model, False)


def optimizer(
    steps: int, *, learning_rate: float = 1e-3, decay: float = 0.1, clip: float = 1.0
) -> optax.GradientTransformation:
    """Stage-2 optimiser: clip to global norm `clip`, Adam, cosine decay to `decay` x the rate.

    Args:
        steps: length of the schedule (optimiser steps).
        learning_rate: initial Adam rate.
        decay: final rate as a fraction of the initial one (thesis: tenfold decline).
        clip: global gradient-norm bound (thesis: clipping once the gradient exceeds unity).
    """
    schedule = optax.cosine_decay_schedule(learning_rate, max(int(steps), 1), alpha=decay)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(schedule))


def pretrain_flow(
    model: DeepVIO,
    state: eqx.nn.State,
    train: Pairs,
    *,
    steps: int,
    key: PRNGKeyArray,
    learning_rate: float = 1e-3,
    batch_size: int = 8,
    progress: bool = False,
    **fit_kwargs,
):
    """Stage 1: train both flow networks on EPE, everything else frozen; a `train.TrainResult`.

    `fit_kwargs` go to `msjax.nets.train.fit` (e.g. `valid=`, `evaluate_fn=evaluate_flow_stage`,
    `checkpoint=`).
    """
    from msjax.nets import train as trainer

    return trainer.fit(
        model,
        state,
        loss_flow_stage,
        train,
        steps=steps,
        optimizer=optax.adam(learning_rate),
        batch_size=batch_size,
        key=key,
        filter_spec=flow_filter_spec(model),
        progress=progress,
        description="deepvio flow",
        **fit_kwargs,
    )


def fit_joint(
    model: DeepVIO,
    state: eqx.nn.State,
    train: Pairs,
    *,
    steps: int,
    key: PRNGKeyArray,
    learning_rate: float = 1e-3,
    batch_size: int = 8,
    progress: bool = False,
    **fit_kwargs,
):
    """Stage 2: train everything but the flow networks on the pose loss; a `train.TrainResult`.

    Uses `loss`, `optimizer(steps, learning_rate=...)` and `joint_filter_spec`; `fit_kwargs` go
    to `msjax.nets.train.fit` (e.g. `valid=`, `evaluate_fn=evaluate`).
    """
    from msjax.nets import train as trainer

    return trainer.fit(
        model,
        state,
        loss,
        train,
        steps=steps,
        optimizer=optimizer(steps, learning_rate=learning_rate),
        batch_size=batch_size,
        key=key,
        filter_spec=joint_filter_spec(model),
        progress=progress,
        description="deepvio joint",
        **fit_kwargs,
    )


def fit_staged(
    model: DeepVIO,
    state: eqx.nn.State,
    train: Pairs,
    *,
    flow_steps: int,
    joint_steps: int,
    key: PRNGKeyArray,
    batch_size: int = 8,
    valid: Pairs | None = None,
    progress: bool = False,
):
    """Both stages of thesis 4.1.3 in order; returns `(stage1, stage2)` `TrainResult`s."""
    k1, k2 = jax.random.split(key)
    extra1: dict[str, Any] = (
        {} if valid is None else {"valid": valid, "evaluate_fn": evaluate_flow_stage}
    )
    extra2: dict[str, Any] = {} if valid is None else {"valid": valid, "evaluate_fn": evaluate}
    first = pretrain_flow(
        model,
        state,
        train,
        steps=flow_steps,
        key=k1,
        batch_size=batch_size,
        progress=progress,
        **extra1,
    )
    second = fit_joint(
        first.model,
        first.state,
        train,
        steps=joint_steps,
        key=k2,
        batch_size=batch_size,
        progress=progress,
        **extra2,
    )
    return first, second


make_deepvio = make
loss_deepvio = loss
evaluate_deepvio = evaluate

MODELS = {"deepvio": (make, loss, evaluate)}
"""Trainer registry: stage 2 (the pose model). Stage 1: `loss_flow_stage` / `pretrain_flow`."""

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
ground-truth flow (`loss_flow_stage`, multi-scale EPE, `flow_filter_spec`); stage 2 (`loss`,
the model's `MODELS["deepvio"]` loss) trains motion removal, super-resolution, IMU encoder and
head jointly on the pose loss with lambda = 2, with the flow networks FROZEN (not a lower
learning rate): their outputs pass through `lax.stop_gradient`, their batch norm runs in
inference mode, and `joint_filter_spec` excludes their leaves from the optimiser so they stay
bit-identical. `optimizer` is the stage-2 optimiser: gradient clipping to global norm 1 ("when
the gradient exceeded unity"), Adam with a learning rate decaying tenfold over the run (the
thesis lowers 0.01 to 0.001 for its unnamed optimiser; with Adam we start at 1e-3). The fit
recipes, on the training floor, are in `msjax.nets.recipes`: `pretrain_flow` (stage 1),
`fit_joint` (stage 2) and `fit_staged` (both).

`small` keeps the topology: flow nets of `flow.make("small")`, Table 3 channels / 32, a
`(1, 10, 12)` coarse image (dense 120), SRCNN widths 16 / 8, LSTM hidden 32, Table 4 widths / 40.

The network and `make` live in `deepvio_model` (re-exported here); this module holds the losses,
the evaluation, the filter specs and the optimiser of the staged training.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets import flow, layers, losses
from msjax.nets.deepvio_model import (
    DROPOUT,
    GRAVITY,
    HEAD_WIDTHS,
    IMU_HIDDEN,
    MR_CHANNELS,
    MR_IMAGE,
    MR_KERNELS,
    POOL,
    SR_CHANNELS,
    SR_SCALE,
    DeepVIO,
    IMUEncoder,
    MotionRemoval,
    SuperResolution,
    make,
)
from msjax.nets.pairs import Pairs

LAMBDA = 2.0
"""Rotation weight of the pose loss in thesis 4.1 (eq. 55-56)."""


def _vmap_flows(model: DeepVIO, state: eqx.nn.State, batch: Pairs) -> Float[Array, "n 4 h w"]:
    return jax.vmap(lambda v, t: model.flows(v, t, state), axis_name=layers.BATCH_AXIS)(
        batch.visible, batch.thermal
    )


def _pose_metrics(pred: Float[Array, "n 6"], target: ArrayLike) -> dict[str, Float[Array, ""]]:
    et, er = losses.vector_errors(pred, target)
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


make_deepvio = make
loss_deepvio = loss
evaluate_deepvio = evaluate

MODELS = {"deepvio": (make, loss, evaluate)}
"""Trainer registry: stage 2 (the pose model). Stage 1: `loss_flow_stage` (its fit recipe is
`msjax.nets.recipes.pretrain_flow`)."""

__all__ = [
    "DROPOUT",
    "GRAVITY",
    "HEAD_WIDTHS",
    "IMU_HIDDEN",
    "LAMBDA",
    "MODELS",
    "MR_CHANNELS",
    "MR_IMAGE",
    "MR_KERNELS",
    "POOL",
    "SR_CHANNELS",
    "SR_SCALE",
    "DeepVIO",
    "IMUEncoder",
    "MotionRemoval",
    "SuperResolution",
    "evaluate",
    "evaluate_deepvio",
    "evaluate_flow_stage",
    "flow_filter_spec",
    "joint_filter_spec",
    "loss",
    "loss_deepvio",
    "loss_flow_stage",
    "make",
    "make_deepvio",
    "optimizer",
    "predict",
]

"""Multispectral error elimination (thesis 4.2, Fig. 87, Table 5): abstraction nets + pose model.

The framework (thesis 4.2.2) compartmentalises odometry into
1. an ABSTRACTION network: image -> edge map (`target="edges"`, labels: OpenCV Canny of the
   clean render) or keypoint map (`target="keypoints"`, labels: GFTT corners), trained with
   the class-balanced binary cross-entropy of HED (`losses.balanced_bce`, thesis 4.2.2);
2. a POSE model (Fig. 87): two identical abstraction instances, branch A and branch B, each
   applied to frames k and k+1 of its image stream; the four abstraction maps (sigmoid
   probabilities) are pooled, flattened and concatenated with the last output of a three-layer
   IMU LSTM stack, and the dense head of Table 5 maps that vector to the pose
   `[t (m), so3.log (rad)]` of body k+1 in body k, trained with eq. 55, λ = 20;
3. ERROR ELIMINATION: every weight frozen except branch B, whose input becomes thermal; B is
   retrained by the pose loss alone (`msjax.nets.recipes.eliminate_errors`), so it learns to
   produce from thermal images the abstraction the frozen head expects from visible ones.

Our reading of Fig. 87 (the thesis gives no layer table for the abstraction network, "the basic
abstraction model is not the subject of this work"):
- "Stereo" streams: branch A always sees the left visible camera; branch B sees the second
  stream, visible in stages 1-2 (the same visible_left images: `Pairs` carries one camera per
  modality, so B's visible stream is A's) and thermal_left in stage 3, the multispectral pair
  of the classical pipeline. Odometry needs two time steps, so each branch abstracts frames k
  and k+1 with shared weights.
- The two branches are one network until stage 3 (thesis: "the two identical models refer to
  a single deep-learning based model architecture ... it proves feasible to initiate the
  parameters of the two abstraction models to be identical"): stages 1-2 train and use branch
  A for both streams (its maps computed once), and stage 3 starts from `tie(model)`, B := A.
- Abstraction network: a small U-Net (our choice): conv 3x3 c1, conv 3x3/2 c2, conv 3x3/2 c3,
  x2 nearest upsampling + conv 3x3 c2, concatenated with the c2 features, x2 upsampling + conv
  3x3 c1, concatenated with the c1 features, conv 3x3 to one logit channel; leaky ReLU, no
  batch norm (the frozen branch A must stay frozen in stage 3: batch-norm running statistics
  would drift under the new input). Upsampling + convolution instead of transposed
  convolutions: no checkerboard artefacts in the thin edge maps, and a third of the gradient
  time on CPU.
  Input height and width must be multiples of 4.
- "The addition of an upsampling layer ... to produce a flattened tensor of 1,500 neurons ...
  post the concatenation of the two abstractions": the four maps are adaptive-average-pooled
  to a `pool` grid each; faithful 15 x 25 cells x 4 maps = 1500 (parameter-free).
- IMU: `[gyro (rad/s), accel / 9.81]` samples of `[t_k, t_k+1)` (accel in units of g so both
  halves are O(1)); three stacked unidirectional LSTMs, hidden 1000 in the faithful
  configuration (DESIGN.md §16: a parameter).
- Table 5: Dense 4000, 3000, 2000, 1500, 1000, 500, 6 with leaky ReLU between
  (`layers.MLP`); its input is 1500 + 1000 = 2500.

Configurations (`CONFIGS`): faithful = 640 x 480 inputs (the ZED-like visible camera), U-Net
channels (32, 64, 128), pool (15, 25), LSTM hidden 1000, Table 5 widths: 53,458,880 parameters
(LSTMs 20,036,000, head 33,015,006, each branch 203,937). small = 96 x 72, channels (4, 8, 16),
pool (9, 12), LSTM hidden 32, widths / 20 (200, 150, 100, 75, 50, 25): 179,322 parameters.

Stages and the trainer contract (DESIGN.md §11): `loss_abstraction` (stage 1, BCE of branch
A on visible frame k), `loss_pose` (stage 2, pose loss with A on both visible streams; the
abstraction maps pass a stop-gradient, so only the LSTM and the head learn), `loss`
= their sum (the trainer's `MODELS["abstraction"]`: stages 1 and 2 in one run, each part
trained by its own objective), `loss_thermal` (stage 3: B on thermal, all gradients; train it
with `train.fit(filter_spec=trainable(model, "thermal"))`, as `recipes.eliminate_errors`
does).
`evaluate` reports the visible pose metrics and the BCE; `evaluate_thermal` the multispectral
ones (A on visible, B on thermal; call it on `tie(model)` for the numbers before stage 3).
`STAGES` maps each stage to its `(loss, evaluate)`, `trainable(model, stage)` to its filter.

The networks, `make` and `trainable` live in `abstraction_model` (re-exported here); this module
holds the losses and the evaluation; the fit recipe of stage 3 (`eliminate_errors`) is in
`msjax.nets.recipes`, on the training floor.
"""

from collections.abc import Callable
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets import layers, losses
from msjax.nets.abstraction_model import (
    CONFIGS,
    GRAVITY,
    AbstractionNet,
    Config,
    PoseModel,
    Spec,
    Target,
    adaptive_average,
    make,
    tie,
    trainable,
)
from msjax.nets.pairs import Pairs

Stage = Literal["abstraction", "pose", "thermal"]
LossOut = tuple[Array, tuple[eqx.nn.State, dict[str, Array]]]

POSE_LAMBDA = 20.0
"""Rotation weight λ of the pose loss (thesis 4.2.2, eq. 55: "the value ... that proved optimal
is 20")."""


# --------------------------------------------------------------------------- losses


def _f32(x: ArrayLike) -> Array:
    return jnp.asarray(x, layers.DTYPE)


def _labels(model: PoseModel, batch: Pairs, modality: str) -> Array:
    name = ("edges_" if model.branch_a.target == "edges" else "keypoints_") + modality
    return jnp.asarray(getattr(batch, name))


def _branch_logits(branch: AbstractionNet, images: Float[ArrayLike, "n h w"],
                   state: eqx.nn.State) -> Float[Array, "n h w"]:  # fmt: skip
    logits, _ = jax.vmap(lambda x: branch(x[None], state), axis_name=layers.BATCH_AXIS,
                         out_axes=(0, None))(_f32(images))  # fmt: skip
    return logits[:, 0]


def _bce(branch: AbstractionNet, images: Array, labels: Array, state: eqx.nn.State) -> Array:
    # Per-image class weights (HED's β per image), averaged over the batch.
    logits = _branch_logits(branch, images, state)
    return jnp.mean(jax.vmap(losses.balanced_bce)(logits, labels))


def _predict(model: PoseModel, state: eqx.nn.State, batch: Pairs, *, thermal: bool,
             key: PRNGKeyArray | None, inference: bool, detach: bool):  # fmt: skip
    """Batched poses. thermal=False: branch A on visible for both streams (stages 1-2);
    thermal=True: A on visible, B on thermal (stage 3). detach: no gradient into the maps."""
    vis = _f32(batch.visible)
    n, _, h, w = vis.shape
    maps_a = model.abstract(model.branch_a, vis.reshape(2 * n, h, w), state).reshape(n, 2, h, w)
    if thermal:
        thr = _f32(batch.thermal).reshape(2 * n, h, w)
        maps_b = model.abstract(model.branch_b, thr, state).reshape(n, 2, h, w)
    else:
        maps_b = maps_a  # computed once: B is A in stages 1-2
    maps = jnp.concatenate([maps_a, maps_b], axis=1)
    if detach:
        maps = jax.lax.stop_gradient(maps)
    imu = _f32(batch.imu)

    def one(mp, m, k):
        return model.predict(mp, m, state, key=k, inference=inference)

    if key is None:
        return jax.vmap(lambda mp, m: one(mp, m, None), axis_name=layers.BATCH_AXIS,
                        out_axes=(0, None))(maps, imu)  # fmt: skip
    keys = jax.random.split(key, n)
    return jax.vmap(one, axis_name=layers.BATCH_AXIS, out_axes=(0, None))(maps, imu, keys)


def loss_abstraction(model: PoseModel, state: eqx.nn.State, batch: Pairs, *,
                     key: PRNGKeyArray) -> LossOut:  # fmt: skip
    """Stage 1: class-balanced BCE of branch A against the visible labels of frame k.

    Returns `(bce, (state, {"bce"}))`; `bce` is the mean of the per-image losses.
    """
    del key
    images, labels = _f32(batch.visible)[:, 0], _labels(model, batch, "visible")
    bce = _bce(model.branch_a, images, labels, state)
    return bce, (state, {"bce": bce})


def loss_pose(model: PoseModel, state: eqx.nn.State, batch: Pairs, *,
              key: PRNGKeyArray) -> LossOut:  # fmt: skip
    """Stage 2: pose loss (eq. 55, λ = 20), branch A on both (visible) streams, maps detached.

    Returns `(pose, (state, {"pose", "pose_t", "pose_r"}))` (mean errors, m and rad).
    """
    pred, state = _predict(model, state, batch, thermal=False, key=key, inference=False,
                           detach=True)  # fmt: skip
    total, metrics = losses.pose_terms(pred, batch.pose, POSE_LAMBDA)
    return total, (state, metrics)


def loss(model: PoseModel, state: eqx.nn.State, batch: Pairs, *,
         key: PRNGKeyArray) -> LossOut:  # fmt: skip
    """Stages 1 and 2 at once (the trainer's loss): `bce + pose`.

    The stop-gradient of `loss_pose` keeps the objectives apart: the branches learn only from
    the labels, the LSTM and the head only from the poses. Metrics `bce`, `pose`, `pose_t`,
    `pose_r`.
    """
    k1, k2 = jax.random.split(key)
    bce, (state, m1) = loss_abstraction(model, state, batch, key=k1)
    pose, (state, m2) = loss_pose(model, state, batch, key=k2)
    return bce + pose, (state, {**m1, **m2})


def loss_thermal(model: PoseModel, state: eqx.nn.State, batch: Pairs, *,
                 key: PRNGKeyArray) -> LossOut:  # fmt: skip
    """Stage 3: pose loss with branch B on THERMAL frames, gradients into everything.

    Freeze all but branch B with `trainable(model, "thermal")` (`recipes.eliminate_errors`).
    """
    pred, state = _predict(model, state, batch, thermal=True, key=key, inference=False,
                           detach=False)  # fmt: skip
    total, metrics = losses.pose_terms(pred, batch.pose, POSE_LAMBDA)
    return total, (state, metrics)


def _evaluate(model: PoseModel, state: eqx.nn.State, batch: Pairs, thermal: bool):
    pred, _ = _predict(model, state, batch, thermal=thermal, key=None, inference=True,
                       detach=True)  # fmt: skip
    return losses.pose_metrics(pred, batch.pose, POSE_LAMBDA)


def predict(model: PoseModel, state: eqx.nn.State, batch: Pairs, *,
            thermal: bool = False) -> Float[Array, "n 6"]:  # fmt: skip
    """Inference poses `[t (m), so3.log (rad)]` of a batch; thermal: branch B on thermal."""
    pred, _ = _predict(model, state, batch, thermal=thermal, key=None, inference=True,
                       detach=True)  # fmt: skip
    return pred


def evaluate(model: PoseModel, state: eqx.nn.State, batch: Pairs) -> dict[str, Array]:
    """Inference metrics of the visible model: `bce` (branch A), `pose`, errors, baseline."""
    images, labels = _f32(batch.visible)[:, 0], _labels(model, batch, "visible")
    return {"bce": _bce(model.branch_a, images, labels, state),
            **_evaluate(model, state, batch, False)}  # fmt: skip


def evaluate_thermal(model: PoseModel, state: eqx.nn.State, batch: Pairs) -> dict[str, Array]:
    """Inference metrics of the multispectral model (A visible, B thermal): pose, baseline."""
    return _evaluate(model, state, batch, True)


_Triple = tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]
MODELS: dict[str, _Triple] = {"abstraction": (make, loss, evaluate)}
"""Trainer registry (DESIGN.md §11): stages 1-2 jointly; stage 3 is `recipes.eliminate_errors`."""

STAGES: dict[str, tuple[Callable[..., Any], Callable[..., Any]]] = {
    "abstraction": (loss_abstraction, evaluate),
    "pose": (loss_pose, evaluate),
    "thermal": (loss_thermal, evaluate_thermal),
}
"""`(loss, evaluate)` per stage; train each with `filter_spec=trainable(model, stage)`."""

__all__ = [
    "CONFIGS",
    "GRAVITY",
    "MODELS",
    "POSE_LAMBDA",
    "STAGES",
    "AbstractionNet",
    "Config",
    "LossOut",
    "PoseModel",
    "Spec",
    "Stage",
    "Target",
    "adaptive_average",
    "evaluate",
    "evaluate_thermal",
    "loss",
    "loss_abstraction",
    "loss_pose",
    "loss_thermal",
    "make",
    "predict",
    "tie",
    "trainable",
]

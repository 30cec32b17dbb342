"""Fit recipes of the model modules: `msjax.nets.train.fit` with each model's loss and leaves.

The model modules (`deepvio`, `abstraction`, `fusion`) hold the networks, losses, filter specs
and optimisers; this training-floor module composes them with the training loop:

- DeepVIO's staged training (thesis 4.1.3): `pretrain_flow` (stage 1: both flow networks on
  multi-scale EPE, everything else frozen), `fit_joint` (stage 2: everything but the flow
  networks on the pose loss, `deepvio.optimizer`) and `fit_staged` (both in order);
- the abstraction model's stage 3, `eliminate_errors` (thesis 4.2: branch B retrained on thermal
  input by the pose loss alone, all else frozen);
- FuseNet (thesis 5.2-5.3): `pretrain_fusenet` (make and train a FuseNet for the pose nets) and
  `finetune_flow` (H1's flow network fine-tuned on fused images, `fusion.fused_pairs`).
"""

from typing import Any

import equinox as eqx
import jax
import optax
from jaxtyping import PRNGKeyArray

from msjax.nets import flow
from msjax.nets import train as trainer
from msjax.nets.abstraction import PoseModel, evaluate_thermal, loss_thermal, tie, trainable
from msjax.nets.deepvio import (
    DeepVIO,
    evaluate,
    evaluate_flow_stage,
    flow_filter_spec,
    joint_filter_spec,
    loss,
    loss_flow_stage,
    optimizer,
)
from msjax.nets.fusion import FuseNet, fused_pairs, loss_fusenet, make_fusenet
from msjax.nets.pairs import Pairs

# --------------------------------------------------------------------------- DeepVIO (4.1.3)


def _fit_stage(
    model: DeepVIO,
    state: eqx.nn.State,
    train: Pairs,
    loss_fn: Any,
    optim: optax.GradientTransformation,
    filter_spec: Any,
    description: str,
    *,
    steps: int,
    key: PRNGKeyArray,
    batch_size: int,
    progress: bool,
    fit_kwargs: dict[str, Any],
):
    """One stage's `msjax.nets.train.fit`: its loss, optimiser, trained leaves and description."""
    return trainer.fit(
        model,
        state,
        loss_fn,
        train,
        steps=steps,
        optimizer=optim,
        batch_size=batch_size,
        key=key,
        filter_spec=filter_spec,
        progress=progress,
        description=description,
        **fit_kwargs,
    )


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
    """DeepVIO stage 1: train both flow networks on EPE, all else frozen; a `train.TrainResult`.

    Uses `deepvio.loss_flow_stage`, Adam and `deepvio.flow_filter_spec`; `fit_kwargs` go to
    `msjax.nets.train.fit` (e.g. `valid=`, `evaluate_fn=deepvio.evaluate_flow_stage`,
    `checkpoint=`).
    """
    return _fit_stage(model, state, train, loss_flow_stage, optax.adam(learning_rate),
                      flow_filter_spec(model), "deepvio flow", steps=steps, key=key,
                      batch_size=batch_size, progress=progress, fit_kwargs=fit_kwargs)  # fmt: skip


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
    """DeepVIO stage 2: all but the flow networks on the pose loss; a `train.TrainResult`.

    Uses `deepvio.loss`, `deepvio.optimizer(steps, learning_rate=...)` and
    `deepvio.joint_filter_spec`; `fit_kwargs` go to `msjax.nets.train.fit` (e.g. `valid=`,
    `evaluate_fn=deepvio.evaluate`).
    """
    return _fit_stage(model, state, train, loss, optimizer(steps, learning_rate=learning_rate),
                      joint_filter_spec(model), "deepvio joint", steps=steps, key=key,
                      batch_size=batch_size, progress=progress, fit_kwargs=fit_kwargs)  # fmt: skip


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
    """Both DeepVIO stages of thesis 4.1.3 in order; returns `(stage1, stage2)` `TrainResult`s."""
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


# --------------------------------------------------------------------------- abstraction (4.2)


def eliminate_errors(
    model: PoseModel,
    state: eqx.nn.State,
    train: Pairs,
    *,
    steps: int,
    key: PRNGKeyArray,
    learning_rate: float = 1e-3,
    batch_size: int = 8,
    valid: Pairs | None = None,
    progress: bool = False,
    tie_branches: bool = True,
) -> Any:
    """Abstraction stage 3: retrain branch B on thermal input by the pose loss; all else frozen.

    `abstraction.tie(model)` (B := A), then `train.fit(abstraction.loss_thermal,
    filter_spec=abstraction.trainable(model, "thermal"))` with Adam: the frozen leaves (branch
    A, LSTM, head) enter the compiled step as a separate argument and come back bit-identical.

    Args:
        model, state: a pose model trained on visible (stages 1-2); pass `tie_branches=False` to
            continue from a branch B of an earlier stage-3 run.
        train: pairs with thermal images; steps, key, learning_rate, batch_size: the run.
        valid: optional held-out pairs, validated with `abstraction.evaluate_thermal`.
        progress: show a progress bar.

    Returns:
        `msjax.nets.train.TrainResult` (its `model` is the retrained one).
    """
    if tie_branches:
        model = tie(model)
    return trainer.fit(
        model, state, loss_thermal, train, steps=steps, optimizer=optax.adam(learning_rate),
        batch_size=batch_size, key=key, valid=valid,
        evaluate_fn=None if valid is None else evaluate_thermal,
        filter_spec=trainable(model, "thermal"), progress=progress, name="abstraction",
        config=model.config, description="eliminate errors",
    )  # fmt: skip


# --------------------------------------------------------------------------- FuseNet (5.2-5.3)


def pretrain_fusenet(
    train: Pairs,
    config: str = "small",
    *,
    steps: int,
    key: PRNGKeyArray,
    learning_rate: float = 3e-3,
    batch_size: int = 8,
    progress: bool = False,
    **overrides: Any,
) -> tuple[FuseNet, eqx.nn.State]:
    """Make and train a FuseNet on `train` with Adam (`train.fit`), for the pose nets.

    Args:
        train: pairs (the first frame of each is used); config: "small" / "faithful".
        steps: optimiser steps; key: init and data key; learning_rate: Adam step size.
        batch_size: pairs per step; progress: show a progress bar.
        overrides: passed to `fusion.make_fusenet` (resolution, channels, loss weights).
    """
    k_make, k_fit = jax.random.split(key)
    model, state = make_fusenet(config, key=k_make, **overrides)
    res = trainer.fit(model, state, loss_fusenet, train, steps=steps,
                      optimizer=optax.adam(learning_rate), batch_size=batch_size, key=k_fit,
                      progress=progress)  # fmt: skip
    return res.model, res.state


def finetune_flow(
    flow_model: Any,
    flow_state: eqx.nn.State,
    fusenet: FuseNet,
    fusenet_state: eqx.nn.State,
    train: Pairs,
    *,
    steps: int,
    key: PRNGKeyArray,
    learning_rate: float = 1e-3,
    batch_size: int = 8,
    valid: Pairs | None = None,
    progress: bool = False,
):
    """Fine-tune a flow network on fused images against the visible ground-truth flow (5.3).

    Args:
        flow_model, flow_state: a (pretrained) `msjax.nets.flow` network with
            `modality="visible"` and its state.
        fusenet, fusenet_state: the frozen FuseNet that produces the fused images
            (`fusion.fused_pairs`).
        train: pairs to fine-tune on; valid: optional held-out pairs (flow's `evaluate`).
        steps, key, learning_rate, batch_size, progress: as `train.fit` (Adam).

    Returns:
        The `train.TrainResult` of the fine-tuning (fused images are computed once up front).
    """
    if getattr(flow_model, "modality", None) != "visible":
        raise ValueError("flow_model must read the visible fields (flow.make(modality='visible')): "
                         "fused images replace the visible images")  # fmt: skip
    fuse_jit = eqx.filter_jit(fused_pairs)
    train_f = fuse_jit(fusenet, fusenet_state, train)
    valid_f = None if valid is None else fuse_jit(fusenet, fusenet_state, valid)
    return trainer.fit(
        flow_model, flow_state, flow.loss, train_f, steps=steps,
        optimizer=optax.adam(learning_rate), batch_size=batch_size, key=key, valid=valid_f,
        evaluate_fn=None if valid is None else flow.evaluate, progress=progress,
    )  # fmt: skip


__all__ = [
    "eliminate_errors",
    "finetune_flow",
    "fit_joint",
    "fit_staged",
    "pretrain_flow",
    "pretrain_fusenet",
]

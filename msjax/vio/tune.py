"""Fit `VioParams` by gradient through the graph (`msjax.vio.graph`), with a hold-out set.

`fit(params, train, holdout, kind=..., groups=...)` runs optax's Adam on the mean loss over
the training sequences and evaluates the hold-out loss every `eval_every` steps, keeping the
parameters with the best hold-out loss (the training loss where there is no hold-out set).
`train` and `holdout` are lists of `VioBatch`es; batches of equal shape and configuration are
stacked (`graph.stack`) and each stack runs in one `vmap`. The BA half of the graph does not
depend on the parameters, so `fit` computes it once per batch (`graph.measure`) and each step
runs only the noise model, the filter and the loss.

What is fitted (`groups`, `GROUPS`): "imu" (the four IMU log densities), "initial" (the
initial log standard deviations; an exactly known state, `-inf`, stays so), "scale" (the VO
variance scale per modality) and "network" (the weights of `params.vo_noise`, a
`noise.HeteroscedasticNoise`; its feature statistics stay fixed). The gate probability is not
fitted (the gate is a step).

`msjax tune` (`msjax.cli.tune`) is the command around it.
"""

import functools
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from msjax.vio import graph
from msjax.vio.params import VioParams

GROUPS = ("imu", "initial", "scale", "network")
"""The parameter groups `fit` can fit (module note)."""


class FitResult(NamedTuple):
    """What `fit` returns.

    Attributes:
        params: the parameters with the best hold-out loss (module note).
        initial_loss, final_loss: mean training loss at the start and of `params`.
        holdout_initial, holdout_final: the same on the hold-out set (None without one).
        steps: optimiser steps taken; best_step: the step `params` come from.
        seconds: wall time of the fit (measurement included).
        history: one dict per evaluation: step, train, holdout.
    """

    params: VioParams
    initial_loss: float
    final_loss: float
    holdout_initial: float | None
    holdout_final: float | None
    steps: int
    best_step: int
    seconds: float
    history: list[dict[str, Any]]


def trainable(params: VioParams, groups: Sequence[str]) -> Any:
    """The boolean filter spec of `params` marking the leaves of `groups` (module note)."""
    unknown = sorted(set(groups) - set(GROUPS))
    if unknown or not groups:
        raise ValueError(f"groups must be among {GROUPS}, got {list(groups)}")
    if "network" in groups and params.vo_noise is None:
        raise ValueError('group "network" needs params.vo_noise (a noise.HeteroscedasticNoise)')
    spec = jax.tree.map(lambda _: False, params)
    chosen = {
        "imu": lambda p: p.imu_noise,
        "initial": lambda p: p.log_initial_sigma,
        "scale": lambda p: p.log_vo_variance_scale,
    }
    for name in groups:
        if name == "network":
            assert params.vo_noise is not None
            mlp_spec = jax.tree.map(eqx.is_inexact_array, params.vo_noise.layers)
            spec = eqx.tree_at(lambda p: p.vo_noise.layers, spec, mlp_spec)
        else:
            get = chosen[name]
            spec = eqx.tree_at(get, spec, jax.tree.map(lambda _: True, get(params)))
    return spec


def group_batches(batches: Sequence[graph.VioBatch]) -> list[graph.VioBatch]:
    """`batches` stacked by equal structure and shapes (one stack per kind), in first-seen
    order."""
    groups: dict[Any, list[graph.VioBatch]] = {}
    for b in batches:
        leaves, treedef = jax.tree.flatten(b)
        key = (treedef, tuple((np.shape(x), str(jnp.asarray(x).dtype)) for x in leaves))
        groups.setdefault(key, []).append(b)
    return [graph.stack(v) for v in groups.values()]


# BA of every sequence of a stack, one after the other (`lax.map`: on CPU a vmapped while loop
# runs every problem until the slowest converges).
_MEASURE = jax.jit(lambda stack: jax.lax.map(graph.measure, stack))


def measure_stack(stack: graph.VioBatch) -> graph.Measurements:
    """`graph.measure` of every batch of a stack (`group_batches`), stacked."""
    return _MEASURE(stack)


def _measure_all(stacks: list[graph.VioBatch]) -> list[graph.Measurements]:
    return [measure_stack(s) for s in stacks]


def _per_sequence(params: VioParams, stack: graph.VioBatch, meas: graph.Measurements, kind):
    weights = {kind: 1.0} if isinstance(kind, str) else dict(kind)

    def one(x):
        b, m = x
        if set(weights) == {"vo_nll"}:  # the measurements' likelihood alone: no filter
            return weights["vo_nll"] * graph.measurement_loss(params, b, m)
        return graph.estimate_loss(graph.estimate(params, b, m), b, kind)

    # One sequence after the other: on CPU the filter's `lax.cond` then runs an update only at
    # the frame steps, where under `vmap` every IMU step would compute both branches.
    return jax.lax.map(one, (stack, meas))


def _mean_loss(params, stacks, measured, kind):
    total = sum(jnp.sum(_per_sequence(params, s, m, kind)) for s, m in zip(stacks, measured,
                                                                          strict=True))  # fmt: skip
    count = sum(s.dt.shape[0] for s in stacks)
    return total / count


def _hashable(kind: Any) -> Any:
    return kind if isinstance(kind, str) else tuple(sorted(dict(kind).items()))


def fit(
    params: VioParams,
    train: Sequence[graph.VioBatch],
    holdout: Sequence[graph.VioBatch] = (),
    *,
    kind: Any = "ate",
    groups: Sequence[str] = ("imu", "initial"),
    steps: int = 100,
    learning_rate: float = 1e-2,
    eval_every: int = 10,
    progress: bool = False,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> FitResult:
    """Fit `groups` of `params` on `train` (module note).

    Args:
        params: the starting parameters (e.g. `VioParams.default(seq)`, with `vo_noise` set to
            fit a network).
        train, holdout: `VioBatch`es (`graph.prepare_batch`); the hold-out set picks the
            parameters kept.
        kind: the loss (`graph.estimate_loss`'s kinds or weights), averaged over sequences.
        groups: what is fitted (`GROUPS`).
        steps: Adam steps (>= 0); learning_rate: Adam's step size (> 0).
        eval_every: steps between hold-out evaluations (>= 1).
        progress: a tqdm bar with the latest losses.
        callback: called with each evaluation's dict.
    """
    if not train:
        raise ValueError("fit needs at least one training batch")
    if steps < 0 or eval_every < 1 or not learning_rate > 0:
        raise ValueError(
            f"need steps >= 0, eval_every >= 1, learning_rate > 0: {steps}, {eval_every}, "
            f"{learning_rate}"
        )
    start = time.perf_counter()
    kind = _hashable(kind)
    spec = trainable(params, groups)
    train_stacks, hold_stacks = group_batches(train), group_batches(holdout)
    train_meas, hold_meas = _measure_all(train_stacks), _measure_all(hold_stacks)

    # The sequences go in as arguments, not as constants of the compiled programs (constants
    # of this size make XLA's compile and run far slower).
    mean_loss = jax.jit(functools.partial(_mean_loss, kind=kind))

    def train_loss(p):
        return mean_loss(p, train_stacks, train_meas)

    def hold_loss(p):
        return mean_loss(p, hold_stacks, hold_meas)

    opt = optax.adam(learning_rate)
    fitted, fixed = eqx.partition(params, spec)

    @jax.jit
    def step(fitted, fixed, state, stacks, meas):
        def f(x):
            return _mean_loss(eqx.combine(x, fixed), stacks, meas, kind)

        value, grad = jax.value_and_grad(f)(fitted)
        # The -inf of an exactly known initial sigma has a zero gradient; keep it out of Adam.
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        with jax.numpy_dtype_promotion("standard"):  # optax 0.2.9's Adam is not strict-clean
            updates, state = opt.update(grad, state, fitted)
        return optax.apply_updates(fitted, updates), state, value

    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(fitted)
    history: list[dict[str, Any]] = []

    def evaluate(k: int, p: VioParams) -> dict[str, Any]:
        entry = {"step": k, "train": float(train_loss(p)),
                 "holdout": float(hold_loss(p)) if hold_stacks else None}  # fmt: skip
        history.append(entry)
        if callback is not None:
            callback(entry)
        return entry

    first = evaluate(0, params)
    best, best_step = params, 0
    best_value = first["holdout"] if hold_stacks else first["train"]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="tune", unit="step")
    for k in range(1, steps + 1):
        fitted, state, _ = step(fitted, fixed, state, train_stacks, train_meas)
        if bar is not None:
            bar.update(1)
        if k % eval_every == 0 or k == steps:
            p = eqx.combine(fitted, fixed)
            entry = evaluate(k, p)
            value = entry["holdout"] if hold_stacks else entry["train"]
            if bar is not None:
                bar.set_postfix(train=f"{entry['train']:.4g}", holdout=entry["holdout"])
            if np.isfinite(value) and value < best_value:
                best, best_step, best_value = p, k, value
    if bar is not None:
        bar.close()
    final = next(e for e in history if e["step"] == best_step)
    return FitResult(
        best, first["train"], final["train"], first["holdout"], final["holdout"], steps,
        best_step, time.perf_counter() - start, history,
    )  # fmt: skip

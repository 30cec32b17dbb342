"""Training loop of the networks (`fit`); the nine `msjax train` models are in `registry`.

`fit` trains any model that follows the model-module contract of DESIGN.md §11: a frozen
`equinox.Module` with batch-norm state, a `loss(model, state, batch, *, key)` returning
`(scalar, (state, metrics))` and an `evaluate(model, state, batch)` returning a metrics dict.

One step is one `eqx.filter_jit`-compiled function (compiled once per model and batch shape):
`eqx.filter_value_and_grad(loss, has_aux=True)` with respect to the trainable leaves only, an
optax update, `eqx.apply_updates`. The trainable leaves are the inexact arrays selected by
`filter_spec` (an `eqx.filter` spec, default every inexact array); everything else, the frozen
leaves included, enters the step as a separate argument that is combined back unchanged, so
frozen leaves are bit-identical after `fit` (batch-norm *state* is not a parameter: it is
whatever the loss returns, so a loss that wants frozen statistics runs those layers with
`inference=True`). A step whose loss or gradient is not finite is not applied (parameters,
state and optimiser state are kept, by `jnp.where`), and `fit` stops there with
`TrainStatus.nonfinite` and the step number (raised as `FloatingPointError` with `throw=True`).

Randomness: `key` splits into a data key and a model key. Batches come from
`msjax.nets.data.batches(train, batch_size, key=data_key)` (epoch e shuffled by
`fold_in(data_key, e)`); step i's loss gets `fold_in(model_key, i)` (dropout). Both depend on
the step number only, so a run resumed from a checkpoint at step s (which skips the first s
batches of the same stream) takes the same steps as an uninterrupted run with the same key:
the final parameters are bit-identical (same program, same inputs, XLA:CPU is deterministic).

Checkpoints (`msjax.nets.checkpoint`) are written every `every` steps and at the end when
`checkpoint=` is given; the header's meta keeps the history, the key and the batch size, and
`resume=True` refuses a checkpoint written with another key or batch size.
"""

import functools
import itertools
import os
import pathlib
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from msjax.nets import checkpoint as ckpt
from msjax.nets import data
from msjax.status import Code, Status

LossFn = Callable[..., tuple[Float[Array, ""], tuple[Any, dict[str, Float[Array, ""]]]]]
EvaluateFn = Callable[[Any, Any, data.Pairs], dict[str, Float[Array, ""]]]


class TrainStatus(Status):
    """How `fit` ended."""

    successful = Code(0, "all steps taken")
    nonfinite = Code(1, "stopped: the loss or a gradient was not finite (the step was not applied)")


class TrainResult(NamedTuple):
    """What `fit` returns.

    Attributes:
        model: the trained model (frozen leaves bit-identical to the input's).
        state: its batch-norm state after the last step.
        opt_state: the optimiser state (over the trainable leaves).
        step: optimiser steps taken in total (including those before a resume).
        history: per step `"step"`, `"loss"` and every metric of the loss; per validation
            `"valid_step"` and `"valid_<metric>"` for every metric of `evaluate_fn`.
        validation: the last validation's metrics (empty without `valid`).
        status: `TrainStatus.successful`, or `TrainStatus.nonfinite` (then `step` is the
            number of steps applied, and the model is the one before the failing step).
        message: a sentence saying how it ended (names the failing step).
    """

    model: Any
    state: Any
    opt_state: PyTree
    step: int
    history: dict[str, list[float]]
    validation: dict[str, float]
    status: Code = TrainStatus.successful
    message: str = ""


def _is_finite_tree(tree: PyTree) -> Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if eqx.is_inexact_array(x)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _keep_if(ok: Array, new: PyTree, old: PyTree) -> PyTree:
    return jax.tree.map(lambda a, b: jnp.where(ok, a, b) if eqx.is_array(a) else a, new, old)


def optimizer_update(
    optimizer: optax.GradientTransformation, grads: PyTree, opt_state: PyTree, params: PyTree
) -> tuple[PyTree, PyTree]:
    """`optimizer.update(grads, opt_state, params)` under standard dtype promotion.

    optax (0.2.9) is not clean under `jax_numpy_dtype_promotion="strict"`: Adam's bias
    correction computes `decay ** count`, a Python float to the power of the int32 step count,
    which strict promotion refuses. Standard promotion is the computation optax intends (and
    the one every run without the strict setting does), so results are unchanged; everything
    outside the optimiser (loss, gradient, `apply_updates`) keeps the caller's setting.
    """
    with jax.numpy_dtype_promotion("standard"):
        return optimizer.update(grads, opt_state, params)


def step_function(loss_fn: LossFn, optimizer: optax.GradientTransformation) -> Callable[..., Any]:
    """The training step of `fit`, not compiled (`make_step` is its jitted form).

    `step(params, rest, state, opt_state, batch, key)` with `params` the trainable leaves
    (`eqx.partition`) and `rest` the others; returns `(params, state, opt_state, loss,
    metrics, finite)`, keeping the inputs when `finite` (loss and gradient) is False.
    """

    def f(params, rest, state, batch, key):
        return loss_fn(eqx.combine(params, rest), state, batch, key=key)

    grad = eqx.filter_value_and_grad(f, has_aux=True)

    def step(params, rest, state, opt_state, batch, key):
        # The loss consumes a clone: `eqx.nn.State` refuses reuse once a layer has set it, and
        # the original is needed to keep the state when the step is not finite.
        leaves, treedef = jax.tree_util.tree_flatten(state)
        clone = jax.tree_util.tree_unflatten(treedef, leaves)
        (loss, (new_state, metrics)), grads = grad(params, rest, clone, batch, key)
        updates, new_opt = optimizer_update(optimizer, grads, opt_state, params)
        new_params = eqx.apply_updates(params, updates)
        finite = jnp.isfinite(loss) & _is_finite_tree(grads)
        return (
            _keep_if(finite, new_params, params),
            _keep_if(finite, new_state, state),
            _keep_if(finite, new_opt, opt_state),
            loss,
            metrics,
            finite,
        )

    return step


@functools.lru_cache(maxsize=32)
def make_step(loss_fn: LossFn, optimizer: optax.GradientTransformation) -> Callable[..., Any]:
    """`eqx.filter_jit(step_function(loss_fn, optimizer))`, cached: fits with the same loss
    function and optimiser object share one compiled program per shape."""
    return eqx.filter_jit(step_function(loss_fn, optimizer))


@functools.lru_cache(maxsize=32)
def _jit_evaluate(evaluate_fn: EvaluateFn) -> Callable[..., Any]:
    return eqx.filter_jit(evaluate_fn)


def partition_trainable(model: Any, filter_spec: Any) -> tuple[Any, Any]:
    """`(params, rest)`: the inexact arrays selected by `filter_spec` (None: all) and every
    other leaf, as the step takes them; `eqx.combine(params, rest)` is the model again."""
    spec = eqx.is_inexact_array if filter_spec is None else filter_spec
    chosen, rest = eqx.partition(model, spec)
    # Only inexact arrays can be trained; a spec that selects e.g. an int leaf leaves it frozen.
    params, nondiff = eqx.partition(chosen, eqx.is_inexact_array)
    return params, eqx.combine(rest, nondiff)


def _evaluate(evaluate_fn: Callable[..., Any], model, state, valid: data.Pairs,
              batch: int) -> dict[str, float]:  # fmt: skip
    # Chunks of at most `batch` pairs (at most two compiled shapes), averaged weighted by size:
    # every metric of the contract is a mean over pairs.
    n = valid.num_pairs
    totals: dict[str, float] = {}
    for start in range(0, n, batch):
        chunk = data.Pairs(*(np.asarray(x)[start : start + batch] for x in valid))
        size = chunk.num_pairs
        out = jax.device_get(evaluate_fn(model, state, chunk))
        for k, v in out.items():
            totals[k] = totals.get(k, 0.0) + float(v) * size
    return {k: v / n for k, v in totals.items()}


def _key_list(key: PRNGKeyArray) -> list[int]:
    # Typed keys (`jax.random.key`) and legacy uint32 keys (`jax.random.PRNGKey`) alike.
    raw = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return [int(v) for v in np.asarray(raw).ravel()]


def fit(
    model: Any,
    state: Any,
    loss_fn: LossFn,
    train: data.Pairs,
    *,
    steps: int,
    optimizer: optax.GradientTransformation,
    batch_size: int = 8,
    key: PRNGKeyArray,
    valid: data.Pairs | None = None,
    evaluate_fn: EvaluateFn | None = None,
    every: int = 50,
    filter_spec: Any = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    meta: dict[str, Any] | None = None,
    name: str | None = None,
    config: str | None = None,
    valid_batch_size: int = 64,
    throw: bool = True,
    description: str = "train",
) -> TrainResult:
    """Train `model` for `steps` optimiser steps on shuffled mini-batches of `train`.

    Args:
        model: an `equinox.Module` (the contract's `make(...)[0]`).
        state: its `eqx.nn.State` (`make(...)[1]`), or `None` for a stateless model.
        loss_fn: `loss(model, state, batch, *, key) -> (loss, (state, metrics))`, jit-able.
        train: training pairs (numpy or JAX), at least `batch_size` of them.
        steps: total optimiser steps (a resumed run continues up to this number).
        optimizer: an optax transformation (clipping and schedules chained inside it); its
            state covers the trainable leaves only.
        batch_size: pairs per step; the last incomplete batch of an epoch is dropped.
        key: PRNG key of the data order and the loss's randomness (module docstring).
        valid: held-out pairs, evaluated with `evaluate_fn` at step 0, every `every` steps
            and at the end (both or neither of `valid` and `evaluate_fn`).
        evaluate_fn: `evaluate(model, state, batch) -> metrics` (inference mode).
        every: steps between validations and checkpoints.
        filter_spec: `eqx.filter` spec of the trainable leaves (default: every inexact array);
            the other leaves are frozen and come back bit-identical.
        checkpoint: file to save to every `every` steps and at the end.
        resume: continue from `checkpoint` if it exists (same key and batch size required);
            start from `model` if it does not.
        progress: a tqdm progress bar with the running loss.
        meta: extra JSON for the checkpoint header.
        name, config: the model's trainer key and configuration, written into (and checked
            against) the checkpoint.
        valid_batch_size: pairs per `evaluate_fn` call.
        throw: raise `FloatingPointError` (naming the step) when a loss or gradient is not
            finite; with False return the result with `TrainStatus.nonfinite` instead.
        description: the progress bar's label.

    Returns:
        `TrainResult(model, state, opt_state, step, history, validation, status, message)`.

    Raises:
        ValueError: bad arguments (naming them), or a checkpoint that does not match.
        FloatingPointError: a non-finite loss or gradient with `throw=True`.
    """
    from tqdm.auto import tqdm

    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps}")
    if int(every) != every or every < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    if (valid is None) != (evaluate_fn is None):
        raise ValueError("valid and evaluate_fn must be given together")
    if not isinstance(train, data.Pairs):
        raise ValueError(f"train must be msjax.nets.data.Pairs, got {type(train).__name__}")
    n = train.num_pairs
    if int(batch_size) != batch_size or not 1 <= batch_size <= n:
        raise ValueError(f"batch_size must be an integer in [1, {n}] (train pairs), "
                         f"got {batch_size}")  # fmt: skip
    if resume and checkpoint is None:
        raise ValueError("resume=True needs checkpoint=")
    if valid is not None and valid.num_pairs < 1:
        raise ValueError("valid has no pairs")
    # Host arrays: a batch is then one numpy gather and one transfer per field.
    train = data.Pairs(*(np.asarray(x) for x in train))
    data_key, model_key = jax.random.split(key)

    params, rest = partition_trainable(model, filter_spec)
    opt_state = optimizer.init(params)
    start = 0
    history: dict[str, list[float]] = {}
    run_meta = {"key": _key_list(key), "batch_size": int(batch_size)}
    path = None if checkpoint is None else pathlib.Path(checkpoint)
    if resume and path is not None and path.exists():
        ck = ckpt.load(path, model, state, opt_state, name=name, config=config)
        for field, want in run_meta.items():
            if ck.meta.get(field) != want:
                raise ValueError(
                    f"checkpoint {path}: written with {field} {ck.meta.get(field)}, "
                    f"this run has {want}; resume with the same seed and batch size"
                )
        model, state, opt_state, start = ck.model, ck.state, ck.opt_state, ck.step
        history = {k: list(v) for k, v in ck.meta.get("history", {}).items()}
        params, rest = partition_trainable(model, filter_spec)
        if start > steps:
            raise ValueError(f"checkpoint {path} is at step {start}, beyond steps={steps}")

    step_fn = make_step(loss_fn, optimizer)
    eval_jit = None if evaluate_fn is None else _jit_evaluate(evaluate_fn)

    def record(prefix: str, values: dict[str, Any], at: int) -> None:
        history.setdefault(prefix + "step", []).append(float(at))
        for k, v in values.items():
            history.setdefault(prefix + k, []).append(float(v))

    validation: dict[str, float] = {}

    def validate(at: int) -> None:
        nonlocal validation
        if eval_jit is None or valid is None:
            return
        if history.get("valid_step", [None])[-1] == float(at):
            return  # already validated at this step (a resumed run's last checkpoint)
        validation = _evaluate(eval_jit, eqx.combine(params, rest), state, valid,
                               valid_batch_size)  # fmt: skip
        record("valid_", validation, at)

    def save(at: int) -> None:
        if path is None:
            return
        ckpt.save(path, eqx.combine(params, rest), state, opt_state, at,
                  {**(meta or {}), **run_meta, "history": history}, name=name,
                  config=config)  # fmt: skip

    if start == 0:
        validate(0)
    elif eval_jit is not None and history.get("valid_step"):
        validation = {k[6:]: v[-1] for k, v in history.items()
                      if k.startswith("valid_") and k != "valid_step"}  # fmt: skip
    it: Iterator[data.Pairs] = data.batches(train, batch_size, key=data_key)
    # The stream depends on the step only; a resumed run skips the batches already used.
    it = itertools.islice(it, start, None)
    status, message = TrainStatus.successful, f"{steps} steps"
    bar = tqdm(total=steps, initial=start, desc=description, disable=not progress,
               dynamic_ncols=True, leave=True)  # fmt: skip
    at = start
    try:
        for at in range(start, steps):
            batch = next(it)
            params, state, opt_state, loss, metrics, finite = step_fn(
                params, rest, state, opt_state, batch, jax.random.fold_in(model_key, at)
            )
            loss, metrics, finite = jax.device_get((loss, metrics, finite))
            if not bool(finite):
                status = TrainStatus.nonfinite
                message = (f"non-finite loss ({float(loss)}) or gradient at step {at} "
                           f"(0-based); stopped with the {at} steps before it applied")  # fmt: skip
                break
            record("", {"loss": loss, **metrics}, at)
            if progress:
                bar.set_postfix(loss=f"{float(loss):.4g}", refresh=False)
            bar.update(1)
            done = at + 1
            if done % every == 0 or done == steps:
                validate(done)
                save(done)
        else:
            at = steps
    finally:
        bar.close()
    if status == TrainStatus.nonfinite:
        save(at)
        if throw:
            raise FloatingPointError(message)
    elif start == steps:
        validate(steps)
    return TrainResult(eqx.combine(params, rest), state, opt_state, at, history, validation,
                       status, message)  # fmt: skip

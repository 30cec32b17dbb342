"""The registry of the nine `msjax train` models: what `msjax train KEY` runs.

Each key (`REGISTRY`) is an `Entry`: its training `Stage`s in order (each names the model
module and the `(make, loss, evaluate)` triple of the trainer contract, DESIGN.md §11, its
share of the steps, what it inherits from the previous stage and which leaves it trains) and
its default `Recipe` per configuration (synthetic sequences, resolution, batch size, learning
rate, steps). `run` trains every stage with `train.fit` and returns a JSON summary;
`estimate_memory` sizes one training step from the abstract model without allocating it.
Model modules are imported only when a key is trained, so a missing module fails with its
name.
"""

import math
import os
import pathlib
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from msjax.nets import data, losses
from msjax.nets.train import EvaluateFn, LossFn, TrainResult, TrainStatus, fit

Triple = tuple[Callable[..., Any], LossFn, EvaluateFn]


class Recipe(NamedTuple):
    """Default data and optimisation of one model in one configuration (`msjax train`).

    Attributes:
        sequences: synthetic grid sequences rendered by `data.pairs`; the last `1 - split`
            of each is held out (`load_pairs`).
        duration: seconds per sequence (20 fps: `20 duration - 1` pairs each).
        resolution: image (width, height); the model modules' own `RESOLUTION[config]`.
        batch_size: pairs per step.
        learning_rate: Adam's initial step size, decayed by a cosine to a tenth of it.
        steps: total optimiser steps over all stages.
        clip: global gradient-norm clip (None: no clipping).
        every: steps between validations / checkpoints.
        split: fraction of the pairs used for training.
    """

    sequences: tuple[str, ...]
    duration: float
    resolution: tuple[int, int]
    batch_size: int
    learning_rate: float
    steps: int
    clip: float | None = 1.0
    every: int = 50
    split: float = 0.8


class Stage(NamedTuple):
    """One training stage of a registry entry.

    Attributes:
        name: label (checkpoint file `<name>.eqx`, progress bar, summary).
        module: the `msjax.nets` module holding the stage's functions (a dotted name is
            imported as given, e.g. a user's `mypackage.models`).
        functions: `"TABLE:key"` for a `(make, loss, evaluate)` triple in a dict of the module
            (e.g. `"MODELS:vonet"`, `"PRETRAIN:autoencoder-alexnet"`), or
            `"make,loss,evaluate"` names of three module attributes.
        share: fraction of the entry's steps spent in this stage.
        inherit: keyword names under which this stage's `make` receives the previous stage's
            trained model and state (e.g. `("fusenet", "fusenet_state")`).
        trainable: `"function"` or `"function:argument"` of the module giving the stage's
            `filter_spec` from the model (e.g. `"trainable:thermal"`); None: every inexact
            array.
        resume_previous: start from the previous stage's trained model and state instead of
            calling `make` (stages of one model, e.g. DeepVIO's flow then joint stage).
    """

    name: str
    module: str
    functions: str
    share: float = 1.0
    inherit: tuple[str, str] | None = None
    trainable: str | None = None
    resume_previous: bool = False


class Entry(NamedTuple):
    """A trainer key: its stages (the last one is the model `msjax train KEY` produces) and
    its default recipes per configuration."""

    stages: tuple[Stage, ...]
    recipes: dict[str, Recipe]


def _module(name: str, key: str | None = None) -> Any:
    # A bare name is a module of msjax.nets; a dotted one is imported as given (user models).
    import importlib

    full = name if "." in name else f"msjax.nets.{name}"
    try:
        return importlib.import_module(full)
    except ModuleNotFoundError as e:
        if e.name != full:
            raise
        what = f"model {key!r} needs" if key else "needs"
        raise ModuleNotFoundError(
            f"{what} the module {full}, which is not installed", name=e.name
        ) from None


def stage_functions(stage: Stage, key: str | None = None) -> Triple:
    """The `(make, loss, evaluate)` of a stage (imports its module; a clear error if absent)."""
    mod = _module(stage.module, key)
    where = mod.__name__ + (f" (needed by {key!r})" if key else "")
    if ":" in stage.functions:
        table_name, model = stage.functions.split(":", 1)
        table = getattr(mod, table_name, None)
        if not isinstance(table, dict) or model not in table:
            raise ValueError(f"{where} has no {table_name}[{model!r}]")
        return table[model]
    names = stage.functions.split(",")
    missing = [n for n in names if not callable(getattr(mod, n, None))]
    if len(names) != 3 or missing:
        raise ValueError(f"{where} lacks the functions {missing or stage.functions}")
    make, loss, evaluate = (getattr(mod, n) for n in names)
    return make, loss, evaluate


def stage_filter_spec(stage: Stage, model: Any, key: str | None = None) -> Any:
    """The stage's `filter_spec` for `model` (None: every inexact array is trained)."""
    if stage.trainable is None:
        return None
    fn_name, _, arg = stage.trainable.partition(":")
    fn = getattr(_module(stage.module, key), fn_name)
    return fn(model, arg) if arg else fn(model)


_SMALL_RES = (96, 72)
_SEQ_SMALL = ("traj1-none-empty", "traj2-none-empty")


def _small(lr: float, steps: int, batch: int = 8, **kw: Any) -> Recipe:
    return Recipe(_SEQ_SMALL, 2.0, _SMALL_RES, batch, lr, steps, **kw)


def _faithful(res: tuple[int, int], lr: float, steps: int = 20000, batch: int = 8) -> Recipe:
    # The thesis trained for hundreds of epochs over the whole grid on a GPU cluster; this
    # default uses the 8 interference-free sequences (trajectories 1-4, "empty" and "objects"
    # rounds), 10 s each; `msjax train --sequences/--duration` override it.
    seqs = tuple(f"traj{t}-none-{r}" for r in ("empty", "objects") for t in range(1, 5))
    return Recipe(seqs, 10.0, res, batch, lr, steps, every=500)


def _entry(stages: tuple[Stage, ...], small: Recipe, faithful: Recipe) -> Entry:
    return Entry(stages, {"small": small, "faithful": faithful})


_FUSENET = Stage("fusenet", "fusion", "MODELS:fusenet", 0.5)
_FUSED = ("fusenet", "fusenet_state")


def _fusion_pose(model: str) -> Entry:
    stages = (_FUSENET, Stage("pose", "fusion_pose", f"MODELS:{model}", 0.5, _FUSED, "trainable"))
    return _entry(stages, _small(1e-3, 300), _faithful((384, 320), 1e-4))


def _autoencoder(model: str) -> Entry:
    stages = (
        Stage("pretrain", "autoencoder", f"PRETRAIN:{model}", 0.5),
        Stage("pose", "autoencoder", f"MODELS:{model}", 0.5, ("autoencoder", "autoencoder_state")),
    )
    return _entry(stages, _small(1e-3, 300), _faithful((224, 224), 1e-4))


REGISTRY: dict[str, Entry] = {
    "flow": _entry(
        (Stage("flow", "flow", "MODELS:flow"),), _small(3e-3, 300), _faithful((512, 384), 1e-4)
    ),
    "deepvio": _entry(
        (
            Stage("flow", "deepvio", "make,loss_flow_stage,evaluate_flow_stage", 0.5,
                  trainable="flow_filter_spec"),
            Stage("joint", "deepvio", "MODELS:deepvio", 0.5, trainable="joint_filter_spec",
                  resume_previous=True),
        ),
        _small(1e-3, 300),
        _faithful((512, 384), 1e-4),
    ),
    "abstraction": _entry(
        (
            Stage("visible", "abstraction", "MODELS:abstraction", 0.6),
            Stage("thermal", "abstraction", "make,loss_thermal,evaluate_thermal", 0.4,
                  trainable="trainable:thermal", resume_previous=True),
        ),
        _small(1e-3, 300),
        _faithful((640, 480), 1e-4),
    ),
    "autoencoder-alexnet": _autoencoder("autoencoder-alexnet"),
    "autoencoder-inception": _autoencoder("autoencoder-inception"),
    "fusenet": _entry(
        (_FUSENET._replace(share=1.0),), _small(3e-3, 300), _faithful((384, 320), 3e-4)
    ),
    "vonet": _fusion_pose("vonet"),
    "latentnet": _fusion_pose("latentnet"),
    "convnet": _fusion_pose("convnet"),
}  # fmt: skip
"""`msjax train` keys -> stages and default recipes. Model modules are imported only when a key
is trained (`stage_functions`), so a missing module fails with its name. Staged models:
deepvio = flow networks on EPE, then the rest on the pose loss with the flows frozen (4.1.3);
abstraction = branches on the labels + LSTM / head on the pose (stages 1-2 jointly), then
branch B alone on thermal by the pose loss (4.2, error elimination); autoencoders = SSIM
pretraining, then encoder + pose head (5.1); vonet / latentnet / convnet = FuseNet, then the
pose net with the FuseNet frozen (5.2)."""


def optimizer_for(recipe: Recipe, steps: int) -> optax.GradientTransformation:
    """Adam with a cosine decay from `learning_rate` to a tenth of it over `steps` (the thesis's
    0.01 -> 0.001 of 4.1.3), after global-norm gradient clipping at `recipe.clip`."""
    schedule = optax.cosine_decay_schedule(recipe.learning_rate, max(int(steps), 1), alpha=0.1)
    adam = optax.adam(schedule)
    if recipe.clip is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(recipe.clip), adam)


def _stage_steps(stages: tuple[Stage, ...], steps: int) -> list[int]:
    shares = np.asarray([s.share for s in stages], float)
    raw = np.floor(steps * shares / shares.sum()).astype(int)
    raw[-1] = steps - raw[:-1].sum()
    return [max(int(r), 1) for r in raw]


def _summary_losses(history: dict[str, list[float]]) -> tuple[float, float]:
    # Batch losses are noisy: the initial and final loss are means over the first and last
    # tenth of the steps (1 to 10 steps).
    loss = history.get("loss", [])
    if not loss:
        return math.nan, math.nan
    k = max(1, min(10, len(loss) // 10))
    return float(np.mean(loss[:k])), float(np.mean(loss[-k:]))


def load_pairs(recipe: Recipe, *, seed: int = 0) -> tuple[data.Pairs, data.Pairs]:
    """The (train, valid) pairs of a recipe: each sequence's `data.pairs` split by time (the
    last `1 - split` of every sequence held out), then concatenated.

    Holding out the end of every sequence, not the end of the last one, makes the validation
    see the recipe's whole range of motion: the last 0.4 s of `traj2-none-empty` alone hardly
    rotates (mean 0.003 rad per pair), so a model that learnt the rotations of the training
    part scored worse than predicting zero rotation there.
    """
    parts = [
        data.split(data.pairs([name], seed=seed, duration=recipe.duration,
                              resolution=recipe.resolution), recipe.split)
        for name in recipe.sequences
    ]  # fmt: skip
    return (data.concatenate([t for t, _ in parts]), data.concatenate([v for _, v in parts]))


def run(name: str, config: str = "small", **kwargs: Any) -> dict[str, Any]:
    """Train registry model `name` through all its stages; the `msjax train` job.

    The summary of `train` (its arguments and what the summary holds are documented there).
    """
    return train(name, config, **kwargs)[0]


def train(
    name: str,
    config: str = "small",
    *,
    steps: int | None = None,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    pairs: tuple[data.Pairs, data.Pairs] | None = None,
    data_seed: int = 0,
    recipe: Recipe | None = None,
) -> tuple[dict[str, Any], Any, Any]:
    """Train registry model `name` through all its stages: `(summary, model, state)`.

    Args:
        name: a `REGISTRY` key ("flow", "deepvio", ..., "convnet").
        config: "small" or "faithful".
        steps: total steps over all stages (default the recipe's), split by the stages'
            shares, at least one each.
        seed: PRNG seed of initialisation, data order and dropout.
        out: folder for `<stage>.eqx` checkpoints (None: no checkpoints).
        resume: continue every stage from its checkpoint in `out` (a finished stage is
            loaded, not retrained).
        progress: tqdm progress bars.
        pairs: (train, valid) to use instead of the recipe's synthetic sequences.
        data_seed: world seed of the synthetic sequences.
        recipe: overrides `REGISTRY[name].recipes[config]`.

    Returns:
        `(summary, model, state)`: the last stage's trained network and its state, and the
        summary (JSON-serialisable): model, config, steps, seed, initial_loss,
        final_loss (of the last stage: means over its first / last tenth of steps, 1 to 10),
        validation (last stage's final metrics), baselines (pose models: the zero-motion and
        training-mean-motion errors on the same held-out pairs, `losses.motion_baselines`, and
        `beats_mean_motion`; else None), status, message, stages (per stage: name,
        steps, initial_loss, final_loss, initial_validation, validation, checkpoint), data.
    """
    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r}; valid: {', '.join(REGISTRY)}")
    entry = REGISTRY[name]
    if config not in entry.recipes:
        raise ValueError(f"config must be one of {sorted(entry.recipes)}, got {config!r}")
    recipe = entry.recipes[config] if recipe is None else recipe
    steps = recipe.steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if resume and out is None:
        raise ValueError("resume needs an output folder (out=)")
    triples = [stage_functions(s, name) for s in entry.stages]
    train_p, valid_p = load_pairs(recipe, seed=data_seed) if pairs is None else pairs
    batch_size = min(recipe.batch_size, train_p.num_pairs)
    key = jax.random.key(seed)
    per_stage = _stage_steps(entry.stages, steps)
    prev: tuple[Any, Any] | None = None
    stages_out: list[dict[str, Any]] = []
    res: TrainResult | None = None
    for i, (stage, (make, loss_fn, evaluate_fn), n) in enumerate(
        zip(entry.stages, triples, per_stage, strict=True)
    ):
        k_make, k_fit = jax.random.split(jax.random.fold_in(key, i))
        if stage.resume_previous and prev is not None:
            model, state = prev
        else:
            kwargs: dict[str, Any] = {}
            if stage.inherit is not None and prev is not None:
                kwargs = {stage.inherit[0]: prev[0], stage.inherit[1]: prev[1]}
            model, state = make(config, key=k_make, **kwargs)
        spec = stage_filter_spec(stage, model, name)
        path = None if out is None else pathlib.Path(out) / f"{stage.name}.eqx"
        res = fit(
            model, state, loss_fn, train_p, steps=n, optimizer=optimizer_for(recipe, n),
            batch_size=batch_size, key=k_fit, valid=valid_p, evaluate_fn=evaluate_fn,
            every=recipe.every, filter_spec=spec, checkpoint=path, resume=resume,
            progress=progress, name=f"{name}/{stage.name}", config=config,
            description=f"{name} {stage.name}", throw=False,
            meta={"model": name, "stage": stage.name, "config": config, "seed": seed},
        )  # fmt: skip
        first, last = _summary_losses(res.history)
        initial_validation = {
            k[6:]: v[0] for k, v in res.history.items() if k.startswith("valid_") and v
        }
        initial_validation.pop("step", None)
        stages_out.append({
            "name": stage.name, "steps": res.step, "initial_loss": first, "final_loss": last,
            "initial_validation": initial_validation, "validation": res.validation,
            "status": res.status.name, "checkpoint": None if path is None else str(path),
        })  # fmt: skip
        if res.status != TrainStatus.successful:
            break
        prev = (res.model, res.state)
    assert res is not None
    last_stage = stages_out[-1]
    baselines = None
    if "pose_error_t" in last_stage["validation"]:  # a pose model: its baselines beside it
        baselines = losses.motion_baselines(train_p.pose, valid_p.pose)
        v = last_stage["validation"]
        baselines["beats_mean_motion"] = bool(v["pose_error_t"] < baselines["mean_motion_t"]
                                              and v["pose_error_r"] < baselines["mean_motion_r"])
    summary = {
        "model": name,
        "config": config,
        "steps": int(sum(s["steps"] for s in stages_out)),
        "seed": seed,
        "initial_loss": last_stage["initial_loss"],
        "final_loss": last_stage["final_loss"],
        "validation": last_stage["validation"],
        "baselines": baselines,
        "status": res.status.name,
        "message": res.message,
        "stages": stages_out,
        "data": {
            "sequences": list(recipe.sequences) if pairs is None else None,
            "duration": recipe.duration, "resolution": list(recipe.resolution),
            "data_seed": data_seed, "train_pairs": train_p.num_pairs,
            "valid_pairs": valid_p.num_pairs, "batch_size": batch_size,
            "learning_rate": recipe.learning_rate, "clip": recipe.clip,
        },
    }  # fmt: skip
    return summary, res.model, res.state


def _nbytes(aval: Any) -> int:
    shape, dtype = getattr(aval, "shape", None), getattr(aval, "dtype", None)
    if shape is None or dtype is None:
        return 0
    try:
        item = np.dtype(dtype).itemsize
    except TypeError:  # PRNG key dtypes
        item = 8
    return int(np.prod(shape, dtype=np.int64)) * item


def _jaxpr_bytes(jaxpr: Any) -> int:
    # Every intermediate of the forward pass, sub-computations included (a scan's body counts
    # once per iteration: reverse mode keeps each iteration's residuals).
    total = 0
    for eqn in jaxpr.eqns:
        total += sum(_nbytes(v.aval) for v in eqn.outvars)
        for name, param in eqn.params.items():
            subs = param if isinstance(param, tuple | list) else (param,)
            for sub in subs:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    reps = int(eqn.params.get("length", 1)) if name == "jaxpr" else 1
                    total += reps * _jaxpr_bytes(inner)
    return total


def abstract_pairs(batch_size: int, resolution: tuple[int, int], m: int = 10) -> data.Pairs:
    """`Pairs` of `jax.ShapeDtypeStruct`s (nothing allocated) of one batch."""
    w, h = resolution
    f, b = jnp.float32, jnp.bool_
    img = jax.ShapeDtypeStruct((batch_size, 2, h, w), f)
    mask = jax.ShapeDtypeStruct((batch_size, h, w), b)
    fields: dict[str, Any] = dict(zip(data.Pairs._fields, [
        img, img, jax.ShapeDtypeStruct((batch_size, m, 6), f),
        jax.ShapeDtypeStruct((batch_size, 6), f), img, mask, img, mask, mask, mask, mask, mask,
    ], strict=True))  # fmt: skip
    return data.Pairs(**fields)


def estimate_memory(name: str, config: str = "faithful", *, batch_size: int = 8,
                    m: int = 10) -> dict[str, int]:  # fmt: skip
    """Bytes one training step of registry model `name` needs, from the abstract model only.

    Nothing is allocated: the models are built with `eqx.filter_eval_shape` and each stage's
    loss is traced to a jaxpr on an abstract batch. `optimizer` = 4 x the parameter bytes
    (parameters, gradients, Adam's two moments; all inexact leaves counted as trainable);
    `activations` = the bytes of every intermediate of the loss's forward pass (what reverse
    mode may keep for the backward pass; an upper bound, XLA reuses buffers). Returns the
    largest stage's `{"parameters", "optimizer", "activations", "total"}` (bytes), total =
    optimizer + activations + the batch.
    """
    entry = REGISTRY[name]
    recipe = entry.recipes[config]
    triples = [stage_functions(s, name) for s in entry.stages]
    key = jax.random.key(0)

    def build() -> list[tuple[Any, Any]]:
        out: list[tuple[Any, Any]] = []
        for stage, (make, _, _) in zip(entry.stages, triples, strict=True):
            if stage.resume_previous and out:
                out.append(out[-1])
                continue
            kwargs: dict[str, Any] = {}
            if stage.inherit is not None and out:
                kwargs = {stage.inherit[0]: out[-1][0], stage.inherit[1]: out[-1][1]}
            out.append(make(config, key=key, **kwargs))
        return out

    built = eqx.filter_eval_shape(build)
    batch = abstract_pairs(batch_size, recipe.resolution, m)
    batch_bytes = sum(_nbytes(x) for x in batch)
    worst = {"parameters": 0, "optimizer": 0, "activations": 0, "total": 0}
    for (model, state), (_, loss_fn, _) in zip(built, triples, strict=True):
        params = sum(
            _nbytes(x) for x in jax.tree.leaves(model)
            if isinstance(x, jax.ShapeDtypeStruct) and jnp.issubdtype(x.dtype, jnp.inexact)
        )  # fmt: skip
        closed = eqx.filter_make_jaxpr(lambda mo, s, b, fn=loss_fn: fn(mo, s, b, key=key))(
            model, state, batch
        )[0]
        acts = _jaxpr_bytes(closed.jaxpr)
        total = 4 * params + acts + batch_bytes
        if total > worst["total"]:
            worst = {"parameters": params, "optimizer": 4 * params, "activations": acts,
                     "total": total}  # fmt: skip
    return worst

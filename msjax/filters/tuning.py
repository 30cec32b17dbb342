"""Differentiable ESKF noise tuning: fit `eskf.NoiseParams` by gradient through the filter (§12).

Two losses over a batch of runs `(inputs, initial, truth_positions)` (leading run axis):

- `"nll"`: the negative log-likelihood of the innovations of the accepted updates
  (the prediction-error decomposition, e.g. Särkkä 2013 §12.3.1, Abbeel et al. 2005),
  `L = Σ_k 0.5 (νₖᵀ Sₖ⁻¹ νₖ + log det Sₖ)` per run, averaged over runs and divided by the number
  of updates. `eskf.run` returns the NIS but not S, so this is its own `lax.scan` over the same
  public steps (`eskf.predict`, `eskf.measurement_jacobian`, `eskf.update`, `eskf.clone`) that
  forms `S = H P Hᵀ + R` before each update (Cholesky; `log det S = 2 Σ log diag L`).
- `"trajectory"`: the mean squared position error of `eskf.run`'s estimates against ground
  truth (m²).

`fit` runs Adam or L-BFGS (optax) on the log densities for a fixed number of steps as one
jitted `lax.scan` (one compilation).

Identifiability (`identifiability`): the white-noise densities set the short-term growth of the
predicted covariance between measurements and so the spread of the innovations; they are
identifiable whenever that growth is comparable with the measurement noise R. The bias random
walks act through the wander of the bias over the run, which the innovations see only once it
is comparable with R too: long runs and a noisy bias. `identifiability` returns the observed
information (the Hessian of the summed innovation NLL in the log densities) and the Cramér-Rao
standard deviations of the log densities it implies, so a user can check before fitting which
parameters the data can determine. For example, with 10 Hz relative-pose VO (1 mm / 1 mrad)
and white-noise densities (0.02, 2e-3), 4 runs of 4 s with bias walks (1e-3, 1e-4) give
log-density standard deviations of about (0.09, 0.12, 3.9, 3.8) — the walks undetermined —
while 8 runs of 30 s with walks (1e-2, 1e-3) give (0.03, 0.03, 0.12, 0.08) (README,
"Noise tuning").
"""

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import lax
from jaxtyping import Array, Float

from msjax.filters import eskf
from msjax.filters.measurements import RelativePose

LOSSES = ("nll", "trajectory")
OPTIMIZERS = ("adam", "lbfgs")


class Identifiability(NamedTuple):
    """Local identifiability of the four log densities from a batch of runs.

    Attributes:
        information: (4, 4) observed information, the Hessian of the summed innovation NLL
            w.r.t. `NoiseParams` (in field order).
        std: (4,) Cramér-Rao standard deviations of the log densities, `sqrt(diag(I⁻¹))`
            (a relative error of the densities; NaN where I is not positive definite).
    """

    information: Float[Array, "4 4"]
    std: Float[Array, " 4"]


class Batch(NamedTuple):
    """Training or held-out runs.

    Attributes:
        inputs: `eskf.RunInputs` with a leading (runs,) axis.
        initial: `eskf.FilterState` with a leading (runs,) axis.
        positions: (runs, n, 3) or (n, 3) true position after each step (m).
    """

    inputs: eskf.RunInputs
    initial: eskf.FilterState
    positions: Float[Array, "*runs n 3"]


class FitHistory(NamedTuple):
    """Per Adam step: `loss` (steps,) before the step and `params` (steps, 4) log densities."""

    loss: Float[Array, " steps"]
    params: Float[Array, "steps 4"]


def as_batch(data: Any) -> Batch:
    """A `Batch` from `(inputs, initial, truth)` or a list of such triples (stacked).

    `truth` is a (n, 3) / (runs, n, 3) position array or anything with a `positions` field
    (e.g. `msjax.studies.montecarlo.Truth`). Raises `ValueError` on an empty list or bad shapes.
    """
    if isinstance(data, list):
        if not data:
            raise ValueError("training / held-out data is an empty list")
        triples = [as_batch(d) for d in data]
        return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *triples)
    if not isinstance(data, tuple | Batch) or len(data) != 3:
        raise ValueError("data must be (inputs, initial, truth) or a list of such triples")
    inputs, initial, truth = data
    positions = jnp.asarray(getattr(truth, "positions", truth))
    if inputs.dt.ndim == 1:  # one unbatched run
        inputs, initial = jax.tree.map(lambda x: jnp.asarray(x)[None], (inputs, initial))
    runs, n = inputs.dt.shape
    if positions.shape == (n, 3):
        positions = jnp.broadcast_to(positions, (runs, n, 3))
    if positions.shape != (runs, n, 3):
        raise ValueError(f"truth positions must be ({n}, 3) or ({runs}, {n}, 3), got "
                         f"{positions.shape}")  # fmt: skip
    return Batch(inputs, initial, positions)


def _run_nll(params: eskf.NoiseParams, inputs: eskf.RunInputs, initial: eskf.FilterState,
             model) -> tuple[Array, Array]:  # fmt: skip
    """(sum of 0.5 (νᵀS⁻¹ν + log det S) over accepted updates, number of them) for one run.

    The filter is `eskf.run` itself (no gate: a gated update would drop its likelihood term).
    """
    out = eskf.run(params, inputs, initial, model=model)
    term = 0.5 * (out.nis + out.log_det)
    return jnp.sum(jnp.where(out.accepted, term, 0.0)), jnp.sum(out.accepted.astype(term.dtype))


def nll_loss(params: eskf.NoiseParams, batch: Batch, *, model=None) -> Float[Array, ""]:
    """Innovation negative log-likelihood per update, averaged over the batch (module doc).

    Args:
        params: filter noise parameters (log densities).
        batch: `Batch` of runs.
        model: the measurement model of `batch.inputs.z` (default `RelativePose()`).

    Returns:
        () `Σ_runs Σ_k 0.5 (νᵀS⁻¹ν + log det S) / Σ_runs (number of accepted updates)`.
    """
    model = RelativePose() if model is None else model
    total, count = jax.vmap(_run_nll, in_axes=(None, 0, 0, None))(
        params, batch.inputs, batch.initial, model
    )
    return jnp.sum(total) / jnp.maximum(jnp.sum(count), 1.0)


def identifiability(
    params: eskf.NoiseParams, data: Any, *, model=None
) -> Identifiability:
    """Observed information and Cramér-Rao bounds of the log densities at `params` (module doc).

    Args:
        params: the noise parameters to evaluate at (e.g. the fitted or the true ones).
        data: `(inputs, initial, truth)` batch or a list of them (`as_batch`).
        model: the measurement model of the batch (default `RelativePose()`).

    Returns:
        `Identifiability`: the Hessian of `Σ_runs Σ_k 0.5 (νᵀS⁻¹ν + log det S)` in the four log
        densities (forward-over-reverse autodiff through the filter) and `sqrt(diag(I⁻¹))`
        (Cholesky solve; NaN if I is not positive definite, i.e. some direction is not
        identifiable at all).
    """
    batch = as_batch(data)
    model = RelativePose() if model is None else model
    dtype = batch.initial.covariance.dtype

    def total(v):
        t, _ = jax.vmap(_run_nll, in_axes=(None, 0, 0, None))(
            eskf.NoiseParams(*v), batch.inputs, batch.initial, model
        )
        return jnp.sum(t)

    info = jax.jit(jax.hessian(total))(_vector(params).astype(dtype))
    info = 0.5 * (info + info.T)
    chol = jnp.linalg.cholesky(info)
    inv = jax.scipy.linalg.cho_solve((chol, True), jnp.eye(4, dtype=dtype))
    std = jnp.where(jnp.all(jnp.isfinite(chol)), jnp.sqrt(jnp.abs(jnp.diagonal(inv))), jnp.nan)
    return Identifiability(info, std)


def trajectory_loss(params: eskf.NoiseParams, batch: Batch, *, model=None) -> Float[Array, ""]:
    """Mean squared position error (m²) of `eskf.run` over all steps and runs of `batch`."""
    model = RelativePose() if model is None else model
    out = jax.vmap(lambda i, f: eskf.run(params, i, f, model=model))(batch.inputs, batch.initial)
    err = out.states.position - batch.positions
    return jnp.mean(jnp.sum(err * err, axis=-1))


def _loss_fn(loss: str):
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    return nll_loss if loss == "nll" else trajectory_loss


def _vector(params: eskf.NoiseParams) -> Array:
    return jnp.stack([jnp.asarray(p) for p in params])


def fit(
    params0: eskf.NoiseParams,
    training: Any,
    *,
    loss: str = "nll",
    steps: int = 100,
    learning_rate: float | optax.Schedule | None = None,
    optimizer: str = "adam",
    model=None,
) -> tuple[eskf.NoiseParams, FitHistory]:
    """Fit the filter's noise parameters by Adam on a loss through the ESKF (DESIGN.md §12).

    Args:
        params0: initial `NoiseParams` (log densities).
        training: `(inputs, initial, truth)` batch or a list of them (`as_batch`).
        loss: `"nll"` (innovation likelihood) or `"trajectory"` (position MSE), module doc.
        steps: number of Adam steps (>= 1), run as one jitted `lax.scan`.
        learning_rate: Adam step size in log-density units or an optax schedule (None: 0.05);
            for `"lbfgs"` a scale of the line-searched step (None: the line search alone).
        optimizer: `"adam"` (optax.adam) or `"lbfgs"` (optax.lbfgs with a zoom line search,
            fewer steps on this smooth low-dimensional loss).
        model: measurement model of the training z (default `RelativePose()`).

    Returns:
        `(params, history)`: the parameters after the last step and a `FitHistory`.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    fn = _loss_fn(loss)
    batch = as_batch(training)
    model = RelativePose() if model is None else model
    return _fit(params0, batch, fn, steps, learning_rate, model, optimizer)


def _fit(params0, batch, fn, steps, learning_rate, model, optimizer):
    def objective(q, data):
        return fn(q, data, model=model)

    if optimizer == "adam":
        opt = optax.adam(0.05 if learning_rate is None else learning_rate)
    else:
        # L-BFGS with a zoom line search (Wolfe conditions): on this smooth 4-parameter loss it
        # needs a few tens of steps where Adam needs hundreds.
        opt = optax.lbfgs(learning_rate=learning_rate)

    @jax.jit
    def go(p0, data):
        f = functools.partial(objective, data=data)
        value_and_grad = optax.value_and_grad_from_state(f)

        def step(carry, _):
            p, state = carry
            if optimizer == "adam":
                value, grad = jax.value_and_grad(f)(p)
                # optax (0.2.9) is not clean under strict dtype promotion (Adam's
                # `decay ** count`, L-BFGS's int64/int32 counters): its update runs under
                # standard promotion, what it was written for (`nets.train.optimizer_update`).
                with jax.numpy_dtype_promotion("standard"):
                    updates, state = opt.update(grad, state, p)
            else:
                value, grad = value_and_grad(p, state=state)
                with jax.numpy_dtype_promotion("standard"):
                    updates, state = opt.update(
                        grad, state, p, value=value, grad=grad, value_fn=f
                    )
            return (optax.apply_updates(p, updates), state), (value, _vector(p))

        (p, _), (values, history) = lax.scan(step, (p0, opt.init(p0)), None, length=steps)
        return p, FitHistory(values, history)

    p0 = eskf.NoiseParams(*(jnp.asarray(x, batch.initial.covariance.dtype) for x in params0))
    return go(p0, batch)


def evaluate(params: eskf.NoiseParams, held_out: Any, *, model=None) -> dict[str, Array]:
    """Both losses of `params` on held-out runs: `{"nll": ..., "trajectory": ...}` (0-d arrays)."""
    batch = as_batch(held_out)
    return {
        "nll": nll_loss(params, batch, model=model),
        "trajectory": trajectory_loss(params, batch, model=model),
    }

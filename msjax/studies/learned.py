"""Training the learned methods of `msjax run --method` under the generalisation protocol.

The protocol (DESIGN.md §12): train on trajectories 1-3 of the synthetic grid, every class
(none / visible / thermal / both interference, empty and objects rounds, world seed 0), and
judge on trajectory 4 of every class, world seeds 0 and 1 (`TEST_SEQUENCES`,
`benchmarks/learned.py`). Inside the training trajectories the work is split so that the
covariance head learns the errors of a trajectory the network has not seen, which is what the
filter meets on a new one:

- the network trains on trajectories 1 and 2 (`NETWORK_SEQUENCES`) with its own staged
  training (`msjax.nets.registry.train`; the last 20% of each sequence is its validation);
- its covariance head (`msjax.vio.learned.fit_covariance`) is fitted by Gaussian NLL on every
  pair of trajectory 3 (`CALIBRATION_SEQUENCES`), with the network frozen. Fitted on the
  held-out tails of the training trajectories instead, the head said 72% (not 95%) of the
  trajectory-4 motions lay inside its 95% bound.

`RECIPES` holds the data and optimisation of each method. `load_or_train(name)` is `msjax run
--method`'s source of weights: a `--weights FILE`, else the cache (`weights_path`:
`<cache>/methods/<name>-<config>-<key>.eqx`, keyed by the recipe and the data's code
versions), else a training run (progress bars) whose result is cached. A cache file that
cannot be read is said once (`msjax.files.CacheWarning`), deleted and trained again.
"""

import hashlib
import json
import pathlib
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from msjax import files
from msjax.data import synthetic
from msjax.errors import InputError
from msjax.geometry.alignment import umeyama
from msjax.nets import data as net_data
from msjax.nets import registry
from msjax.nets.registry import Recipe
from msjax.vio import graph, learned
from msjax.vio import params as vio_params
from msjax.vio.frames import initial_nominal, prepare
from msjax.vio.learned import Heads, LearnedOdometry

__all__ = [
    "CALIBRATION_SEQUENCES",
    "CLASSES",
    "NETWORK_SEQUENCES",
    "RECIPES",
    "TEST_SEQUENCES",
    "TRAIN_SEQUENCES",
    "VERSION",
    "FilterRuns",
    "filter_ate",
    "filter_runs",
    "fine_tune",
    "load_or_train",
    "train",
    "weights_path",
]

CLASSES = tuple(f"{i}-{r}" for r in ("empty", "objects")
                for i in ("none", "visible", "thermal", "both"))  # fmt: skip
"""The eight classes of the grid (interference x round)."""
NETWORK_SEQUENCES = tuple(f"traj{t}-{c}" for t in (1, 2) for c in CLASSES)
CALIBRATION_SEQUENCES = tuple(f"traj3-{c}" for c in CLASSES)
TRAIN_SEQUENCES = NETWORK_SEQUENCES + CALIBRATION_SEQUENCES
"""The protocol's training set, trajectories 1-3 of every class."""
TEST_SEQUENCES = tuple(f"traj4-{c}" for c in CLASSES)
VERSION = "1"
"""Bump when training or the method file changes meaning (part of the cache key)."""

RECIPES: dict[tuple[str, str], Recipe] = {
    # 16 sequences x 4 s at 20 fps: 1264 pairs, 1008 to train the network, 256 for its
    # validation; the small DeepVIO's flow then joint stages, 1200 steps each (at 600 in all
    # the rotation error on the validation pairs was 0.0101 rad, at 2400 0.0049).
    ("deepvio", "small"): Recipe(NETWORK_SEQUENCES, 4.0, (96, 72), 8, 1e-3, 2400, every=200),
}
"""The default training of each `(method, config)`."""


def weights_path(name: str, config: str = "small") -> pathlib.Path | None:
    """Where the cache keeps the method's weights (None: the cache is off, `MSJAX_CACHE=off`)."""
    root = synthetic.cache_root()
    if root is None:
        return None
    recipe = RECIPES[(name, config)]
    blob = json.dumps([name, config, list(recipe), CALIBRATION_SEQUENCES, synthetic.CODE_VERSION,
                       net_data.FORMAT_VERSION, VERSION], default=list)  # fmt: skip
    key = hashlib.sha256(blob.encode()).hexdigest()[:16]
    return root / "methods" / f"{name}-{config}-{key}.eqx"


def _inputs(p: net_data.Pairs) -> learned.Inputs:
    return learned.Inputs(np.asarray(p.visible, np.float32), np.asarray(p.thermal, np.float32),
                          np.asarray(p.imu, np.float32))  # fmt: skip


def train(
    name: str = "deepvio",
    config: str = "small",
    *,
    steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    recipe: Recipe | None = None,
) -> tuple[LearnedOdometry, dict[str, Any]]:
    """Train method `name` under the protocol (module docstring): `(method, summary)`.

    The summary is `msjax.nets.registry.train`'s (its validation errors beside the zero- and
    mean-motion baselines) with "covariance": `fit_covariance`'s NLLs on the calibration
    sequences.

    Raises:
        ValueError: an unknown method or config, or a training that did not succeed.
    """
    if (name, config) not in RECIPES and recipe is None:
        raise ValueError(f"no recipe for the method {name!r} ({config}); valid: "
                         f"{', '.join(f'{n} ({c})' for n, c in RECIPES)}")  # fmt: skip
    recipe = RECIPES[(name, config)] if recipe is None else recipe
    train_p, valid_p = registry.load_pairs(recipe)
    summary, model, state = registry.train(name, config, steps=steps, seed=seed,
                                           progress=progress, pairs=(train_p, valid_p),
                                           recipe=recipe)  # fmt: skip
    if summary["status"] != "successful":
        raise ValueError(f"training {name} ended {summary['status']}: {summary['message']}")
    summary["data"]["sequences"] = list(recipe.sequences)
    method = learned.new(name, config, recipe.resolution, model, state)
    calib = net_data.pairs(list(CALIBRATION_SEQUENCES), duration=recipe.duration,
                           resolution=recipe.resolution)  # fmt: skip
    method, fit = learned.fit_covariance(method, _inputs(calib), np.asarray(calib.pose))
    summary["covariance"] = {**fit, "sequences": list(CALIBRATION_SEQUENCES)}
    return method, summary


def load_or_train(
    name: str,
    *,
    weights: str | None = None,
    config: str = "small",
    progress: bool = True,
    say: Callable[[str], None] = print,
) -> tuple[LearnedOdometry, str]:
    """The method's weights for a run, and where they came from (module docstring).

    Raises:
        InputError: `weights` names no file or a file that is not a method's, or a method
            other than `name`.
    """
    if weights is not None:
        method, _ = learned.load(weights)
        if method.name != name:
            raise InputError(f"--weights {weights}: holds the method {method.name!r}, not "
                             f"{name!r}")  # fmt: skip
        return method, weights
    path = weights_path(name, config)
    if path is not None and path.exists():
        try:
            return learned.load(path)[0], str(path)
        except InputError as e:
            files.warn_corrupt(path, str(e))
            path.unlink(missing_ok=True)
    cached = "cached" if path else "not cached: the cache is off"
    say(f"{name}: no trained weights yet; training the {config} network under the protocol "
        f"(trajectories 1-3, every class; a few minutes), once ({cached})")
    method, summary = train(name, config, progress=progress)
    if path is None:
        return method, "trained (not cached)"
    learned.save(path, method, {"summary": summary})
    return method, str(path)


# --------------------------------------------------------------------------- through the filter


class FilterRuns(NamedTuple):
    """Sequences of equal length stacked for `filter_ate` (numpy; leading axis the sequence).

    Attributes: `hidden` (B, P, D) the network's `learned.penultimate` activations, `imu` (B,
    P, m, 6) its IMU windows, `dt`, `gyro`, `accel` the filter's IMU steps, `steps` (B, P) the
    step reaching each frame, `nominal0` the start (ground truth at frame 0, zero biases),
    `groundtruth` (B, P + 1, 3) positions at the frames; `names` the sequences.
    """

    hidden: np.ndarray
    imu: np.ndarray
    dt: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    steps: np.ndarray
    nominal0: Any
    groundtruth: np.ndarray
    names: tuple[str, ...]


def filter_runs(method: LearnedOdometry, names: tuple[str, ...], *, seed: int = 0,
                duration: float = 4.0) -> FilterRuns:  # fmt: skip
    """The `FilterRuns` of synthetic sequences rendered at the network's resolution."""
    rows = []
    for name in names:
        seq = synthetic.sequence(name, seed=seed, duration=duration,
                                 resolution=method.resolution)  # fmt: skip
        fr = prepare(seq, learned.CAMERAS[0])
        inputs = learned.network_inputs(seq, fr, method.resolution)
        local = fr.imu_index - fr.imu_index[0]
        assert fr.groundtruth is not None
        rows.append((learned.penultimate(method, inputs), inputs.imu, np.diff(fr.imu_times),
                     fr.gyro[:-1], fr.accel[:-1], local[1:] - 1, initial_nominal(fr),
                     np.asarray(fr.groundtruth.positions)))  # fmt: skip
    stacked = [np.stack(x) if i != 6 else jax.tree.map(lambda *a: np.stack(a), *x)
               for i, x in enumerate(zip(*rows, strict=True))]  # fmt: skip
    hidden, imu, dt, gyro, accel, steps, nominal0, gt = stacked
    return FilterRuns(hidden, imu, dt, gyro, accel, steps, nominal0, gt, tuple(names))


def _params() -> vio_params.VioParams:
    # The synthetic IMU's preset; the covariances as the heads give them (no VO scale).
    return vio_params.for_source("msjax.data.synthetic").replace(
        vo_variance_scale=np.ones(len(vio_params.MODALITIES)))


def filter_ate(h: Heads, runs: FilterRuns, output_scale: float,
               params: vio_params.VioParams) -> jax.Array:  # fmt: skip
    """(B,) ATE RMSE (m, SE(3)-aligned) of the EKF fed with the heads' motions and
    covariances, per sequence; differentiable in `h` (`graph.fuse`, one `vmap`)."""
    dtype = jnp.asarray(runs.dt).dtype
    h = Heads(*(jnp.asarray(x) for x in h))

    def one(hidden, imu, dt, gyro, accel, steps, nominal0, gt):
        z, cov = learned.head_motions(h, hidden.astype(dtype), imu, output_scale)
        p = z.shape[0]
        meas = graph.Measurements(z[:, None], cov[:, None],
                                  jnp.zeros((p, 1, graph.noise.NUM_FEATURES), dtype),
                                  jnp.ones((p, 1), bool))  # fmt: skip
        est = graph.fuse(params, dt, gyro, accel, steps, nominal0, meas, ("visible",))
        fit = umeyama(est.positions, gt, with_scale=False)
        aligned = est.positions @ fit.rotation.T + fit.translation[None]
        return jnp.sqrt(jnp.mean(jnp.sum((aligned - gt) ** 2, axis=-1)))

    return jax.vmap(one)(jnp.asarray(runs.hidden), jnp.asarray(runs.imu), jnp.asarray(runs.dt),
                         jnp.asarray(runs.gyro), jnp.asarray(runs.accel),
                         jnp.asarray(runs.steps), runs.nominal0,
                         jnp.asarray(runs.groundtruth))  # fmt: skip


def fine_tune(
    method: LearnedOdometry,
    runs: FilterRuns,
    *,
    steps: int = 40,
    learning_rate: float = 1e-3,
) -> tuple[LearnedOdometry, list[float]]:
    """The method with its motion and covariance heads fine-tuned through the EKF (item 4 of
    issue 17): Adam on the mean log ATE of `filter_ate` over `runs` (the geometric mean of the
    sequences' ATE), the network below the heads frozen. Returns the method with the heads of
    the lowest loss seen (gating makes the loss piecewise: at 3e-3 a run left its best point
    for a plateau where every measurement was gated) and the loss per step (before each
    update)."""
    params = _params()
    scale = float(method.model.output_scale)
    h0 = Heads(*(jnp.asarray(x, runs.dt.dtype) for x in learned.heads(method)))
    opt = optax.adam(learning_rate)

    def loss(h):
        return jnp.mean(jnp.log(filter_ate(h, runs, scale, params)))

    @jax.jit
    def step(h, state):
        value, grad = jax.value_and_grad(loss)(h)
        updates, state = opt.update(grad, state, h)
        return optax.apply_updates(h, updates), state, value

    h, history, best = h0, [], (np.inf, h0)
    with jax.numpy_dtype_promotion("standard"):  # optax's Adam is not strict-clean
        state = opt.init(h)
        for _ in range(int(steps)):
            new, state, value = step(h, state)
            history.append(float(value))
            if float(value) < best[0]:  # `value` is the loss of `h`, before this update
                best = (float(value), h)
            h = new
    return learned.with_heads(method, best[1]), history

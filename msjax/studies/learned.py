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
from typing import Any

import numpy as np

from msjax import files
from msjax.data import synthetic
from msjax.errors import InputError
from msjax.nets import data as net_data
from msjax.nets import registry
from msjax.nets.registry import Recipe
from msjax.vio import learned
from msjax.vio.learned import LearnedOdometry

__all__ = [
    "CALIBRATION_SEQUENCES",
    "CLASSES",
    "NETWORK_SEQUENCES",
    "RECIPES",
    "TEST_SEQUENCES",
    "TRAIN_SEQUENCES",
    "VERSION",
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

"""Fixtures shared by the FuseNet tests (test_fusion.py) and its pose nets (test_fusion_pose.py).

Session-scoped, so the small FuseNet training behind `pretrained_fusenet` runs once for both
modules (slow tests only: nothing here is built unless a test asks for it).
"""

import jax
import numpy as np
import optax
import pytest

from msjax.nets import data, fusion, train

# A tiny FuseNet for the gradient checks: compile time, not accuracy, is what matters here.
_TINY = {"resolution": (16, 16), "channels": (2, 2, 4)}


@pytest.fixture(scope="session")
def tiny_fusenet():
    """A tiny FuseNet and its state, shared (eager initialisation costs seconds per shape)."""
    return fusion.make_fusenet(key=jax.random.key(7), **_TINY)


def split_each(names, fraction=0.8):
    """Train / valid pairs: the first `fraction` of EACH sequence and the rest (so both sets
    hold every motion type; `data.split` of a concatenation would hold out one sequence)."""
    parts = [data.split(data.pairs([n]), fraction) for n in names]
    return tuple(
        data.Pairs(*(np.concatenate(f) for f in zip(*(p[i] for p in parts), strict=True)))
        for i in range(2)
    )


@pytest.fixture(scope="session")
def synthetic_pairs():
    return split_each(["traj1-none-empty", "traj2-none-empty"])


@pytest.fixture(scope="session")
def fusenet_run(synthetic_pairs):
    """One small FuseNet training, shared by its test and the pose nets (compiles once)."""
    train_pairs, valid = synthetic_pairs
    model, state = fusion.make_fusenet(key=jax.random.key(1))
    return train.fit(model, state, fusion.loss_fusenet, train_pairs, steps=60,
                     optimizer=optax.adam(3e-3), key=jax.random.key(1), progress=False,
                     valid=valid, evaluate_fn=fusion.evaluate_fusenet, every=60)  # fmt: skip


@pytest.fixture(scope="session")
def pretrained_fusenet(fusenet_run):
    return fusenet_run.model, fusenet_run.state

"""Tests of `msjax.nets.train`: the jitted training loop, frozen leaves, resume, NaN stop."""

import equinox as eqx
import jax
import numpy as np
import optax
import pytest

from msjax.nets import data, train
from tests.nets.helpers import leaves_equal, make_tiny, tiny_evaluate, tiny_loss

RES = (16, 12)  # (width, height): tiny images, one compile of the step per test module
N_PAIRS = 24


def learnable_pairs(n, *, seed):
    """Pairs (numpy, so no compile) whose pose is a fixed linear function of each pair's
    brightness and contrast, so a conv + batch-norm + pooling network can learn it."""
    rng = np.random.default_rng(seed)
    h, w = RES[1], RES[0]
    a = rng.uniform(0.2, 1.0, (n, 1, 1, 1)).astype(np.float32)
    b = rng.uniform(0.0, 0.3, (n, 1, 1, 1)).astype(np.float32)
    vis = (a * rng.uniform(size=(n, 2, h, w)) + b).astype(np.float32)
    feat = np.concatenate([a[:, :, 0, 0], b[:, :, 0, 0]], axis=1)  # (n, 2)
    wt = np.asarray([[0.5, -0.2, 0.1, 0.05, 0.0, -0.03], [0.3, 0.1, -0.4, 0.0, 0.02, 0.01]])
    img = np.zeros((n, 2, h, w), np.float32)
    mask = np.zeros((n, h, w), bool)
    return data.Pairs(
        visible=vis, thermal=img, imu=np.zeros((n, 2, 6), np.float32),
        pose=(feat @ wt).astype(np.float32), flow_visible=img, flow_valid_visible=mask,
        flow_thermal=img, flow_valid_thermal=mask, edges_visible=mask, edges_thermal=mask,
        keypoints_visible=mask, keypoints_thermal=mask,
    )  # fmt: skip


OPT = optax.adam(3e-2)  # one optimiser object: its step compiles once for the whole module
EVERY = 10


@pytest.fixture(scope="module")
def sets():
    tr = learnable_pairs(N_PAIRS, seed=1)
    va = learnable_pairs(8, seed=2)
    return tr, va


def run(sets, steps, **kw):
    tr, va = sets
    model, state = make_tiny(key=jax.random.key(0))
    kw.setdefault("valid", va)
    kw.setdefault("evaluate_fn", tiny_evaluate if kw["valid"] is not None else None)
    return train.fit(model, state, tiny_loss, tr, steps=steps, optimizer=OPT, batch_size=8,
                     key=jax.random.key(3), every=EVERY, progress=False, **kw)  # fmt: skip


def test_fit_lowers_loss_and_beats_zero_motion(sets):
    res = run(sets, 60)
    assert res.status == train.TrainStatus.successful and res.step == 60
    h = res.history
    assert h["step"] == [float(i) for i in range(60)]
    assert set(h) >= {"loss", "pose_t", "pose_r", "valid_step", "valid_pose_error_t"}
    assert h["valid_step"] == [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
    # A learnable linear target: 60 Adam steps take the loss (mean of the first / last 5 steps,
    # to average out batch noise) down by at least 3x (observed ~10x).
    assert np.mean(h["loss"][-5:]) < np.mean(h["loss"][:5]) / 3
    v = res.validation
    assert v["pose_error_t"] < 0.5 * v["zero_motion_t"]
    assert v["pose_error_r"] < 0.5 * v["zero_motion_r"]
    assert h["valid_pose_error_t"][-1] == v["pose_error_t"]


def test_frozen_leaves_bit_identical(sets):
    model, _ = make_tiny(key=jax.random.key(0))
    # Train only the head; the conv and batch-norm parameters are frozen.
    spec = jax.tree.map(lambda _: False, model)
    spec = eqx.tree_at(lambda m: (m.head.weight, m.head.bias), spec, replace=(True, True))
    res = run(sets, 20, filter_spec=spec)
    for name in ("conv", "norm"):
        assert leaves_equal(getattr(res.model, name), getattr(model, name)), name
    assert not np.array_equal(np.asarray(res.model.head.weight), np.asarray(model.head.weight))
    # The optimiser state covers the trainable leaves only (Adam: mu and nu of two arrays).
    n_state = len(jax.tree.leaves(eqx.filter(res.opt_state, eqx.is_inexact_array)))
    assert n_state == 4


def test_resume_is_bit_exact(sets, tmp_path):
    full = run(sets, 2 * EVERY)
    path = tmp_path / "ck.eqx"
    half = run(sets, EVERY, checkpoint=path)
    assert half.step == EVERY and path.exists()
    resumed = run(sets, 2 * EVERY, checkpoint=path, resume=True)
    # Same program on the same inputs (batches and dropout keys depend on the step only):
    # bit-identical, not just close.
    assert resumed.step == 2 * EVERY
    assert leaves_equal(resumed.model, full.model)
    assert leaves_equal(resumed.state, full.state)
    assert leaves_equal(resumed.opt_state, full.opt_state)
    assert resumed.history == full.history
    assert resumed.validation == full.validation
    # The checkpoint now holds the end of the run; resuming again takes no step.
    again = run(sets, 2 * EVERY, checkpoint=path, resume=True)
    assert again.step == 2 * EVERY and leaves_equal(again.model, full.model)


def test_resume_refuses_another_seed(sets, tmp_path):
    path = tmp_path / "ck.eqx"
    run(sets, EVERY, checkpoint=path, valid=None)
    tr, _ = sets
    model, state = make_tiny(key=jax.random.key(0))
    with pytest.raises(ValueError, match="key"):
        train.fit(model, state, tiny_loss, tr, steps=2 * EVERY, optimizer=OPT, batch_size=8,
                  key=jax.random.key(4), checkpoint=path, resume=True, progress=False)  # fmt: skip


def test_nonfinite_loss_stops_with_status(sets):
    tr, _ = sets
    # One pair with a NaN image: the first batch that holds it gives a NaN loss. The pair is
    # chosen from the documented batch stream (data key = split(key)[0], epoch 0 shuffled by
    # permutation(fold_in(data_key, 0))) to be in the third batch, so step 2 fails.
    data_key = jax.random.split(jax.random.key(3))[0]
    perm = np.asarray(jax.random.permutation(jax.random.fold_in(data_key, 0), N_PAIRS))
    bad = tr._replace(visible=np.asarray(tr.visible).copy())
    bad.visible[perm[16], 0, 0, 0] = np.nan
    stream = data.batches(bad, 8, key=data_key)
    first = next(i for i, b in enumerate(stream) if np.isnan(b.visible).any())
    assert first == 2
    model, state = make_tiny(key=jax.random.key(0))
    kw = dict(optimizer=OPT, batch_size=8, key=jax.random.key(3), progress=False, every=EVERY)
    with pytest.raises(FloatingPointError, match=f"step {first} "):
        train.fit(model, state, tiny_loss, bad, steps=50, **kw)
    res = train.fit(model, state, tiny_loss, bad, steps=50, throw=False, **kw)
    assert res.status == train.TrainStatus.nonfinite and res.step == first
    assert f"step {first}" in res.message and len(res.history.get("loss", [])) == first
    # The failing step was not applied: the model equals `first` clean steps on the same data.
    ref = train.fit(model, state, tiny_loss, bad, steps=first, **kw)
    assert leaves_equal(res.model, ref.model) and leaves_equal(res.opt_state, ref.opt_state)
    assert all(
        np.isfinite(np.asarray(x)).all()
        for x in jax.tree.leaves(eqx.filter(res.model, eqx.is_inexact_array))
    )


def test_bad_arguments(sets):
    tr, va = sets
    model, state = make_tiny(key=jax.random.key(0))
    kw = dict(optimizer=OPT, key=jax.random.key(3), progress=False)
    with pytest.raises(ValueError, match="batch_size"):
        train.fit(model, state, tiny_loss, tr, steps=1, batch_size=N_PAIRS + 1, **kw)
    with pytest.raises(ValueError, match="evaluate_fn"):
        train.fit(model, state, tiny_loss, tr, steps=1, valid=va, **kw)
    with pytest.raises(ValueError, match="steps"):
        train.fit(model, state, tiny_loss, tr, steps=-1, **kw)
    with pytest.raises(ValueError, match="checkpoint"):
        train.fit(model, state, tiny_loss, tr, steps=1, resume=True, **kw)

"""Tests of msjax.nets.abstraction: Fig. 87 model, Table 5 counts, staged training, elimination."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from msjax.geometry import so3
from msjax.nets import abstraction as ab
from msjax.nets import data, layers, losses, recipes, train

NAME = "traj1-none-empty"
# Tests run the small configuration at half its resolution (the cached 96x72 pairs averaged
# 2x2): a quarter of the convolution work, same topology.
RES = (48, 36)


@pytest.fixture(scope="module")
def small_pairs() -> tuple[data.Pairs, data.Pairs]:
    # 39 pairs of 2 s: the first 29 train, the last 10 (0.5 s later in time) validate.
    return data.split(data.downsample(data.pairs([NAME]), 2), 0.75)


def test_faithful_counts_and_shapes():
    model, _ = eqx.filter_eval_shape(ab.make, "faithful", key=jax.random.key(0))
    # LSTM layer: 4h (in + h) + 4h (one bias); h = 1000, in = 6 then 1000:
    #   4000 * 1006 + 4000 = 4,028,000 and 2 x (4000 * 2000 + 4000) = 16,008,000.
    assert layers.count_params(model.imu) == 4_028_000 + 16_008_000
    # Table 5 on 4 maps x 15 x 25 cells = 1500 abstraction features + 1000 LSTM features:
    #   2500*4000+4000 + 4000*3000+3000 + 3000*2000+2000 + 2000*1500+1500 + 1500*1000+1000
    #   + 1000*500+500 + 500*6+6 = 33,015,006.
    assert layers.count_params(model.head) == 33_015_006
    widths = [lin.weight.shape for lin in model.head.layers]
    assert widths == [(4000, 2500), (3000, 4000), (2000, 3000), (1500, 2000), (1000, 1500),
                      (500, 1000), (6, 500)]  # fmt: skip
    # U-Net (32, 64, 128), 3x3 kernels with bias: 1->32: 320; 32->64: 18,496; 64->128:
    # 73,856; 128->64: 73,792; (64+64)->32: 36,896; (32+32)->1: 577; sum 203,937 per branch.
    assert layers.count_params(model.branch_a) == layers.count_params(model.branch_b) == 203_937
    assert layers.count_params(model) == 20_036_000 + 33_015_006 + 2 * 203_937 == 53_458_880
    # The whole forward pass at 640x480, abstractly: pose (6,).
    out = eqx.filter_eval_shape(
        lambda m: m(jnp.zeros((2, 480, 640)), jnp.zeros((2, 480, 640)), jnp.zeros((10, 6)),
                    eqx.nn.State(m), inference=True)[0], model)  # fmt: skip
    assert out.shape == (6,) and out.dtype == jnp.float32


def test_adaptive_average_matches_the_bin_rule(rng):
    x = rng.normal(size=(3, 10, 13)).astype(np.float32)
    got = np.asarray(ab.adaptive_average(x, (4, 5)))
    want = np.zeros((3, 4, 5), np.float32)
    for i in range(4):
        for j in range(5):
            r0, r1 = int(np.floor(i * 10 / 4)), int(np.ceil((i + 1) * 10 / 4))
            c0, c1 = int(np.floor(j * 13 / 5)), int(np.ceil((j + 1) * 13 / 5))
            want[:, i, j] = x[:, r0:r1, c0:c1].mean(axis=(1, 2))
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)  # float32 sums of <= 12 terms


def test_stage_filters_select_the_right_leaves(key):
    model, _ = ab.make("small", key=key, resolution=RES)
    for stage, parts in (("abstraction", {"branch_a"}), ("pose", {"imu", "head"}),
                         ("thermal", {"branch_b"})):  # fmt: skip
        spec = ab.trainable(model, stage)
        for name in ("branch_a", "branch_b", "imu", "head"):
            flags = jax.tree.leaves(getattr(spec, name))
            arrays = jax.tree.leaves(eqx.filter(getattr(model, name), eqx.is_inexact_array))
            assert sum(flags) == (len(arrays) if name in parts else 0), (stage, name)
    # The target picks the labels the BCE uses.
    batch = data.random_pairs(2, key=key, resolution=RES)
    np.testing.assert_array_equal(ab._labels(model, batch, "visible"), batch.edges_visible)
    kp, _ = ab.make("small", key=key, resolution=RES, target="keypoints")
    np.testing.assert_array_equal(ab._labels(kp, batch, "visible"), batch.keypoints_visible)
    # Both branches start identical (one initialisation key).
    for a, b in zip(jax.tree.leaves(model.branch_a), jax.tree.leaves(model.branch_b),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)


def test_bad_arguments(key, unchecked):
    with pytest.raises(ValueError, match="config"):
        ab.make("huge", key=key)
    with pytest.raises(ValueError, match="target"):
        ab.make("small", key=key, target="corners")
    with pytest.raises(ValueError, match="multiples of 4"):
        ab.make("small", key=key, resolution=(50, 36))
    with pytest.raises(ValueError, match="unknown overrides"):
        ab.make("small", key=key, hiden=10)
    model, state = ab.make("small", key=key, resolution=RES)
    with pytest.raises(ValueError, match="stage"):
        ab.trainable(model, "all")
    with unchecked(), pytest.raises(ValueError, match="stream_b"):
        model(jnp.zeros((2, 36, 48)), jnp.zeros((2, 36, 40)), jnp.zeros((10, 6)), state)


def _leaves(tree):
    return jax.tree.leaves(eqx.filter(tree, eqx.is_inexact_array))


@pytest.mark.slow  # ~25 s: a training run (README: training runs are slow)
def test_staged_training_and_error_elimination(small_pairs, key):
    tr, va = small_pairs
    model, state = ab.make("small", key=key, resolution=RES)
    # Stages 1 + 2 (the trainer's loss): 60 Adam steps of 8 pairs.
    r = train.fit(model, state, ab.loss, tr, steps=60, optimizer=optax.adam(3e-3),
                  key=jax.random.key(1), valid=va, evaluate_fn=ab.evaluate, every=60,
                  progress=False)  # fmt: skip
    loss = np.array(r.history["loss"])
    bce = np.array(r.history["bce"])
    # Measured (first step -> mean of the last 10): loss 5.43 -> 0.47 (the untrained head's
    # pose error dominates), BCE 0.298 -> 0.263 (x 0.88); bounds x 1/5 and x 0.95.
    assert loss[-10:].mean() < loss[0] / 5
    assert bce[-10:].mean() < 0.95 * bce[0]
    v = r.validation
    # Held-out (later) pairs: better than predicting no motion, in both parts (measured
    # 0.0050 vs 0.022 m, 0.0039 vs 0.013 rad).
    assert v["pose_error_t"] < 0.5 * v["zero_motion_t"]
    assert v["pose_error_r"] < 0.5 * v["zero_motion_r"]

    # Stage 3: B := A, input thermal, only B trains (30 steps).
    before = ab.tie(r.model)
    # Validated on its own training pairs: the objective stage 3 minimises (held-out
    # sequences are the slow test's study).
    r3 = recipes.eliminate_errors(r.model, r.state, tr, steps=30, key=jax.random.key(2),
                                  valid=tr)  # fmt: skip
    after = r3.model
    for name in ("branch_a", "imu", "head"):
        pairs = zip(_leaves(getattr(before, name)), _leaves(getattr(after, name)), strict=True)
        for x, y in pairs:
            np.testing.assert_array_equal(x, y)  # frozen: bit-identical
    pairs = zip(_leaves(before.branch_b), _leaves(after.branch_b), strict=True)
    assert all(not np.array_equal(x, y) for x, y in pairs)  # every weight and bias of B moved
    # The multispectral (B on thermal) pose loss of the full training set drops.
    hist = r3.history["valid_pose"]
    # Measured 0.0392 -> 0.0349 (x 0.89) in 30 steps.
    assert hist[-1] < 0.95 * hist[0], hist


def _drift(pred: np.ndarray, target: np.ndarray) -> float:
    """End-point drift %: chain the relative poses from the origin, final position error over
    the ground-truth path length."""

    def chain(z):
        rot = np.asarray(so3.exp(np.asarray(z[:, 3:], np.float64)))
        r, p = np.eye(3), np.zeros(3)
        for rk, tk in zip(rot, np.asarray(z[:, :3], np.float64), strict=True):
            r, p = r @ rk, p + r @ tk  # T_w,k+1 = T_w,k T_k,k+1
        return p

    length = np.linalg.norm(np.asarray(target[:, :3], np.float64), axis=1).sum()
    return float(100.0 * np.linalg.norm(chain(pred) - chain(target)) / length)


@pytest.mark.slow
def test_error_elimination_on_held_out_sequences(key, capsys):
    # Train on traj1 + traj2 of world seed 0; hold out the same two trajectories in the
    # worlds of seed 1 (other room layout, textures, warm objects, sensor noise; never
    # trained on). Half resolution of the cached 96x72 pairs; 2 s = 39 pairs per sequence.
    names = ["traj1-none-empty", "traj2-none-empty"]
    tr = data.downsample(data.pairs(names), 2)
    held = data.downsample(data.pairs(names, seed=1), 2)
    model, state = ab.make("small", key=key, resolution=RES)
    r = train.fit(model, state, ab.loss, tr, steps=200, optimizer=optax.adam(3e-3),
                  key=jax.random.key(1), progress=False)  # fmt: skip
    r3 = recipes.eliminate_errors(r.model, r.state, tr, steps=100, key=jax.random.key(2))
    predict = eqx.filter_jit(ab.predict)
    target = np.asarray(held.pose)

    def run(m, thermal):
        pred = np.asarray(predict(m, r.state, held, thermal=thermal))
        err = jax.device_get(losses.pose_metrics(pred, target))
        drift = [_drift(pred[i : i + 39], target[i : i + 39]) for i in (0, 39)]
        return {"pose": float(ab.losses.pose_loss(pred, target, ab.POSE_LAMBDA)),
                "t": float(err["pose_error_t"]), "r": float(err["pose_error_r"]),
                "drift_%": float(np.mean(drift))}  # fmt: skip

    visible = run(ab.tie(r.model), False)
    before = run(ab.tie(r.model), True)
    after = run(r3.model, True)
    zero = jax.device_get(losses.pose_metrics(np.zeros_like(target), target))
    zero_drift = np.mean([_drift(np.zeros((39, 6)), target[i : i + 39]) for i in (0, 39)])
    with capsys.disabled():
        print(f"\nheld-out {names} seed 1 ({held.num_pairs} pairs):\n  visible {visible}\n"
              f"  multispectral before {before}\n  multispectral after {after}\n"
              f"  zero motion t {float(zero['zero_motion_t']):.4f} m, "
              f"r {float(zero['zero_motion_r']):.4f} rad, drift {zero_drift:.1f} %")
    # Measured (pose loss, t m, r rad, drift %): visible 0.0466, 0.0027, 0.0022, 11.7;
    # multispectral before 0.0677, 0.0025, 0.0033, 12.8; after 0.0599, 0.0026, 0.0029, 12.1;
    # zero motion 0.026 m, 0.0082 rad, 99.4 %. The acceptance: elimination lowers the error.
    assert after["pose"] < before["pose"]
    assert after["t"] < float(zero["zero_motion_t"]) and after["r"] < float(zero["zero_motion_r"])

"""Learned odometry as a method of the main job: a pose network and its covariance head.

A `LearnedOdometry` is a trained pose network of `msjax.nets` (today DeepVIO, thesis 4.1:
the left visible and left thermal frames k, k+1 and the IMU window between them) with a
heteroscedastic covariance head, so that its per-pair motions enter the ESKF as `RelativePose`
measurements with a covariance, exactly where the stereo VO's do (`msjax.vio.pipeline`,
DESIGN.md §12):

- `network_inputs(seq, fr)`: the network's inputs from any sequence with those cameras and an
  IMU: the images of the run's frames brought to the network's resolution (visible: grey in
  [0, 1], area-resized; thermal: AGC-normalised as `msjax.vision.thermal.normalize`, then
  linearly resized, as the training pairs of `msjax.nets.data`), and the IMU samples
  `t_k <= t < t_{k+1}` of each pair;
- `predict(method, inputs)`: the motions `[t (m), so3.log (rad)]` of body k+1 in body k and
  their diagonal covariances, batched in chunks of `BATCH` pairs (one compilation);
- the covariance head: `log σ²_i = b_i + w_i · f` with the features `f = covariance_features`
  (the predicted translation and rotation magnitudes and the mean gyro rate of the window,
  each divided by a typical value), so a fast turn can say it is less sure; trained by the
  Gaussian negative log-likelihood (`nll`, `fit_covariance`) with the network frozen;
- `measurements(method, seq, fr)`: the `VisualMeasurements` the pipeline chains and filters;
- `save` / `load`: one checked `msjax.nets.checkpoint` file (network, batch-norm state, head,
  and in its header the model, config, resolution and training summary).

Training lives on the studies floor (`msjax.studies.learned`: the protocol's data and the
first-use cache of `msjax run --method`).
"""

import os
import pathlib
from typing import Any, NamedTuple

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from msjax.data.sequence import Sequence
from msjax.errors import InputError
from msjax.nets import checkpoint, layers
from msjax.vio.body_motion import VisualMeasurements, from_body_motions
from msjax.vio.frames import Frames
from msjax.vision import thermal as thermal_norm

__all__ = [
    "BATCH",
    "CAMERAS",
    "FEATURE_SCALE",
    "METHODS",
    "Inputs",
    "LearnedOdometry",
    "Heads",
    "covariance",
    "covariance_features",
    "head_motions",
    "heads",
    "penultimate",
    "with_heads",
    "fit_covariance",
    "load",
    "measurements",
    "network_inputs",
    "nll",
    "predict",
    "save",
]

METHODS = ("deepvio",)
"""The learned methods of `msjax run --method` (each a `msjax.nets.registry` pose model)."""
CAMERAS = ("visible_left", "thermal_left")
"""The cameras a DeepVIO reads (its two flow networks)."""
BATCH = 32
"""Pairs per network call (padded), so every sequence length shares one compilation."""
FEATURE_SCALE = (0.1, 0.01, 0.1)
"""Typical values (m per pair, rad per pair, rad/s) dividing the covariance features."""
_NUM_FEATURES = len(FEATURE_SCALE)


class Inputs(NamedTuple):
    """The network inputs of n frame pairs (numpy float32).

    Attributes:
        visible: (n, 2, h, w) left visible grey images of frames k, k+1 in [0, 1].
        thermal: (n, 2, h, w) left thermal, AGC-normalised, in [0, 1].
        imu: (n, m, 6) `[gyro rad/s, accel m/s²]` samples `t_k <= t < t_{k+1}`.
    """

    visible: np.ndarray
    thermal: np.ndarray
    imu: np.ndarray


class LearnedOdometry(eqx.Module):
    """A trained pose network and its diagonal log-variance head (module docstring).

    Attributes:
        model: the network (`msjax.nets.deepvio.DeepVIO`).
        state: its batch-norm state.
        head_weight: (6, F) weights of the log-variance head on `covariance_features`.
        head_bias: (6,) its biases (log variances of `[t, so3.log]`, m² and rad²).
        name: the method ("deepvio"), a `msjax.nets.registry` key.
        config: the network's configuration ("small" / "faithful").
        resolution: (width, height) of its input images.
    """

    model: Any
    state: Any
    head_weight: Float[Array, "6 f"]
    head_bias: Float[Array, " 6"]
    name: str = eqx.field(static=True)
    config: str = eqx.field(static=True)
    resolution: tuple[int, int] = eqx.field(static=True)


def covariance_features(
    motion: Float[ArrayLike, "n 6"], imu: Float[ArrayLike, "n m 6"]
) -> Float[Array, "n f"]:
    """The covariance head's inputs: `[|t|, |r|, |mean gyro|]` of each pair / `FEATURE_SCALE`."""
    motion, imu = jnp.asarray(motion), jnp.asarray(imu)
    scale = jnp.asarray(FEATURE_SCALE, motion.dtype)
    f = jnp.stack(
        [jnp.linalg.norm(motion[:, :3], axis=-1), jnp.linalg.norm(motion[:, 3:], axis=-1),
         jnp.linalg.norm(jnp.mean(imu[..., :3], axis=1), axis=-1).astype(motion.dtype)], -1,
    )  # fmt: skip
    return f / scale[None, :]


def log_variance(weight: Array, bias: Array, features: Array) -> Array:
    """(n, 6) log variances of the head `bias + features @ weightᵀ` (in the features' dtype)."""
    return bias.astype(features.dtype)[None, :] + features @ weight.T.astype(features.dtype)


def covariance(method: LearnedOdometry, motion: ArrayLike, imu: ArrayLike) -> Float[Array, "n 6 6"]:
    """The (n, 6, 6) diagonal covariance the head gives the motions `motion` of windows `imu`."""
    s = log_variance(method.head_weight, method.head_bias, covariance_features(motion, imu))
    return jax.vmap(jnp.diag)(jnp.exp(s))


def nll(
    weight: Array, bias: Array, motion: Array, target: Array, features: Array
) -> Float[Array, ""]:
    """Mean Gaussian negative log-likelihood of `target` under the head (constant dropped):
    `½ Σ_i (r_i² e^{-s_i} + s_i)` per pair, `r = target - motion`."""
    s = log_variance(weight, bias, features)
    r2 = jnp.square(target - motion)
    return 0.5 * jnp.mean(jnp.sum(r2 * jnp.exp(-s) + s, axis=-1))


def _fit_head(motion: Array, target: Array, features: Array) -> tuple[Array, Array, Array]:
    """(weight, bias, NLL per step) of the head fitted to `target` (module docstring)."""
    with jax.numpy_dtype_promotion("standard"):  # optax's Adam is not strict-clean
        return _fit_head_jit(motion, target, features)


@jax.jit
def _fit_head_jit(motion: Array, target: Array, features: Array) -> tuple[Array, Array, Array]:
    # Start from the homoscedastic fit (bias = log of the mean squared residual, no slope);
    # Adam on the convex NLL, 400 steps in one scan.
    r2 = jnp.mean(jnp.square(target - motion), axis=0)
    bias0 = jnp.log(jnp.maximum(r2, 1e-12))
    weight0 = jnp.zeros((6, features.shape[-1]), motion.dtype)
    opt = optax.adam(0.05)

    def step(carry, _):
        params, opt_state = carry
        value, grads = jax.value_and_grad(lambda p: nll(p[0], p[1], motion, target,
                                                        features))(params)  # fmt: skip
        updates, opt_state = opt.update(grads, opt_state)
        return (optax.apply_updates(params, updates), opt_state), value

    params = (weight0, bias0)
    (params, _), values = jax.lax.scan(step, (params, opt.init(params)), None, length=400)
    return params[0], params[1], values


def fit_covariance(
    method: LearnedOdometry, inputs: Inputs, target: Float[ArrayLike, "n 6"]
) -> tuple[LearnedOdometry, dict[str, float]]:
    """`method` with its covariance head fitted by Gaussian NLL on `target` (network frozen).

    Fit it on pairs the network did not train on (the protocol's calibration trajectory,
    `msjax.studies.learned`), or it learns the training residuals.

    Returns:
        The method and `{"nll_homoscedastic", "nll", "pairs"}` (the NLL of the start, a
        constant variance per axis, and of the fitted head).
    """
    predicted, _ = predict(method, inputs)
    motion = jnp.asarray(predicted)
    goal = jnp.asarray(target, motion.dtype)
    feats = covariance_features(motion, jnp.asarray(inputs.imu, motion.dtype))
    weight, bias, values = _fit_head(motion, goal, feats)
    head = (weight.astype(jnp.float32), bias.astype(jnp.float32))  # stored as float32
    fitted = eqx.tree_at(lambda m: (m.head_weight, m.head_bias), method, head)
    final = float(nll(weight, bias, motion, goal, feats))
    return fitted, {"nll_homoscedastic": float(values[0]), "nll": final,
                    "pairs": int(motion.shape[0])}  # fmt: skip


@eqx.filter_jit
def _predict_chunk(model: Any, state: Any, visible: Array, thermal: Array, imu: Array) -> Array:
    # equinox's layers (batch norm's `momentum ** counter`) need JAX's standard promotion.
    with jax.numpy_dtype_promotion("standard"):
        return jax.vmap(lambda v, t, m: model(v, t, m, state, inference=True)[0])(
            visible, thermal, imu)


def predict(
    method: LearnedOdometry, inputs: Inputs
) -> tuple[Float[np.ndarray, "n 6"], Float[np.ndarray, "n 6 6"]]:
    """The network's motions of every pair and the head's covariances (numpy float64)."""
    n = inputs.imu.shape[0]
    pad = (-n) % BATCH
    arrays = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) if pad else a for a in inputs]
    out = [
        np.asarray(_predict_chunk(method.model, method.state,
                                  *(jnp.asarray(a[i:i + BATCH]) for a in arrays)))
        for i in range(0, n + pad, BATCH)
    ]  # fmt: skip
    motion = np.concatenate(out)[:n].astype(np.float64)
    cov = np.asarray(covariance(method, motion, inputs.imu.astype(np.float64)), np.float64)
    return motion, cov


def _resize(image: np.ndarray, wh: tuple[int, int], interpolation: int) -> np.ndarray:
    return cv2.resize(np.ascontiguousarray(image), wh, interpolation=interpolation)


def _grey01(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def network_inputs(seq: Sequence, fr: Frames, resolution: tuple[int, int]) -> Inputs:
    """The network inputs of every frame pair of a run (module docstring).

    Raises:
        InputError: the sequence lacks a camera of `CAMERAS`, or the IMU windows between the
            frames differ in length (the network takes a fixed window).
    """
    missing = [c for c in CAMERAS if c not in seq.cameras]
    if missing:
        raise InputError(f"sequence {seq.name!r} has no camera {', '.join(missing)}, which the "
                         f"learned methods read ({', '.join(CAMERAS)})")  # fmt: skip
    counts = np.diff(fr.imu_index)
    if counts.size and np.any(counts != counts[0]):
        raise InputError(f"sequence {seq.name!r}: the IMU windows between frames differ in "
                         f"length ({sorted(set(counts.tolist()))} samples); the learned "
                         "methods take a fixed window")  # fmt: skip
    wh = (int(resolution[0]), int(resolution[1]))
    n = fr.times.shape[0]
    vis, thr = seq.cameras[CAMERAS[0]], seq.cameras[CAMERAS[1]]
    visible = np.stack([_resize(_grey01(vis.images[k]), wh, cv2.INTER_AREA) for k in range(n)])
    thermal = np.stack([
        _resize(thermal_norm.normalize(np.asarray(thr.images[k])), wh,
                cv2.INTER_LINEAR).astype(np.float32) / 255.0
        for k in range(n)
    ])  # fmt: skip
    m = int(counts[0]) if counts.size else 0
    local = fr.imu_index - fr.imu_index[0]
    rows = local[:-1, None] + np.arange(m)[None, :]
    imu = np.concatenate([fr.gyro[rows], fr.accel[rows]], -1).astype(np.float32)
    pairs = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
    return Inputs(visible[pairs].astype(np.float32), thermal[pairs].astype(np.float32), imu)


def measurements(method: LearnedOdometry, seq: Sequence, fr: Frames) -> VisualMeasurements:
    """The learned motions of a run as `VisualMeasurements` (every finite pair measured)."""
    inputs = network_inputs(seq, fr, method.resolution)
    motion, cov = predict(method, inputs)
    ok = np.all(np.isfinite(motion), -1) & np.all(np.isfinite(cov), (-2, -1))
    vm = from_body_motions(np.where(ok[:, None], motion, 0.0),
                           np.where(ok[:, None, None], cov, np.eye(6)), ok)  # fmt: skip
    return vm


# --------------------------------------------------------------------------- through the filter


def penultimate(method: LearnedOdometry, inputs: Inputs) -> Float[np.ndarray, "n d"]:
    """The pose head's last hidden activations of every pair (inference mode; numpy): what
    its output layer, the motion head, maps to the motion (`with_heads`)."""
    net, state = method.model, method.state

    def one(v, t, m):
        with jax.numpy_dtype_promotion("standard"):  # equinox's batch norm (`_predict_chunk`)
            flows = net.flows(v, t, state)
            coarse, _ = net.motion_removal(flows, state, inference=True)
            fine, _ = net.super_resolution(coarse, state, inference=True)
            enc, _ = net.imu_encoder(m, state, inference=True)
            y = jnp.concatenate([fine.reshape(-1), enc])
            for layer in net.head.layers[:-1]:
                y = layers.leaky_relu(layer(y))  # dropout is the identity in inference
            return y

    f = eqx.filter_jit(jax.vmap(one))
    return np.concatenate([np.asarray(f(*(jnp.asarray(a[i:i + BATCH]) for a in inputs)))
                           for i in range(0, inputs.imu.shape[0], BATCH)])  # fmt: skip


class Heads(NamedTuple):
    """The trainable ends of a method: the motion head (the pose head's output layer) and the
    covariance head. `motion = (weight h + bias) output_scale` of the `penultimate` h."""

    weight: Array
    bias: Array
    cov_weight: Array
    cov_bias: Array


def heads(method: LearnedOdometry) -> Heads:
    """The method's current `Heads`."""
    last = method.model.head.layers[-1]
    return Heads(last.weight, last.bias, method.head_weight, method.head_bias)


def with_heads(method: LearnedOdometry, h: Heads) -> LearnedOdometry:
    """`method` with the heads `h` (float32, as the network stores them)."""
    h = Heads(*(jnp.asarray(x, jnp.float32) for x in h))
    out = eqx.tree_at(lambda m: (m.model.head.layers[-1].weight, m.model.head.layers[-1].bias),
                      method, (h.weight, h.bias))  # fmt: skip
    return eqx.tree_at(lambda m: (m.head_weight, m.head_bias), out, (h.cov_weight, h.cov_bias))


def head_motions(h: Heads, hidden: Array, imu: Array, output_scale: float) -> tuple[Array, Array]:
    """The motions and diagonal covariances the heads give the activations `hidden` (jnp;
    differentiable in `h`)."""
    dtype = hidden.dtype
    motion = (hidden @ h.weight.T.astype(dtype) + h.bias.astype(dtype)[None, :]) * output_scale
    s = log_variance(h.cov_weight, h.cov_bias, covariance_features(motion, imu.astype(dtype)))
    return motion, jax.vmap(jnp.diag)(jnp.exp(s))


# --------------------------------------------------------------------------- files


def _like(name: str, config: str) -> tuple[Any, Any]:
    if name not in METHODS:
        raise ValueError(f"unknown learned method {name!r}; valid: {', '.join(METHODS)}")
    from msjax.nets import deepvio

    return deepvio.make(config, key=jax.random.key(0))


def new(name: str, config: str, resolution: tuple[int, int], model: Any = None,
        state: Any = None) -> LearnedOdometry:  # fmt: skip
    """A method of the network `model` (None: freshly initialised) with a unit-variance head
    (fit it with `fit_covariance`)."""
    if model is None:
        model, state = _like(name, config)
    return LearnedOdometry(model, state, jnp.zeros((6, _NUM_FEATURES), jnp.float32),
                           jnp.zeros(6, jnp.float32), name, config,
                           (int(resolution[0]), int(resolution[1])))  # fmt: skip


def _int32(tree: Any) -> Any:
    # Integer leaves (batch-norm counters) are int32 or int64 with jax_enable_x64: the file
    # keeps int32, so that weights written in one mode load in the other.
    def cast(x: Any) -> Any:
        if isinstance(x, jax.Array | np.ndarray) and jnp.issubdtype(x.dtype, jnp.integer):
            return jnp.asarray(x, jnp.int32)
        return x

    return jax.tree.map(cast, tree)


def _like_dtypes(tree: Any, like: Any) -> Any:
    return jax.tree.map(lambda x, y: jnp.asarray(x, y.dtype) if hasattr(y, "dtype") else x,
                        tree, like)  # fmt: skip


def save(path: str | os.PathLike, method: LearnedOdometry,
         meta: dict[str, Any] | None = None) -> pathlib.Path:  # fmt: skip
    """Write `method` to one checked checkpoint file, atomically (`msjax.nets.checkpoint`)."""
    head = (method.head_weight, method.head_bias)
    info = {"method": method.name, "resolution": list(method.resolution), **(meta or {})}
    return checkpoint.save(path, _int32(method.model), _int32(method.state), head, 0, info,
                           name=f"method:{method.name}", config=method.config)  # fmt: skip


def load(path: str | os.PathLike) -> tuple[LearnedOdometry, dict[str, Any]]:
    """A method written by `save`, and its header's meta (training summary).

    Raises:
        InputError: no such file, or not a learned method's file (one line naming it).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such weights file")
    try:
        header = checkpoint.read_header(path)
        name = str(header.get("model") or "")
        if not name.startswith("method:"):
            raise ValueError(f"holds the model {name or None!r}, not a learned method's "
                             "weights (msjax run --method writes them)")  # fmt: skip
        method_name, config = name.split(":", 1)[1], str(header.get("config"))
        meta = header.get("meta", {})
        like = new(method_name, config, tuple(meta.get("resolution", (96, 72))))
        ck = checkpoint.load(path, _int32(like.model), _int32(like.state),
                             (like.head_weight, like.head_bias), name=name,
                             config=config)  # fmt: skip
    except ValueError as e:
        raise InputError(f"{path}: {' '.join(str(e).split())}") from None
    method = eqx.tree_at(lambda m: (m.model, m.state, m.head_weight, m.head_bias), like,
                         (_like_dtypes(ck.model, like.model), _like_dtypes(ck.state, like.state),
                          *ck.opt_state))  # fmt: skip
    return method, dict(ck.meta)

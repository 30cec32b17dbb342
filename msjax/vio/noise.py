"""Measurement-noise models of the VO measurement (issue 16, DESIGN.md §12).

The ESKF weighs each frame pair's body motion `z` by a (6, 6) covariance `R`. Three models, from
the thesis's to a learned one, all applied by `msjax.vio.graph.estimate`:

(a) the bundle-adjustment Hessian covariance pushed to the body frame (`params.vo_noise` is
    None and the scales are 1: the thesis's choice and the default);
(b) that covariance times a learned factor per modality (`VioParams.log_vo_variance_scale`);
(c) `HeteroscedasticNoise`: a small MLP on features of the pair that the front-end and BA
    already have, which outputs two log factors, `u_t` for the translation and `u_r` for the
    rotation, and `R' = D R D` with `D = diag(e^{u_t/2} I_3, e^{u_r/2} I_3)` (so the
    correlations of the Hessian covariance are kept and `R'` stays positive definite). Each
    factor is bounded, `u = U tanh(raw / U)` with `U = max_log_factor`, and the last layer
    starts at zero, so an untrained model is model (a). The per-modality factor of (b)
    applies on top.

The features of one pair (`FEATURES`, in this order; `pair_features` computes them):

- `log_inliers`: `log(1 + n)`, n the RANSAC inliers BA uses;
- `inlier_ratio`: n over the valid correspondences;
- `log_cost`: `log(1e-6 + cost / n)`, BA's final robust cost per inlier (whitened pixels²);
- `ba_inlier_ratio`: BA's own inliers (`BAResult.num_inliers`) over n;
- `log_var_tx` ... `log_var_rz`: the logs of the six diagonal entries of the body-frame
  covariance (m², rad²), and `log_det`: its log-determinant over 6 (the Hessian's scale and
  conditioning; eigenvalues are not used because their gradient is undefined where two
  coincide, and the features stay differentiable w.r.t. the pixels);
- `log_depth`: the mean log depth of the inlier points (m), and `log_parallax`:
  `log(1e-4 + |t_b|) - log_depth`, the motion over the depth;
- `log_rotation`: `log(1e-5 + |Log R_b|)`;
- `texture`, `contrast`: the mean gradient magnitude (per sample, on every s-th pixel with
  about 120 rows left) and the standard deviation of the reference image at frame k + 1, each
  over the image's 99th percentile (dtype-free, so 8-bit visible and 16-bit thermal images
  compare; `image_statistics`, computed once per frame outside the graph);
- `is_visible`, `is_thermal`, `is_multispectral`, `is_fourway`: the modality, one-hot.

Normalisation: `HeteroscedasticNoise.init(key, features)` stores the mean and standard
deviation of each feature over the training pairs it is given (measured pairs only; a feature
with zero spread keeps scale 1) and the network sees `(f - mean) / std`. The statistics are
fixed (outside the gradient) once made.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.vio import configs

FEATURES = (
    "log_inliers", "inlier_ratio", "log_cost", "ba_inlier_ratio",
    "log_var_tx", "log_var_ty", "log_var_tz", "log_var_rx", "log_var_ry", "log_var_rz",
    "log_det", "log_depth", "log_parallax", "log_rotation", "texture", "contrast",
    "is_visible", "is_thermal", "is_multispectral", "is_fourway",
)  # fmt: skip
"""The names of the pair features, in order (module note)."""

NUM_FEATURES = len(FEATURES)

MAX_LOG_FACTOR = 6.0
"""Default bound of the learned log factors (a factor of e^6 ≈ 400 either way)."""


def image_statistics(image: ArrayLike) -> tuple[float, float]:
    """(texture, contrast) of one image (module note): numpy, outside the graph."""
    img = np.asarray(image)
    # Every s-th pixel, s so that about 120 rows remain: a ~1 ms statistic at any resolution.
    step = max(1, min(img.shape[:2]) // 120)
    img = img[::step, ::step].astype(np.float64)
    if img.ndim == 3:
        img = img.mean(axis=-1)
    top = float(np.percentile(img, 99.0))
    top = top if top > 0 else 1.0
    gy, gx = np.gradient(img)
    return float(np.mean(np.hypot(gx, gy)) / top), float(np.std(img) / top)


def modality_onehot(modality: str) -> np.ndarray:
    """The one-hot vector of a modality of `configs.MODALITIES` (the last four features)."""
    if modality not in configs.MODALITIES:
        raise ValueError(f"modality must be one of {configs.MODALITIES}, got {modality!r}")
    return np.asarray([m == modality for m in configs.MODALITIES], np.float64)


def pair_features(
    z: Float[Array, " 6"],
    covariance: Float[Array, "6 6"],
    inliers: Array,
    mask: Array,
    points: Float[Array, "c 3"],
    cost: Float[Array, ""],
    ba_inliers: Array,
    image_stats: Float[Array, " 2"],
    modality: str | Float[Array, " 4"],
) -> Float[Array, " f"]:
    """The (NUM_FEATURES,) features of one pair (module note); pure, differentiable.

    `modality` is a name of `configs.MODALITIES` or its one-hot vector (`modality_onehot`, an
    array argument: one compilation for every modality)."""
    dtype = covariance.dtype
    used = inliers & mask
    n = jnp.sum(used).astype(dtype)
    n_valid = jnp.maximum(jnp.sum(mask), 1).astype(dtype)
    n1 = jnp.maximum(n, 1.0)
    diag = jnp.clip(jnp.diagonal(covariance), 1e-30, None)
    # slogdet through a Cholesky of the SPD covariance (its gradient is defined everywhere).
    chol = jnp.linalg.cholesky(covariance + 1e-30 * jnp.eye(6, dtype=dtype))
    log_det = 2.0 * jnp.sum(jnp.log(jnp.clip(jnp.diagonal(chol), 1e-30, None))) / 6.0
    log_det = jnp.where(jnp.isfinite(log_det), log_det, jnp.mean(jnp.log(diag)))
    depth = jnp.clip(points[:, 2], 1e-3, None)
    log_depth = jnp.sum(jnp.where(used, jnp.log(depth), 0.0)) / n1
    t_norm = jnp.sqrt(jnp.sum(z[:3] ** 2) + 1e-12)
    r_norm = jnp.sqrt(jnp.sum(z[3:] ** 2) + 1e-12)
    onehot = modality_onehot(modality) if isinstance(modality, str) else modality
    onehot = jnp.asarray(onehot, dtype)
    return jnp.concatenate([
        jnp.stack([
            jnp.log1p(n), n / n_valid, jnp.log(1e-6 + jnp.asarray(cost, dtype) / n1),
            jnp.asarray(ba_inliers, dtype) / n1,
        ]),
        jnp.log(diag),
        jnp.stack([log_det, log_depth, jnp.log(1e-4 + t_norm) - log_depth,
                   jnp.log(1e-5 + r_norm)]),
        jnp.asarray(image_stats, dtype),
        onehot,
    ])  # fmt: skip


class HeteroscedasticNoise(eqx.Module):
    """Model (c) of the module note: an MLP from normalised pair features to the log factors
    `(u_t, u_r)` of the covariance's translation and rotation blocks.

    Every leaf is an array (the activation, tanh, is fixed), so a `VioParams` holding one goes
    through `jax.jit`, `jax.grad` and `jax.tree.map` as plain arrays.

    Attributes:
        layers: `eqx.nn.Linear` layers, NUM_FEATURES → width → ... → 2, tanh between them;
            the last one zero at init.
        feature_mean, feature_std: (NUM_FEATURES,) the training features' statistics.
        max_log_factor: the bound U of `u = U tanh(raw / U)` (static).
        inflate_only: `u = max(u, 0)`, never below the BA covariance (static).
    """

    layers: tuple[eqx.nn.Linear, ...]
    feature_mean: Float[Array, " f"]
    feature_std: Float[Array, " f"]
    max_log_factor: float = eqx.field(static=True, default=MAX_LOG_FACTOR)
    inflate_only: bool = eqx.field(static=True, default=False)

    @classmethod
    def init(
        cls,
        key: PRNGKeyArray,
        features: Float[ArrayLike, "m f"] | None = None,
        *,
        width: int = 16,
        depth: int = 2,
        max_log_factor: float = MAX_LOG_FACTOR,
        inflate_only: bool = False,
    ) -> "HeteroscedasticNoise":
        """A model that starts as the plain Hessian covariance (zero last layer), `depth`
        hidden layers of `width` units, normalised by the statistics of `features` (training
        pairs, e.g. `graph.measure(batch).features` of the measured pairs; None: mean 0,
        scale 1); `inflate_only` keeps the BA covariance as a floor."""
        if width < 1 or depth < 0:
            raise ValueError(f"need width >= 1 and depth >= 0, got {width}, {depth}")
        dtype = jnp.result_type(float)
        sizes = [NUM_FEATURES, *([width] * depth), 2]
        keys = jax.random.split(key, len(sizes) - 1)
        layers = [eqx.nn.Linear(a, b, key=k, dtype=dtype)
                  for a, b, k in zip(sizes[:-1], sizes[1:], keys, strict=True)]  # fmt: skip
        last = layers[-1]
        assert last.bias is not None
        zero = (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias))
        layers[-1] = eqx.tree_at(lambda m: (m.weight, m.bias), last, zero)
        if features is None:
            mean, std = np.zeros(NUM_FEATURES), np.ones(NUM_FEATURES)
        else:
            f = np.asarray(features, np.float64).reshape(-1, NUM_FEATURES)
            f = f[np.all(np.isfinite(f), axis=1)]
            if len(f) == 0:
                raise ValueError("HeteroscedasticNoise.init: no finite feature rows given")
            mean, std = f.mean(axis=0), f.std(axis=0)
            std = np.where(std > 1e-9, std, 1.0)
        return cls(tuple(layers), jnp.asarray(mean, dtype), jnp.asarray(std, dtype),
                   max_log_factor, inflate_only)  # fmt: skip

    def log_factors(self, features: Float[Array, " f"]) -> Float[Array, " 2"]:
        """`(u_t, u_r)` of one pair's features."""
        mean = jax.lax.stop_gradient(self.feature_mean)
        std = jax.lax.stop_gradient(self.feature_std)
        x = (features - mean) / std
        for layer in self.layers[:-1]:
            x = jnp.tanh(layer(x))
        bound = self.max_log_factor
        u = bound * jnp.tanh(self.layers[-1](x) / bound)
        # Inflation only: the BA Hessian's covariance (the Cramér-Rao bound of the pixel noise
        # model) as a floor.
        return jnp.maximum(u, 0.0) if self.inflate_only else u

    def __call__(
        self, features: Float[Array, " f"], covariance: Float[Array, "6 6"]
    ) -> Float[Array, "6 6"]:
        """The corrected covariance `D R D` (module note)."""
        u = self.log_factors(features)
        d = jnp.exp(0.5 * jnp.repeat(u, 3))
        return covariance * d[:, None] * d[None, :]

    def config(self) -> dict[str, Any]:
        """The hyperparameters `like` needs to rebuild the structure (saved with it)."""
        depth = len(self.layers) - 1
        width = self.layers[0].out_features if depth else 0
        return {"width": int(width), "depth": depth, "max_log_factor": self.max_log_factor,
                "inflate_only": self.inflate_only}  # fmt: skip


def like(config: dict[str, Any]) -> HeteroscedasticNoise:
    """A model of the structure `HeteroscedasticNoise.config()` describes (values arbitrary):
    what `params.load` deserialises into."""
    depth = int(config["depth"])
    return HeteroscedasticNoise.init(
        jax.random.key(0), width=max(1, int(config["width"])), depth=depth,
        max_log_factor=float(config["max_log_factor"]),
        inflate_only=bool(config.get("inflate_only", False)),
    )  # fmt: skip

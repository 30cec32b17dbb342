"""Training objectives of the thesis's networks: pose loss, SSIM, balanced BCE, KL, end-point error.

All losses compute in float32 (inputs are cast) and return float32 scalars. Every norm and
ratio is safe for values AND gradients at the degenerate points the training data produce:
zero pose error, constant or all-zero images (SSIM's division by zero in the thesis, DESIGN.md
§11), label maps with a single class, flow fields without a valid pixel.

Pose parameterisation (thesis eq. 55-56, DESIGN.md §11): a pose is the 6-vector
`[t (3, metres), r (3, rotation vector = so3.log, radians)]` of body k+1 in body k,
`se3.compose(se3.inverse(T_wb_k), T_wb_k1)`. The rotation error `||r̂ - r||` is the Euclidean
distance of rotation vectors, which equals the geodesic angle for small relative rotations
(frame-to-frame motion) and avoids the non-differentiable wrap at pi.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

DTYPE = jnp.float32

# SSIM stabilisers of Wang et al. 2004 (K1 = 0.01, K2 = 0.03): they keep both denominators at
# least C1 and C2 for any input, constant and all-zero images included.
_K1 = 0.01
_K2 = 0.03


def _f32(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=DTYPE)


def safe_norm(x: Float[ArrayLike, "*s"], axis: int = -1) -> Float[Array, "*r"]:
    """Euclidean norm along `axis` whose value AND gradient are finite at exactly zero.

    The result has the shape of `x` without `axis` (float32).

    Double-where trick: the square root sees 1 where the squared norm is 0, and the result is
    replaced by 0 there, so the gradient at the origin is 0 (a valid subgradient) instead of NaN.
    """
    x = _f32(x)
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def vector_errors(
    pred: Float[ArrayLike, "*b 6"], target: Float[ArrayLike, "*b 6"]
) -> tuple[Float[Array, "*b"], Float[Array, "*b"]]:
    """Per-sample translation and rotation errors `(||t̂ - t||_2 (m), ||r̂ - r||_2 (rad))`.

    Args:
        pred, target: poses `[t (m), r = so3.log (rad)]`, same shape `(*b, 6)`.
    """
    pred, target = _f32(pred), _f32(target)
    if pred.shape != target.shape or pred.shape[-1:] != (6,):
        raise ValueError(
            f"pred and target must both have shape (..., 6), got {pred.shape} and {target.shape}"
        )
    d = pred - target
    return safe_norm(d[..., :3]), safe_norm(d[..., 3:])


def pose_loss(
    pred: Float[ArrayLike, "*b 6"],
    target: Float[ArrayLike, "*b 6"],
    lam: float | Float[ArrayLike, ""],
) -> Float[Array, ""]:
    """Pose loss `mean_b( ||t̂ - t||_2 + λ ||r̂ - r||_2 )` (thesis eq. 55-56).

    Args:
        pred, target: poses `[t (m), r = so3.log (rad)]`, shape `(*b, 6)`; the mean runs over
            all leading axes.
        lam: rotation weight λ: 2 (thesis 4.1, DeepVIO), 20 (4.2), 15 (5.1-5.2); a Python
            number or a 0-d array (e.g. traced under `jit`).

    Returns:
        A float32 scalar; its gradient is finite (zero) where the error is exactly zero.
    """
    et, er = vector_errors(pred, target)
    return jnp.mean(et + jnp.asarray(lam, DTYPE) * er)


def pose_terms(
    pred: Float[ArrayLike, "n 6"],
    target: Float[ArrayLike, "n 6"],
    lam: float | Float[ArrayLike, ""],
) -> tuple[Float[Array, ""], dict[str, Float[Array, ""]]]:
    """The pose loss and its training metrics, for the pose networks' `loss` functions.

    Args:
        pred, target: poses `[t (m), r = so3.log (rad)]`, shape `(n, 6)`.
        lam: rotation weight λ of `pose_loss` (eq. 55-56).

    Returns:
        `(pose_loss, {"pose": pose_loss, "pose_t": mean ||t̂ - t|| (m), "pose_r": mean
        ||r̂ - r|| (rad)})`, float32 scalars.
    """
    target = _f32(target)
    total = pose_loss(pred, target, lam)
    et, er = vector_errors(pred, target)
    return total, {"pose": total, "pose_t": jnp.mean(et), "pose_r": jnp.mean(er)}


def pose_metrics(
    pred: Float[ArrayLike, "n 6"],
    target: Float[ArrayLike, "n 6"],
    lam: float | Float[ArrayLike, ""] | None = None,
) -> dict[str, Float[Array, ""]]:
    """Mean pose errors of predictions and of the zero-motion baseline (trainer contract).

    Returns `{"pose_error_t": mean ||t̂ - t|| (m), "pose_error_r": mean ||r̂ - r|| (rad),
    "zero_motion_t": mean ||t||, "zero_motion_r": mean ||r||}`, float32 scalars (the
    zero-motion terms are the errors of predicting no motion, the baseline every pose net must
    beat); with a rotation weight `lam`, first also `"pose": pose_loss(pred, target, lam)`
    (the pose models' `evaluate`).
    """
    target = _f32(target)
    et, er = vector_errors(pred, target)
    zt, zr = vector_errors(jnp.zeros_like(target), target)
    loss = {} if lam is None else {"pose": pose_loss(pred, target, lam)}
    return {**loss, "pose_error_t": jnp.mean(et), "pose_error_r": jnp.mean(er),
            "zero_motion_t": jnp.mean(zt), "zero_motion_r": jnp.mean(zr)}  # fmt: skip


def motion_baselines(
    train_pose: Float[ArrayLike, "m 6"], valid_pose: Float[ArrayLike, "n 6"]
) -> dict[str, float]:
    """Mean pose errors on `valid_pose` of the two baselines a pose net must beat.

    Returns `{"zero_motion_t", "zero_motion_r"}` (predicting no motion) and
    `{"mean_motion_t", "mean_motion_r"}` (predicting the training set's mean motion for every
    pair), as `pose_metrics` measures them (mean ||t̂ - t|| in m, mean ||r̂ - r|| in rad), as
    Python floats. A learned model that does not beat the mean motion has learned no more than
    the average step of its training trajectories.
    """
    target = _f32(valid_pose)
    mean = jnp.mean(_f32(train_pose), axis=0)
    zt, zr = vector_errors(jnp.zeros_like(target), target)
    mt, mr = vector_errors(jnp.broadcast_to(mean, target.shape), target)
    return {"zero_motion_t": float(jnp.mean(zt)), "zero_motion_r": float(jnp.mean(zr)),
            "mean_motion_t": float(jnp.mean(mt)), "mean_motion_r": float(jnp.mean(mr))}  # fmt: skip


def _window(window: int, sigma: float | None) -> Array:
    """Normalised `(window, window)` filter: uniform, or Gaussian with std `sigma` pixels."""
    if sigma is None:
        w1 = jnp.ones((window,), DTYPE)
    else:
        r = jnp.arange(window, dtype=DTYPE) - (window - 1) / 2
        w1 = jnp.exp(-0.5 * (r / sigma) ** 2)
    w1 = w1 / jnp.sum(w1)
    return w1[:, None] * w1[None, :]


def ssim_map(
    x: Float[ArrayLike, "*b h w"],
    y: Float[ArrayLike, "*b h w"],
    *,
    data_range: float = 1.0,
    window: int = 7,
    sigma: float | None = None,
) -> Float[Array, "*b h_out w_out"]:
    """Local SSIM index (Wang et al. 2004, eq. 13) over every fully-inside window position.

    `SSIM = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))`, with local
    statistics from a `window`-sized uniform filter (or a Gaussian of std `sigma`, truncated to
    the window), sample (N-1) covariances for the uniform window as in scikit-image's default,
    `C1 = (0.01 L)²`, `C2 = (0.03 L)²`, `L = data_range`. Variances are clamped at 0 against
    float32 cancellation, so the denominators never fall below `C1 C2`: the value and gradient
    are finite for constant and all-zero images (where SSIM(x, x) = 1).

    Args:
        x, y: images of the same shape `(*b, h, w)` (e.g. `(h, w)` or `(C, h, w)`), values in
            `[0, data_range]`.
        data_range: dynamic range `L` of the images (a positive Python float).
        window: odd window side in pixels, at most `min(h, w)`.
        sigma: Gaussian window std in pixels; None (default) for the uniform window.

    Returns:
        The SSIM map, shape `(*b, h - window + 1, w - window + 1)`, float32.
    """
    x, y = _f32(x), _f32(y)
    if x.shape != y.shape or x.ndim < 2:
        raise ValueError(f"x and y must have the same shape (..., h, w), got {x.shape}, {y.shape}")
    if window < 1 or window % 2 == 0 or window > min(x.shape[-2:]):
        raise ValueError(
            f"window must be odd and at most min(h, w) = {min(x.shape[-2:])}, got {window}"
        )
    if not data_range > 0:
        raise ValueError(f"data_range must be positive, got {data_range}")
    lead, (h, w) = x.shape[:-2], x.shape[-2:]
    kernel = _window(window, sigma)[None, None]
    # Moments of the images centred on their global means: (co)variances are shift-invariant,
    # and centring removes most of the float32 cancellation in E[x²] - E[x]² (constant images
    # give exactly zero variance).
    xbar = jnp.mean(x, axis=(-2, -1), keepdims=True)
    ybar = jnp.mean(y, axis=(-2, -1), keepdims=True)
    xc, yc = x - xbar, y - ybar
    # The five local moments as one batch of single-channel images: one convolution call.
    stack = jnp.stack([xc, yc, xc * xc, yc * yc, xc * yc]).reshape(-1, 1, h, w)
    moments = jax.lax.conv_general_dilated(stack, kernel, (1, 1), "VALID")
    moments = moments.reshape(5, *lead, h - window + 1, w - window + 1)
    mxc, myc, mxx, myy, mxy = moments
    mx, my = mxc + xbar, myc + ybar
    # Unbiased (N-1) covariances for the uniform window, as scikit-image's default.
    n = window * window
    cov_norm = n / (n - 1) if (sigma is None and n > 1) else 1.0
    vx = jnp.maximum(cov_norm * (mxx - mxc * mxc), 0.0)
    vy = jnp.maximum(cov_norm * (myy - myc * myc), 0.0)
    cxy = cov_norm * (mxy - mxc * myc)
    c1 = (_K1 * data_range) ** 2
    c2 = (_K2 * data_range) ** 2
    num = (2 * mx * my + c1) * (2 * cxy + c2)
    den = (mx * mx + my * my + c1) * (vx + vy + c2)
    return num / den


def ssim(
    x: Float[ArrayLike, "*b h w"],
    y: Float[ArrayLike, "*b h w"],
    *,
    data_range: float = 1.0,
    window: int = 7,
    sigma: float | None = None,
) -> Float[Array, ""]:
    """Mean SSIM of two images (or batches of images): the mean of `ssim_map` (same arguments).

    Returns a float32 scalar in [-1, 1], 1 for identical images (constant and all-zero ones
    included); value and gradient are finite everywhere. `1 - ssim` is the reconstruction loss
    of thesis 5.1-5.2.
    """
    return jnp.mean(ssim_map(x, y, data_range=data_range, window=window, sigma=sigma))


def balanced_bce(
    logits: Float[ArrayLike, "*s"],
    labels: Bool[ArrayLike, "*s"] | Float[ArrayLike, "*s"],
    mask: Bool[ArrayLike, "*s"] | None = None,
) -> Float[Array, ""]:
    """Class-balanced binary cross-entropy of HED (Xie & Tu 2015, eq. 2), per valid element.

    `L = -(1/|Y|) [ β Σ_{Y+} log σ(x) + (1 - β) Σ_{Y-} log(1 - σ(x)) ]`, `β = |Y-| / |Y|`, with
    the counts over the valid elements of the whole input (pass one image, or vmap for
    per-image weights). Rare positive labels (edges, keypoints) so weigh as much in total as the
    negatives. `log σ` is `jax.nn.log_sigmoid`, stable for any logit. When every valid label is
    of one class that class gets weight 0 (HED's formula) and the loss is 0; with no valid
    element the loss is 0.

    Args:
        logits: pre-sigmoid scores, any shape.
        labels: 0/1 (bool or float) targets, same shape.
        mask: optional bool mask of the elements that count, same shape.

    Returns:
        A float32 scalar.
    """
    logits = _f32(logits)
    labels = _f32(labels)
    if logits.shape != labels.shape:
        raise ValueError(f"logits {logits.shape} and labels {labels.shape} differ in shape")
    valid = jnp.ones_like(logits) if mask is None else _f32(mask)
    if valid.shape != logits.shape:
        raise ValueError(f"mask {valid.shape} and logits {logits.shape} differ in shape")
    pos = labels * valid
    neg = (1.0 - labels) * valid
    total = jnp.sum(valid)
    safe_total = jnp.maximum(total, 1.0)
    beta = jnp.sum(neg) / safe_total
    terms = beta * pos * jax.nn.log_sigmoid(logits) + (1 - beta) * neg * jax.nn.log_sigmoid(-logits)
    return -jnp.sum(terms) / safe_total


def gaussian_kl(
    mu: Float[ArrayLike, "*s"], logvar: Float[ArrayLike, "*s"], *, batch_dims: int = 0
) -> Float[Array, ""]:
    """KL divergence `KL(N(μ, diag σ²) || N(0, I))` in closed form (Kingma & Welling 2014, App. B).

    `KL = -1/2 Σ (1 + log σ² - μ² - σ²)`, summed over all non-batch axes and averaged over the
    first `batch_dims` axes.

    Args:
        mu: means, any shape.
        logvar: log-variances `log σ²`, same shape.
        batch_dims: number of leading batch axes to average over (0: one sample).

    Returns:
        A float32 scalar (nats), non-negative up to rounding.
    """
    mu, logvar = _f32(mu), _f32(logvar)
    if mu.shape != logvar.shape:
        raise ValueError(f"mu {mu.shape} and logvar {logvar.shape} differ in shape")
    if not 0 <= batch_dims <= mu.ndim:
        raise ValueError(f"batch_dims must be in [0, {mu.ndim}], got {batch_dims}")
    per = -0.5 * (1.0 + logvar - mu * mu - jnp.exp(logvar))
    per = per.reshape(*mu.shape[:batch_dims], -1)
    return jnp.mean(jnp.sum(per, axis=-1))


def endpoint_error(
    flow_pred: Float[ArrayLike, "*b 2 h w"],
    flow: Float[ArrayLike, "*b 2 h w"],
    valid: Bool[ArrayLike, "*b h w"] | None = None,
) -> Float[Array, ""]:
    """Mean end-point error `||f̂ - f||_2` (pixels) over the valid pixels (Dosovitskiy 2015).

    Args:
        flow_pred, flow: `(du, dv)` flow fields, channel-first, same shape `(*b, 2, h, w)`.
        valid: bool mask `(*b, h, w)` of the pixels with ground truth; None: all pixels.

    Returns:
        A float32 scalar; 0 (with zero gradient) when no pixel is valid; gradient finite where
        the error is exactly zero.
    """
    flow_pred, flow = _f32(flow_pred), _f32(flow)
    if flow_pred.shape != flow.shape or flow.ndim < 3 or flow.shape[-3] != 2:
        raise ValueError(
            f"flow_pred and flow must both be (..., 2, h, w), got {flow_pred.shape}, {flow.shape}"
        )
    err = safe_norm(flow_pred - flow, axis=-3)
    if valid is None:
        return jnp.mean(err)
    mask = _f32(valid)
    if mask.shape != err.shape:
        raise ValueError(f"valid must have shape {err.shape}, got {mask.shape}")
    return jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def mse(x: Float[ArrayLike, "*s"], y: Float[ArrayLike, "*s"]) -> Float[Array, ""]:
    """Mean squared error of two same-shape arrays, a float32 scalar."""
    x, y = _f32(x), _f32(y)
    if x.shape != y.shape:
        raise ValueError(f"x {x.shape} and y {y.shape} differ in shape")
    return jnp.mean((x - y) ** 2)

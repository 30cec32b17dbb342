"""FuseNet VAE image fusion of visible and thermal images (thesis 5.2-5.3, Figs. 163-165).

FuseNet (thesis 5.2.2, Figs. 163-165). Two encoders, one per modality, of three 3x3 stride-2
padding-1 convolutions with batch norm and leaky ReLU (`C1, C2, C3` channels; faithful 64, 128,
256: the text's "half the length and width and double the depth", with the first block's
depth read from the decoder's skip sums, 2 x 64 = 128 and 2 x 128 = 256). Each encoder's
third block has "an associated mean and variance" per feature map: a depthwise dense layer
(one `h/8 x w/8` weight map and a bias per channel) gives `(μ, log σ²)` of a `C3`-dimensional
Gaussian (faithful 256, which is Table 8's flatten of two latents, 512). The two Gaussians
are fused by their product (`product_of_gaussians`: precisions add, the mean is
precision-weighted), sampled by the reparameterisation `z = μ + σ ε`, and decoded: `z` is
expanded depthwise back to a `C3 x h/8 x w/8` map ("transformed into a 32x32x256 tensor"),
deconvolved to `2 C2` channels at `h/4` and added to the concatenated second blocks of both
encoders, deconvolved to `2 C1` at `h/2` plus the first blocks, deconvolved to `C1` at full
size, and a 3x3 convolution with a sigmoid gives the one-channel fused image. Loss (eq. 57):
`λa MSE(fused, thermal) + λb (1 - SSIM(visible, fused)) + β KL(q(z) || N(0, I))`, with the
stable SSIM of `losses.ssim` (the thesis's division by zero on dark thermal images does not
occur: finite values and gradients on all-zero images).

The pose networks on FuseNet's outputs (VoNet, LatentNet, ConvNet of Tables 7-9, with the
FuseNet frozen inside) are in `fusion_pose`. The faithful input is 320 x 384 (height x width),
the size that Table 7's flatten of 7680 = 256 x 5 x 6 implies (`fusion_pose` docstring).

Latent-space flow (thesis 5.3): `fused_pairs` replaces the visible images of a `Pairs` batch
by the frozen FuseNet's fused images, and `msjax.nets.recipes.finetune_flow` trains H1's flow
network on them against the visible camera's ground-truth flow (the fused image lives on the
visible image plane; the thesis likewise mapped visible flow onto the fused images).

`small` configuration: channels / 8 (8, 16, 32; latent 32), 96 x 72 (width x height) inputs,
the data module's default.

FuseNet follows the trainer contract (DESIGN.md §11): `make_fusenet`, `loss_fusenet`,
`evaluate_fusenet` and `MODELS["fusenet"]`. Its input (unbatched) is `(2, h, w)` =
[visible, thermal] of one frame. Its fit recipes (`pretrain_fusenet`, `finetune_flow`) are in
`msjax.nets.recipes`, on the training floor.
"""

from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets import layers, losses
from msjax.nets.pairs import Pairs

Config = Literal["small", "faithful"]

RESOLUTION: dict[str, tuple[int, int]] = {"small": (96, 72), "faithful": (384, 320)}
"""Default input (width, height) per configuration (module docstring: Table 7's flatten)."""

ENCODER_CHANNELS: dict[str, tuple[int, int, int]] = {
    "small": (8, 16, 32),
    "faithful": (64, 128, 256),
}
"""FuseNet encoder blocks `(C1, C2, C3)`; the latent has `C3` dimensions."""


def input_resolution(config: str, resolution: tuple[int, int] | None) -> tuple[int, int]:
    """The (width, height) of a FuseNet input: `resolution`, or the config's `RESOLUTION`."""
    w, h = RESOLUTION[config] if resolution is None else resolution
    if int(w) != w or int(h) != h or w % 8 or h % 8 or w < 8 or h < 8:
        raise ValueError(
            f"resolution must be (width, height) positive multiples of 8 (three stride-2 "
            f"encoder blocks), got {resolution}"
        )
    return int(w), int(h)


# --------------------------------------------------------------------------- Gaussians


def product_of_gaussians(
    mu: Float[ArrayLike, " k *d"], logvar: Float[ArrayLike, " k *d"]
) -> tuple[Float[Array, "*d"], Float[Array, "*d"]]:
    """Product of `k` diagonal Gaussian densities (experts), renormalised: a Gaussian.

    `1/σ² = Σ_i 1/σ_i²` and `μ = σ² Σ_i μ_i / σ_i²` (precisions add, the mean is
    precision-weighted; e.g. Bromiley 2003, "Products and convolutions of Gaussian probability
    density functions", eq. 5-6; Wu & Goodman 2018's product of experts). Computed in log
    space, `log σ² = -logsumexp_i(-log σ_i²)` and weights `softmax_i(-log σ_i²)`, so
    precisions spanning many orders of magnitude neither overflow nor lose the mean.

    Args:
        mu: means, the experts along axis 0, shape `(k, *d)` (any trailing shape).
        logvar: log-variances `log σ_i²`, same shape.

    Returns:
        `(μ, log σ²)` of the product, each of shape `*d` (float32 or the inputs' dtype).
    """
    mu, logvar = jnp.asarray(mu), jnp.asarray(logvar)
    if mu.shape != logvar.shape or mu.ndim < 1:
        raise ValueError(f"mu {mu.shape} and logvar {logvar.shape} must match, experts on axis 0")
    weights = jax.nn.softmax(-logvar, axis=0)
    return jnp.sum(weights * mu, axis=0), -jax.nn.logsumexp(-logvar, axis=0)


class _MapGaussian(eqx.Module):
    """Per-feature-map Gaussian: `μ_c = <W_c, F_c> + b_c`, likewise `log σ²_c` (depthwise dense)."""

    w_mu: Float[Array, "c h w"]
    b_mu: Float[Array, " c"]
    w_logvar: Float[Array, "c h w"]
    b_logvar: Float[Array, " c"]

    def __init__(self, channels: int, h: int, w: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        # Fan-in h*w per output: the default dense initialisation scale.
        scale = 1.0 / jnp.sqrt(jnp.asarray(h * w, layers.DTYPE))
        self.w_mu = scale * jax.random.normal(k1, (channels, h, w), layers.DTYPE)
        self.b_mu = jnp.zeros((channels,), layers.DTYPE)
        # A tenth of the scale: the posterior starts near unit variance, a tame KL.
        self.w_logvar = 0.1 * scale * jax.random.normal(k2, (channels, h, w), layers.DTYPE)
        self.b_logvar = jnp.zeros((channels,), layers.DTYPE)

    def __call__(self, f: Float[Array, "c h w"]) -> tuple[Float[Array, " c"], Float[Array, " c"]]:
        mu = jnp.einsum("chw,chw->c", self.w_mu, f) + self.b_mu
        return mu, jnp.einsum("chw,chw->c", self.w_logvar, f) + self.b_logvar


class _MapExpand(eqx.Module):
    """Depthwise expansion of a latent vector to maps: `M_c = z_c V_c + B_c`, then leaky ReLU."""

    v: Float[Array, "c h w"]
    b: Float[Array, "c h w"]

    def __init__(self, channels: int, h: int, w: int, *, key: PRNGKeyArray):
        self.v = jax.random.normal(key, (channels, h, w), layers.DTYPE)
        self.b = jnp.zeros((channels, h, w), layers.DTYPE)

    def __call__(self, z: Float[Array, " c"]) -> Float[Array, "c h w"]:
        return layers.leaky_relu(z[:, None, None] * self.v + self.b)


# --------------------------------------------------------------------------- FuseNet


class Fused(NamedTuple):
    """FuseNet outputs for one frame.

    Attributes:
        image: (1, h, w) fused image in (0, 1) (sigmoid).
        z: (d,) latent sample (`μ` in inference).
        mu, logvar: (d,) the fused Gaussian (product of the two modalities').
        mu_modal, logvar_modal: (2, d) the visible and thermal Gaussians.
        block3: (2, C3, h/8, w/8) third encoder blocks of visible and thermal.
    """

    image: Float[Array, "1 h w"]
    z: Float[Array, " d"]
    mu: Float[Array, " d"]
    logvar: Float[Array, " d"]
    mu_modal: Float[Array, "2 d"]
    logvar_modal: Float[Array, "2 d"]
    block3: Float[Array, "2 c3 h8 w8"]


class FuseNet(eqx.Module):
    """The FuseNet VAE of thesis 5.2 (module docstring): [visible, thermal] -> fused image."""

    encoder_visible: layers.Sequential
    encoder_thermal: layers.Sequential
    gaussian_visible: _MapGaussian
    gaussian_thermal: _MapGaussian
    expand: _MapExpand
    up3: layers.DeconvBlock
    up2: layers.DeconvBlock
    up1: layers.DeconvBlock
    out: layers.ConvBlock
    resolution: tuple[int, int] = eqx.field(static=True)
    channels: tuple[int, int, int] = eqx.field(static=True)
    lambda_mse: float = eqx.field(static=True)
    lambda_ssim: float = eqx.field(static=True)
    beta: float = eqx.field(static=True)

    def __init__(
        self,
        resolution: tuple[int, int],
        channels: tuple[int, int, int],
        *,
        lambda_mse: float = 20.0,
        lambda_ssim: float = 1.0,
        beta: float = 1e-3,
        key: PRNGKeyArray,
    ):
        """Args:
        resolution: input (width, height), multiples of 8.
        channels: `(C1, C2, C3)` of the three encoder blocks; the latent has `C3` dimensions.
        lambda_mse, lambda_ssim, beta: the loss weights `λa`, `λb`, `β` of eq. 57. The thesis
            does not state its values. The MSE of [0, 1] images is about 20 times smaller than
            `1 - SSIM` between the two modalities (TNO night scene: 0.040 vs 0.83), so
            `λa = 20, λb = 1` make the two reconstruction terms comparable (either input alone
            then scores about the same, and the fusion must draw on both); `β = 1e-3` keeps
            the KL (nats, summed over the latent) a regulariser.
        key: initialisation key.
        """
        w, h = resolution
        c1, c2, c3 = channels
        ks = jax.random.split(key, 12)

        def encoder(k):
            kk = jax.random.split(k, 3)
            return layers.Sequential([
                layers.ConvBlock(1, c1, 3, 2, 1, key=kk[0]),
                layers.ConvBlock(c1, c2, 3, 2, 1, key=kk[1]),
                layers.ConvBlock(c2, c3, 3, 2, 1, key=kk[2]),
            ])  # fmt: skip

        self.encoder_visible = encoder(ks[0])
        self.encoder_thermal = encoder(ks[1])
        self.gaussian_visible = _MapGaussian(c3, h // 8, w // 8, key=ks[2])
        self.gaussian_thermal = _MapGaussian(c3, h // 8, w // 8, key=ks[3])
        self.expand = _MapExpand(c3, h // 8, w // 8, key=ks[4])
        # k = 4, s = 2, p = 1 doubles the size exactly (FlowNet's deconvolutions).
        self.up3 = layers.DeconvBlock(c3, 2 * c2, 4, 2, 1, key=ks[5])
        self.up2 = layers.DeconvBlock(2 * c2, 2 * c1, 4, 2, 1, key=ks[6])
        self.up1 = layers.DeconvBlock(2 * c1, c1, 4, 2, 1, key=ks[7])
        self.out = layers.ConvBlock(c1, 1, 3, 1, 1, batch_norm=False, activation=False, key=ks[8])
        self.resolution = (int(w), int(h))
        self.channels = (int(c1), int(c2), int(c3))
        self.lambda_mse = float(lambda_mse)
        self.lambda_ssim = float(lambda_ssim)
        self.beta = float(beta)

    def __call__(
        self,
        x: Float[ArrayLike, "2 h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Fused, eqx.nn.State]:
        """Fuse one [visible, thermal] frame; a key is needed in training (reparameterisation).

        Returns `(Fused, state)`; in inference `z = μ` and the batch-norm state is unchanged.
        """
        x = jnp.asarray(x, layers.DTYPE)
        w, h = self.resolution
        if x.shape != (2, h, w):
            raise ValueError(f"x must have shape (2, {h}, {w}) = [visible, thermal], got {x.shape}")
        if not inference and key is None:
            raise ValueError("FuseNet needs key= in training (reparameterisation sample)")
        fv, state = self.encoder_visible.features(x[:1], state, inference=inference)
        ft, state = self.encoder_thermal.features(x[1:], state, inference=inference)
        mv, lv = self.gaussian_visible(fv[2])
        mt, lt = self.gaussian_thermal(ft[2])
        mu_modal, logvar_modal = jnp.stack([mv, mt]), jnp.stack([lv, lt])
        mu, logvar = product_of_gaussians(mu_modal, logvar_modal)
        if inference or key is None:
            z = mu
        else:
            z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape, layers.DTYPE)
        y = self.expand(z)
        y, state = self.up3(y, state, inference=inference)
        y = y + jnp.concatenate([fv[1], ft[1]])
        y, state = self.up2(y, state, inference=inference)
        y = y + jnp.concatenate([fv[0], ft[0]])
        y, state = self.up1(y, state, inference=inference)
        y, state = self.out(y, state)
        out = Fused(
            image=jax.nn.sigmoid(y), z=z, mu=mu, logvar=logvar, mu_modal=mu_modal,
            logvar_modal=logvar_modal, block3=jnp.stack([fv[2], ft[2]]),
        )  # fmt: skip
        return out, state


def fusion_terms(
    model: FuseNet,
    state: eqx.nn.State,
    visible: Float[ArrayLike, "n h w"],
    thermal: Float[ArrayLike, "n h w"],
    *,
    key: PRNGKeyArray | None = None,
    inference: bool = False,
) -> tuple[Float[Array, ""], tuple[eqx.nn.State, dict[str, Float[Array, ""]]]]:
    """The FuseNet objective (eq. 57) on a batch of registered visible / thermal images.

    `λa MSE(fused, thermal) + λb (1 - SSIM(visible, fused)) + β KL`, the KL of the fused
    posterior against `N(0, I)`, summed over latent dimensions and averaged over the batch.

    Args:
        model, state: a FuseNet and its batch-norm state.
        visible, thermal: `(n, h, w)` images in [0, 1].
        key: reparameterisation key (training); None only with `inference=True`.
        inference: running batch-norm statistics and `z = μ`.

    Returns:
        `(loss, (state, {"loss", "mse", "ssim", "kl", "reconstruction"}))`, float32 scalars:
        "ssim" is the SSIM index itself and "reconstruction" `λa mse + λb (1 - ssim)`.
    """
    visible = jnp.asarray(visible, layers.DTYPE)
    thermal = jnp.asarray(thermal, layers.DTYPE)
    if visible.shape != thermal.shape or visible.ndim != 3:
        raise ValueError(f"visible {visible.shape} and thermal {thermal.shape} must be (n, h, w)")
    out, state = layers.vmap_batch(model, state, jnp.stack([visible, thermal], 1), key, inference)
    fused = out.image[:, 0]
    mse = losses.mse(fused, thermal)
    sim = losses.ssim(visible, fused)
    kl = losses.gaussian_kl(out.mu, out.logvar, batch_dims=1)
    reconstruction = model.lambda_mse * mse + model.lambda_ssim * (1.0 - sim)
    total = reconstruction + model.beta * kl
    return total, (state, {"loss": total, "mse": mse, "ssim": sim, "kl": kl,
                           "reconstruction": reconstruction})  # fmt: skip


def reconstruction_terms(
    fused: Float[ArrayLike, "n h w"],
    visible: Float[ArrayLike, "n h w"],
    thermal: Float[ArrayLike, "n h w"],
    *,
    lambda_mse: float = 20.0,
    lambda_ssim: float = 1.0,
) -> dict[str, Float[Array, ""]]:
    """Reconstruction terms of eq. 57 for any candidate fused image (baselines, e.g. averages).

    Returns `{"mse": MSE(fused, thermal), "ssim": SSIM(visible, fused), "reconstruction":
    λa mse + λb (1 - ssim)}` (no KL: a fixed image has no latent).
    """
    mse = losses.mse(fused, thermal)
    sim = losses.ssim(visible, fused)
    return {"mse": mse, "ssim": sim, "reconstruction": lambda_mse * mse + lambda_ssim * (1 - sim)}


def make_fusenet(
    config: str = "small",
    *,
    key: PRNGKeyArray,
    resolution: tuple[int, int] | None = None,
    channels: tuple[int, int, int] | None = None,
    **overrides: float,
) -> tuple[FuseNet, eqx.nn.State]:
    """A FuseNet and its initial state.

    Args:
        config: "small" or "faithful" (module docstring).
        key: initialisation key.
        resolution: input (width, height), default per config (`RESOLUTION`).
        channels: encoder channels, default per config (`ENCODER_CHANNELS`).
        overrides: `lambda_mse`, `lambda_ssim`, `beta` (loss weights).
    """
    layers.check_config(config)
    res = input_resolution(config, resolution)
    ch = ENCODER_CHANNELS[config] if channels is None else tuple(channels)
    return eqx.nn.make_with_state(FuseNet)(res, ch, key=key, **overrides)  # type: ignore[arg-type]


def loss_fusenet(model: FuseNet, state: eqx.nn.State, batch: Pairs, *, key: PRNGKeyArray):
    """Training loss of FuseNet on the first frame of every pair (`fusion_terms`)."""
    vis, thr = jnp.asarray(batch.visible), jnp.asarray(batch.thermal)
    return fusion_terms(model, state, vis[:, 0], thr[:, 0], key=key)


def evaluate_fusenet(model: FuseNet, state: eqx.nn.State, batch: Pairs) -> dict[str, Array]:
    """Inference-mode FuseNet objective terms on the first frame of every pair."""
    vis, thr = jnp.asarray(batch.visible), jnp.asarray(batch.thermal)
    _, (_, metrics) = fusion_terms(model, state, vis[:, 0], thr[:, 0], inference=True)
    return metrics


def fuse(
    model: FuseNet,
    state: eqx.nn.State,
    visible: Float[ArrayLike, "n h w"],
    thermal: Float[ArrayLike, "n h w"],
) -> Fused:
    """Inference-mode FuseNet over a batch `(n, h, w)` of visible / thermal images."""
    x = jnp.stack([layers.as_f32(visible), layers.as_f32(thermal)], 1)
    out, _ = layers.vmap_batch(model, state, x, None, True)
    return out


MODELS: dict[str, tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]] = {
    "fusenet": (make_fusenet, loss_fusenet, evaluate_fusenet),
}
"""Trainer registry: `MODELS["fusenet"] = (make, loss, evaluate)` (DESIGN.md §11 contract);
the pose nets on FuseNet are in `fusion_pose.MODELS`."""


# --------------------------------------------------------------------------- latent flow (5.3)


def fused_pairs(fusenet: FuseNet, state: eqx.nn.State, batch: Pairs) -> Pairs:
    """`batch` with its visible images replaced by the frozen FuseNet's fused images (5.3).

    Frames k and k+1 are fused independently (inference mode); every other field (the visible
    flow labels included) is unchanged, so a visible-modality flow loss trains on fused images.
    """
    vis, thr = jnp.asarray(batch.visible), jnp.asarray(batch.thermal)
    n, _, h, w = vis.shape
    out = fuse(fusenet, state, vis.reshape(2 * n, h, w), thr.reshape(2 * n, h, w))
    return batch._replace(visible=out.image.reshape(n, 2, h, w))

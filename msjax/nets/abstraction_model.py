"""The networks of thesis 4.2 (Fig. 87): the abstraction U-Net, the two-branch pose model, `make`.

Configurations (`CONFIGS`), construction and the per-stage filter specs (`trainable`); our
reading of Fig. 87, the losses and the stages are described in `msjax.nets.abstraction`.
"""

from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from msjax.nets import layers

Config = Literal["small", "faithful"]
Target = Literal["edges", "keypoints"]

GRAVITY = layers.GRAVITY
"""Accelerometer inputs are divided by this (m/s^2), so the IMU features are O(1)."""


class Spec(NamedTuple):
    """Hyper-parameters of one configuration.

    Attributes:
        resolution: (width, height) of the input images (multiples of 4).
        channels: U-Net channels (c1, c2, c3) at full, half and quarter resolution.
        pool: (rows, columns) grid each abstraction map is averaged to before the head.
        hidden: hidden size of each of the three IMU LSTMs.
        widths: hidden widths of the dense head (Table 5 without the final 6).
    """

    resolution: tuple[int, int]
    channels: tuple[int, int, int]
    pool: tuple[int, int]
    hidden: int
    widths: tuple[int, ...]


CONFIGS: dict[str, Spec] = {
    "faithful": Spec(
        (640, 480), (32, 64, 128), (15, 25), 1000, (4000, 3000, 2000, 1500, 1000, 500)
    ),
    "small": Spec((96, 72), (4, 8, 16), (9, 12), 32, (200, 150, 100, 75, 50, 25)),
}


def _upsample(x: Float[Array, "c h w"]) -> Float[Array, "c 2*h 2*w"]:
    """Nearest-neighbour x2 upsampling (exact inverse of the stride-2 sizes)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def _bins(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) averaging matrix: bin i covers [floor(i n / m), ceil((i + 1) n / m))."""
    p = np.zeros((n_out, n_in), np.float32)
    for i in range(n_out):
        lo, hi = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        p[i, lo:hi] = 1.0 / (hi - lo)
    return p


def adaptive_average(x: Float[ArrayLike, "c h w"], grid: tuple[int, int]) -> Float[Array, "c r q"]:
    """Adaptive average pooling of `(c, h, w)` to `(c, rows, cols)` (PyTorch's bin rule).

    Two constant matrix products `P_r x P_cᵀ` (cheaper to compile than windowed pooling).
    """
    x = jnp.asarray(x, layers.DTYPE)
    pr = jnp.asarray(_bins(x.shape[1], grid[0]))
    pc = jnp.asarray(_bins(x.shape[2], grid[1]))
    return jnp.einsum("rh,chw,qw->crq", pr, x, pc)


class AbstractionNet(eqx.Module):
    """Image -> logit map of edges or keypoints: a small U-Net (module note), `(1, h, w)` both.

    h and w must be multiples of 4 (two stride-2 levels and their exact inverses).
    """

    enc1: layers.ConvBlock
    enc2: layers.ConvBlock
    enc3: layers.ConvBlock
    dec2: layers.ConvBlock
    dec1: layers.ConvBlock
    out: layers.ConvBlock
    target: str = eqx.field(static=True)

    def __init__(self, channels: tuple[int, int, int], target: str = "edges", *,
                 key: PRNGKeyArray):  # fmt: skip
        """Args: `channels` (c1, c2, c3); `target` "edges" or "keypoints"; `key`."""
        if target not in ("edges", "keypoints"):
            raise ValueError(f"target must be 'edges' or 'keypoints', got {target!r}")
        c1, c2, c3 = channels
        k = jax.random.split(key, 6)
        conv = dict(batch_norm=False)
        self.enc1 = layers.ConvBlock(1, c1, 3, 1, 1, key=k[0], **conv)
        self.enc2 = layers.ConvBlock(c1, c2, 3, 2, 1, key=k[1], **conv)
        self.enc3 = layers.ConvBlock(c2, c3, 3, 2, 1, key=k[2], **conv)
        self.dec2 = layers.ConvBlock(c3, c2, 3, 1, 1, key=k[3], **conv)
        self.dec1 = layers.ConvBlock(2 * c2, c1, 3, 1, 1, key=k[4], **conv)
        self.out = layers.ConvBlock(2 * c1, 1, 3, 1, 1, batch_norm=False, activation=False,
                                    key=k[5])  # fmt: skip
        self.target = target

    def __call__(
        self,
        x: Float[ArrayLike, "1 h w"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "1 h w"], eqx.nn.State]:
        """Logits (pre-sigmoid) of the abstraction map of a grey image in [0, 1]."""
        del key, inference  # no dropout, no batch norm
        x = jnp.asarray(x, layers.DTYPE)
        if x.ndim != 3 or x.shape[0] != 1 or x.shape[1] % 4 or x.shape[2] % 4:
            raise ValueError(f"x must be (1, h, w) with h, w multiples of 4, got {x.shape}")
        f1, state = self.enc1(x, state)
        f2, state = self.enc2(f1, state)
        f3, state = self.enc3(f2, state)
        u2, state = self.dec2(_upsample(f3), state)
        u1, state = self.dec1(_upsample(jnp.concatenate([u2, f2])), state)
        return self.out(jnp.concatenate([u1, f1]), state)


class PoseModel(eqx.Module):
    """Fig. 87: two abstraction branches on frames k, k+1 + IMU LSTM stack -> Table 5 -> pose."""

    branch_a: AbstractionNet
    branch_b: AbstractionNet
    imu: layers.LSTMStack
    head: layers.MLP
    pool: tuple[int, int] = eqx.field(static=True)
    config: str = eqx.field(static=True)
    resolution: tuple[int, int] = eqx.field(static=True)

    def __init__(self, spec: Spec, config: str, target: str = "edges", *, dropout: float = 0.0,
                 key: PRNGKeyArray):  # fmt: skip
        """Args: `spec`, its `config` name, the abstraction `target`, head `dropout`, `key`."""
        k_abs, k_imu, k_head = jax.random.split(key, 3)
        # One key for both branches: they start identical (thesis 4.2.2).
        self.branch_a = AbstractionNet(spec.channels, target, key=k_abs)
        self.branch_b = AbstractionNet(spec.channels, target, key=k_abs)
        self.imu = layers.LSTMStack(6, spec.hidden, 3, key=k_imu)
        n_in = 4 * spec.pool[0] * spec.pool[1] + spec.hidden
        self.head = layers.MLP(n_in, spec.widths, 6, dropout=dropout, key=k_head)
        self.pool = (int(spec.pool[0]), int(spec.pool[1]))
        self.config = config
        self.resolution = spec.resolution

    def abstract(self, branch: AbstractionNet, frames: Float[ArrayLike, "f h w"],
                 state: eqx.nn.State) -> Float[Array, "f h w"]:  # fmt: skip
        """Abstraction probabilities (sigmoid of the logits) of one branch on f frames."""
        frames = jnp.asarray(frames, layers.DTYPE)
        logits, _ = jax.vmap(lambda x: branch(x[None], state), out_axes=(0, None))(frames)
        return jax.nn.sigmoid(logits[:, 0])

    def predict(
        self,
        maps: Float[ArrayLike, "4 h w"],
        imu: Float[ArrayLike, "m 6"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "6"], eqx.nn.State]:
        """Pose from the four abstraction maps `[A_k, A_k+1, B_k, B_k+1]` and the IMU window."""
        pooled = adaptive_average(jnp.asarray(maps, layers.DTYPE), self.pool).reshape(-1)
        code, state = self.imu(layers.normalise_imu(imu), state)
        return self.head(jnp.concatenate([pooled, code]), state, key=key, inference=inference)

    def __call__(
        self,
        stream_a: Float[ArrayLike, "2 h w"],
        stream_b: Float[ArrayLike, "2 h w"],
        imu: Float[ArrayLike, "m 6"],
        state: eqx.nn.State,
        *,
        key: PRNGKeyArray | None = None,
        inference: bool = False,
    ) -> tuple[Float[Array, "6"], eqx.nn.State]:
        """Pose `[t (m), so3.log (rad)]` of body k+1 in body k from one pair (unbatched).

        Args:
            stream_a, stream_b: frames k, k+1 of branch A's and branch B's streams, [0, 1].
            imu: `[gyro (rad/s), accel (m/s^2)]` samples of `[t_k, t_k+1)`.
            state: the (empty) model state, passed through.
            key: dropout key of the head (training with dropout > 0).
            inference: no dropout.
        """
        w, h = self.resolution
        for name, s in (("stream_a", stream_a), ("stream_b", stream_b)):
            if jnp.shape(s) != (2, h, w):
                raise ValueError(f"{name} must have shape (2, {h}, {w}), got {jnp.shape(s)}")
        maps = jnp.concatenate([self.abstract(self.branch_a, stream_a, state),
                                self.abstract(self.branch_b, stream_b, state)])  # fmt: skip
        return self.predict(maps, imu, state, key=key, inference=inference)


def tie(model: "PoseModel") -> "PoseModel":
    """Branch B := branch A (the start of error elimination, thesis 4.2.2).

    Stages 1-2 train and use branch A for both streams ("the two identical models refer to a
    single ... model"); stage 3 then unfreezes its copy B.
    """
    return eqx.tree_at(lambda m: m.branch_b, model, model.branch_a)


# --------------------------------------------------------------------------- construction


def make(config: str = "small", *, key: PRNGKeyArray, target: str = "edges",
         dropout: float = 0.0, **overrides: Any) -> tuple[PoseModel, eqx.nn.State]:  # fmt: skip
    """Build the Fig. 87 model and its (empty) state.

    Args:
        config: "small" or "faithful" (`CONFIGS`).
        key: initialisation key (both branches get the same sub-key).
        target: "edges" (Canny labels) or "keypoints" (GFTT labels).
        dropout: dropout rate of the dense head (0: the thesis names none for 4.2).
        **overrides: `Spec` fields to replace (e.g. `hidden=100`, `resolution=(64, 48)`).

    Returns:
        `(model, state)` from `eqx.nn.make_with_state`.
    """
    if config not in CONFIGS:
        raise ValueError(f"config must be one of {sorted(CONFIGS)}, got {config!r}")
    bad = set(overrides) - set(Spec._fields)
    if bad:
        raise ValueError(f"unknown overrides {sorted(bad)}; valid: {list(Spec._fields)}")
    spec = CONFIGS[config]._replace(**overrides)
    w, h = spec.resolution
    if w % 4 or h % 4 or w < 8 or h < 8:
        raise ValueError(f"resolution must be multiples of 4 and >= 8, got {spec.resolution}")
    return eqx.nn.make_with_state(PoseModel)(spec, config, target, dropout=dropout, key=key)


def trainable(model: PoseModel, stage: str) -> PoseModel:
    """`eqx.filter` spec (a pytree of bools) of the leaves a stage trains.

    "abstraction": branch A; "pose": the LSTM stack and the head; "thermal": branch B only
    (error elimination). Non-array leaves are False.
    """
    parts = {"abstraction": ("branch_a",), "pose": ("imu", "head"),
             "thermal": ("branch_b",)}  # fmt: skip
    if stage not in parts:
        raise ValueError(f"stage must be one of {sorted(parts)}, got {stage!r}")
    spec = jax.tree.map(lambda _: False, model)
    for name in parts[stage]:
        sub = jax.tree.map(eqx.is_inexact_array, getattr(model, name))

        def where(m: PoseModel, n: str = name) -> eqx.Module:
            return getattr(m, n)

        spec = eqx.tree_at(where, spec, sub)
    return spec

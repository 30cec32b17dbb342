"""Builders and parameter counts shared by several tests of `msjax.nets` (not a test module).

- `Tiny`, `make_tiny`, `tiny_loss`, `tiny_evaluate`, `leaves_equal`: the tiny pose network of
  test_train.py, also trained by test_command.py and saved by test_checkpoint.py. One
  definition, so every module hands `train`'s jit caches (keyed on the loss and evaluation
  functions) the same function objects, and a step compiled for one is reused by the others.
- `flownet_conv`, `flownet_faithful_count`: FlowNetS (Table 2) counted by hand, for test_flow.py
  and for the two FlowNets inside DeepVIO (test_deepvio.py).
- `fusenet_conv`, `dense_chain`, `fusenet_count`, `same_arrays`: FuseNet counted by hand, for
  test_fusion.py and the pose nets built on it (test_fusion_pose.py).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from msjax.nets import losses

F32 = jnp.float32


# --------------------------------------------------------------------------- the tiny pose net


class Tiny(eqx.Module):
    """A real (tiny) pose network with batch norm and dropout: conv -> BN -> pool -> head."""

    conv: eqx.nn.Conv2d
    norm: eqx.nn.BatchNorm
    drop: eqx.nn.Dropout
    head: eqx.nn.Linear

    def __init__(self, *, key):
        k1, k2 = jax.random.split(key)
        self.conv = eqx.nn.Conv2d(2, 4, 3, stride=2, padding=1, key=k1, dtype=F32)
        self.norm = eqx.nn.BatchNorm(4, "batch", momentum=0.9, mode="batch", dtype=F32)
        self.drop = eqx.nn.Dropout(0.1)
        self.head = eqx.nn.Linear(8, 6, key=k2, dtype=F32)

    def __call__(self, x, state, *, key=None, inference=False):
        h, state = self.norm(self.conv(x.astype(F32)), state, inference=inference)
        h = jax.nn.leaky_relu(h, 0.1)
        h = jnp.concatenate([jnp.mean(h, axis=(1, 2)), jnp.std(h, axis=(1, 2))])
        h = self.drop(h, key=key, inference=inference or key is None)
        return self.head(h), state


def make_tiny(*, key):
    return eqx.nn.make_with_state(Tiny)(key=key)


def tiny_loss(model, state, batch, *, key):
    keys = jax.random.split(key, batch.pose.shape[0])
    pred, state = jax.vmap(model, axis_name="batch", in_axes=(0, None), out_axes=(0, None))(
        batch.visible, state, key=keys
    )
    et, er = losses.vector_errors(pred, batch.pose)
    loss = losses.pose_loss(pred, batch.pose, 2.0)
    return loss, (state, {"pose_t": jnp.mean(et), "pose_r": jnp.mean(er)})


def tiny_evaluate(model, state, batch):
    pred, _ = jax.vmap(
        lambda x: model(x, state, inference=True), axis_name="batch"
    )(batch.visible)  # fmt: skip
    return losses.pose_metrics(pred, batch.pose)


def leaves_equal(a, b):
    """Same number of array leaves, each of the same dtype and bit-identical."""
    la, lb = (
        jax.tree.leaves(eqx.filter(a, eqx.is_array)),
        jax.tree.leaves(eqx.filter(b, eqx.is_array)),
    )
    same = (
        x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(la, lb, strict=False)
    )
    return len(la) == len(lb) and all(same)


# --------------------------------------------------------------------------- FlowNetS counts


def flownet_conv(c_in, c_out, k, bias):
    """Parameters of a k x k convolution c_in -> c_out, with or without bias."""
    return c_in * c_out * k * k + (c_out if bias else 0)


def flownet_faithful_count() -> int:
    """FlowNetS with Table 2's encoder, counted by hand from the layer list."""
    enc_in = (2, 64, 128, 256, 256, 512, 512, 512, 512)
    enc_out = (64, 128, 256, 256, 512, 512, 512, 512, 1024)
    kernels = (11, 7, 5, 3, 3, 3, 3, 3, 3)
    # Encoder convs have no bias; each batch norm adds gamma and beta (2 c).
    encoder = sum(
        flownet_conv(a, b, k, False) + 2 * b
        for a, b, k in zip(enc_in, enc_out, kernels, strict=True)
    )
    # Decoder level inputs: conv6 (1024), then skip + deconv + 2 flow channels:
    # 512 + 512 + 2, 512 + 256 + 2, 256 + 128 + 2, 128 + 64 + 2.
    level_in = (1024, 1026, 770, 386, 194)
    predict = sum(flownet_conv(c, 2, 3, True) for c in level_in)  # 3x3 -> 2, with bias
    deconv = sum(
        flownet_conv(c, d, 4, True) for c, d in zip(level_in[:4], (512, 256, 128, 64), strict=True)
    )
    upflow = 4 * flownet_conv(2, 2, 4, False)  # 4x4, 2 -> 2, no bias
    return encoder + predict + deconv + upflow


# --------------------------------------------------------------------------- FuseNet counts


def fusenet_conv(k, c_in, c_out, bn=True):
    """Parameters of a k x k convolution: no bias with batch norm (2 c_out affine instead)."""
    return k * k * c_in * c_out + (2 * c_out if bn else c_out)


def dense_chain(widths):
    """Parameters of the dense layers widths[0] -> widths[1] -> ..., each with bias."""
    return sum(a * b + b for a, b in zip(widths[:-1], widths[1:], strict=True))


def fusenet_count(h, w, c1=64, c2=128, c3=256):
    """FuseNet at h x w (height x width) with block channels c1, c2, c3, counted by hand."""
    encoder = fusenet_conv(3, 1, c1) + fusenet_conv(3, c1, c2) + fusenet_conv(3, c2, c3)
    gaussian = 2 * (c3 * (h // 8) * (w // 8) + c3)  # depthwise weights + bias, for μ and log σ²
    expand = 2 * c3 * (h // 8) * (w // 8)  # V and B maps
    decoder = (
        fusenet_conv(4, c3, 2 * c2) + fusenet_conv(4, 2 * c2, 2 * c1)
        + fusenet_conv(4, 2 * c1, c1)
    )  # fmt: skip
    out = fusenet_conv(3, c1, 1, bn=False)
    return 2 * encoder + 2 * gaussian + expand + decoder + out


def _arrays(tree) -> list:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array))]


def same_arrays(a, b) -> bool:
    """At least one array leaf, and the same array leaves, equal value for value."""
    la, lb = _arrays(a), _arrays(b)
    return len(la) == len(lb) > 0 and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))

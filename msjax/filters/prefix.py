"""Inclusive prefix products of an associative operation, shaped for XLA:CPU.

`scan(combine, elems, identity)` returns `[e_0, e_0 ∘ e_1, ..., e_0 ∘ ... ∘ e_{n-1}]` for an
associative `combine` over a pytree of 1-D arrays (one array per component, structure of
arrays). It equals `lax.associative_scan(combine, elems)` to rounding and is faster on a CPU:
`lax.associative_scan` runs about 2 log2(n) levels of strided slices and interleaves, each a
handful of small kernels per leaf, while here the work is blocked (a two-level scan):

1. the n elements (padded with `identity` to C x L) are cut into C blocks of L; one `lax.scan`
   of L steps forms every block's local prefix, each step one fused elementwise kernel over
   the C blocks;
2. one `lax.scan` of C steps forms the exclusive prefix of the block totals;
3. one elementwise `combine` applies each block's offset to its local prefix.

That is 2n combines (as the work-optimal parallel prefix) in about L + C sequential steps,
L ~ C ~ sqrt(n). Under `vmap` the batch widens every step's kernel instead of adding steps.
Pure, jit-able, differentiable, static shapes.
"""

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike

Combine = Callable[[Any, Any], Any]


def _block_length(n: int) -> int:
    """The block length L: about sqrt(2 n) (the block-offset scan's steps cost more per step)."""
    return max(1, min(n, math.ceil(math.sqrt(2.0 * n))))


def scan(combine: Combine, elems: Any, identity: Any, *, block: int | None = None) -> Any:
    """Inclusive prefix of `elems` under the associative `combine` (module note).

    Args:
        combine: `combine(a, b)`, "a then b", associative, elementwise over the leaves'
            shared shape (it is called on 1-D and 2-D leaves alike).
        elems: pytree whose leaves are (n,) arrays.
        identity: pytree of scalars (the leaves' structure): `combine(identity, e) == e`.
        block: the block length L (static; default about sqrt(2 n)).

    Returns:
        The pytree of (n,) inclusive prefixes.
    """
    leaves = jax.tree.leaves(elems)
    if not leaves:
        return elems
    n = leaves[0].shape[0]
    if any(leaf.shape != (n,) for leaf in leaves):
        raise ValueError(f"every leaf must have shape ({n},), got {[x.shape for x in leaves]}")
    if n == 0:
        return elems
    length = _block_length(n) if block is None else max(1, min(int(block), n))
    blocks = -(-n // length)
    pad = blocks * length - n

    def blocked(x: jax.Array, e: ArrayLike) -> jax.Array:
        filled = jnp.concatenate([x, jnp.full((pad,), e, x.dtype)]) if pad else x
        return filled.reshape(blocks, length).T  # (L, C): step l of every block

    grid = jax.tree.map(blocked, elems, identity)
    first = jax.tree.map(lambda x: x[0], grid)

    def local_step(carry: Any, e: Any) -> tuple[Any, Any]:
        out = combine(carry, e)
        return out, out

    rest = jax.tree.map(lambda x: x[1:], grid)
    _, tail = lax.scan(local_step, first, rest)
    local = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, tail)  # (L, C)
    totals = jax.tree.map(lambda x: x[-1], local)  # (C,)

    def offset_step(carry: Any, total: Any) -> tuple[Any, Any]:
        return combine(carry, total), carry

    start = jax.tree.map(lambda e, x: jnp.asarray(e, x.dtype), identity, totals)
    _, offsets = lax.scan(offset_step, start, totals)  # (C,) exclusive prefix
    full = combine(jax.tree.map(lambda x: x[None, :], offsets), local)
    return jax.tree.map(lambda x: x.T.reshape(-1)[:n], full)

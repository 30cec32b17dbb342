"""Inclusive prefix products of an associative operation, shaped for XLA:CPU.

`scan(combine, elems, identity)` returns `[e_0, e_0 ∘ e_1, ..., e_0 ∘ ... ∘ e_{n-1}]` for an
associative `combine` over a pytree of 1-D arrays (one array per component, structure of
arrays). It equals `lax.associative_scan(combine, elems)` to rounding and is faster on a CPU:
`lax.associative_scan` runs about 2 log2(n) levels of strided slices and interleaves, each a
handful of small kernels per leaf, while here the work is blocked:

1. the n elements (padded with `identity` to C x L) are cut into C blocks of L (`BLOCK`); one
   `lax.scan` of L steps forms every block's local prefix, each step one fused elementwise
   kernel over the C blocks;
2. the exclusive prefix of the C block totals, by this scan again (recursively);
3. one elementwise `combine` applies each block's offset to its local prefix.

That is about 2n combines (as the work-optimal parallel prefix) in L log_L(n) sequential steps
(L = 64: 192 for n = 10^5, where a sequential scan takes 10^5). Under `vmap` the batch widens
every step's kernel instead of adding steps. A measurement on this project's 2-core CPU
(`python benchmarks/ins.py`, 10^5 strapdown increments): L = 64 took half the time of
L = 447 (two levels), and the latter half that of `lax.associative_scan`.
Pure, jit-able, differentiable, static shapes.
"""

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike

Combine = Callable[[Any, Any], Any]


BLOCK = 64
"""The default block length (module note)."""


def scan(combine: Combine, elems: Any, identity: Any, *, block: int | None = None) -> Any:
    """Inclusive prefix of `elems` under the associative `combine` (module note).

    Args:
        combine: `combine(a, b)`, "a then b", associative, elementwise over the leaves'
            shared shape (it is called on 1-D and 2-D leaves alike).
        elems: pytree whose leaves are (n,) arrays.
        identity: pytree of scalars (the leaves' structure): `combine(identity, e) == e`.
        block: the block length L (static, at least 2; default `BLOCK`).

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
    length = max(2, min(BLOCK if block is None else int(block), n))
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

    # The blocks' offsets: the exclusive prefix of their totals, by this scan again.
    inclusive = scan(combine, totals, identity, block=block) if blocks > 1 else totals
    offsets = jax.tree.map(
        lambda x, e: jnp.concatenate([jnp.full((1,), e, x.dtype), x[:-1]]), inclusive, identity
    )
    full = combine(jax.tree.map(lambda x: x[None, :], offsets), local)
    return jax.tree.map(lambda x: x.T.reshape(-1)[:n], full)

"""Tests of msjax.filters.prefix (issue 19, item 1): the blocked prefix product."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from msjax.filters import prefix


def affine(a, b):
    """Composition of 1-D affine maps x -> s x + o, "a then b": not commutative."""
    (sa, oa), (sb, ob) = a, b
    return sa * sb, oa * sb + ob


IDENTITY = (1.0, 0.0)
SCAN = jax.jit(lambda e, block=None: prefix.scan(affine, e, IDENTITY, block=block),
               static_argnames="block")  # fmt: skip


@pytest.mark.parametrize("n", [1, 7, 1001])
@pytest.mark.parametrize("block", [None, 3])
def test_equals_the_associative_scan(rng, n, block):
    # Block lengths that do not divide n (identity padding) and n = 1: the same prefix as
    # lax.associative_scan, to rounding.
    elems = (jnp.asarray(rng.uniform(0.9, 1.1, n)), jnp.asarray(rng.normal(size=n)))
    got = SCAN(elems, block=block)
    want = lax.associative_scan(affine, elems)
    for g, w in zip(got, want, strict=True):
        assert g.shape == (n,)
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
    # And the plain sequential fold.
    s, o = 1.0, 0.0
    for sk, ok in zip(*(np.asarray(e) for e in elems), strict=True):
        s, o = affine((s, o), (sk, ok))
    np.testing.assert_allclose([got[0][-1], got[1][-1]], [s, o], rtol=1e-12)


def test_vmap_grad_and_empty(rng):
    elems = (jnp.asarray(rng.uniform(0.9, 1.1, (3, 50))), jnp.asarray(rng.normal(size=(3, 50))))
    batched = jax.jit(jax.vmap(lambda e: prefix.scan(affine, e, IDENTITY)))(elems)
    for i in range(3):
        want = lax.associative_scan(affine, (elems[0][i], elems[1][i]))
        np.testing.assert_allclose(batched[1][i], want[1], rtol=1e-12)

    def last(o):
        return prefix.scan(affine, (elems[0][0], o), IDENTITY)[1][-1]

    # d(last offset)/d(o_k) = prod of the scales after k.
    grad = jax.grad(last)(elems[1][0])
    scales = np.asarray(elems[0][0])
    want = np.array([np.prod(scales[k + 1:]) for k in range(50)])
    np.testing.assert_allclose(grad, want, rtol=1e-12)
    empty = (jnp.zeros(0), jnp.zeros(0))
    assert prefix.scan(affine, empty, IDENTITY)[0].shape == (0,)
    with pytest.raises(ValueError, match="shape"):
        prefix.scan(affine, (jnp.zeros(3), jnp.zeros(4)), IDENTITY)

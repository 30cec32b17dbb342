"""Tests of msjax.ba.robust: kernel values, IRLS weights as derivatives, square-rooted form."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.ba import robust

S = jnp.array([0.0, 1e-9, 0.3, 0.999999, 1.0, 1.000001, 4.0, 100.0, 1e6])


@pytest.mark.parametrize("name", ["huber", "cauchy", None])
def test_weight_is_derivative_and_sqrt_weight_matches(name):
    kernel = robust.get(name)
    k = kernel(S, 1.0)
    # IRLS weight = rho'(s) (1e-9: float64 autodiff vs closed form).
    grad = jax.vmap(jax.grad(lambda s: kernel(s, 1.0).rho))(S)
    np.testing.assert_allclose(k.weight, grad, rtol=1e-9)
    # sqrt_weight² s = rho exactly (1e-12 relative: float64 algebra).
    sw = robust.sqrt_weight(name, S)
    np.testing.assert_allclose(sw**2 * S, k.rho, rtol=1e-12, atol=1e-300)
    # Near zero every kernel is s (value and weight 1), and the square-rooted factor has a
    # finite gradient at exactly 0 (the double-where branch). 2e-9: Cauchy's weight at
    # s = 1e-9 is 1 - 1e-9.
    np.testing.assert_allclose(k.weight[:2], 1.0, rtol=2e-9)
    g0 = jax.grad(lambda s: robust.sqrt_weight(name, s))(0.0)
    assert np.isfinite(g0)


def test_huber_and_cauchy_values():
    c = 2.0
    s = jnp.array([1.0, 4.0, 9.0])
    # Huber: s inside c², 2 c sqrt(s) - c² outside (exact in float64).
    np.testing.assert_allclose(robust.huber(s, c).rho, [1.0, 4.0, 2 * 2 * 3 - 4], rtol=1e-15)
    np.testing.assert_allclose(robust.huber(s, c).weight, [1.0, 1.0, 2 / 3], rtol=1e-15)
    np.testing.assert_allclose(robust.cauchy(s, c).rho, 4 * np.log1p(np.array([1, 4, 9]) / 4))
    np.testing.assert_allclose(robust.cauchy(s, c).weight, 1 / (1 + np.array([1, 4, 9]) / 4))


def test_bad_arguments(unchecked):
    with pytest.raises(ValueError, match="robust"):
        robust.get("tukey")
    with unchecked(), pytest.raises(ValueError, match="scale"):
        robust.huber(S, jnp.ones(2))

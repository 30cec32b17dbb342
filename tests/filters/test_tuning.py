"""Tests of msjax.filters.tuning: gradient vs finite differences, recovery of 10x-off noise."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax import montecarlo
from msjax.filters import eskf, imu, tuning

# A noisy IMU and precise VO, so the white-noise densities shape the innovations: over one
# 0.1 s VO interval the gyro adds 2e-3 * sqrt(0.1) = 6e-4 rad against R's 1e-3 rad, the accel
# ~1e-3 m against R's 1e-3 m (module docstring of tuning: identifiability).
NOISE = imu.ImuNoise(0.02, 2e-3, 1e-3, 1e-4)
TRUE = eskf.NoiseParams.from_imu_noise(NOISE)


def _runs(seed: int, num_runs: int, seconds: float) -> tuning.Batch:
    data = montecarlo.simulate_runs(
        jax.random.key(seed), num_runs=num_runs, seconds=seconds, imu_rate=50.0, vo_rate=10.0,
        noise=NOISE, vo_sigma=(1e-3, 1e-3),
    )  # fmt: skip
    return tuning.as_batch(data)


@pytest.mark.slow  # ~40 s: compiles the gradient of a whole filter run
def test_trajectory_gradient_matches_central_differences():
    batch = _runs(3, 2, 1.0)
    params = eskf.NoiseParams(*(p + 0.3 for p in TRUE))
    grad = jax.jit(jax.grad(tuning.trajectory_loss))(params, batch)
    h = 1e-4
    x0 = jnp.stack([jnp.asarray(p) for p in params])
    shifts = jnp.concatenate([jnp.eye(4) * h, -jnp.eye(4) * h])
    losses = jax.jit(jax.vmap(lambda d: tuning.trajectory_loss(
        eskf.NoiseParams(*(x0 + d)), batch)))(shifts)  # fmt: skip
    fd = (losses[:4] - losses[4:]) / (2 * h)
    g = np.array([float(x) for x in grad])
    # Central differences have O(h²) = 1e-8 relative truncation error on this smooth loss and
    # rounding ~eps * |L| / h ~ 1e-11 relative: rtol 1e-4 (the acceptance criterion) is loose;
    # atol covers a component that is near zero.
    np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-4, atol=1e-6 * np.max(np.abs(g)))
    assert np.all(np.abs(g) > 0)  # every parameter reaches the loss


@pytest.mark.slow  # ~90 s: compiles and runs an Adam fit through the filter
def test_fit_recovers_white_noise_densities_from_10x_off():
    training = _runs(0, 4, 4.0)
    held_out = _runs(1, 4, 4.0)
    ten = math.log(10.0)
    start = eskf.NoiseParams(TRUE[0] + ten, TRUE[1] - ten, TRUE[2] + ten, TRUE[3] - ten)
    params, history = tuning.fit(start, training, loss="nll", steps=40, learning_rate=0.15)
    ratio = [float(jnp.exp(a - b)) for a, b in zip(params, TRUE, strict=True)]
    # Identifiable: the white-noise densities (accel, gyro) within 30% (acceptance criterion).
    # The bias random walks do not shape 4 s of innovations; they are not asserted.
    assert abs(ratio[0] - 1.0) < 0.3, ratio
    assert abs(ratio[1] - 1.0) < 0.3, ratio
    assert history.loss.shape == (40,) and float(history.loss[-1]) < float(history.loss[0])
    fitted = tuning.evaluate(params, held_out)
    initial = tuning.evaluate(start, held_out)
    truth = tuning.evaluate(TRUE, held_out)
    # On held-out runs the fit beats the start and comes within 0.05 nats per update of the
    # simulator's parameters (a 30% density error costs ~0.1 nats per update here).
    assert float(fitted["nll"]) < float(initial["nll"])
    assert float(fitted["nll"]) < float(truth["nll"]) + 0.05


def test_bad_arguments():
    batch = _runs(0, 1, 0.4)
    with pytest.raises(ValueError, match="loss must be one of"):
        tuning.fit(TRUE, batch, loss="mse", steps=1)
    with pytest.raises(ValueError, match="steps"):
        tuning.fit(TRUE, batch, steps=0)
    with pytest.raises(ValueError, match="empty list"):
        tuning.as_batch([])
    with pytest.raises(ValueError, match="truth positions"):
        tuning.as_batch((batch.inputs, batch.initial, jnp.zeros((3, 3))))

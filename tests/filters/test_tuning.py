"""Tests of msjax.filters.tuning: gradient vs finite differences, recovery of 10x-off noise."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.filters import eskf, imu, tuning
from msjax.studies import montecarlo

STEPS = 20  # L-BFGS steps (line-searched); Adam needs > 50 for the bias walks

# A noisy IMU and precise VO, so the white-noise densities shape the innovations: over one
# 0.1 s VO interval the gyro adds 2e-3 * sqrt(0.1) = 6e-4 rad against R's 1e-3 rad, the accel
# ~1e-3 m against R's 1e-3 m (module docstring of tuning: identifiability).
NOISE = imu.ImuNoise(0.02, 2e-3, 1e-3, 1e-4)
TRUE = eskf.NoiseParams.from_imu_noise(NOISE)
# Bias random walks 10x larger: over 30 s runs the bias wander reaches the scale of R, so all
# four densities are identifiable (`tuning.identifiability` on 8 such runs: Cramér-Rao standard
# deviations of the log densities ~0.03, 0.03, 0.12, 0.08; on 4 s runs the walks get ~4).
NOISE_WALK = imu.ImuNoise(0.02, 2e-3, 1e-2, 1e-3)
TRUE_WALK = eskf.NoiseParams.from_imu_noise(NOISE_WALK)


def _runs(seed: int, num_runs: int, seconds: float, noise=NOISE) -> tuning.Batch:
    data = montecarlo.simulate_runs(
        jax.random.key(seed), num_runs=num_runs, seconds=seconds, imu_rate=50.0, vo_rate=10.0,
        noise=noise, vo_sigma=(1e-3, 1e-3),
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


@pytest.mark.slow  # ~2-3 min: compiles and runs an L-BFGS fit through the filter
def test_fit_recovers_all_four_densities_from_10x_off(tmp_path):
    training = _runs(0, 8, 30.0, NOISE_WALK)
    held_out = _runs(1, 8, 30.0, NOISE_WALK)
    ten = math.log(10.0)
    start = eskf.NoiseParams(*(t + s * ten for t, s in zip(TRUE_WALK, (1, -1, 1, -1), strict=True)))
    params, history = tuning.fit(start, training, loss="nll", steps=STEPS, optimizer="lbfgs")
    ratio = [float(jnp.exp(a - b)) for a, b in zip(params, TRUE_WALK, strict=True)]
    # Acceptance: every density within 30% of the simulator's (the Cramér-Rao deviations above
    # are 3-12%, so 30% is 2.5 of them for the worst-determined, the accel bias walk).
    np.testing.assert_array_less(np.abs(np.array(ratio) - 1.0), 0.3, err_msg=str(ratio))
    assert history.loss.shape == (STEPS,) and float(history.loss[-1]) < float(history.loss[0])
    fitted = tuning.evaluate(params, held_out)
    initial = tuning.evaluate(start, held_out)
    truth = tuning.evaluate(TRUE_WALK, held_out)
    # On held-out runs the fit beats the start and comes within 0.02 nats per update of the
    # simulator's parameters.
    assert float(fitted["nll"]) < float(initial["nll"])
    assert float(fitted["nll"]) < float(truth["nll"]) + 0.02
    # The fit goes back into the pipeline's parameters (`run_sequence(params=)`, `msjax run
    # --params FILE`) unchanged, through the parameter file.
    from msjax.vio import params as vp

    vio = vp.make(imu.MTI_G_710, (0.1,) * 6).replace(imu_noise=params)
    back = vp.load(vp.save(tmp_path / "fitted.eqx", vio))
    for a, b in zip(back.imu_noise, params, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # ~90 s: compiles a Hessian through the filter
def test_identifiability_is_the_hessian_of_the_summed_nll():
    batch = _runs(0, 4, 4.0)  # the runs the module docstring quotes
    ident = tuning.identifiability(TRUE, batch)
    info = np.asarray(ident.information)

    def total(v):
        t, _ = jax.vmap(tuning._run_nll, in_axes=(None, 0, 0, None))(
            eskf.NoiseParams(*v), batch.inputs, batch.initial, tuning.RelativePose()
        )
        return jnp.sum(t)

    x0 = jnp.stack([jnp.asarray(p) for p in TRUE])
    dirs = jnp.array([[1.0, 0.0, 0.0, 0.0], [0.5, -0.5, 0.5, 0.5]])
    h = 1e-3
    points = jnp.concatenate([x0[None] + h * dirs, x0[None], x0[None] - h * dirs])
    vals = np.asarray(jax.jit(jax.vmap(total))(points))
    second = (vals[:2] - 2.0 * vals[2] + vals[3:]) / h**2
    # Second central differences of the value: O(h²) = 1e-6 relative truncation, rounding
    # ~eps |L| / h² ~ 1e-8 relative; rtol 1e-4.
    quad = np.einsum("ki,ij,kj->k", np.asarray(dirs), info, np.asarray(dirs))
    np.testing.assert_allclose(quad, second, rtol=1e-4)
    np.testing.assert_allclose(info, info.T, rtol=0, atol=1e-12 * np.abs(info).max())
    np.testing.assert_allclose(
        np.asarray(ident.std), np.sqrt(np.diag(np.linalg.inv(info))), rtol=1e-9
    )
    # Four runs of 4 s: the white noise is determined (Cramér-Rao ~0.1), the bias walks are
    # not (~4, i.e. a factor e^4 either way).
    assert np.all(np.asarray(ident.std[:2]) < 0.3), ident.std
    assert np.all(np.asarray(ident.std[2:]) > 1.0), ident.std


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

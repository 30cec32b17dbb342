"""Tests of `msjax.filters.inputs`: the one builder of the filter's inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.filters import eskf, inputs
from msjax.filters.measurements import Position
from msjax.filters.state import make_state

T = np.arange(6) * 0.01
GYRO = np.zeros((6, 3))
ACCEL = np.tile([0.0, 0.0, 9.81], (6, 1))


def test_make_inputs_checks_timestamps_and_rows_at_the_boundary(unchecked):
    z, r = np.zeros((1, 3)), np.eye(3)[None]
    out = inputs.make_inputs(T, GYRO, ACCEL, step=np.array([2]), z=z, z_cov=r)
    assert out.dt.shape == (5,) and np.allclose(np.asarray(out.dt), 0.01)
    assert np.asarray(out.has_measurement).tolist() == [False, False, True, False, False]
    assert np.asarray(out.clone_after).tolist() == [False, False, True, False, False]
    for bad, message in (
        (np.array([0.0, 0.01, 0.01, 0.03, 0.04, 0.05]), "duplicated at index 2"),
        (np.array([0.0, 0.01, 0.02, 0.015, 0.04, 0.05]), "decreasing at index 3"),
        (np.array([0.0, 0.01, np.nan, 0.03, 0.04, 0.05]), r"timestamps\[2\] is not finite"),
    ):
        with unchecked(), pytest.raises(ValueError, match=message):
            inputs.make_inputs(bad, GYRO, ACCEL, measurement_dim=3)
    with unchecked(), pytest.raises(ValueError, match="step 5 outside the 5 steps"):
        inputs.make_inputs(T, GYRO, ACCEL, step=np.array([5]), z=z, z_cov=r)
    with unchecked(), pytest.raises(ValueError, match="step -1 outside"):
        inputs.make_inputs(T, GYRO, ACCEL, step=np.array([-1]), z=z, z_cov=r)
    with unchecked(), pytest.raises(ValueError, match="two measurement rows at step 2"):
        inputs.make_inputs(T, GYRO, ACCEL, step=np.array([2, 2]), z=np.zeros((2, 3)),
                           z_cov=np.stack([np.eye(3)] * 2))  # fmt: skip
    with unchecked(), pytest.raises(ValueError, match="gyro and accel"):
        inputs.make_inputs(T, GYRO[:4], ACCEL, measurement_dim=3)
    with unchecked(), pytest.raises(ValueError, match="measurement_dim"):
        inputs.make_inputs(T, GYRO, ACCEL)
    with unchecked(), pytest.raises(ValueError, match="z_cov"):
        inputs.make_inputs(T, GYRO, ACCEL, step=np.array([2]), z=z, z_cov=np.eye(2)[None])


def test_slots_masks_and_clones():
    z = np.arange(12.0).reshape(2, 2, 3)
    r = np.broadcast_to(2.0 * np.eye(3), (2, 2, 3, 3))
    mask = np.array([[False, True], [True, False]])
    out = inputs.make_inputs(T, GYRO, ACCEL, step=np.array([1, 3]), z=z, z_cov=r, mask=mask)
    assert np.asarray(out.has_measurement).tolist() == [
        [False, False], [False, True], [False, False], [True, False], [False, False]]  # fmt: skip
    assert np.asarray(out.clone_after).tolist() == [False, True, False, True, False]
    # A masked-off slot holds z = 0 and R = I, not the row's values.
    np.testing.assert_array_equal(np.asarray(out.z[1]), [np.zeros(3), z[0, 1]])
    np.testing.assert_array_equal(np.asarray(out.z_cov[3, 1]), np.eye(3))
    np.testing.assert_array_equal(np.asarray(out.z_cov[3, 0]), r[1, 0])
    never = inputs.make_inputs(T, GYRO, ACCEL, step=np.array([1, 3]), z=z, z_cov=r, clone=False)
    assert not np.any(np.asarray(never.clone_after))


def test_scatter_drops_padding_rows_and_passes_gradients_to_used_rows_only():
    """Rows with step >= n are padding; d(inputs)/d(rows) is the scatter, masked rows get 0."""
    dt, g, a = np.diff(T), GYRO[:-1], ACCEL[:-1]
    step = jnp.array([1, 3, 5])  # the last row is padding (n = 5 steps)
    mask = jnp.array([True, False, True])  # row 1 is masked off
    z = jnp.arange(9.0).reshape(3, 3)
    cov = jnp.broadcast_to(1e-4 * jnp.eye(3), (3, 3, 3))
    w_z = jnp.arange(15.0).reshape(5, 3)  # a weight per step and component
    w_c = jnp.arange(45.0).reshape(5, 3, 3)

    def weighted(z, z_cov):
        built = inputs.scatter(dt, g, a, step, z, z_cov, mask)
        return jnp.sum(built.z * w_z) + jnp.sum(built.z_cov * w_c)

    built = jax.jit(inputs.scatter)(dt, g, a, step, z, cov, mask)
    assert np.asarray(built.has_measurement).tolist() == [False, True, False, False, False]
    gz, gc = jax.jit(jax.grad(weighted, argnums=(0, 1)))(z, cov)
    np.testing.assert_array_equal(gz, np.stack([w_z[1], np.zeros(3), np.zeros(3)]))
    np.testing.assert_array_equal(gc, np.stack([w_c[1], np.zeros((3, 3)), np.zeros((3, 3))]))


@pytest.mark.slow
def test_the_filter_is_differentiable_through_scatter():
    """Gradients of the filter's estimate reach the measured rows and not the padding."""
    model = Position()
    dt, g, a = np.diff(T), GYRO[:-1], ACCEL[:-1]
    x0 = eskf.initial_state(
        make_state(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0])), jnp.full(18, 0.1)
    )
    params = eskf.NoiseParams(*(jnp.log(jnp.asarray(1e-2)),) * 4)
    step = jnp.array([1, 3, 5])  # the last row is padding (n = 5 steps)
    z = jnp.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0], [7.0, 7.0, 7.0]])

    def final_x(z, z_cov):
        built = inputs.scatter(dt, g, a, step, z, z_cov)
        return eskf.run(params, built, x0, model=model).final.nominal.position[0]

    cov = jnp.broadcast_to(1e-4 * jnp.eye(3), (3, 3, 3))
    built = jax.jit(inputs.scatter)(dt, g, a, step, z, cov)
    assert np.asarray(built.has_measurement).tolist() == [False, True, False, True, False]
    gz, gr = jax.jit(jax.grad(final_x, argnums=(0, 1)))(z, cov)  # one compilation
    assert np.all(np.isfinite(gz)) and np.all(np.isfinite(gr))
    assert abs(float(gz[0, 0])) > 0 and abs(float(gz[1, 0])) > 0
    assert float(jnp.max(jnp.abs(gz[2]))) == 0.0 and float(jnp.max(jnp.abs(gr[2]))) == 0.0

"""The data world's IMU against the INS (issue "Data world" acceptance).

Noise-free IMU samples of a synthetic trajectory, integrated with the INS equations of DESIGN
§4 from the true initial state, reproduce the ground truth: the position error after 30 s falls
at the integrator's order as the IMU rate doubles, and RK4 at 200 Hz is below 1 mm.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.data import trajectories
from msjax.filters import imu, ins, state

DURATION = 30.0
RATES = (100, 200, 400)
INTEGRATE = {
    m: jax.jit(lambda x, g, a, dt, m=m: ins.integrate(x, g, a, dt, method=m))
    for m in ("euler", "rk4")
}


@pytest.fixture(scope="module")
def final_errors():
    errors = {}
    for rate in RATES:
        t = np.arange(int(DURATION * rate) + 1) / rate
        kin = trajectories.kinematics("traj2", t)  # the figure-eight: the most turning
        meas = imu.ideal_measurements(kin)
        x0 = state.make_state(kin.positions[0], kin.quaternions[0], velocity=kin.velocities[0])
        dt = jnp.diff(jnp.asarray(t))
        for method, run in INTEGRATE.items():
            xs = run(x0, meas.gyro[:-1], meas.accel[:-1], dt)
            errors[method, rate] = float(
                np.linalg.norm(np.asarray(xs.position[-1]) - np.asarray(kin.positions[-1]))
            )
    return errors


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
@pytest.mark.parametrize("method, low, high", [("euler", 1.8, 2.2), ("rk4", 10.0, 22.0)])
def test_error_falls_at_the_integrator_order(final_errors, method, low, high):
    # First order halves the error per doubled rate; fourth order divides it by 16. The bands
    # exclude the neighbouring orders (4 for second order, 8 for third).
    for coarse, fine in zip(RATES[:-1], RATES[1:], strict=True):
        ratio = final_errors[method, coarse] / final_errors[method, fine]
        assert low < ratio < high, (method, coarse, ratio, final_errors)


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_rk4_at_200_hz_below_a_millimetre(final_errors):
    assert final_errors["rk4", 200] < 1e-3, final_errors
    assert final_errors["euler", 200] > 100 * final_errors["rk4", 200]  # the test can tell

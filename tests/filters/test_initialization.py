"""Tests of msjax.filters.initialization (issue 18 item 1): the start state without ground truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.data import trajectories
from msjax.errors import InputError
from msjax.filters import imu, initialization
from msjax.geometry import quaternion

RATE, EVERY = 200.0, 10  # IMU Hz; a frame every 10 samples (20 Hz)


@pytest.fixture(scope="module")
def moving_start():
    """2 s of traj2 (it moves from t = 0) at 200 Hz, ideal IMU plus a gyro bias, and the body
    poses seen in a VO frame: the world turned by an arbitrary rotation and shifted."""
    t = np.arange(int(2.0 * RATE) + 1) / RATE
    kin = trajectories.kinematics("traj2", t)
    meas = imu.ideal_measurements(kin)
    bias = np.array([0.01, -0.02, 0.015])
    r_wb = np.asarray(quaternion.to_matrix(np.asarray(kin.quaternions)))
    r_vw = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    idx = np.arange(0, t.size, EVERY)
    r_vb = np.einsum("ij,kjl->kil", r_vw, r_wb[idx])
    p_vb = np.asarray(kin.positions)[idx] @ r_vw.T + [5.0, -3.0, 1.0]
    return dict(t=t, kin=kin, gyro=np.asarray(meas.gyro) + bias, accel=np.asarray(meas.accel),
                bias=bias, r_wb=r_wb, r_vb=r_vb, p_vb=p_vb, idx=idx)  # fmt: skip


@pytest.mark.slow  # 25 s: the kinematics' jacfwd and the vmapped preintegration compile
def test_recovers_gravity_velocity_and_gyro_bias(moving_start):
    m = moving_start
    init = initialization.visual_inertial(m["r_vb"], m["p_vb"], m["idx"], m["t"], m["gyro"],
                                          m["accel"])  # fmt: skip
    # Observed: bias error 8e-5 rad/s, tilt 1e-5 rad, body velocity 4e-5 m/s, |g| misfit
    # 1e-4 m/s², rotation residual 9e-6 rad (the Euler preintegration's discretisation at
    # 200 Hz); the bounds leave a margin.
    np.testing.assert_allclose(init.gyro_bias, m["bias"], atol=2e-4)
    r0 = np.asarray(quaternion.to_matrix(np.asarray(init.nominal.quaternion)))
    down = np.array([0.0, 0.0, -1.0])
    tilt = np.arccos(np.clip((r0.T @ down) @ (m["r_wb"][0].T @ down), -1, 1))
    assert tilt < 1e-3
    v_true = np.asarray(m["kin"].velocities)[0]
    body_v = r0.T @ np.asarray(init.nominal.velocity)
    np.testing.assert_allclose(body_v, m["r_wb"][0].T @ v_true, atol=1e-2)
    assert np.linalg.norm(v_true) > 0.5  # it does move from the start
    np.testing.assert_allclose(init.world_from_vo @ init.gravity_vo, [0, 0, -9.81], atol=1e-12)
    assert init.gravity_misfit < 0.05 and init.rotation_residual < 1e-3
    np.testing.assert_allclose(np.asarray(init.nominal.gyro_bias), init.gyro_bias)


def test_refuses_too_few_frames_and_bad_indices():
    t, w = np.arange(31) / RATE, np.zeros((31, 3))
    r, p = np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3))
    with pytest.raises(InputError, match="K >= 3"):
        initialization.visual_inertial(r[:2], p[:2], np.array([0, 10]), t, w, w)
    with pytest.raises(InputError, match="increase"):
        initialization.visual_inertial(r, p, np.array([0, 20, 10]), t, w, w)
    with pytest.raises(InputError, match="increase"):
        initialization.visual_inertial(r, p, np.array([0, 10, 40]), t, w, w)

"""The preset trajectories of msjax.data.trajectories: derivatives, rotations, closed-form curves.

`tests/data/test_synthetic.py` checks the whole default duration of every preset at dt = 5 ms
(speed, room clearance, heading). Here a few random instants are checked more tightly: central
differences at h = 1e-4 s, the quaternion kinematics `q̇ = ½ q ⊗ (0, w)` (body-frame `w`), and
the documented closed-form curves. Every call goes through the one compiled chunk of 4096
samples, whatever the preset and the length.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from msjax.data import trajectories

H = 1e-4  # finite-difference step, s
N_TIMES = 12


def _stencil(times):
    """Times t - H, t, t + H for each t, flattened (one kinematics call)."""
    return (np.asarray(times)[:, None] + np.array([-H, 0.0, H])[None, :]).reshape(-1)


def _by_offset(x):
    x = np.asarray(x)
    return x.reshape(-1, 3, *x.shape[1:]).swapaxes(0, 1)  # (3 offsets, times, ...)


def _quat_mul(a, b):
    """Hamilton product of [w, x, y, z] quaternions (numpy reference)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)  # fmt: skip


@pytest.mark.parametrize("name", sorted(trajectories.PRESETS))
def test_derivatives_by_central_differences_and_quaternion_kinematics(name, rng):
    duration = trajectories.default_duration(name)
    times = np.sort(rng.uniform(H, duration - H, N_TIMES))
    k = trajectories.kinematics(name, _stencil(times))
    assert k.positions.dtype == np.float64 and k.quaternions.shape == (3 * N_TIMES, 4)
    q = np.asarray(k.quaternions)
    # Unit quaternions (from rotation matrices): 1e-12 is a few float64 ulps.
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    p, v, a, w = (_by_offset(x) for x in (k.positions, k.velocities, k.accelerations,
                                          k.angular_velocities))  # fmt: skip
    qs = _by_offset(q)
    # Central differences: truncation H^2/6 |x'''| <= 2e-9 for |x'''| <= 1 (m/s^3, m/s^4 on these
    # slow curves), rounding 1e-16 * |x| / H <= 1e-11: 1e-7 leaves a wide margin, yet a wrong
    # factor (e.g. phase rate or a dropped chain-rule term) shows at >= 1e-3.
    np.testing.assert_allclose((p[2] - p[0]) / (2 * H), v[1], atol=1e-7)
    np.testing.assert_allclose((v[2] - v[0]) / (2 * H), a[1], atol=1e-7)
    # Quaternion kinematics with the body-frame rate: q̇ = ½ q ⊗ (0, w). q(t ± H) of one
    # instant are on the same hemisphere (H w << 1) unless from_matrix flips the sign.
    sign = np.sign(np.sum(qs[0] * qs[2], axis=1))
    q_dot = (sign[:, None] * qs[2] - qs[0]) / (2 * H)
    w_quat = np.concatenate([np.zeros((N_TIMES, 1)), w[1]], axis=1)
    want = 0.5 * _quat_mul(qs[1], w_quat)
    # Match the signs of q(t) and q(t + H) too, then the same 1e-7 bound as above (|q'''| ~ w^3).
    sign1 = np.sign(np.sum(qs[1] * qs[2], axis=1))
    np.testing.assert_allclose(sign1[:, None] * q_dot, want, atol=1e-7)


def test_traj1_and_traj4_follow_their_documented_curves(rng):
    # traj1: the ellipse (a cos phi, b sin phi), traj4: the 1:3 Lissajous (a cos phi, b sin 3 phi),
    # phi = 2 pi laps t / duration; height 0.25 m plus a bounce of at most 6 mm.
    for name, m in (("traj1", 1.0), ("traj4", 3.0)):
        pre = trajectories.PRESETS[name]
        t = rng.uniform(0.0, pre.duration, N_TIMES)
        omega = 2 * np.pi * pre.laps / pre.duration
        phi = omega * t
        k = trajectories.kinematics(name, t)
        p, v = np.asarray(k.positions), np.asarray(k.velocities)
        np.testing.assert_allclose(p[:, 0], pre.a * np.cos(phi), atol=1e-12)
        np.testing.assert_allclose(p[:, 1], pre.b * np.sin(m * phi), atol=1e-12)
        assert np.all(np.abs(p[:, 2] - trajectories.BODY_HEIGHT) <= 0.006)
        np.testing.assert_allclose(v[:, 0], -pre.a * omega * np.sin(phi), atol=1e-12)
        np.testing.assert_allclose(v[:, 1], pre.b * m * omega * np.cos(m * phi), atol=1e-12)
        # The yaw follows the planar velocity; roll and pitch stay small (< 2 deg).
        yaw, pitch, roll = Rotation.from_quat(np.asarray(k.quaternions),
                                              scalar_first=True).as_euler("ZYX").T  # fmt: skip
        heading = np.arctan2(v[:, 1], v[:, 0])
        np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - heading))), 0.0, atol=1e-9)
        assert np.all(np.abs(roll) < 0.035) and np.all(np.abs(pitch) < 0.035)


@pytest.mark.parametrize("name", sorted(trajectories.PRESETS))
def test_whole_laps_close_the_planar_loop(name):
    # Every preset runs a whole number of laps: at t = 0 and t = duration the planar position,
    # velocity and yaw agree (the height bounce and roll/pitch have unrelated periods).
    pre = trajectories.PRESETS[name]
    per_lap = pre.duration / pre.laps
    k = trajectories.kinematics(name, np.array([0.0, per_lap, pre.duration]))
    p, v = np.asarray(k.positions), np.asarray(k.velocities)
    yaw = Rotation.from_quat(np.asarray(k.quaternions), scalar_first=True).as_euler("ZYX")[:, 0]
    for i in (1, 2):
        np.testing.assert_allclose(p[i, :2], p[0, :2], atol=1e-9)
        np.testing.assert_allclose(v[i, :2], v[0, :2], atol=1e-9)
        np.testing.assert_allclose(np.angle(np.exp(1j * (yaw[i] - yaw[0]))), 0.0, atol=1e-9)


def test_samples_do_not_depend_on_the_batch_or_its_chunking():
    # 4097 samples take two padded chunks; a sample is the same alone or in the long batch.
    t = np.linspace(0.0, 60.0, 4097)
    long = trajectories.kinematics("traj2", t)
    picks = [0, 4095, 4096]
    short = trajectories.kinematics("traj2", t[picks])
    for name, x, y in zip(long._fields, long, short, strict=True):
        assert np.asarray(x).shape[0] == 4097
        np.testing.assert_allclose(np.asarray(x)[picks], np.asarray(y), atol=1e-12, err_msg=name)


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match=r"unknown trajectory preset 'traj5'; valid: \['traj1'"):
        trajectories.kinematics("traj5", np.zeros(1))
    with pytest.raises(ValueError, match="unknown trajectory preset 'loop'"):
        trajectories.default_duration("loop")


def test_static_start_stands_still_then_eases_into_the_preset():
    # Issue 18 item 1: a static start for tests of the self-initialisation. At rest the body
    # holds the preset's t = 0 pose with zero velocity, acceleration and rate; after the ramp it
    # is the preset RAMP/2 s later; central differences hold across the ramp (no jump), and
    # static_start = 0 gives the preset bit for bit.
    rest, ramp = 1.0, trajectories.RAMP
    t = np.array([0.0, 0.5, 0.99, rest + 0.3 * ramp, rest + 0.8 * ramp, rest + ramp + 0.7])
    k = trajectories.kinematics("traj2", _stencil(t), static_start=rest)
    p, v, a, w = (_by_offset(x) for x in (k.positions, k.velocities, k.accelerations,
                                          k.angular_velocities))  # fmt: skip
    start = trajectories.kinematics("traj2", np.zeros(1))
    np.testing.assert_array_equal(p[1][:3], np.broadcast_to(start.positions, (3, 3)))
    for x in (v[1][:3], a[1][:3], w[1][:3]):
        np.testing.assert_array_equal(x, 0.0)
    np.testing.assert_allclose((p[2] - p[0]) / (2 * H), v[1], atol=1e-7)
    np.testing.assert_allclose((v[2] - v[0]) / (2 * H), a[1], atol=1e-6)
    assert 0.0 < np.linalg.norm(v[1][3]) < np.linalg.norm(v[1][4])  # speeding up on the ramp
    late = trajectories.kinematics("traj2", np.array([t[-1] - rest - 0.5 * ramp]))
    np.testing.assert_allclose(p[1][-1], np.asarray(late.positions)[0], atol=1e-12)
    np.testing.assert_allclose(v[1][-1], np.asarray(late.velocities)[0], atol=1e-12)
    plain = trajectories.kinematics("traj2", t)
    same = trajectories.kinematics("traj2", t, static_start=0.0)
    for x, y in zip(plain, same, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="static_start"):
        trajectories.kinematics("traj2", t, static_start=-1.0)

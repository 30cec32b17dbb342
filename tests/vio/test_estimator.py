"""The online estimator (`msjax.vio.estimator`, issue 18 item 4): fed IMU samples and frames one
at a time, it reproduces the batch EKF of `pipeline.run_sequence` (`fusion.run_filter`)."""

import numpy as np
import pytest

from msjax.data import Frame, synthetic
from msjax.errors import InputError
from msjax.vio import params as vp
from msjax.vio import pipeline
from msjax.vio.estimator import Estimator, FrameEstimate
from msjax.vio.frames import initial_nominal, prepare

FRAMES = 12


def _feed(est, seq, fr, frames):
    """IMU samples up to each frame, then the frame; the estimates after frames 1..N-1."""
    t_imu = np.asarray(seq.imu.timestamps)
    gyro, accel = np.asarray(seq.imu.gyro), np.asarray(seq.imu.accel)
    i, out = 0, []
    for k in range(frames):
        t = fr.times[k]
        while i < t_imu.size and t_imu[i] <= t + 1e-6:
            est.add_imu(t_imu[i], gyro[i], accel[i])
            i += 1
        res = est.add_frame(t, seq.frame(k, est.frontend.cameras))
        assert (res is None) == (k == 0)
        out += [] if res is None else [res]
    return out


@pytest.mark.slow  # renders 12 frames at 640x480 and compiles the one-pair back-end
def test_online_estimates_equal_the_batch_filter():
    seq = synthetic.sequence("traj1-none-empty", duration=1.0)
    batch = pipeline.run_sequence(seq, ["visible"], frames=FRAMES, progress=False)
    ekf = batch["trajectories"]["visible"]["ekf"]
    fr = prepare(seq, "visible_left", FRAMES)
    est = Estimator(seq.rig, "visible", params=vp.for_sequence(seq), start=initial_nominal(fr),
                    start_time=fr.times[0])  # fmt: skip
    out = _feed(est, seq, fr, FRAMES)
    assert all(isinstance(o, FrameEstimate) for o in out) and len(out) == FRAMES - 1
    # Observed: 2e-16 in position and quaternion (the same functions, one interval at a time).
    np.testing.assert_allclose([o.position for o in out], ekf.positions[1:], atol=1e-9)
    q = np.array([o.quaternion for o in out])
    np.testing.assert_allclose(np.abs(np.sum(q * ekf.quaternions[1:], axis=1)), 1.0, atol=1e-9)
    counts = batch["results"]["visible"]["ekf"]["counts"]
    assert sum(o.accepted for o in out) == counts["used"][0]
    assert sum(o.measured for o in out) == counts["given"][0] == FRAMES - 1
    for o in out:
        assert o.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(o.covariance) > 0)
        assert set(o.timing) == {"frontend", "backend", "filter"}


def test_bad_input_is_refused_with_one_line():
    seq = synthetic.sequence("traj1-none-empty", duration=1.0, cache=False)
    fr = prepare(seq, "visible_left", 3)
    make = dict(params=vp.for_sequence(seq), start=initial_nominal(fr), start_time=fr.times[0])
    with pytest.raises(InputError, match="measuring configurations"):
        Estimator(seq.rig, "union", **make)
    with pytest.raises(InputError, match="needs its frame interval dt"):
        Estimator(seq.rig, "visible", vo_options={"max_speed": 2.0}, **make)
    est = Estimator(seq.rig, "visible", **make)
    est.add_imu(0.0, np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="in time order"):
        est.add_imu(0.0, np.zeros(3), np.zeros(3))
    # Checked before any image is looked at: frames without images do.
    with pytest.raises(InputError, match="the first frame is at"):
        est.add_frame(0.5, Frame(0, {}))
    assert est.add_frame(fr.times[0], Frame(0, {})) is None
    with pytest.raises(InputError, match="no IMU sample within"):  # the IMU has not reached it
        est.add_frame(fr.times[1], Frame(1, {}))


@pytest.mark.slow  # renders 2.5 s of frames at 320x240
@pytest.mark.parametrize("rest", [0.0, 1.0], ids=["moving", "at-rest"])
def test_online_self_initialisation_equals_the_batch_run_without_groundtruth(rest):
    # start=None: the estimator finds its start as the batch path does without ground truth
    # (moving: once a frame past the 2 s window arrives; at rest: after 5 still pairs) and
    # then gives every frame's estimate, equal to the batch EKF's.
    import dataclasses

    from msjax.vio import selfinit

    seq = synthetic.sequence("traj1-none-empty", duration=2.5, resolution=(320, 240),
                             static_start=rest)  # fmt: skip
    n = len(seq.cameras["visible_left"].timestamps)
    batch = pipeline.run_sequence(dataclasses.replace(seq, groundtruth=None), ["visible"],
                                  progress=False)  # fmt: skip
    ekf = batch["trajectories"]["visible"]["ekf"]
    fr = prepare(seq, "visible_left")
    params = vp.for_sequence(seq).replace(initial_sigma=selfinit.INITIAL_SIGMA)
    est = Estimator(seq.rig, "visible", params=params, start=None, start_time=fr.times[0])
    t_imu = np.asarray(seq.imu.timestamps)
    gyro, accel = np.asarray(seq.imu.gyro), np.asarray(seq.imu.accel)
    i, first = 0, None
    for k in range(n):
        while i < t_imu.size and t_imu[i] <= fr.times[k] + 1e-6:
            est.add_imu(t_imu[i], gyro[i], accel[i])
            i += 1
        if est.add_frame(fr.times[k], seq.frame(k, est.frontend.cameras)) is not None:
            first = k if first is None else first
    assert est.init is not None
    assert est.init.method == batch["init"]["visible"]["method"]
    assert est.init.method == ("static" if rest else "visual-inertial")
    assert first == (selfinit.REST_FRAMES if rest else 41)  # 20 Hz: the frame after 2 s
    assert len(est.history) == n - 1
    np.testing.assert_allclose([o.position for o in est.history], ekf.positions[1:], atol=1e-9)

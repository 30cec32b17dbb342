"""Runs without ground truth whose filter initialises itself (issue 18 item 1), through
`msjax.vio.pipeline.run_sequence` and `msjax.vio.selfinit`.

The VO is simulated (`measure=`: the exact body motions between the ground-truth frames), so
nothing is rendered; the ground truth is used only to make those motions and to score here.
A moving start (traj1 moves from t = 0) takes the visual-inertial alignment, a start at rest
(`synthetic.sequence(static_start=...)`) the static one.
"""

import dataclasses

import numpy as np
import pytest

from msjax.data import synthetic
from msjax.eval import metrics
from msjax.geometry import quaternion, so3
from msjax.studies import report
from msjax.vio import pipeline as pl
from msjax.vio import selfinit, visual

DURATION = 3.0


def _exact_vo(seq):
    """`measure=` of the exact body motions between the frames (covariance 1e-6)."""
    gt = pl.prepare(seq, "visible_left").groundtruth
    r = np.asarray(quaternion.to_matrix(gt.quaternions))
    p = np.asarray(gt.positions)
    dp = np.einsum("mji,mj->mi", r[:-1], p[1:] - p[:-1])
    dr = np.einsum("mji,mjk->mik", r[:-1], r[1:])
    motions = np.concatenate([dp, np.asarray(so3.log(dr))], axis=1)
    vm = visual.from_body_motions(motions, np.broadcast_to(np.eye(6) * 1e-6, (len(dp), 6, 6)))
    return gt, (lambda config: vm)


def _tilt(q_est, q_true):
    """The angle between the world's down axis seen in two body attitudes (rad)."""
    down = np.array([0.0, 0.0, -1.0])
    a = np.asarray(quaternion.to_matrix(np.asarray(q_est))).T @ down
    b = np.asarray(quaternion.to_matrix(np.asarray(q_true))).T @ down
    return float(np.arccos(np.clip(a @ b, -1.0, 1.0)))


@pytest.fixture(scope="module", params=[0.0, 1.0], ids=["moving", "at-rest"])
def run(request):
    rest = request.param
    seq = synthetic.sequence("traj1-none-empty", duration=DURATION, cache=False,
                             static_start=rest)  # fmt: skip
    gt, measure = _exact_vo(seq)
    out = pl.run_sequence(dataclasses.replace(seq, groundtruth=None), ["visible"],
                          measure=measure, progress=False)  # fmt: skip
    return rest, seq, gt, out


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_the_filter_starts_itself_and_nothing_is_scored(run):
    rest, seq, gt, out = run
    init = out["init"]["visible"]
    assert init["method"] == ("static" if rest else "visual-inertial")
    res = out["results"]["visible"]
    for method in ("ins", "vo", "ekf"):
        assert res[method]["status"] == pl.UNSCORED and res[method]["ate"] is None
    assert set(out["trajectories"]["visible"]) == {"ins", "vo", "ekf"}
    assert out["groundtruth"] is None and report.any_measured(out)
    assert f"self-initialised ({init['method']}" in report.format_table(out)
    assert report.summary(out)["init"] == out["init"]
    # The start: the world is the body at frame 0 turned to gravity; velocity and tilt match
    # the truth. Observed: tilt 5.0e-3 rad both ways, the accelerometer bias over |g| (0.0054
    # rad: a bias no start can tell from the attitude); velocity off by 0.014 m/s moving,
    # exactly 0 at rest.
    ekf = out["trajectories"]["visible"]["ekf"]
    np.testing.assert_array_equal(ekf.positions[0], 0.0)
    truth = seq.groundtruth
    q0 = np.asarray(gt.quaternions)[0]
    bias_tilt = np.linalg.norm(np.asarray(truth.accel_bias)[0]) / 9.81
    assert _tilt(ekf.quaternions[0], q0) < bias_tilt + 1e-3
    r_est = np.asarray(quaternion.to_matrix(np.asarray(ekf.quaternions[0])))
    r_true = np.asarray(quaternion.to_matrix(q0))
    v_body = r_est.T @ np.asarray(init["velocity"])
    np.testing.assert_allclose(v_body, r_true.T @ np.asarray(truth.velocities)[0], atol=0.02)
    if rest:
        np.testing.assert_array_equal(init["velocity"], 0.0)
        assert init["frames"] > selfinit.REST_FRAMES and init["gravity_misfit"] is None


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_the_trajectories_are_the_truth_up_to_position_and_yaw(run):
    # Exact VO: the VO is the ground truth after a 4-DoF (position + yaw) alignment, because
    # the self-initialisation turned it to gravity (error ~ the start's tilt times the path
    # length); the EKF on it is as close, and the INS drifts but stays in the same world.
    # Observed (moving / at rest): VO 1.9 / 1.0 mm, EKF 1.2 / 0.8 mm, INS 12 / 24 mm.
    _, _, gt, out = run
    trajs = out["trajectories"]["visible"]
    ate = {m: float(metrics.ate(gt, t, align="posyaw").stats["rmse"]) for m, t in trajs.items()}
    assert ate["vo"] < 0.005 and ate["ekf"] < 0.005, ate
    assert ate["ins"] < 0.1, ate
    # No alignment at all: the estimates start at the origin, the truth at its own start.
    raw = float(metrics.ate(gt, trajs["vo"], align="none").stats["rmse"])
    assert raw > 1.0


def test_too_few_frames_to_align_leave_the_filter_absent_with_the_reason():
    seq = synthetic.sequence("traj1-none-empty", duration=DURATION, cache=False)
    _, measure = _exact_vo(seq)
    vm = measure("visible")
    one = visual.from_body_motions(vm.z[:1], vm.z_cov[:1])  # two frames: one pair
    out = pl.run_sequence(dataclasses.replace(seq, groundtruth=None), ["visible"], frames=2,
                          measure=lambda c: one, progress=False)  # fmt: skip
    res = out["results"]["visible"]
    assert res["ins"]["status"] == res["ekf"]["status"] == pl.ABSENT_NO_START
    assert res["vo"]["status"] == pl.UNSCORED
    assert "K >= 3" in out["init"]["visible"]["error"]
    assert set(out["trajectories"]["visible"]) == {"vo"}
    assert "no start state" in report.format_table(out)

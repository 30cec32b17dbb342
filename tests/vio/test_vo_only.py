"""VO-only runs (no IMU) and runs without ground truth through `msjax.vio.pipeline.run_sequence`.

The VO is simulated (`measure=`: the exact body motions between the ground-truth frames), so
nothing is rendered and the VO back-end is not compiled; 5 frames of traj1 keep it small.
"""

import dataclasses
import json

import numpy as np
import pytest

from msjax.data import synthetic, tum
from msjax.geometry import quaternion, so3
from msjax.studies import report
from msjax.vio import pipeline as pl
from msjax.vio import visual

FRAMES = 5


@pytest.fixture(scope="module")
def sequence():
    """1 s of traj1 (20 frames, IMU and ground truth); no image is read."""
    return synthetic.sequence("traj1-none-empty", duration=1.0, cache=False)


@pytest.fixture(scope="module")
def truth(sequence):
    """The ground truth at the first FRAMES frames, and its exact body motions."""
    gt = pl.prepare(sequence, "visible_left", FRAMES).groundtruth
    r = np.asarray(quaternion.to_matrix(gt.quaternions))
    p = np.asarray(gt.positions)
    dp = np.einsum("mji,mj->mi", r[:-1], p[1:] - p[:-1])
    dr = np.einsum("mji,mjk->mik", r[:-1], r[1:])
    return gt, np.concatenate([dp, np.asarray(so3.log(dr))], axis=1)


def _measure(motions, ok=None, timing=None):
    cov = np.broadcast_to(np.eye(6) * 1e-6, (motions.shape[0], 6, 6))
    vm = visual.from_body_motions(motions, cov, ok)
    return lambda config: vm._replace(timing=timing or {})


def _run(seq, motions, **kwargs):
    return pl.run_sequence(seq, ["visible"], frames=FRAMES, measure=_measure(motions, **kwargs),
                           progress=False)  # fmt: skip


def test_no_imu_runs_the_vo_alone_from_the_groundtruth_start(sequence, truth):
    gt, motions = truth
    seq = dataclasses.replace(sequence, imu=None)
    out = _run(seq, motions, timing={"frontend_s": 1.5, "backend_s": 0.5})
    res = out["results"]["visible"]
    for method in ("ins", "ekf"):
        assert res[method] == {"ate": None, "rpe": None, "drift_percent": None,
                               "status": pl.ABSENT_NO_IMU}  # fmt: skip
    assert res["vo"]["status"] == "ok" and res["vo"]["ate"]["rmse"] < 1e-9  # exact motions
    assert set(out["trajectories"]["visible"]) == {"vo"}
    vo = out["trajectories"]["visible"]["vo"]
    # The frames are the reference camera's times (truncated); the VO starts at the GT pose.
    np.testing.assert_array_equal(
        vo.timestamps, sequence.cameras["visible_left"].timestamps[:FRAMES]
    )
    np.testing.assert_allclose(vo.positions[0], gt.positions[0], atol=1e-12)
    np.testing.assert_allclose(vo.positions, gt.positions, atol=1e-9)  # float64 chaining
    assert out["timing"]["visible"]["frames_per_second"] == (FRAMES - 1) / 2.0
    assert report.any_measured(out)
    table = report.format_table(out)
    assert table.count(pl.ABSENT_NO_IMU) == 2 and "failed" not in table
    ins, vo, ekf = table.splitlines()[3:6]
    assert ins.split()[-4] == ekf.split()[-4] == "-"  # "VO used" of absent rows
    assert vo.split()[-2:] == [f"{FRAMES - 1}/{FRAMES - 1}", "ok"]
    assert "VO frame pairs per second" in table and "visible 2.00" in table


def test_no_groundtruth_starts_at_the_identity_and_is_unscored(sequence, truth, tmp_path):
    gt, motions = truth
    seq = dataclasses.replace(sequence, imu=None, groundtruth=None)
    out = _run(seq, motions)
    res = out["results"]["visible"]
    assert res["vo"]["status"] == pl.UNSCORED and res["vo"]["ate"] is None
    assert res["vo"]["rpe"] is None and res["vo"]["drift_percent"] is None
    assert res["vo"]["counts"]["slots"][0]["measured"] == FRAMES - 1
    assert res["ins"]["status"] == res["ekf"]["status"] == pl.ABSENT_NO_IMU
    assert out["groundtruth"] is None and out["timing"]["visible"]["frames_per_second"] is None
    vo = out["trajectories"]["visible"]["vo"]
    np.testing.assert_array_equal(vo.positions[0], 0.0)
    np.testing.assert_array_equal(vo.quaternions[0], [1.0, 0.0, 0.0, 0.0])
    # The world is the body at frame 0: the VO is the ground truth seen from its first pose.
    r = np.asarray(quaternion.to_matrix(gt.quaternions))
    rel = np.einsum("ji,nj->ni", r[0], np.asarray(gt.positions) - np.asarray(gt.positions)[0])
    np.testing.assert_allclose(vo.positions, rel, atol=1e-9)
    assert report.any_measured(out)  # an unscored estimate is an estimate, not a failure
    table = report.format_table(out)
    assert pl.UNSCORED in table and "failed" not in table and "no measurements" not in table
    summary = json.loads(report.summary_json(out))
    assert summary["results"]["visible"]["vo"]["status"] == pl.UNSCORED
    written = report.write_outputs(out, tmp_path / "out")
    names = {p.name for p in (tmp_path / "out").iterdir()}
    assert names == {"visible_vo.tum", "visible_top_view.png", "top_view.png", "summary.json"}
    assert len(written) == 4
    back = tum.read_tum(tmp_path / "out" / "visible_vo.tum")
    np.testing.assert_allclose(back.positions, vo.positions, atol=1e-12)
    # Nothing measured: "no measurements", and no estimate at all.
    none = _run(seq, motions, ok=np.zeros(FRAMES - 1, bool))
    assert report.entry_status("vo", none["results"]["visible"]["vo"]) == report.NO_MEASUREMENTS
    assert not report.any_measured(none)

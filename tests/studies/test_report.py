"""Reporting of msjax.studies.report on small hand-made `run_sequence` results.

The statuses a result can carry: "ok", the pipeline's `ABSENT_NO_IMU` / `ABSENT_NO_START` and
`UNSCORED`, "failed: ...", and the report's own `NO_MEASUREMENTS` (derived from the counts).
`tests/vio/test_vo_only.py` and `test_pipeline.py` exercise the same functions on real runs;
here every status, the exact table text and the files of `write_outputs` (plots stubbed) are
checked by hand. Nothing is compiled.
"""

import copy
import json
import math

import numpy as np
import pytest

from msjax.data import tum
from msjax.eval import plots
from msjax.kinematics import Trajectory
from msjax.studies import report
from msjax.vio.pipeline import ABSENT_NO_IMU, ABSENT_NO_START, UNSCORED

FAILED = "failed: ValueError: boom"


def _entry(ate=None, rpe_t=None, rpe_r=None, drift=None, status="ok", counts=None):
    rpe = None if rpe_t is None else {"translation": {"rmse": rpe_t},
                                      "rotation_deg": {"rmse": rpe_r}}  # fmt: skip
    entry = {"ate": None if ate is None else {"rmse": ate}, "rpe": rpe, "drift_percent": drift,
             "status": status}  # fmt: skip
    if counts is not None:
        entry["counts"] = counts
    return entry


def _slots(*measured_pairs):
    return {"slots": [{"measured": m, "pairs": p} for m, p in measured_pairs]}


def _absent(status):
    return _entry(status=status)


def _result():
    """Three configurations: all scored; VO and EKF failed; no IMU (INS/EKF absent)."""
    return {
        "sequence": "seq", "seed": 3, "frames": 12,
        "results": {
            "visible": {
                "ins": _entry(1.23456, 0.01, 0.5, 3.25),
                "vo": _entry(0.5, 0.002, 0.1, 1.5, counts=_slots((7, 9), (0, 9))),
                "ekf": _entry(0.25, 0.0015, 0.05, 0.75, counts={"used": [7, 0]}),
            },
            "thermal": {
                "ekf": _entry(status=FAILED),  # dict order differs from the METHODS order
                "vo": _entry(status=FAILED),
                "ins": _entry(1.23456, 0.01, 0.5, 3.25),
            },
            "union": {
                "ins": _absent(ABSENT_NO_IMU),
                "vo": _entry(status=UNSCORED, counts=_slots((3, 11))),
                "ekf": _absent(ABSENT_NO_START),
            },
        },
        "trajectories": {},  # not part of the summary
        "timing": {"visible": {"frames_per_second": 12.5},
                   "thermal": {"frames_per_second": None}},  # fmt: skip
        "groundtruth": None,
    }


def test_entry_status_marks_estimates_without_measurements():
    ok_vo = _entry(0.5, counts=_slots((0, 9), (0, 4)))
    assert report.entry_status("vo", ok_vo) == report.NO_MEASUREMENTS
    assert report.entry_status("vo", {**ok_vo, "status": UNSCORED}) == report.NO_MEASUREMENTS
    assert report.entry_status("vo", _entry(counts=_slots((0, 9), (1, 4)))) == "ok"
    assert report.entry_status("ekf", _entry(counts={"used": [0, 0]})) == report.NO_MEASUREMENTS
    assert report.entry_status("ekf", _entry(counts={"used": [0, 2]})) == "ok"
    # A failure or an absence stays what it is; without counts nothing is derived; the INS
    # never uses VO measurements.
    assert report.entry_status("vo", _entry(status=FAILED, counts=_slots((0, 9)))) == FAILED
    assert report.entry_status("ekf", _absent(ABSENT_NO_START)) == ABSENT_NO_START
    assert report.entry_status("vo", _entry()) == "ok"
    assert report.entry_status("vo", _entry(counts={})) == "ok"
    assert report.entry_status("ins", _entry(counts={"used": [0]})) == "ok"


def test_any_measured():
    result = _result()
    assert report.any_measured(result)  # visible's VO and EKF
    # Only the unscored VO of "union" left: still an estimate (no ground truth is no failure).
    del result["results"]["visible"]
    assert report.any_measured(result)
    # ... unless it measured nothing.
    result["results"]["union"]["vo"]["counts"] = _slots((0, 11))
    assert not report.any_measured(result)
    # A scored INS alone is no VO/EKF estimate.
    only_ins = {"results": {"c": {"ins": _entry(1.0), "vo": _entry(status=FAILED),
                                  "ekf": _entry(status=FAILED)}}}  # fmt: skip
    assert not report.any_measured(only_ins)
    assert not report.any_measured({"results": {}})


def test_summary_keeps_the_json_part_and_the_reported_statuses():
    result = _result()
    result["results"]["visible"]["ekf"]["counts"] = {"used": [0, 0]}
    before = copy.deepcopy(result)
    out = report.summary(result)
    assert list(out) == list(report.SUMMARY_KEYS)
    assert (out["sequence"], out["seed"], out["frames"]) == ("seq", 3, 12)
    statuses = {c: {m: e["status"] for m, e in by.items()} for c, by in out["results"].items()}
    assert statuses == {
        "visible": {"ins": "ok", "vo": "ok", "ekf": report.NO_MEASUREMENTS},
        "thermal": {"ekf": FAILED, "vo": FAILED, "ins": "ok"},
        "union": {"ins": ABSENT_NO_IMU, "vo": UNSCORED, "ekf": ABSENT_NO_START},
    }
    assert out["results"]["visible"]["vo"]["ate"] == {"rmse": 0.5}  # the rest kept
    assert result == before  # the result itself is not changed


def test_summary_json_is_marked_strict_json(monkeypatch):
    text = report.summary_json(_result())
    assert text.endswith("}\n") and text.startswith("{\n  ")  # indented, one trailing newline
    back = json.loads(text)
    assert back["msjax"]["command"] == "run" and "version" in back["msjax"]
    assert {k: back[k] for k in report.SUMMARY_KEYS} == report.summary(_result())
    bad = _result()
    bad["results"]["visible"]["vo"]["ate"]["rmse"] = math.nan
    with pytest.raises(ValueError, match="JSON"):  # NaN is not JSON: refused, not written
        report.summary_json(bad)


TABLE = """\
seq (seed 3, 12 frames)
config   method  ATE rmse (m)  RPE (m/frame)  RPE (deg/frame)  drift %  VO used  status
-------  ------  ------------  -------------  ---------------  -------  -------  ----------------------------------------------
visible  ins           1.2346        0.01000           0.5000     3.25        -  ok
visible  vo            0.5000        0.00200           0.1000     1.50  7/9+0/9  ok
visible  ekf           0.2500        0.00150           0.0500     0.75  7/9+0/9  ok
thermal  ins           1.2346        0.01000           0.5000     3.25        -  ok
thermal  vo                 -              -                -        -        -  failed: ValueError: boom
thermal  ekf                -              -                -        -        -  failed: ValueError: boom
union    ins                -              -                -        -        -  absent: no IMU
union    vo                 -              -                -        -     3/11  unscored: no ground truth
union    ekf                -              -                -        -        -  absent: the filter could not initialise itself
VO frame pairs per second (front-end + back-end, compilation included): visible 12.50"""  # noqa: E501


def test_format_table_text():
    # Written by hand: each column as wide as its longest cell (the rule under "status" as
    # wide as the longest status, 46 characters), numbers right-aligned, text left-aligned,
    # two spaces between columns, no trailing blanks; rows in the METHODS order; the frame
    # rate line lists the configurations that have one.
    assert report.format_table(_result()).splitlines() == TABLE.splitlines()


def test_format_table_without_timing_or_vo_counts():
    result = _result()
    del result["timing"]
    del result["results"]["visible"]["vo"]["counts"]
    lines = report.format_table(result).splitlines()
    assert len(lines) == 3 + 9  # title, header, rule, 3 configurations x 3 methods
    cells = [line.split("  ") for line in lines[3:6]]
    # Without the VO's slot counts the VO and EKF rows show "-" for "VO used".
    assert [[c for c in row if c][-2:] for row in cells] == [["-", "ok"]] * 3
    empty = report.format_table({**result, "results": {}}).splitlines()
    assert empty[1].split() == ["config", "method", "ATE", "rmse", "(m)", "RPE", "(m/frame)",
                                "RPE", "(deg/frame)", "drift", "%", "VO", "used", "status"]
    assert len(empty) == 3


def _traj(n, shift=0.0):
    t = np.arange(n) * 0.5
    p = np.stack([t + shift, np.zeros(n), np.zeros(n)], axis=-1)
    return Trajectory(t, p, np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))


def test_write_outputs_files_with_groundtruth_and_imu(tmp_path, monkeypatch):
    calls = []

    def fake_top(trajs, path, *, reference=None):
        calls.append(("top", tuple(trajs), reference))
        path.write_bytes(b"png")

    def fake_errors(gt, ests, path):
        calls.append(("errors", tuple(ests), None))
        path.write_bytes(b"png")

    monkeypatch.setattr(plots, "plot_top_view", fake_top)
    monkeypatch.setattr(plots, "plot_axis_errors", fake_errors)
    result = _result()
    gt, ins, vo, ekf = _traj(4), _traj(4, 0.1), _traj(4, 0.2), _traj(4, 0.3)
    result["groundtruth"] = gt
    result["params"] = None
    result["trajectories"] = {"visible": {"ins": ins, "vo": vo, "ekf": ekf},
                              "thermal": {"ins": ins, "ekf": ekf}, "union": {}}  # fmt: skip
    extra = tmp_path / "copy.json"
    written = report.write_outputs(result, tmp_path / "out", json_path=str(extra))
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == sorted([
        "groundtruth.tum", "ins.tum", "visible_vo.tum", "visible_ekf.tum", "thermal_ekf.tum",
        "visible_top_view.png", "visible_errors.png", "thermal_top_view.png",
        "thermal_errors.png", "top_view.png", "summary.json",
    ])  # fmt: skip
    # One ins.tum for all configurations; nothing for "union", which has no trajectory.
    assert len(written) == len(names) + 1 and str(extra) in written
    assert extra.read_text() == (tmp_path / "out" / "summary.json").read_text()
    back = tum.read_tum(tmp_path / "out" / "visible_vo.tum")
    np.testing.assert_array_equal(back.positions, vo.positions)  # full precision
    # The per-configuration views show every method against the ground truth; the overall
    # view the EKF of every configuration.
    assert ("top", ("ground truth", "ins", "vo", "ekf"), "ground truth") in calls
    assert ("top", ("ground truth", "ins", "ekf"), "ground truth") in calls
    assert ("errors", ("ins", "vo", "ekf"), None) in calls
    assert calls[-1] == ("top", ("ground truth", "visible ekf", "thermal ekf"), "ground truth")

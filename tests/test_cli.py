"""The command line: help lists the real commands; `ransac` runs the study; bad input exits."""

import json

import pytest

from msjax import cli


def test_help_lists_existing_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for command in ("info", "ransac"):
        assert command in out


def test_info_json(capsys):
    assert cli.main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["x64"] is True
    assert info["packages"]["jax"] != "missing"


def test_ransac_study_json(capsys):
    assert cli.main(["ransac", "--trials", "4", "--points", "60", "--hypotheses", "64",
                     "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["trials"] == 4 and report["points"] == 60
    # 60 points, 50% outliers, 1 px noise: every trial meets the bar (the acceptance study
    # in tests/geometry/test_ransac.py checks the > 99% rate on 200 trials).
    assert report["success_rate"] == 1.0
    assert 0.9 < report["inlier_recall_median"] <= 1.0


@pytest.mark.parametrize(
    "argv", [["ransac", "--outliers", "1.5"], ["ransac", "--points", "3"], ["nonsense"]]
)
def test_bad_arguments_exit_nonzero(argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code not in (0, None)


def test_run_help_and_bad_arguments(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--sequence", "--seed", "--euroc", "--config", "--out", "--json", "--frames"):
        assert option in out
    for argv, message in (
        (["run", "--config", "visible,infrared"], "unknown --config 'infrared'"),
        (["run", "--sequence", "traj9-none-empty"], "unknown sequence"),
        (["run", "--frames", "1"], "--frames must be >= 2"),
        (["run", "--workers", "0"], "--workers must be >= 1"),
    ):
        with pytest.raises(SystemExit, match=message):
            cli.main(argv)


@pytest.mark.slow  # compiles the VO back-end and the EKF (~1 min on 2 cores)
def test_run_writes_table_trajectories_plots_and_json(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["run", "--duration", "0.5", "--resolution", "320x240", "--frames", "6",
            "--config", "visible", "--config", "thermal,union", "--out", str(out),
            "--json", str(tmp_path / "s.json"), "--quiet"]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "traj1-none-empty (seed 0, 6 frames)" in text and "ATE rmse" in text
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary == json.loads((out / "summary.json").read_text())
    assert set(summary) == {"sequence", "seed", "frames", "results"}
    assert summary["sequence"] == "traj1-none-empty" and summary["frames"] == 6
    assert set(summary["results"]) == {"visible", "thermal", "union"}
    for by_method in summary["results"].values():
        assert set(by_method) == {"ins", "vo", "ekf"}
        for entry in by_method.values():
            assert {"ate", "rpe", "drift_percent", "status"} <= set(entry)
            assert entry["status"] == "ok" and "rmse" in entry["ate"]
    names = {p.name for p in out.iterdir()}
    assert {"groundtruth.tum", "ins.tum", "visible_vo.tum", "union_ekf.tum", "top_view.png",
            "visible_top_view.png", "visible_errors.png", "summary.json"} <= names
    from msjax.data import tum

    assert tum.read_tum(out / "union_ekf.tum").num_poses == 6

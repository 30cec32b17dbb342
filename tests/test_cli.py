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

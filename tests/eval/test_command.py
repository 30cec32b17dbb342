"""`msjax eval` end to end on the evo fixtures: JSON numbers equal evo's; boundary errors exit 2."""

import argparse
import copy
import json

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.tools import file_interface

from msjax import cli, files
from msjax.cli import evaluate as command
from msjax.errors import InputError


def _run(argv):
    """Exit code of `msjax eval ARGV` through `msjax.cli.main` (one error convention)."""
    return cli.main(["eval", *argv])


def _parse(argv):
    parser = argparse.ArgumentParser(prog="msjax")
    command.add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["eval", *argv])


def _evo_reference(gt_path, est_path, delta):
    gt = (file_interface.read_euroc_csv_trajectory(gt_path) if gt_path.endswith(".csv")
          else file_interface.read_tum_trajectory_file(gt_path))
    est = file_interface.read_tum_trajectory_file(est_path)
    # msjax's Trajectory needs strictly increasing stamps: the command keeps the first of poses
    # logged twice at one stamp (4 rows of V102.txt); give evo the same rows.
    keep = np.concatenate([[True], np.diff(est.timestamps) > 0])
    est.reduce_to_ids(np.flatnonzero(keep))
    gt, est = sync.associate_trajectories(gt, est)
    rpe = evo_metrics.RPE(delta=delta)
    rpe.process_data((gt, est))
    aligned = copy.deepcopy(est)
    aligned.align(gt)
    ape = evo_metrics.APE()
    ape.process_data((gt, aligned))
    return gt.num_poses, ape.get_all_statistics(), rpe.get_all_statistics()


@pytest.mark.parametrize(
    "gt,est",
    [("V102_groundtruth.csv", "V102.txt"),
     ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt")],
)
def test_eval_json_matches_evo(shared_data, tmp_path, capsys, gt, est):
    d = shared_data / "evo_fixtures"
    out, png = tmp_path / "res.json", tmp_path / "res.png"
    argv = [str(d / gt), str(d / est), "--delta", "1", "--json", str(out), "--plot", str(png)]
    assert _run(argv) == 0
    assert "ape" in capsys.readouterr().out
    res = json.loads(out.read_text())
    pairs, ape, rpe = _evo_reference(str(d / gt), str(d / est), 1)
    assert res["pairs"] == pairs
    for k, v in ape.items():  # evo acceptance tolerance; observed differences are ~1e-13
        assert abs(res["ape"][k] - v) <= 1e-6, k
    for k, v in rpe.items():
        assert abs(res["rpe"][k] - v) <= 1e-6, k
    assert res["alignment"]["scale"] == 1.0 and len(res["alignment"]["rotation"]) == 3
    assert "kitti" not in res  # both runs are well below 100 m of path
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_eval_boundary_errors_exit_2(shared_data, tmp_path, capsys):
    d = shared_data / "evo_fixtures"
    gt, est = str(d / "freiburg1_xyz-groundtruth.txt"), str(d / "freiburg1_xyz-rgbdslam.txt")
    assert _run([str(tmp_path / "missing.txt"), est]) == 2
    assert "missing.txt" in capsys.readouterr().err
    assert _run([gt, est, "--offset", "1e6"]) == 2
    assert "no matching timestamps" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 2.0 3.0\n")
    assert _run([gt, str(bad)]) == 2
    assert "bad.txt" in capsys.readouterr().err


def test_eval_outputs_never_overwrite_inputs_or_foreign_files(shared_data, tmp_path, capsys):
    d = shared_data / "evo_fixtures"
    gt, est = str(d / "freiburg1_xyz-groundtruth.txt"), str(d / "freiburg1_xyz-rgbdslam.txt")
    # An input is never an output, even with --overwrite; checked before reading anything.
    for option in ("--json", "--plot"):
        with pytest.raises(InputError, match="is the input"):
            command.run(_parse([gt, est, option, est, "--overwrite"]))
    with pytest.raises(InputError, match="same file"):
        command.run(_parse([gt, est, "--json", str(tmp_path / "a"), "--plot", str(tmp_path / "a")]))
    foreign = tmp_path / "res.json"
    foreign.write_text('{"mine": 1}')
    assert _run([gt, est, "--json", str(foreign)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "msjax did not write it; pass --overwrite" in err
    assert foreign.read_text() == '{"mine": 1}'
    png = tmp_path / "res.png"
    assert _run([gt, est, "--json", str(foreign), "--plot", str(png), "--overwrite"]) == 0
    assert files.is_own_file(foreign) and files.is_own_file(png)
    # Its own earlier outputs are replaced without a flag.
    assert _run([gt, est, "--json", str(foreign), "--plot", str(png)]) == 0
    assert json.loads(foreign.read_text())["msjax"]["command"] == "eval"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res.json", "res.png"]


def _tum(path, n, *, step=0.1):
    """A small TUM file of `n` poses on a curve (enough for an SE(3) alignment)."""
    rows = [f"{i * step:.3f} {np.cos(i):.6f} {np.sin(i):.6f} {0.1 * i:.6f} 0 0 0 1\n"
            for i in range(n)]  # fmt: skip
    path.write_text("# t x y z qx qy qz qw\n" + "".join(rows))
    return str(path)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
@pytest.mark.parametrize("text", ["", "# only a comment\n"])
def test_eval_empty_file_is_named(tmp_path, capsys, fmt, text):
    # An empty (or comment-only) file is bad input naming that file, in every format: not an
    # anonymous association failure ("empty trajectory (reference 10, estimate 0 poses)").
    ref = _tum(tmp_path / "ref.txt", 10)
    if fmt == "kitti":
        ref_path = tmp_path / "ref.kitti"
        ref_path.write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(10)))
        ref = str(ref_path)
    empty = tmp_path / ("empty.csv" if fmt == "euroc" else "empty.txt")
    empty.write_text(text)
    argv = [ref, str(empty), "--est-format", fmt]
    if fmt == "kitti":
        argv += ["--ref-format", "kitti"]
    assert _run(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{empty}: no poses" in err


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        ([], "se3 alignment needs >= 3 pairs"),  # a one-pose estimate
        (["--offset", "1e308"], "no matching timestamps"),
        (["--align", "none", "--delta", "1000", "--unit", "m"], "produced no pose pair"),
    ],
)
def test_eval_failures_name_both_files(tmp_path, capsys, argv, fragment):
    ref = _tum(tmp_path / "ref.txt", 10)
    est = _tum(tmp_path / "est.txt", 1 if not argv else 10)
    assert _run([ref, est, *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{est} against {ref}: " in err and fragment in err


def test_eval_posyaw_and_n_to_align(tmp_path, capsys):
    # An estimate that is the reference turned by a yaw and shifted: --align posyaw undoes it
    # exactly (ATE ~0); fitted to the first 3 poses only, it still does (the motion is rigid).
    ref = _tum(tmp_path / "ref.txt", 12)
    rows = np.loadtxt(ref)
    c, s_ = np.cos(0.7), np.sin(0.7)
    xy = rows[:, 1:3] @ np.array([[c, -s_], [s_, c]]).T + [3.0, -2.0]
    moved = tmp_path / "est.txt"
    moved.write_text("".join(f"{r[0]:.3f} {x:.9f} {y:.9f} {r[3] + 0.5:.9f} 0 0 0 1\n"
                             for r, (x, y) in zip(rows, xy, strict=True)))  # fmt: skip
    js = tmp_path / "out.json"
    for extra in ([], ["--n-to-align", "3"]):
        assert _run([ref, str(moved), "--align", "posyaw", "--json", str(js), "--overwrite",
                     *extra]) == 0  # fmt: skip
        res = json.loads(js.read_text())
        assert res["ape"]["rmse"] < 1e-6 and res["alignment"]["scale"] == 1.0
        rot = np.asarray(res["alignment"]["rotation"])
        np.testing.assert_allclose(rot[:2, :2], [[c, s_], [-s_, c]], atol=1e-6)
    capsys.readouterr()
    assert _run([ref, str(moved), "--align", "origin", "--n-to-align", "3"]) == 2
    assert "--n-to-align applies to se3, sim3 and posyaw" in capsys.readouterr().err
    assert _run([ref, str(moved), "--n-to-align", "2"]) == 2
    assert "se3 alignment needs >= 3 pairs, got 2" in capsys.readouterr().err


def test_eval_huge_frame_delta_refused_before_reading(tmp_path, capsys):
    # Checked before any file is read (the files do not exist); no 300-digit integer printed.
    assert _run([str(tmp_path / "a"), str(tmp_path / "b"), "--delta", "1e308"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--delta must be at most 1e+09 frames, got 1e+308" in err

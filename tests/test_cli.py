"""The command line: help lists the real commands; `ransac` runs the study; the error convention
(one line, exit 2 for bad input, 1 for internal errors, 130 for Ctrl-C); output ownership."""

import json
import pathlib
import types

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


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_ransac_study_json(capsys):
    assert cli.main(["ransac", "--trials", "4", "--points", "60", "--hypotheses", "64",
                     "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["trials"] == 4 and report["points"] == 60
    # 60 points, 50% outliers, 1 px noise; the acceptance study in
    # tests/geometry/test_ransac.py checks the > 99% success rate on 200 trials. At a failure
    # rate p <= 1% per trial, 2 or more failures out of 4 happen with probability about
    # 6 p^2 <= 6e-4 (measured: none failed). A broken solver or CLI fails nearly every trial.
    assert report["success_rate"] >= 0.75
    assert 0.9 < report["inlier_recall_median"] <= 1.0


def _exit(argv, capsys):
    """(exit code, stderr) of `msjax ARGV` in-process: argparse errors exit through
    SystemExit(2), everything else is `main`'s return value."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


_TUNE = ["tune", "--out", "p.eqx", "--sequences", "traj1-none-empty"]

BAD_NUMBERS = [
    # (argv, words the one line must contain); each is refused before any work starts.
    (["ransac", "--hypotheses", "0"], "--hypotheses"),
    (["ransac", "--noise", "-1"], "--noise"),
    (["ransac", "--noise", "nan"], "finite"),
    (["ransac", "--threshold", "inf"], "finite"),
    (["ransac", "--threshold", "0"], "--threshold"),
    (["ransac", "--trials", "0"], "--trials"),
    (["ransac", "--outliers", "1.5"], "--outliers"),
    (["ransac", "--points", "3"], "--points"),
    (["ransac", "--seed", "-1"], "--seed"),
    (["run", "--duration", "nan"], "finite"),
    (["run", "--duration", "inf"], "finite"),
    (["run", "--duration", "-1"], "--duration"),
    (["run", "--duration", "1e9"], "<= 3600"),
    (["run", "--seed", "-1"], "--seed"),
    (["run", "--resolution=-160x120"], "16 to 4096"),
    (["run", "--resolution", "16x16x3"], "WIDTHxHEIGHT"),
    (["run", "--resolution", "abc"], "WIDTHxHEIGHT"),
    (["run", "--frames", "1"], "--frames"),
    (["run", "--workers", "0"], "--workers"),
    (["run", "--sequence", "traj9-none-empty"], "unknown sequence"),
    (["run", "--method", "classical,bogus"], "unknown --method 'bogus'"),
    (["run", "--weights", "w.eqx"], "--weights is the weights of one learned --method"),
    (["run", "--method", "deepvio", "--weights", "none.eqx"], "no such file"),
    (["run", "--method", "deepvio", "--config", "visible"], "add it to --config"),
    (["simulate", "traj1-none-empty", "--out", "x", "--duration", "nan"], "finite"),
    (["simulate", "traj1-none-empty", "--out", "x", "--seed", "-3"], "--seed"),
    (["simulate", "traj9-none-empty", "--out", "x"], "unknown sequence"),
    (["train", "flow", "--steps", "0"], "--steps"),
    (["train", "flow", "--lr", "nan"], "finite"),
    (["train", "flow", "--lr", "-1"], "--lr"),
    (["train", "flow", "--batch-size", "0"], "--batch-size"),
    (["train", "flow", "--duration", "inf"], "finite"),
    (["train", "flow", "--seed", "-1"], "--seed"),
    (["montecarlo", "--runs", "0"], "--runs"),
    (["montecarlo", "--seconds", "nan"], "--seconds"),
    (["montecarlo", "--rate", "inf"], "--rate"),
    (["montecarlo", "--vo-rate", "-1"], "--vo-rate"),
    (["montecarlo", "--seconds", "1e9"], "--seconds"),
    (["montecarlo", "--seed", "-1"], "--seed"),
    (["montecarlo", "--seed", str(2**32)], "--seed must be <= 4294967295"),
    (["montecarlo", "--runs", "1000000000000"], "--runs must be <= 1000000"),
    (["montecarlo", "--chunk", "0"], "--chunk must be >= 1"),
    (["montecarlo", "--chunk", "1000000000"], "--chunk must be <= 1000000"),
    (["eval", "ref.txt", "est.txt", "--delta", "nan"], "--delta"),
    (["eval", "ref.txt", "est.txt", "--max-diff", "-1"], "--max-diff"),
    (["eval", "ref.txt", "est.txt", "--offset", "inf"], "--offset"),
    (["tune", "--out", "p.eqx"], "give training data"),
    (["tune", "--out", "p.eqx", "--sequences", "traj9-none-empty"], "unknown sequence"),
    (["tune", "--out", "p.eqx", "--sequences", "traj1-none-empty@x"], "seed after @"),
    ([*_TUNE, "--loss", "ape"], "unknown kind"),
    ([*_TUNE, "--loss", "ate:-1"], "> 0"),
    ([*_TUNE, "--loss", "ate,ate"], "twice"),
    ([*_TUNE, "--fit", "gate"], "--fit"),
    ([*_TUNE, "--fit", "network"], "--model heteroscedastic"),
    ([*_TUNE, "--config", "ir"], "unknown --config"),
    ([*_TUNE, "--params", "none.eqx"], "no such file"),
    (["tune", "--out", "p.eqx", "--euroc", "nowhere"], "not a folder"),
    ([*_TUNE, "--steps", "-1"], "--steps"),
    ([*_TUNE, "--lr", "nan"], "finite"),
    (["nonsense"], "invalid choice"),
]


@pytest.mark.parametrize("argv,words", BAD_NUMBERS, ids=[" ".join(a) for a, _ in BAD_NUMBERS])
def test_bad_arguments_one_line_exit_2(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = _exit(argv, capsys)
    line = _one_line(err)
    assert code == 2 and line.startswith(f"msjax {argv[0]}" if argv[0] != "nonsense" else "msjax")
    assert words in line
    assert list(tmp_path.iterdir()) == []  # refused before writing anything


def test_run_help_and_bad_arguments(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--sequence", "--seed", "--euroc", "--config", "--out", "--json", "--frames",
                   "--overwrite"):
        assert option in out
    code, err = _exit(["run", "--config", "visible,infrared"], capsys)
    assert code == 2 and "unknown --config 'infrared'" in _one_line(err)


def test_bad_output_paths_refused_before_work(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    for argv, words in (
        (["run", "--out", str(tmp_path / "file")], "is a file, not a folder"),
        (["run", "--out", str(tmp_path / "file" / "out")], "is a file, not a folder"),
        (["run", "--out", str(mine)], "pass --overwrite"),
        (["run", "--out", str(tmp_path / "o"), "--json", str(tmp_path)], "is a folder"),
        (["run", "--out", str(tmp_path / "o"), "--json", str(tmp_path / "o" / "s.json")],
         "inside --out"),
        (["run", "--euroc", str(tmp_path / "nowhere")], "not a folder"),
        (["simulate", "traj1-none-empty", "--out", str(mine)], "pass --overwrite"),
        (["train", "flow", "--out", str(mine)], "pass --overwrite"),
        (["train", "flow", "--out", str(tmp_path / "t"), "--json", str(tmp_path / "file")],
         "msjax did not write it"),
        (["montecarlo", "--json", str(tmp_path)], "is a folder"),
        (["montecarlo", "--plot", str(tmp_path / "no" / "stem")], "does not exist"),
    ):  # fmt: skip
        code, err = _exit(argv, capsys)
        assert code == 2 and words in _one_line(err), (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "mine"]
    assert (mine / "notes.txt").read_text() == "precious"


def _fake_run(monkeypatch, measured: int):
    """Replace the synthetic sequence and `run_sequence` by a 3-pose result (no JAX work); VO
    measured `measured` of 2 pairs."""
    import numpy as np

    from msjax.data import synthetic
    from msjax.data.sequence import Trajectory
    from msjax.eval import plots
    from msjax.vio import pipeline

    t = np.arange(3.0)
    traj = Trajectory(t, np.stack([t, t**2, 0 * t], 1), np.tile([1.0, 0, 0, 0], (3, 1)))
    ok = {"ate": {"rmse": 0.1}, "rpe": None, "drift_percent": 1.0, "status": "ok"}
    result = {
        "sequence": "fake", "seed": 0, "frames": 3,
        "results": {"visible": {
            "ins": ok,
            "vo": {**ok, "counts": {"slots": [{"measured": measured, "pairs": 2}]}},
            "ekf": {**ok, "counts": {"used": [measured]}},
        }},
        "trajectories": {"visible": {"ins": traj, "vo": traj, "ekf": traj}},
        "groundtruth": traj,
    }  # fmt: skip
    monkeypatch.setenv("MSJAX_CACHE", "off")
    monkeypatch.setattr(synthetic, "sequence", lambda *a, **k: object())
    monkeypatch.setattr(pipeline, "run_sequence", lambda *a, **k: result)

    def fake_plot(*args, **kwargs):
        pathlib.Path(args[-1]).write_bytes(b"png")

    monkeypatch.setattr(plots, "plot_top_view", fake_plot)
    monkeypatch.setattr(plots, "plot_axis_errors", fake_plot)


def test_run_params_file_reaches_the_pipeline_and_is_written(tmp_path, monkeypatch, capsys):
    import types

    from msjax.data import synthetic
    from msjax.filters import imu
    from msjax.vio import params as vp
    from msjax.vio import pipeline

    monkeypatch.chdir(tmp_path)
    _fake_run(monkeypatch, measured=2)
    seq = types.SimpleNamespace(name="fake", imu=object())  # has an IMU: the filter runs
    monkeypatch.setattr(synthetic, "sequence", lambda *a, **k: seq)
    fake = pipeline.run_sequence
    given = {}

    def recording(*args, **kwargs):
        given.update(kwargs)
        return {**fake(*args, **kwargs), "params": kwargs["params"] or mine}

    monkeypatch.setattr(pipeline, "run_sequence", recording)
    mine = vp.make(imu.ADIS16448, (0.1,) * 6, vo_variance_scale=3.0, gate_probability=0.99)
    vp.save(tmp_path / "mine.eqx", mine)
    # Without --params the pipeline takes its defaults; the run writes what it used.
    assert cli.main(["run", "--config", "visible", "--quiet", "--out", "a"]) == 0
    assert given["params"] is None and (tmp_path / "a" / "params.eqx").is_file()
    assert "filter parameters: the defaults of" in capsys.readouterr().out
    # With --params the file's values reach run_sequence, and the output holds them again.
    assert cli.main(["run", "--config", "visible", "--quiet", "--out", "b",
                     "--params", "mine.eqx"]) == 0  # fmt: skip
    assert "filter parameters: mine.eqx\n" in capsys.readouterr().out
    assert given["params"].as_dict() == mine.as_dict()
    assert vp.load(tmp_path / "b" / "params.eqx").as_dict() == mine.as_dict()
    capsys.readouterr()
    # Bad files: one line, exit 2, before any work.
    (tmp_path / "junk.eqx").write_text("{}")
    for path, words in (("nowhere.eqx", "no such file"), ("junk.eqx", "not an msjax checkpoint"),
                        ("b/params.eqx", "holds the input")):  # fmt: skip
        out = "b" if path.startswith("b/") else "c"
        code, err = _exit(["run", "--out", out, "--params", path], capsys)
        assert code == 2 and words in _one_line(err), err
    assert not (tmp_path / "c").exists()
    seq.imu = None  # VO only (a KITTI folder): no filter, so --params is refused, not ignored
    code, err = _exit(["run", "--out", "c", "--config", "visible", "--params", "mine.eqx"],
                      capsys)  # fmt: skip
    assert code == 2 and "has no IMU, so no filter runs" in _one_line(err)


def test_run_output_folder_ownership_and_no_measurements(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "msjax-out"
    # Nothing measured: the status says so, and the command exits 1 after writing the table.
    _fake_run(monkeypatch, measured=0)
    assert cli.main(["run", "--config", "visible", "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "no measurements" in captured.out and "drift" in captured.out
    assert "no configuration produced" in _one_line(captured.err)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["results"]["visible"]["vo"]["status"] == "no measurements"
    assert summary["results"]["visible"]["ins"]["status"] == "ok"
    # Re-running into its own earlier output (the default ./msjax-out) needs no flag, and
    # replaces it as a whole: a file left there is gone.
    (out / "stale.tum").write_text("from an earlier run")
    _fake_run(monkeypatch, measured=2)
    assert cli.main(["run", "--config", "visible", "--quiet"]) == 0
    capsys.readouterr()
    names = {p.name for p in out.iterdir()}
    assert "stale.tum" not in names and {"summary.json", "visible_vo.tum"} <= names
    assert json.loads((out / "summary.json").read_text())["results"]["visible"]["vo"][
        "status"] == "ok"  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["msjax-out"]  # no temporary folder
    # A foreign non-empty folder: refused, then replaced as a whole with --overwrite.
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "old.txt").write_text("x")
    code, err = _exit(["run", "--config", "visible", "--out", str(foreign)], capsys)
    assert code == 2 and "--overwrite" in _one_line(err)
    assert cli.main(["run", "--config", "visible", "--out", str(foreign), "--overwrite",
                     "--json", str(tmp_path / "s.json"), "--quiet"]) == 0  # fmt: skip
    assert not (foreign / "old.txt").exists() and (foreign / "summary.json").exists()
    # Its own --json file is replaced without a flag; a foreign file is not.
    assert cli.main(["run", "--config", "visible", "--out", str(foreign),
                     "--json", str(tmp_path / "s.json"), "--quiet"]) == 0  # fmt: skip
    (tmp_path / "notes.json").write_text("{}")
    code, err = _exit(["run", "--config", "visible", "--out", str(foreign), "--json",
                       str(tmp_path / "notes.json")], capsys)  # fmt: skip
    assert code == 2 and "msjax did not write it" in _one_line(err)


@pytest.mark.parametrize("config", ["", ",", " , "])
def test_run_config_naming_nothing_is_refused(config, tmp_path, monkeypatch, capsys):
    # `--config ""` is not "all configurations" (nor an empty run): one line, exit 2, no work.
    monkeypatch.chdir(tmp_path)
    code, err = _exit(["run", "--config", config], capsys)
    assert code == 2 and "names no configuration" in _one_line(err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("short", ["imu", "groundtruth"])
def test_run_euroc_too_short_is_bad_input(short, tmp_path, monkeypatch, capsys):
    # A header-only imu0/data.csv (or ground truth) reads as 0 samples: bad input naming the
    # data, exit 2 before any work (it was an IndexError, exit 1, inside the pipeline).
    import numpy as np

    from msjax.data import euroc
    from msjax.data.sequence import GroundTruth, ImuData, Trajectory
    from msjax.vio import pipeline

    n_imu, n_gt = (0, 5) if short == "imu" else (5, 1)
    imu = ImuData(np.arange(n_imu) * 0.005, np.zeros((n_imu, 3)), np.zeros((n_imu, 3)))
    gt = GroundTruth(Trajectory(np.arange(n_gt) * 0.005, np.zeros((n_gt, 3)),
                                np.tile([1.0, 0, 0, 0], (n_gt, 1))))  # fmt: skip
    seq = types.SimpleNamespace(imu=imu, groundtruth=gt)
    monkeypatch.setattr(euroc, "read_sequence", lambda root: seq)
    monkeypatch.setattr(pipeline, "run_sequence", lambda *a, **k: pytest.fail("ran"))
    (tmp_path / "seq").mkdir()
    code, err = _exit(["run", "--euroc", str(tmp_path / "seq"), "--out", str(tmp_path / "o")],
                      capsys)  # fmt: skip
    line = _one_line(err)
    assert code == 2 and "at least 2 are needed" in line and str(tmp_path / "seq") in line
    assert ("IMU samples: 0" if short == "imu" else "ground truth: poses: 1") in line


def test_run_bad_image_is_bad_input_not_internal(tmp_path, monkeypatch, capsys):
    # Nothing measured because a configuration raised an InputError (an undecodable image,
    # recorded by run_sequence in "input_errors"): exit 2 naming the file, not the generic
    # "no configuration produced" exit 1. The table and outputs are still written (§15).
    from msjax.vio import pipeline

    monkeypatch.chdir(tmp_path)
    _fake_run(monkeypatch, measured=0)
    fake = pipeline.run_sequence
    message = "seq/cam0/data/5.png: image (frame 2) cannot be decoded"
    monkeypatch.setattr(pipeline, "run_sequence",
                        lambda *a, **k: {**fake(), "input_errors": {"visible": message}})
    code, err = _exit(["run", "--config", "visible", "--quiet"], capsys)
    line = _one_line(err)
    assert code == 2 and line.startswith(f"msjax run: {message}") and "visible" in line
    assert (tmp_path / "msjax-out" / "summary.json").exists()


def test_error_convention(monkeypatch, capsys):
    from msjax.errors import InputError

    def raising(exc):
        def command(args):
            raise exc

        return command

    cases = [
        (RuntimeError("boom\nsecond line"), 1, "msjax info: internal error: RuntimeError: boom"),
        (InputError("poses.txt line 3: expected 8 columns, got 2"), 2,
         "msjax info: poses.txt line 3: expected 8 columns, got 2"),
        (FileNotFoundError(2, "No such file or directory", "gt.csv"), 2,
         "msjax info: gt.csv: No such file or directory"),
        (KeyboardInterrupt(), 130, "msjax info: interrupted"),
        (BrokenPipeError(), 0, None),
    ]  # fmt: skip
    for exc, code, start in cases:
        monkeypatch.setattr(cli.app, "info", raising(exc))
        got, err = _exit(["info"], capsys)
        assert got == code, exc
        if start is None:
            assert err == ""
        else:
            assert _one_line(err).startswith(start), err
    monkeypatch.setattr(cli.app, "info", raising(RuntimeError("boom")))
    assert "--debug" in _exit(["info"], capsys)[1]
    code, err = _exit(["--debug", "info"], capsys)
    assert code == 1 and "Traceback" in err and "RuntimeError: boom" in err
    monkeypatch.setenv("MSJAX_DEBUG", "1")
    code, err = _exit(["info"], capsys)
    assert code == 1 and "Traceback" in err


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
    assert set(summary) == {"sequence", "seed", "frames", "results", "msjax"}
    assert summary["sequence"] == "traj1-none-empty" and summary["frames"] == 6
    assert set(summary["results"]) == {"visible", "thermal", "union"}
    for by_method in summary["results"].values():
        assert set(by_method) == {"ins", "vo", "ekf"}
        for entry in by_method.values():
            assert {"ate", "rpe", "drift_percent", "status"} <= set(entry)
            assert "rmse" in entry["ate"]
        # A method that measured nothing says so (at 6 frames of 160x120 thermal, a thermal
        # view can be too flat for any VO pair); the others are "ok".
        measured = sum(slot["measured"] for slot in by_method["vo"]["counts"]["slots"])
        used = sum(by_method["ekf"]["counts"]["used"])
        assert by_method["ins"]["status"] == "ok"
        assert by_method["vo"]["status"] == ("ok" if measured else "no measurements"), text
        assert by_method["ekf"]["status"] == ("ok" if used else "no measurements"), text
    assert summary["results"]["visible"]["vo"]["status"] == "ok", text
    names = {p.name for p in out.iterdir()}
    assert {"groundtruth.tum", "ins.tum", "visible_vo.tum", "union_ekf.tum", "top_view.png",
            "visible_top_view.png", "visible_errors.png", "summary.json"} <= names
    from msjax.data import tum

    assert tum.read_tum(out / "union_ekf.tum").num_poses == 6


def test_run_kitti_not_a_folder_or_with_euroc_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file.txt").write_text("x")
    for target in (tmp_path / "file.txt", tmp_path / "nowhere"):
        code, err = _exit(["run", "--kitti", str(target)], capsys)
        assert code == 2 and _one_line(err) == f"msjax run: --kitti {target}: not a folder"
    code, err = _exit(["run", "--kitti", str(tmp_path), "--euroc", str(tmp_path)], capsys)
    assert code == 2 and "not allowed with argument" in _one_line(err)
    # A folder that is no KITTI folder: bad input naming what is missing, before any work.
    (tmp_path / "empty").mkdir()
    code, err = _exit(["run", "--kitti", str(tmp_path / "empty"), "--out", str(tmp_path / "o")],
                      capsys)  # fmt: skip
    assert code == 2 and "no image_0/" in _one_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "file.txt"]


@pytest.mark.slow  # compiles the VO back-end (~1 min on 2 cores); 3 pairs of 1226x370 images
def test_run_kitti_clip_vo_only(tmp_path, monkeypatch, capsys):
    from tests.conftest import data_dir, missing_data

    root = data_dir()
    if root is None or not (root / "kitti_odometry_clip").is_dir():
        missing_data("the KITTI odometry clip (kitti_odometry_clip)")
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["run", "--kitti", str(root / "kitti_odometry_clip"), "--frames", "4", "--out",
            str(out), "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "kitti_odometry_clip (seed 0, 4 frames)" in text
    assert text.count("absent: no IMU") == 2 and "VO frame pairs per second" in text
    summary = json.loads((out / "summary.json").read_text())
    vis = summary["results"]["visible"]
    assert set(summary["results"]) == {"visible"}
    assert vis["ins"]["status"] == vis["ekf"]["status"] == "absent: no IMU"
    assert vis["vo"]["status"] == "ok" and vis["vo"]["counts"]["slots"][0]["measured"] == 3
    # ~1.2 m per frame, nearly straight: 3 pairs of real VO within 10 cm (ATE, SE(3)-aligned).
    assert vis["vo"]["ate"]["rmse"] < 0.1
    names = {p.name for p in out.iterdir()}
    assert {"groundtruth.tum", "visible_vo.tum", "visible_top_view.png", "visible_errors.png",
            "top_view.png", "summary.json"} <= names  # fmt: skip
    assert not {"ins.tum", "visible_ekf.tum"} & names  # no IMU: no INS, no EKF
    from msjax.data import tum

    assert tum.read_tum(out / "visible_vo.tum").num_poses == 4


@pytest.mark.slow  # prepares two short sequences and compiles BA, the filter and its gradient
def test_tune_writes_params_that_msjax_run_takes(tmp_path, monkeypatch, capsys):
    """`msjax tune` end to end: a heteroscedastic noise network fitted on one sequence with a
    hold-out sequence of another world seed; the parameter file and the JSON it writes; `msjax
    run --params` takes the file and says so; an existing file it did not write is refused."""
    from msjax.vio import params as vp

    monkeypatch.chdir(tmp_path)
    small = ["--duration", "1.5", "--resolution", "320x240"]
    argv = ["tune", "--sequences", "traj1-none-empty", "--holdout", "traj1-none-empty@1",
            *small, "--model", "heteroscedastic", "--fit", "network", "--loss", "nll",
            "--steps", "2", "--eval-every", "1", "--width", "4", "--quiet",
            "--out", "p.eqx", "--json", "tune.json"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "holdout loss" in out and "wrote p.eqx and tune.json" in out
    summary = json.loads((tmp_path / "tune.json").read_text())
    for key in ("initial_loss", "final_loss", "holdout_initial", "holdout_final", "steps",
                "seconds"):  # fmt: skip
        assert key in summary
    assert summary["steps"] == 2 and [e["step"] for e in summary["history"]] == [0, 1, 2]
    assert summary["train"] == ["traj1-none-empty@0:visible"]
    assert summary["holdout"] == ["traj1-none-empty@1:visible"]
    params = vp.load(tmp_path / "p.eqx")
    assert params.vo_noise is not None and params.vo_noise.config()["width"] == 4
    assert cli.main(["run", *small, "--config", "visible", "--quiet", "--out", "o",
                     "--params", "p.eqx"]) == 0  # fmt: skip
    assert "with a learned heteroscedastic VO noise model" in capsys.readouterr().out
    # A second tune replaces its own file without --overwrite, but never a file of the user's.
    (tmp_path / "mine.txt").write_text("notes")
    code, err = _exit([*argv[:-4], "--out", "mine.txt"], capsys)
    assert code == 2 and "msjax did not write it" in _one_line(err)
    assert (tmp_path / "mine.txt").read_text() == "notes"

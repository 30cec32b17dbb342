"""`msjax study thesis` (msjax.studies.thesis, thesis_report, msjax.cli.study).

Default suite: the command end to end in this process on two short sequences of two classes
(report, figures, results), reuse of finished sequences, a rerun when the plan changes, a
failed sequence, bad input, and the report's tables on hand-made summaries (learned rows,
statuses). Slow pass: worker processes and a local Ray instance give the in-process numbers,
with a learned method (an untrained DeepVIO: the wiring, not its accuracy, is tested here).
"""

import json
import math

import numpy as np
import pytest

from msjax import cli
from msjax.studies import thesis, thesis_report

ARGS = ["study", "thesis", "--duration", "1", "--resolution", "64x48", "--configs",
        "visible", "--methods", "classical", "--quiet"]  # fmt: skip
TWO = "traj2-none-empty,traj2-both-objects"  # one trajectory: its kinematics compile once


@pytest.fixture
def simulated_vo(monkeypatch):
    """The study's pipeline runs with a stand-in VO (zero motion, unit covariance) and no
    rendering (the frame cache off): the study's own work is what the default pass tests; the
    slow pass runs the real front-end. Returns the real `run_sequence`."""
    from msjax.vio import pipeline, visual

    real = pipeline.run_sequence

    def measure(config):
        return visual.from_body_motions(np.zeros((19, 6)), np.broadcast_to(np.eye(6), (19, 6, 6)))

    def run_sequence(seq, *args, **kwargs):
        return real(seq, *args, measure=measure, **kwargs)

    monkeypatch.setenv("MSJAX_CACHE", "off")
    monkeypatch.setattr(pipeline, "run_sequence", run_sequence)
    return run_sequence


def _main(argv, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse's errors
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _mtimes(folder):
    return {p.relative_to(folder): p.stat().st_mtime_ns for p in folder.rglob("*")
            if p.is_file()}  # fmt: skip


def test_study_writes_the_report_and_reuses_finished_sequences(tmp_path, monkeypatch, capsys,
                                                               simulated_vo):  # fmt: skip
    monkeypatch.chdir(tmp_path)
    code, out, err = _main([*ARGS, "--sequences", TWO, "--out", "rep"], capsys)
    assert code == 0, err
    assert "0 finished earlier (reused), 2 to run" in out and "[2/2]" in out
    rep = tmp_path / "rep"
    res = json.loads((rep / "results.json").read_text())
    assert res["finished"] == TWO.split(",") and not res["failed"]
    assert set(res["classes"]) == {"none-empty", "both-objects"}
    for block in res["classes"].values():
        for method in ("ins", "vo", "ekf"):
            cell = block["means"]["visible"][method]
            assert cell["n"] == 1 and math.isfinite(cell["ate_rmse_m"]) and not cell["not_ok"]
    # The class mean of one sequence is that sequence's entry.
    entry = res["sequences"]["traj2-none-empty"]["results"]["visible"]["ekf"]
    assert res["classes"]["none-empty"]["means"]["visible"]["ekf"]["ate_rmse_m"] == \
        entry["ate"]["rmse"]  # fmt: skip
    text = (rep / "report.md").read_text()
    for name in TWO.split(","):
        folder = rep / "sequences" / name
        assert {"summary.json", "groundtruth.tum", "ins.tum", "visible_vo.tum", "visible_ekf.tum",
                "top_view.png", "errors.png"} <= {p.name for p in folder.iterdir()}
        assert (folder / "top_view.png").read_bytes()[:4] == b"\x89PNG"
        assert f"](sequences/{name}/top_view.png)" in text
    assert "## none-empty" in text and "## both-objects" in text
    assert "| visible | ekf |" in text and "ATE RMSE (m) per class" in text

    before = _mtimes(rep / "sequences")
    code, out, _ = _main([*ARGS, "--sequences", TWO, "--out", "rep"], capsys)
    assert code == 0 and "2 finished earlier (reused), 0 to run" in out
    assert _mtimes(rep / "sequences") == before  # nothing was run again
    assert json.loads((rep / "results.json").read_text())["reused"] == TWO.split(",")

    # A sequence added to the plan runs alone; one whose run raises is reported (exit 1), its
    # folder is not written, and the next invocation retries it.
    from msjax.vio import pipeline

    real = simulated_vo

    def boom(seq, *a, **k):
        if seq.name == "traj2-thermal-empty":
            raise RuntimeError("boom")
        return real(seq, *a, **k)

    monkeypatch.setattr(pipeline, "run_sequence", boom)
    code, out, err = _main([*ARGS, "--sequences", TWO + ",traj2-thermal-empty", "--out", "rep"],
                           capsys)  # fmt: skip
    assert code == 1 and "2 finished earlier (reused), 1 to run" in out
    assert "traj2-thermal-empty: failed: RuntimeError: boom" in out and "1 sequences failed" in err
    res = json.loads((rep / "results.json").read_text())
    assert res["failed"] == {"traj2-thermal-empty": "RuntimeError: boom"}
    assert res["finished"] == TWO.split(",")
    assert not (rep / "sequences" / "traj2-thermal-empty").exists()
    assert "## Failed sequences" in (rep / "report.md").read_text()
    monkeypatch.setattr(pipeline, "run_sequence", real)
    code, out, _ = _main([*ARGS, "--sequences", "traj2-thermal-empty", "--out", "rep"], capsys)
    assert code == 0 and "0 finished earlier (reused), 1 to run" in out
    assert (rep / "sequences" / "traj2-thermal-empty" / "summary.json").is_file()
    assert (rep / "sequences" / "traj2-none-empty" / "summary.json").is_file()  # kept


def test_a_changed_setting_or_weights_file_is_not_reused(tmp_path):
    plan = thesis.Plan(("traj1-none-empty",), ("visible",), ("deepvio",), 1.0, 0, (64, 48))
    key = thesis.fingerprint("traj1-none-empty", plan, {"deepvio": "aa"})
    seq = tmp_path / "sequences" / "traj1-none-empty"
    seq.mkdir(parents=True)
    (seq / "summary.json").write_text(json.dumps({"fingerprint": key, "results": {}}))
    assert thesis.finished(tmp_path, "traj1-none-empty", key) is not None
    for changed in (plan._replace(duration=2.0), plan._replace(seed=1),
                    plan._replace(resolution=(32, 24)), plan._replace(configs=("thermal",)),
                    plan._replace(methods=())):  # fmt: skip
        other = thesis.fingerprint("traj1-none-empty", changed, {"deepvio": "aa"})
        assert thesis.finished(tmp_path, "traj1-none-empty", other) is None
    assert thesis.finished(tmp_path, "traj1-none-empty", thesis.fingerprint(
        "traj1-none-empty", plan, {"deepvio": "bb"})) is None  # other weights  # fmt: skip
    (seq / "summary.json").write_text('{"fingerprint": ')  # half-written: run again
    assert thesis.finished(tmp_path, "traj1-none-empty", key) is None


@pytest.mark.parametrize(("extra", "message"), [
    (["--sequences", "traj9-none-empty"], "unknown sequences 'traj9-none-empty'"),
    (["--configs", "infrared"], "unknown configs 'infrared'; valid: visible, thermal"),
    (["--configs", ","], "--configs ',': names nothing"),
    (["--methods", "classical,vonet"], "unknown methods 'vonet'"),
    (["--methods", "deepvio", "--configs", "visible"], "add it to --configs"),
    (["--methods", "classical", "--weights", "w.eqx"], "--weights is the weights of one"),
    (["--methods", "deepvio", "--weights", "none.eqx"], "--weights none.eqx: no such file"),
    (["--ray", "local", "--workers", "2"], "give one of them"),
    (["--out", "mine"], "--out mine"),
    (["--duration", "nan"], "finite"),
    (["--workers", "0"], "--workers"),
])  # fmt: skip
def test_bad_input_is_one_line_and_exit_2(extra, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("a user's file")
    (tmp_path / "w.eqx").write_bytes(b"weights")
    code, _, err = _main(["study", "thesis", "--configs", "multispectral", *extra], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and message in lines[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "w.eqx"]
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def _entry(ate, status="ok"):
    return {"ate": {"rmse": ate}, "rpe": {"translation": {"rmse": ate / 10},
            "rotation_deg": {"rmse": ate * 2}}, "drift_percent": ate * 100, "status": status}


def test_class_tables_on_hand_made_summaries():
    """Means over a class's sequences, learned rows in multispectral, statuses noted."""
    def summary(scale, failed=False):
        ms = {m: _entry(scale * k) for k, m in enumerate(("ins", "vo", "ekf"), start=1)}
        ms["deepvio"] = _entry(scale * 4)
        ms["deepvio+ekf"] = _entry(scale * 5, "failed: ValueError: x" if failed else "ok")
        if failed:
            ms["deepvio+ekf"]["ate"] = None
        return {"results": {"visible": {m: _entry(scale * k) for k, m in
                                        enumerate(("ins", "vo", "ekf"), start=1)},
                            "multispectral": ms}}  # fmt: skip

    plan = thesis.Plan(("traj1-none-empty", "traj2-none-empty", "traj4-thermal-objects"),
                       ("visible", "multispectral"), ("deepvio",), 1.0, 0, (64, 48))
    summaries = {"traj1-none-empty": summary(1.0), "traj2-none-empty": summary(3.0, True),
                 "traj4-thermal-objects": summary(10.0)}  # fmt: skip
    res = thesis_report.results(plan, summaries, {}, weights={"deepvio": "ab"}, reused=[],
                                wall_s=1.0)  # fmt: skip
    none = res["classes"]["none-empty"]["means"]
    assert none["visible"]["ekf"]["ate_rmse_m"] == pytest.approx(6.0)  # (3 + 9) / 2
    assert none["multispectral"]["deepvio"]["rpe_translation_m"] == pytest.approx(0.8)
    learned = none["multispectral"]["deepvio+ekf"]
    assert learned["n"] == 1 and learned["ate_rmse_m"] == pytest.approx(5.0)
    assert learned["not_ok"] == [("traj2-none-empty", "failed: ValueError: x")]
    assert res["classes"]["thermal-objects"]["sequences"] == ["traj4-thermal-objects"]
    text = thesis_report.markdown(res)
    assert "| multispectral | deepvio+ekf | 5.0000 | 0.50000 | 10.0000 | 500.00 | 1 |" in text
    assert "- traj2-none-empty multispectral deepvio+ekf: failed: ValueError: x" in text
    assert text.index("## none-empty") < text.index("## thermal-objects")
    assert "| config | method | none-empty | thermal-objects |" in text
    held_out = text[text.index("## Held out: traj4"):text.index("## none-empty")]
    assert "| multispectral | deepvio+ekf | 50.000 |" in held_out and "| visible |" not in held_out


@pytest.mark.slow
def test_worker_processes_and_ray_give_the_in_process_numbers(tmp_path, monkeypatch):
    """The same plan, with a learned method, in this process, then by the command line in 2
    spawned worker processes and as tasks of a local Ray instance (each a fresh `msjax`
    process, so Ray starts before any JAX work): the same numbers in every entry."""
    import subprocess
    import sys

    from msjax.vio import learned

    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path / "cache"))  # rendered once, for all three
    method = learned.new("deepvio", "small", (96, 72))
    weights = learned.save(tmp_path / "w.eqx", method)
    plan = thesis.Plan(tuple(TWO.split(",")), ("visible", "multispectral"), ("deepvio",), 0.5,
                       0, (320, 240))  # fmt: skip
    (tmp_path / "here").mkdir()
    ref = thesis.study(plan, tmp_path / "here", methods={"deepvio": learned.load(weights)[0]},
                       say=lambda s: None)["sequences"]  # fmt: skip
    argv = [sys.executable, "-m", "msjax", "study", "thesis", "--sequences", TWO, "--configs",
            "visible,multispectral", "--methods", "deepvio", "--weights", str(weights),
            "--duration", "0.5", "--resolution", "320x240"]  # fmt: skip
    for how, extra in (("processes", ["--workers", "2"]), ("ray", ["--ray", "local"])):
        done = subprocess.run([*argv, *extra, "--out", str(tmp_path / how)], text=True,
                              capture_output=True, timeout=900)  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert "0 finished earlier (reused), 2 to run" in done.stdout, done.stdout
        res = json.loads((tmp_path / how / "results.json").read_text())
        assert res["finished"] == list(plan.sequences) and not res["failed"]
        for name, summary in res["sequences"].items():
            for config, by_method in summary["results"].items():
                assert set(by_method) == set(ref[name]["results"][config])
                for m, entry in by_method.items():
                    want = ref[name]["results"][config][m]
                    assert entry["status"] == want["status"] == "ok", (how, name, config, m)
                    assert entry["ate"]["rmse"] == pytest.approx(want["ate"]["rmse"], rel=1e-9)

"""Tests of `msjax train` (`msjax.cli.train`), which runs `registry.run` end to end."""

import json
import subprocess
import sys

import equinox as eqx
import jax
import numpy as np
import pytest

from msjax import cli, files
from msjax.cli import train as command
from msjax.nets import checkpoint, registry
from tests.nets import helpers

TINY_RECIPE = registry.Recipe(("traj1-none-empty",), 2.0, (96, 72), 8, 3e-2, 20, every=10)


def make_tiny(config="small", *, key):
    """The contract's `make` for the tiny test model of tests/nets/helpers.py (one config only)."""
    if config != "small":
        raise ValueError(f"config must be 'small', got {config!r}")
    return helpers.make_tiny(key=key)


@pytest.fixture
def tiny_registry(monkeypatch):
    """A registry entry `tiny` of two stages (the second continues the first's model, training
    only its head), so the staged machinery runs in seconds on the real data pipeline."""
    functions = "make_tiny,tiny_loss,tiny_evaluate"
    entry = registry.Entry(
        (
            registry.Stage("all", "tests.nets.test_command", functions, 0.5),
            registry.Stage("head", "tests.nets.test_command", functions, 0.5,
                        trainable="head_only", resume_previous=True),
        ),
        {"small": TINY_RECIPE},
    )  # fmt: skip
    monkeypatch.setitem(registry.REGISTRY, "tiny", entry)
    return entry


tiny_loss, tiny_evaluate = helpers.tiny_loss, helpers.tiny_evaluate


def head_only(model):
    """Filter spec of the "head" stage: the dense head only."""
    spec = jax.tree.map(lambda _: False, model)
    return eqx.tree_at(lambda m: (m.head.weight, m.head.bias), spec, replace=(True, True))


def test_train_command_end_to_end(tiny_registry, tmp_path, capsys):
    out, js = tmp_path / "out", tmp_path / "s.json"
    argv = ["train", "tiny", "--steps", "20", "--out", str(out), "--json", str(js)]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    summary = json.loads(js.read_text())
    assert summary == json.loads((out / "summary.json").read_text())
    assert {"model", "config", "steps", "initial_loss", "final_loss", "validation"} <= set(summary)
    assert summary["model"] == "tiny" and summary["config"] == "small" and summary["steps"] == 20
    assert [s["name"] for s in summary["stages"]] == ["all", "head"]
    assert [s["steps"] for s in summary["stages"]] == [10, 10]
    assert (out / "all.eqx").exists() and (out / "head.eqx").exists()
    # One sequence of 2 s at 20 fps = 39 pairs, 80% for training.
    assert summary["data"]["train_pairs"] == 31 and summary["data"]["valid_pairs"] == 8
    assert np.isfinite(summary["final_loss"]) and "pose_error_t" in summary["validation"]
    # The baselines on the same held-out pairs, beside the model's errors (issue 17 item 5).
    base = summary["baselines"]
    assert base["zero_motion_t"] == pytest.approx(summary["validation"]["zero_motion_t"])
    assert 0 < base["mean_motion_t"] < base["zero_motion_t"]  # the car moves forward
    assert base["beats_mean_motion"] == (
        summary["validation"]["pose_error_t"] < base["mean_motion_t"]
        and summary["validation"]["pose_error_r"] < base["mean_motion_r"])
    assert "the training set's mean motion" in captured.out
    # The summary table and a tqdm bar per stage (tqdm writes to stderr).
    assert "head" in captured.out and "pose_error_t" in captured.out
    assert "tiny all" in captured.err and "tiny head" in captured.err and "10/10" in captured.err
    # The frozen conv of the "head" stage is the one the "all" stage left behind.
    like = make_tiny(key=jax.random.key(0))
    first = checkpoint.load(out / "all.eqx", *like, _opt(like[0], "all"))
    second = checkpoint.load(out / "head.eqx", *like, _opt(like[0], "head"))
    assert helpers.leaves_equal(first.model.conv, second.model.conv)
    assert not helpers.leaves_equal(first.model.head, second.model.head)

    # --resume of a finished run trains nothing and reproduces the summary.
    assert cli.main(argv + ["--resume", "--quiet"]) == 0
    again = json.loads(js.read_text())
    assert again["validation"] == summary["validation"] and again["steps"] == 20
    assert capsys.readouterr().err == ""  # --quiet: no progress bar


def _opt(model, stage):
    spec = head_only(model) if stage == "head" else None
    params = eqx.filter(model, eqx.is_inexact_array if spec is None else spec)
    params = eqx.filter(params, eqx.is_inexact_array)
    return registry.optimizer_for(TINY_RECIPE, 10).init(params)


def _exit(argv, capsys):
    """(exit code, stderr) of `cli.main(argv)`: argparse errors exit through SystemExit(2)."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def test_bad_arguments(tiny_registry, tmp_path, capsys):
    code, err = _exit(["train", "nonsense"], capsys)
    assert code == 2 and "invalid choice" in err
    cases = {
        ("--steps", "0"): "argument --steps: must be >= 1",
        ("--sequences", "traj9-x"): "unknown --sequences",
        ("--duration", "-1"): "argument --duration: must be > 0",
        ("--batch-size", "0"): "argument --batch-size: must be >= 1",
        ("--lr", "nan"): "argument --lr: must be a finite number",
        ("--json", str(tmp_path)): "--json " + str(tmp_path) + ": is a folder",
    }
    for extra, message in cases.items():
        code, err = _exit(["train", "tiny", "--out", str(tmp_path), *extra], capsys)
        assert code == 2 and err.count("\n") == 1 and message in err, (extra, err)
    assert not any(tmp_path.iterdir())  # refused before writing anything


def test_resume_refuses_a_garbage_checkpoint(tiny_registry, tmp_path, capsys):
    out = tmp_path / "out"
    files.prepare_output_dir(out, command="train")
    (out / "all.eqx").write_bytes(checkpoint.MAGIC + b"\x05\x00")  # a half-written file
    code, err = _exit(["train", "tiny", "--out", str(out), "--resume", "--quiet"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "all.eqx" in err and "truncated" in err and "without --resume" in err
    assert sorted(p.name for p in out.iterdir()) == [files.MARKER, "all.eqx"]  # untouched


def test_faithful_refused_when_memory_is_short(monkeypatch, tmp_path, capsys):
    # DeepVIO faithful has ~1.5e9 parameters (Table 3's 1024..5820-channel convolutions):
    # parameters, gradients and Adam moments alone are 4 x 5.7 GiB.
    need = registry.estimate_memory("deepvio", "faithful", batch_size=8)
    assert need["optimizer"] == 4 * need["parameters"] and need["parameters"] > 5 * 2**30
    monkeypatch.setattr(command, "_mem_available", lambda: 16 * 2**30)
    code = cli.main(["train", "deepvio", "--config", "faithful", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "16.0 GiB are available" in err and "deepvio faithful needs" in err
    assert not any(tmp_path.iterdir())  # refused before rendering or writing anything


@pytest.mark.slow
def test_deepvio_small_from_the_command_line(tmp_path):
    # The acceptance check of the issue: a real subprocess with a progress bar, both stages.
    out = tmp_path / "deepvio"
    proc = subprocess.run(
        [sys.executable, "-m", "msjax", "train", "deepvio", "--config", "small", "--steps", "4",
         "--out", str(out)],
        capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert [s["name"] for s in summary["stages"]] == ["flow", "joint"]
    assert summary["steps"] == 4 and np.isfinite(summary["final_loss"])
    assert "deepvio flow" in proc.stderr and "deepvio joint" in proc.stderr  # tqdm bars
    assert "joint" in proc.stdout and "pose_error_t" in proc.stdout
    # The weights `msjax run --method deepvio --weights FILE` takes, with a fitted head.
    from msjax.vio import learned

    method, meta = learned.load(out / "method.eqx")
    assert method.name == "deepvio" and f"--weights {out / 'method.eqx'}" in proc.stdout
    assert np.all(np.isfinite(np.asarray(method.head_bias))) and meta["covariance"]["pairs"] > 0

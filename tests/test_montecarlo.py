"""Tests of msjax.studies.montecarlo: consistency, the sharded path, the command, bad arguments."""

import argparse
import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from msjax import files
from msjax.cli import montecarlo as montecarlo_command
from msjax.errors import InputError
from msjax.geometry import quaternion
from msjax.studies import montecarlo

# Short runs (brief: 10 s at 100 Hz IMU, 10 Hz VO) keep the 200-run study in one vmapped call.
SETTINGS = {"seconds": 10.0, "imu_rate": 100.0, "vo_rate": 10.0}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="msjax")
    montecarlo_command.add_parser(parser.add_subparsers(dest="command"))
    return parser


@pytest.fixture(scope="module")
def relative_report(tmp_path_factory):
    """The command end to end: 200 relative-mode runs in one chunk, JSON and plots written."""
    out = tmp_path_factory.mktemp("mc")
    args = _parser().parse_args([
        "montecarlo", "--runs", "200", "--seconds", "10", "--rate", "100", "--mode", "relative",
        "--seed", "0", "--json", str(out / "mc.json"), "--plot", str(out / "mc"), "--quiet",
    ])  # fmt: skip
    assert args.func(args) == 0
    # Its own outputs are msjax's: a second run into the same names replaces them unasked.
    outputs = [out / "mc.json", *montecarlo_command.plot_paths(out / "mc")]
    assert all(files.is_own_file(p) for p in outputs)
    return json.loads((out / "mc.json").read_text()), out


def test_command_writes_json_and_plots(relative_report):
    report, out = relative_report
    for key in ("runs", "mode", "anees", "anees_band", "final_position_error", "seconds_per_run"):
        assert key in report
    assert report["runs"] == 200 and report["mode"] == "relative"
    assert set(report["final_position_error"]) >= {"mean", "std"}
    for suffix in ("time", "distance", "nees"):
        png = out / f"mc_{suffix}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # 100 VO frames in 10 s: the curves are sampled at each.
    assert len(report["curves"]["anees"]) == 100


def test_consistency_relative_inside_band(relative_report):
    report, _ = relative_report
    lo, hi = report["anees_band"]
    # Bar-Shalom's 95% band of the ANEES of 200 consistent runs (chi2(1200) / 200): the
    # time-average of the per-step ANEES must lie inside (acceptance criterion).
    assert lo < report["anees"] < hi, report["anees"]
    assert report["status_counts"]["nees_invalid"] == 0


@pytest.mark.slow  # ~20 s: a second study of 200 runs, in absolute mode
def test_consistency_absolute_overconfident(relative_report):
    report, _ = relative_report
    lo, hi = report["anees_band"]
    absolute = montecarlo.study(
        jax.random.key(0), num_runs=200, mode="absolute", progress=False, **SETTINGS
    )
    print(f"ANEES relative {report['anees']:.3f}, absolute {absolute.anees:.3f}, "
          f"band [{lo:.3f}, {hi:.3f}]")  # fmt: skip
    # The chained pose's covariance ignores the correlation between consecutive chained poses,
    # so the filter is overconfident: measured ~100 at 20 s; assert clearly above the band.
    assert absolute.anees > 2 * hi


_SHARDED = textwrap.dedent(
    """
    import json, jax
    from msjax.studies import montecarlo
    assert len(jax.devices()) == 4, jax.devices()
    r = montecarlo.study(jax.random.key(7), num_runs=6, seconds=2.0, imu_rate=100.0,
                         vo_rate=10.0, chunk_size=3, progress=False)
    print(json.dumps({"anees": r.anees, "pe": r.position_error_mean.tolist(),
                      "he": r.heading_error_std.tolist(), "series": r.anees_series.tolist()}))
    """
)


@pytest.fixture(scope="module")
def local_seven():
    """6 runs of key 7 in one process, one chunk: the reference of the sharded tests."""
    return montecarlo.study(jax.random.key(7), num_runs=6, seconds=2.0, imu_rate=100.0,
                            vo_rate=10.0, chunk_size=6, progress=False)  # fmt: skip


def _same_runs(other: dict, local) -> None:
    # Same runs, same float64 operations per run; only the batching differs (1e-9, brief).
    np.testing.assert_allclose(other["pe"], local.position_error_mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(other["he"], local.heading_error_std, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(other["series"], local.anees_series, rtol=1e-9)
    assert abs(other["anees"] - local.anees) <= 1e-9 * abs(local.anees)


# Slow: compiles the sharded study on a device mesh, ~35 s on 2 cores.
@pytest.mark.slow
def test_sharded_matches_unsharded(local_seven):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", _SHARDED], env=env, capture_output=True,
                          text=True, timeout=300, check=False)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    # 6 runs, chunks of 3 padded to 4 on 4 devices: padding and sharding must not change a run.
    _same_runs(json.loads(proc.stdout.strip().splitlines()[-1]), local_seven)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# Slow: two JAX processes compile the sharded study, ~60 s on 2 cores.
@pytest.mark.slow
def test_two_processes_match_one(tmp_path, local_seven):
    """`msjax montecarlo` as two `jax.distributed` processes on 127.0.0.1 (one CPU device each)."""
    out = tmp_path / "two.json"
    argv = [sys.executable, "-m", "msjax", "montecarlo", "--seed", "7", "--runs", "6",
            "--seconds", "2", "--rate", "100", "--vo-rate", "10", "--chunk", "3", "--quiet",
            "--coordinator", f"127.0.0.1:{_free_port()}", "--num-processes", "2"]  # fmt: skip
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([*argv, "--process-id", str(i), *(["--json", str(out)] * (i == 0))],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in (0, 1)]  # fmt: skip
    texts = [p.communicate(timeout=400) for p in procs]
    for p, (stdout, stderr) in zip(procs, texts, strict=True):
        assert p.returncode == 0, stdout[-1000:] + stderr[-3000:]
    assert "2 processes, 2 devices" in texts[0][0]
    assert "process 1 of 2: done" in texts[1][0] and not list(tmp_path.glob("*.tmp*"))
    report = json.loads(out.read_text())
    assert report["processes"] == 2 and report["devices"] == 2 and report["runs"] == 6
    # Each process ran its half of each chunk of 3 (padded to 4) and both gathered all six.
    # The JSON holds the curves at the VO steps: compare them with the local study's (1e-9).
    local = local_seven.to_json()
    for name, values in local["curves"].items():
        np.testing.assert_allclose(report["curves"][name], values, rtol=1e-9, atol=1e-12)
    assert abs(report["anees"] - local["anees"]) <= 1e-9 * abs(local["anees"])
    assert report["status_counts"] == local["status_counts"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sequence": "traj9-none-empty"}, "unknown synthetic sequence"),
        ({"mode": "chained"}, "mode must be one of"),
        ({"seconds": -1.0}, "seconds must be"),
        ({"imu_rate": 100.0, "vo_rate": 30.0}, "whole number"),
        ({"num_runs": 0}, "num_runs"),
        ({"vo_sigma": (0.01, -1.0)}, "vo_sigma"),
        ({"seconds": 0.05}, "shorter than one VO interval"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    base = {"num_runs": 2, "seconds": 1.0, "imu_rate": 100.0, "vo_rate": 10.0}
    with pytest.raises(ValueError, match=match):
        montecarlo.simulate_runs(jax.random.key(0), **{**base, **kwargs})


def test_command_bad_arguments_exit_with_message(tmp_path):
    # Files the user owns are refused as outputs before any work (no --overwrite).
    (tmp_path / "notes.json").write_text("{}")
    (tmp_path / "mine_nees.png").write_bytes(b"a user's picture")
    parser = _parser()
    for argv, match in (
        (["--runs", "0"], "--runs must be >= 1"),
        (["--mode", "chained"], "mode must be one of"),
        (["--json", str(tmp_path / "missing" / "x.json")], "does not exist"),
        (["--json", str(tmp_path)], "is a folder"),
        (["--json", str(tmp_path / "notes.json")], "pass --overwrite"),
        (["--plot", str(tmp_path / "mine")], "pass --overwrite"),
        (["--coordinator", "127.0.0.1:1234"], "go together"),
        (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"],
         "must be HOST:PORT"),
        (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"],
         "--num-processes must be in"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
         r"--process-id must be in \[0, 2\)"),
    ):
        args = parser.parse_args(["montecarlo", *argv, "--quiet"])
        with pytest.raises(InputError, match=match):
            args.func(args)


def test_simulated_measurements_are_exact_without_noise():
    zero = montecarlo.imu.ImuNoise(0.0, 0.0, 0.0, 0.0)
    inputs, initial, truth = montecarlo.simulate_runs(
        jax.random.key(0), num_runs=1, seconds=1.0, imu_rate=100.0, vo_rate=10.0, noise=zero,
        vo_sigma=(1e-12, 1e-12), initial_sigma=(0.0,) * 6,
    )  # fmt: skip
    assert inputs.has_measurement.shape == (1, 100) and int(inputs.has_measurement.sum()) == 10
    # The first relative pose (t0 -> 0.1 s) against the trajectory itself: noise 1e-12.
    k = 9
    r0 = quaternion.to_matrix(initial.nominal.quaternion[0])
    dp = r0.T @ (truth.positions[k] - initial.nominal.position[0])
    np.testing.assert_allclose(inputs.z[0, k, :3], dp, atol=1e-10)

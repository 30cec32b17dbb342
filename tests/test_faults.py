"""Tests of msjax.studies.faults and `montecarlo.study(..., faults=...)` (issue 13 item 6)."""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.cli import montecarlo as montecarlo_command
from msjax.data import trajectories
from msjax.errors import InputError
from msjax.filters import eskf, imu, measurements
from msjax.studies import faults, montecarlo

# Short flights keep the study small: 27 runs (3 per class) of 2 s at 100 Hz IMU / 10 Hz VO,
# one compilation of the shared chunk function for the study and the command.
SETTINGS = {"seconds": 2.0, "imu_rate": 100.0, "vo_rate": 10.0}
RUNS = 27
SEED = 3


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="msjax")
    montecarlo_command.add_parser(parser.add_subparsers(dest="command"))
    return parser


@pytest.fixture(scope="module")
def result():
    return montecarlo.study(jax.random.key(SEED), num_runs=RUNS, progress=False,
                            faults=faults.FaultOptions(), **SETTINGS)  # fmt: skip


@pytest.mark.slow  # the fault study (module fixture): ~40 s of runs and compiles
def test_report_has_one_row_per_class_with_counts(result):
    assert isinstance(result, faults.FaultStudyResult)
    print("\n" + result.table())
    assert [r.name for r in result.reports] == list(faults.CLASSES)
    assert all(r.runs == RUNS // len(faults.CLASSES) for r in result.reports)
    report = json.loads(json.dumps(result.to_json()))
    assert report["runs"] == RUNS and set(report["classes"]) == set(faults.CLASSES)
    for row in report["classes"].values():
        for key in ("runs", "diverged", "non_finite", "anees", "anees_band", "gated", "counts",
                    "wall_seconds"):  # fmt: skip
            assert key in row
        lo, hi = row["anees_band"]
        assert 0 < lo < 6 < hi
    none = report["classes"]["none"]
    assert none["gated"] is None and sum(none["counts"].values()) == 0
    assert len(result.table().splitlines()) == 1 + len(faults.CLASSES)


@pytest.mark.slow  # the fault study
def test_faults_are_handled(result):
    by = {r.name: r for r in result.reports}
    for r in result.reports:
        assert r.non_finite == 0 and r.diverged == 0, r
    c = by["vo_outlier"].counts
    assert c["outliers"] > 0 and c["outliers_gated"] >= 0.95 * c["outliers"], c
    c = by["imu_spike"].counts
    assert c["spikes"] > 0 and c["spikes_skipped"] == c["spikes"] == c["imu_skipped"], c
    # NaN samples are skipped and never reach the state (non_finite == 0 above).
    c = by["imu_nan"].counts
    assert c["nans"] > 0 and c["nans_skipped"] == c["nans"] == c["imu_skipped"], c
    c = by["duplicate"].counts
    assert c["duplicates"] > 0 and c["duplicates_rejected"] == c["duplicates"], c
    for name in ("blackout", "drop"):
        assert by[name].counts["frames_lost"] > 0
    assert by["all"].gated is not None and by["all"].gated >= 0.95


@pytest.mark.slow  # the fault study
def test_command_matches_study_and_is_deterministic(result, tmp_path):
    out = tmp_path / "faults.json"
    args = _parser().parse_args([
        "montecarlo", "--faults", "--runs", str(RUNS), "--seconds", "2", "--rate", "100",
        "--seed", str(SEED), "--json", str(out), "--quiet",
    ])  # fmt: skip
    assert args.func(args) == 0
    report = json.loads(out.read_text())
    # A second study with the same seed (through the command): identical per-class results.
    for r in result.reports:
        row = report["classes"][r.name]
        assert row["counts"] == r.counts and row["diverged"] == r.diverged
        assert row["anees"] == r.anees and row["max_sigma_ratio"] == r.max_sigma_ratio


def _scenario(seconds=2.0, rate=100.0, stride=10):
    n = round(seconds * rate)
    t = np.arange(n + 1) / rate
    kin = trajectories.kinematics("traj1", t)
    return {
        "kinematics": kin,
        "vo_index": jnp.arange(stride, n + 1, stride),
        "noise": imu.MTI_G_710,
        "vo_sigma": jnp.asarray(montecarlo.DEFAULT_VO_SIGMA),
        "initial_sigma": jnp.repeat(jnp.asarray(montecarlo.DEFAULT_INITIAL_SIGMA), 3),
    }


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_each_class_injects_something():
    """Every class changes the filter's input stream relative to the fault-free run."""
    options = faults.FaultOptions(drop_probability=0.5, duplicate_probability=0.5,
                                  spike_probability=0.1, nan_probability=0.1,
                                  outlier_probability=0.5)  # fmt: skip
    table = options.table(jnp.float64)
    scen = _scenario()

    def one(params, scen):
        return faults.simulate_run(jax.random.key(11), params, **scen)

    inputs, _, draw, delivered = jax.jit(jax.vmap(one, in_axes=(0, None)))(table, scen)
    row = {name: i for i, name in enumerate(options.classes)}

    def at(tree, name):
        return jax.tree_util.tree_map(lambda a: np.asarray(a[row[name]]), tree)

    ref, ref_draw = at(inputs, "none"), at(draw, "none")
    assert ref_draw.delivered.all() and not ref_draw.outlier.any() and not ref_draw.spike.any()
    assert np.isfinite(ref.gyro).all() and np.isfinite(ref.accel).all()
    steps = np.asarray(scen["vo_index"]) - 1
    for name in ("blackout", "drop"):
        x, d = at(inputs, name), at(draw, name)
        assert (~d.delivered).sum() > 0, name
        assert (x.has_measurement != ref.has_measurement).any(), name
        assert (x.clone_after != ref.clone_after).any(), name
    # A blackout is one contiguous window of frames.
    lost = np.flatnonzero(~at(draw, "blackout").delivered)
    assert np.all(np.diff(lost) == 1) and 8 <= lost.size <= 11
    # Duplicates: the delivered stream holds the copies; deduplication removes them all.
    d, dup_has = at(draw, "duplicate"), np.asarray(delivered[row["duplicate"]])
    assert d.duplicate.sum() > 0 and dup_has.sum() == ref.has_measurement.sum() + d.duplicate.sum()
    np.testing.assert_array_equal(at(inputs, "duplicate").has_measurement, ref.has_measurement)
    # Spikes: beyond the filter's limits where injected, the samples untouched elsewhere.
    x, d = at(inputs, "imu_spike"), at(draw, "imu_spike")
    assert d.spike.sum() > 0
    big = (np.linalg.norm(x.accel, axis=-1) > options.accel_limit) | (
        np.linalg.norm(x.gyro, axis=-1) > options.gyro_limit
    )
    np.testing.assert_array_equal(big, d.spike)
    np.testing.assert_array_equal(x.accel[~d.spike], ref.accel[~d.spike])
    x = at(inputs, "imu_nan")
    bad = ~(np.isfinite(x.accel).all(-1) & np.isfinite(x.gyro).all(-1))
    np.testing.assert_array_equal(bad, at(draw, "imu_nan").nan.any(-1))
    assert bad.sum() > 0
    # Outliers: wrong by at least the outlier size where injected, the same elsewhere.
    x, d = at(inputs, "vo_outlier"), at(draw, "vo_outlier")
    assert d.outlier.sum() > 0
    dz = np.linalg.norm(x.z[steps, :3] - ref.z[steps, :3], axis=-1)
    assert np.all(dz[d.outlier] > 0.5 * options.outlier_translation)
    np.testing.assert_allclose(dz[~d.outlier], 0.0, atol=1e-12)
    # Jitter: small changes of every IMU sample and VO measurement (1 ms, 2 ms).
    x = at(inputs, "jitter")
    dg = np.abs(x.gyro - ref.gyro).max(-1)
    assert np.all(dg < 0.05) and np.mean(dg > 0) > 0.9
    dz = np.abs(x.z[steps] - ref.z[steps]).max(-1)
    assert np.all(dz < 0.01) and np.all(dz > 0)


def test_deduplicate_rejects_repeated_frame_times():
    t = jnp.asarray([0.0, 0.1, 0.1, 0.0, 0.2, 0.15, 0.3])
    has = jnp.asarray([False, True, True, False, True, True, True])
    keep = faults.deduplicate(t, has)
    np.testing.assert_array_equal(keep, [False, True, False, False, True, False, True])


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_imu_limits_skip_spikes_and_hold_keeps_time():
    n = 30
    scen = _scenario(seconds=n / 100.0, stride=10)
    params = faults.FaultOptions().params("none")
    inputs, initial, _, _ = faults.simulate_run(jax.random.key(0), params, **scen)
    run = jax.jit(eskf.run, static_argnames=("model", "hold_skipped"))
    kwargs = {"model": measurements.RelativePose(), "imu_limits": (50.0, 10.0)}
    spiked = inputs._replace(accel=inputs.accel.at[12].add(jnp.asarray([300.0, 0.0, 0.0])),
                             gyro=inputs.gyro.at[20, 1].set(jnp.nan))  # fmt: skip
    # Hold replaces the whole sample (gyro and accel) by the last usable one.
    held = inputs._replace(
        accel=inputs.accel.at[12].set(inputs.accel[11]).at[20].set(inputs.accel[19]),
        gyro=inputs.gyro.at[12].set(inputs.gyro[11]).at[20].set(inputs.gyro[19]),
    )
    out = run(eskf.NoiseParams.from_imu_noise(imu.MTI_G_710), spiked, initial, hold_skipped=True,
              **kwargs)  # fmt: skip
    ref = run(eskf.NoiseParams.from_imu_noise(imu.MTI_G_710), held, initial, hold_skipped=True,
              **kwargs)  # fmt: skip
    skipped = (np.asarray(out.status) & eskf.IMU_SKIPPED) != 0
    np.testing.assert_array_equal(np.flatnonzero(skipped), [12, 20])
    assert not ((np.asarray(ref.status) & eskf.IMU_SKIPPED) != 0).any()
    # The skipped samples are replaced by the previous ones, bit for bit (float64 exact).
    np.testing.assert_array_equal(out.states.position, ref.states.position)
    np.testing.assert_array_equal(out.covariance_diag, ref.covariance_diag)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"classes": ("none", "bogus")}, "unknown fault class"),
        ({"classes": ()}, "no fault class"),
        ({"classes": ("none", "none")}, "repeated"),
        ({"drop_probability": 1.5}, "drop_probability must be in"),
        ({"spike_accel": float("nan")}, "spike_accel must be"),
        ({"gate_probability": 1.0}, "gate_probability"),
    ],
)
def test_bad_fault_options_raise_input_error(kwargs, match):
    with pytest.raises(InputError, match=match):
        faults.FaultOptions(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "absolute"}, "need mode 'relative'"),
        ({"num_runs": 3}, "3 runs for 9 fault classes"),
        ({"vo_rate": 100.0}, "imu_rate / vo_rate >= 2"),
        ({"faults": faults.FaultOptions(blackout_seconds=5.0)}, "blackout_seconds"),
    ],
)
def test_study_rejects_faults_that_do_not_fit(kwargs, match):
    base = {"num_runs": 9, **SETTINGS, "faults": faults.FaultOptions(), "progress": False}
    with pytest.raises(InputError, match=match):
        montecarlo.study(jax.random.key(0), **{**base, **kwargs})


def test_command_bad_fault_arguments_raise_input_error(tmp_path):
    parser = _parser()
    for argv, match in (
        (["--fault-classes", "none,bogus"], "unknown fault class 'bogus'"),
        (["--plot", str(tmp_path)], "--plot is not available"),
        (["--mode", "absolute"], "need mode 'relative'"),
    ):
        args = parser.parse_args(["montecarlo", "--faults", "--runs", "9", "--quiet", *argv])
        with pytest.raises(InputError, match=match):
            args.func(args)

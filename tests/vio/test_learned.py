"""Tests of msjax.vio.learned (learned odometry in the pipeline) and msjax.studies.learned.

The pipeline's wiring is tested with a stand-in network that integrates the gyro (cheap to
compile, exact to check); the DeepVIO itself is saved and loaded, and trained on first use by
`msjax run --method deepvio` in the slow pass.
"""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax import cli
from msjax.data import synthetic
from msjax.errors import InputError
from msjax.geometry import quaternion, so3
from msjax.nets import checkpoint
from msjax.studies import learned as learned_study
from msjax.studies import report
from msjax.vio import learned, visual
from msjax.vio import pipeline as pl
from msjax.vio.frames import initial_nominal

RES = (32, 24)


class GyroNet(eqx.Module):
    """A stand-in pose network: no translation, the rotation of the summed gyro samples (the
    images are read, weighted by zero, so their shapes are checked)."""

    dt: float

    def __call__(self, visible, thermal, imu, state, *, inference=False):
        assert visible.shape == (2, RES[1], RES[0]) and thermal.shape == visible.shape
        rot = jnp.sum(imu[:, :3], axis=0) * self.dt
        seen = 0.0 * (jnp.mean(visible) + jnp.mean(thermal))
        return jnp.concatenate([jnp.zeros(3, rot.dtype), rot]) + seen, state


@pytest.fixture(scope="module")
def tiny():
    """1 s of traj2 at 64 x 48 (20 frames, 200 IMU samples at 200 Hz)."""
    return synthetic.sequence("traj2-none-empty", duration=1.0, resolution=(64, 48), cache=False)


def _gyro_method():
    return learned.new("deepvio", "small", RES, GyroNet(1.0 / 200.0), None)


def test_network_inputs_are_the_frames_and_imu_windows(tiny):
    fr = pl.prepare(tiny, "visible_left")
    x = learned.network_inputs(tiny, fr, RES)
    n = fr.times.shape[0] - 1
    assert x.visible.shape == (n, 2, RES[1], RES[0]) and x.thermal.shape == x.visible.shape
    assert x.imu.shape == (n, 10, 6) and x.visible.dtype == np.float32
    assert 0.0 <= x.visible.min() and x.visible.max() <= 1.0 and x.thermal.max() <= 1.0
    np.testing.assert_array_equal(x.visible[1:, 0], x.visible[:-1, 1])  # k+1 of pair k
    first = np.asarray(tiny.imu.gyro)[fr.imu_index[3]:fr.imu_index[4]]
    np.testing.assert_allclose(x.imu[3, :, :3], first, rtol=1e-6)
    cams = {k: v for k, v in tiny.cameras.items() if k.startswith("visible")}
    no_thermal = dataclasses.replace(tiny, cameras=cams, stereo_pairs={
        "visible": tiny.stereo_pairs["visible"]})
    with pytest.raises(InputError, match="no camera thermal_left"):
        learned.network_inputs(no_thermal, fr, RES)
    uneven = fr._replace(imu_index=fr.imu_index + (np.arange(fr.imu_index.size) == 5))
    with pytest.raises(InputError, match="differ in length"):
        learned.network_inputs(tiny, uneven, RES)


def test_covariance_head_recovers_heteroscedastic_noise():
    rng = np.random.default_rng(0)
    n = 4000
    motion = rng.normal(size=(n, 6)) * np.array([0.1, 0.1, 0.1, 0.01, 0.01, 0.01])
    imu = rng.normal(size=(n, 10, 6)) * 0.5
    feats = np.asarray(learned.covariance_features(motion, imu))
    w_true = np.zeros((6, 3))
    w_true[:3, 0], w_true[3:, 2] = 0.8, 1.2  # translation noise grows with |t|, rotation with ω
    b_true = np.log(np.array([1e-5, 1e-5, 1e-5, 1e-6, 1e-6, 1e-6]))
    sigma = np.exp(0.5 * (b_true + feats @ w_true.T))
    target = motion + rng.normal(size=(n, 6)) * sigma
    w, b, values = learned._fit_head(jnp.asarray(motion), jnp.asarray(target), jnp.asarray(feats))
    np.testing.assert_allclose(np.asarray(b), b_true, atol=0.15)
    np.testing.assert_allclose(np.asarray(w), w_true, atol=0.15)
    assert float(values[-1]) < float(values[0]) - 0.1  # better than one variance per axis
    # The fitted model is calibrated: ~95% of the normalised residuals inside the 95% bound.
    s = np.asarray(learned.log_variance(w, b, jnp.asarray(feats)))
    nis = np.sum((target - motion) ** 2 * np.exp(-s), axis=-1)
    assert 0.93 < np.mean(nis <= 12.5916) < 0.97


def test_learned_rows_in_the_pipeline(tiny, tmp_path):
    method = _gyro_method()
    fr = pl.prepare(tiny, "visible_left")

    def measure(config):  # the classical rows: perfect VO, it is not what is tested here
        return visual.from_body_motions(np.zeros((19, 6)), np.broadcast_to(np.eye(6), (19, 6, 6)))

    out = pl.run_sequence(tiny, ["visible", "multispectral"], measure=measure, progress=False,
                          learned={"gyro": method})  # fmt: skip
    block = out["results"]["multispectral"]
    assert list(block) == ["ins", "vo", "ekf", "gyro", "gyro+ekf"]
    assert "gyro" not in out["results"]["visible"]
    vm = learned.measurements(method, tiny, fr)
    assert vm.ok.all() and block["gyro"]["counts"]["slots"][0]["measured"] == 19
    # The chained motions: the gyro's rotation, no translation.
    traj = out["trajectories"]["multispectral"]["gyro"]
    np.testing.assert_allclose(traj.positions, np.broadcast_to(traj.positions[0], (20, 3)))
    r = np.asarray(quaternion.to_matrix(traj.quaternions))
    gt = np.asarray(quaternion.to_matrix(fr.groundtruth.quaternions))
    angle = np.linalg.norm(np.asarray(so3.log(np.swapaxes(gt, -1, -2) @ r)), axis=-1)
    assert angle.max() < 5e-3  # 1 s of noisy gyro, summed per pair
    # The fused row is the filter on exactly these measurements.
    filt = pl.run_filter(fr, [vm], params=out["params"])
    np.testing.assert_allclose(out["trajectories"]["multispectral"]["gyro+ekf"].positions,
                               filt.trajectory.positions, atol=1e-12)  # fmt: skip
    assert block["gyro+ekf"]["counts"]["given"] == [19]
    assert 0 <= block["gyro+ekf"]["counts"]["within_95"][0] <= 19
    json.dumps(report.summary(out), allow_nan=False)
    table = report.format_table(out)
    assert "multispectral  gyro+ekf" in table and "19/19" in table
    written = report.write_outputs(out, tmp_path)
    assert str(tmp_path / "multispectral_gyro+ekf.tum") in written
    with pytest.raises(ValueError, match="include it in configs"):
        pl.run_sequence(tiny, ["visible"], measure=measure, progress=False,
                        learned={"gyro": method})  # fmt: skip
    no_imu = dataclasses.replace(tiny, imu=None)
    out = pl.run_sequence(no_imu, ["multispectral"], measure=measure, progress=False,
                          learned={"gyro": method})  # fmt: skip
    assert out["results"]["multispectral"]["gyro+ekf"]["status"] == pl.ABSENT_NO_IMU


def test_weights_file_round_trip_and_bad_files(tmp_path):
    method = learned.new("deepvio", "small", (96, 72))
    method = eqx.tree_at(lambda m: m.head_bias, method, jnp.arange(6, dtype=jnp.float32))
    path = learned.save(tmp_path / "w.eqx", method, {"note": "test"})
    back, meta = learned.load(path)
    assert meta["note"] == "test" and back.resolution == (96, 72) and back.name == "deepvio"
    arrays = eqx.filter(method, eqx.is_array), eqx.filter(back, eqx.is_array)
    for a, b in zip(*map(jax.tree.leaves, arrays), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = tmp_path / "net.eqx"  # a `msjax train` checkpoint, not a method's file
    checkpoint.save(other, method.model, method.state, None, 3, name="deepvio", config="small")
    with pytest.raises(InputError, match="not a learned method's weights"):
        learned.load(other)
    garbage = tmp_path / "garbage.eqx"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="garbage.eqx"):
        learned.load(garbage)
    with pytest.raises(InputError, match="no such weights file"):
        learned.load(tmp_path / "none.eqx")
    with pytest.raises(InputError, match="not 'other'"):
        learned_study.load_or_train("other", weights=str(path))


def test_run_refuses_a_weights_file_that_is_not_a_method(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "w.eqx").write_bytes(b"nope")
    code = cli.main(["run", "--method", "deepvio", "--weights", "w.eqx", "--duration", "1",
                     "--resolution", "64x48"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "w.eqx" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.eqx"]


@pytest.mark.slow
def test_run_method_deepvio_trains_on_first_use(tmp_path, capsys, monkeypatch):
    """`msjax run --method deepvio` with no weights anywhere: it trains under the protocol
    (progress bars), caches the weights and runs; the second run takes them from the cache."""
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    argv = ["run", "--method", "deepvio", "--config", "multispectral", "--duration", "2",
            "--resolution", "320x240", "--json", "run.json", "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "training the small network" in out and "deepvio: weights" in out
    path = learned_study.weights_path("deepvio")
    assert path is not None and path.is_file()
    block = json.loads((tmp_path / "run.json").read_text())["results"]["multispectral"]
    for name in ("deepvio", "deepvio+ekf"):
        assert block[name]["status"] == "ok" and block[name]["ate"]["rmse"] < 1.0
    assert cli.main([*argv, "--overwrite"]) == 0
    again = capsys.readouterr().out
    assert "training" not in again and f"deepvio: weights {path}" in again
    # The weights read back from the cache run as the trained ones did (under the tests'
    # strict dtype promotion too: equinox's batch norm is called under standard promotion).
    block = json.loads((tmp_path / "run.json").read_text())["results"]["multispectral"]
    for name in ("deepvio", "deepvio+ekf"):
        assert block[name]["status"] == "ok" and block[name]["ate"]["rmse"] < 1.0


@pytest.mark.slow
def test_fine_tuning_through_the_filter_lowers_the_trajectory_error(tiny):
    """`fine_tune` on a run whose motion head is 30% too long: the gradient through the EKF
    (`filter_ate`, `graph.fuse`) pulls it back, and the true heads give a near-exact path."""
    fr = pl.prepare(tiny, "visible_left")
    r = np.asarray(quaternion.to_matrix(fr.groundtruth.quaternions))
    p = np.asarray(fr.groundtruth.positions)
    true = np.concatenate([np.einsum("mji,mj->mi", r[:-1], p[1:] - p[:-1]),
                           np.asarray(so3.log(np.swapaxes(r[:-1], -1, -2) @ r[1:]))], 1)
    hidden = np.concatenate([true / 0.1, np.zeros_like(true)], 1)  # D = 12, the small head's
    local = fr.imu_index - fr.imu_index[0]
    imu = learned.network_inputs(tiny, fr, RES).imu
    runs = learned_study.FilterRuns(
        hidden[None], imu[None], np.diff(fr.imu_times)[None], fr.gyro[None, :-1],
        fr.accel[None, :-1], (local[1:] - 1)[None],
        jax.tree.map(lambda a: np.asarray(a)[None], initial_nominal(fr)),
        p[None], ("tiny",))  # fmt: skip
    # σ = 1 cm and 10 mrad per pair: the 30% long motions (about 1.5 cm) pass the gate.
    exact = learned.Heads(np.eye(6, 12), np.zeros(6), np.zeros((6, 3)), np.full(6, np.log(1e-4)))
    params = learned_study._params()
    assert float(learned_study.filter_ate(exact, runs, 0.1, params)[0]) < 5e-3
    method = learned.with_heads(learned.new("deepvio", "small", RES),
                                exact._replace(weight=1.3 * np.eye(6, 12)))  # fmt: skip
    tuned, history = learned_study.fine_tune(method, runs, steps=15, learning_rate=0.01)
    assert np.all(np.isfinite(history)) and min(history) < history[0] - 0.2
    after = learned_study.filter_ate(learned.heads(tuned), runs, 0.1, params)[0]
    assert np.log(float(after)) == pytest.approx(min(history), abs=1e-3)  # the best heads

"""Tests of msjax.vio.pipeline: the EKF on simulated VO, the real front-end + back-end on tiny
synthetic and EuRoC data, and failure handling.

Compiled functions are shared: every EKF run of this module uses one sequence length (SIM's
frames) and the pipeline's two-slot form, so `eskf.run` compiles once per measurement model.
"""

import dataclasses
import json

import numpy as np
import pytest

from msjax.data import synthetic
from msjax.data.sequence import CameraStream, LazyImages
from msjax.geometry import quaternion, se3, so3
from msjax.studies import report
from msjax.vio import pipeline as pl
from msjax.vio import visual

SIGMA_VO = np.array([0.005, 0.005, 0.005, 1e-3, 1e-3, 1e-3])  # m, rad per frame pair


@pytest.fixture(scope="module")
def sim_sequence():
    """3 s of traj1 (60 frames, 600 IMU samples); nothing is rendered (no images are read)."""
    return synthetic.sequence("traj1-none-empty", duration=3.0, cache=False)


def _matrix(pose: se3.Pose) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = np.asarray(pose.rotation), np.asarray(pose.translation)
    return m


# --------------------------------------------------------------------------- simulated VO


def _true_motions(fr: pl.Frames) -> np.ndarray:
    r = np.asarray(quaternion.to_matrix(fr.groundtruth.quaternions))
    p = np.asarray(fr.groundtruth.positions)
    dp = np.einsum("mji,mj->mi", r[:-1], p[1:] - p[:-1])
    dr = np.einsum("mji,mjk->mik", r[:-1], r[1:])
    return np.concatenate([dp, np.asarray(so3.log(dr))], axis=1)


def _simulated_vo(fr, seed, *, fail=(), outlier=None):
    """Noisy true body motions (SIGMA_VO) with failed pairs and one optional gross outlier."""
    rng = np.random.default_rng(seed)
    z = _true_motions(fr)
    noise = rng.normal(size=z.shape) * SIGMA_VO
    z = np.concatenate([z[:, :3] + noise[:, :3],
                        np.asarray(so3.log(so3.exp(z[:, 3:]) @ so3.exp(noise[:, 3:])))], axis=1)
    if outlier is not None:
        z[outlier, :3] += 0.5  # 0.5 m off with σ = 5 mm: NIS ~ 3e4, far beyond the gate
    ok = np.ones(z.shape[0], bool)
    ok[list(fail)] = False
    cov = np.broadcast_to(np.diag(SIGMA_VO**2), (z.shape[0], 6, 6))
    return visual.from_body_motions(z, cov, ok)


def test_simulated_vo_through_every_method_with_gating_skips_and_a_failure(sim_sequence):
    fr = pl.prepare(sim_sequence, "visible_left")
    assert fr.times.shape == (60,) and fr.imu_times.shape == (591,)
    failed_pairs = range(20, 35)

    def measure(config):
        if config == "fourway":
            raise RuntimeError("simulated front-end crash")
        if config == "thermal":
            return _simulated_vo(fr, 2, fail=failed_pairs, outlier=40)
        return _simulated_vo(fr, 1)

    out = pl.run_sequence(sim_sequence, ["visible", "thermal", "fourway", "union"],
                          measure=measure, progress=False)
    summary = {k: out[k] for k in ("sequence", "seed", "frames", "results")}
    json.dumps(summary, allow_nan=False)  # plain JSON, no NaN
    assert out["frames"] == 60 and set(out["results"]) == {"visible", "thermal", "fourway",
                                                            "union"}
    four = out["results"]["fourway"]
    assert four["vo"]["status"] == four["ekf"]["status"] == (
        "failed: RuntimeError: simulated front-end crash")
    assert four["ins"]["status"] == "ok"
    for config in ("visible", "thermal", "union"):
        res = out["results"][config]
        for method in pl.METHODS:
            assert res[method]["status"] == "ok", (config, method)
            assert set(res[method]["ate"]) >= {"rmse", "mean", "median", "max"}
        for traj in out["trajectories"][config].values():
            assert np.all(np.isfinite(traj.positions)) and traj.num_poses == 60
    therm = out["results"]["thermal"]["ekf"]["counts"]
    assert therm["skipped"] == [15] and therm["gated"] == [1] and therm["used"] == [59 - 16]
    union = out["results"]["union"]["ekf"]["counts"]
    assert union["used"] == [59, 59 - 16] and union["gated"] == [0, 1]
    ate = {c: {m: out["results"][c][m]["ate"]["rmse"] for m in pl.METHODS}
           for c in ("visible", "thermal", "union")}  # fmt: skip
    # VO noise 5 mm / 0.06° per pair over 3 s: the VO random walk is ~2 cm; the INS alone with
    # unknown biases drifts ~10 cm; the EKF fusing both must beat each of them on the
    # fully measured "visible" VO, and fusing two VO sources must beat the thermal one alone.
    assert ate["visible"]["ekf"] < min(ate["visible"]["vo"], ate["visible"]["ins"])
    assert ate["union"]["ekf"] < ate["thermal"]["ekf"]


def test_params_route_changes_the_filter_and_defaults_are_the_preset(sim_sequence):
    from msjax.filters import eskf
    from msjax.vio import params as vp

    fr = pl.prepare(sim_sequence, "visible_left")

    def measure(config):
        return _simulated_vo(fr, 1)

    def ekf(params):
        out = pl.run_sequence(sim_sequence, ["visible"], measure=measure, progress=False,
                              params=params)  # fmt: skip
        return out, np.asarray(out["trajectories"]["visible"]["ekf"].positions)

    default_out, default = ekf(None)
    preset = vp.for_sequence(sim_sequence)
    assert default_out["params"] is not None
    np.testing.assert_array_equal(ekf(preset)[1], default)  # None is the preset, exactly
    # The VO scale reaches the filter: 100x the VO variance is the same as giving the EKF the
    # scaled covariances directly, and moves the estimate.
    loose = preset.replace(vo_variance_scale={"visible": 100.0})
    scaled = _simulated_vo(fr, 1)
    scaled = scaled._replace(z_cov=scaled.z_cov * 100.0)
    direct = np.asarray(pl.run_filter(fr, [scaled], params=preset).trajectory.positions)
    np.testing.assert_allclose(ekf(loose)[1], direct, rtol=0, atol=1e-12)
    assert np.max(np.abs(direct - default)) > 1e-4
    # The IMU noise reaches it too: log densities (what `tuning.fit` returns) 10x larger.
    logs = eskf.NoiseParams(*(x + np.log(10.0) for x in preset.imu_noise))
    noisy = preset.replace(imu_noise=logs)
    assert np.max(np.abs(ekf(noisy)[1] - default)) > 1e-4
    # A sequence whose data source has no preset: one clear error before any work, naming
    # what to pass; with the parameters given it runs.
    other = dataclasses.replace(sim_sequence, metadata={**sim_sequence.metadata,
                                                        "source": "my-rig"})  # fmt: skip
    with pytest.raises(ValueError, match=r"'my-rig' has no IMU noise preset.*params="):
        pl.run_sequence(other, ["visible"], measure=measure, progress=False)
    with pytest.raises(TypeError, match="VioParams"):
        pl.run_sequence(sim_sequence, ["visible"], measure=measure, params={"gate": 0.9})


def test_prepare_rejects_frames_off_the_imu_grid(sim_sequence):
    cam = sim_sequence.cameras["visible_left"]
    shifted = dataclasses.replace(cam, timestamps=cam.timestamps + 0.0021)
    seq = dataclasses.replace(sim_sequence, cameras={**sim_sequence.cameras,
                                                     "visible_left": shifted})
    with pytest.raises(ValueError, match=r"frame 0 at .* has no IMU sample"):
        pl.prepare(seq, "visible_left")
    with pytest.raises(ValueError, match="frames must be >= 2"):
        pl.prepare(sim_sequence, "visible_left", frames=1)
    with pytest.raises(ValueError, match="unknown configuration"):
        pl.run_sequence(sim_sequence, ["infrared"])


def _blacked_out(seq, modality):
    """`seq` with the cameras of `modality` replaced by all-zero images of the same size."""
    cams = dict(seq.cameras)
    for name, cam in seq.cameras.items():
        if cam.modality == modality:
            dtype = np.uint16 if modality == "thermal" else np.uint8
            w, h = cam.resolution
            zeros = LazyImages(lambda i, h=h, w=w, dtype=dtype: np.zeros((h, w), dtype),
                               len(cam.images))  # fmt: skip
            cams[name] = dataclasses.replace(cam, images=zeros)
    assert isinstance(next(iter(cams.values())), CameraStream)
    return dataclasses.replace(seq, cameras=cams)


# --------------------------------------------------------------------------- real front-end


@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory):
    """1.5 s of traj1 at 320x240 (30 frames), rendered into a temporary cache."""
    mp = pytest.MonkeyPatch()
    mp.setenv("MSJAX_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield synthetic.sequence("traj1-none-empty", duration=1.5, resolution=(320, 240))
    mp.undo()


@pytest.mark.slow  # ~60 s on 2 cores, most of it the one compilation of the batched back-end
def test_tiny_synthetic_sequence_every_configuration_and_blacked_out_thermal(tiny_sequence):
    out = pl.run_sequence(tiny_sequence, pl.CONFIGS, progress=False)
    assert out["frames"] == 30
    for config in pl.CONFIGS:
        res = out["results"][config]
        assert [res[m]["status"] for m in pl.METHODS] == ["ok"] * 3, config
        slots = res["vo"]["counts"]["slots"]
        for slot in slots:
            assert sum(slot["frontend_status"].values()) == sum(slot["vo_status"].values()) == 29
        for traj in out["trajectories"][config].values():
            assert np.all(np.isfinite(traj.positions)) and np.all(np.isfinite(traj.quaternions))
    # The visible VO on clean 320x240 images: the VO within 2 cm of the ground truth over the
    # 1.5 s (~0.8 m travelled; measured ~4 mm), the EKF likewise. The renders are noise-free,
    # so a pair goes unmeasured only if its BA inliers drop under visual.MIN_INLIERS (20);
    # measured: 51-71 per pair (median 61), all 29 pairs measured. At least 27 of 29 leaves
    # room to retune the front-end or MIN_INLIERS. A front-end or RANSAC regression loses most
    # pairs, so it still fails.
    vis = out["results"]["visible"]
    slot = vis["vo"]["counts"]["slots"][0]
    assert slot["pairs"] == 29 and slot["measured"] >= 27
    assert vis["vo"]["ate"]["rmse"] < 0.02 and vis["ekf"]["ate"]["rmse"] < 0.02

    # A blacked-out thermal modality: statuses and skipped measurements, no exception, no NaN.
    dark = pl.run_sequence(_blacked_out(tiny_sequence, "thermal"), ["thermal", "union"],
                           progress=False)  # fmt: skip
    therm = dark["results"]["thermal"]
    assert therm["vo"]["counts"]["slots"][0]["frontend_status"] == {"blank_image": 29}
    assert therm["ekf"]["counts"]["skipped"] == [29] and therm["ekf"]["counts"]["used"] == [0]
    union = dark["results"]["union"]
    assert union["ekf"]["counts"]["used"] == [29, 0]
    for config in ("thermal", "union"):
        for traj in dark["trajectories"][config].values():
            assert np.all(np.isfinite(traj.positions))
    # Without thermal measurements the union EKF is the visible EKF (the empty slot is skipped).
    np.testing.assert_allclose(dark["trajectories"]["union"]["ekf"].positions,
                               out["trajectories"]["visible"]["ekf"].positions, atol=1e-9)


@pytest.mark.slow  # ~10 s after the back-end compilation above (EuRoC images, 752x480)
def test_euroc_static_frames_give_less_than_a_centimetre_of_vo_motion(shared_data):
    from msjax.data import euroc

    seq = euroc.read_sequence(shared_data / "euroc_v101_stereo")
    assert pl.available_configs(seq) == ("visible",)
    out = pl.run_sequence(seq, ["visible", "thermal"], progress=False)
    vis = out["results"]["visible"]
    assert vis["vo"]["counts"]["slots"][0]["measured"] == 9
    vo = out["trajectories"]["visible"]["vo"]
    # The MAV is at rest (0.4 mm of ground-truth motion over the 10 frames): the VO's total
    # frame-to-frame motion must stay below 1 cm (issue 5 acceptance).
    steps = np.linalg.norm(np.diff(np.asarray(vo.positions), axis=0), axis=1)
    assert steps.sum() < 0.01, steps
    assert out["results"]["thermal"]["vo"]["status"].startswith("failed: ValueError")
    assert vis["ekf"]["status"] == "ok"


def test_format_table_shows_measured_pairs_per_modality():
    entry = {"ate": {"rmse": 0.5}, "rpe": {"translation": {"rmse": 0.01},
                                           "rotation_deg": {"rmse": 0.1}},
             "drift_percent": 2.0, "status": "ok"}  # fmt: skip
    counts = {"slots": [{"measured": 7, "pairs": 9}, {"measured": 0, "pairs": 9}]}
    result = {"sequence": "s", "seed": 0, "frames": 10, "results": {"union": {
        "ins": entry, "vo": {**entry, "counts": counts}, "ekf": {**entry, "counts": {}}}}}
    lines = report.format_table(result).splitlines()
    assert "VO used" in lines[1]
    ins, vo, ekf = lines[3:6]
    assert ins.split()[-2:] == ["-", "ok"]
    assert vo.split()[-2:] == ekf.split()[-2:] == ["7/9+0/9", "ok"]


def test_a_configuration_failing_on_bad_input_is_recorded_as_an_input_error(sim_sequence):
    # An InputError (an undecodable image) is bad input: its one line is in "input_errors",
    # which the command line turns into exit 2; any other exception is not.
    from msjax.data import DataFormatError

    def measure(config):
        if config == "visible":
            raise DataFormatError("seq/cam0/data/5.png: image (frame 2)\ncannot be decoded")
        raise RuntimeError("simulated front-end crash")

    out = pl.run_sequence(sim_sequence, ["visible", "thermal"], measure=measure, progress=False)
    assert out["input_errors"] == {"visible": "seq/cam0/data/5.png: image (frame 2) cannot be "
                                   "decoded"}  # fmt: skip
    assert out["results"]["visible"]["vo"]["status"].startswith("failed: DataFormatError")
    assert out["results"]["thermal"]["ekf"]["status"].startswith("failed: RuntimeError")

"""Tests of msjax.data.synthetic (GRID, lazy sequences, IMU, caching, FFC) and trajectories."""

import numpy as np
import pytest

from msjax import cli
from msjax.data import euroc, render, scene, synthetic, trajectories
from msjax.filters import imu as imu_model
from msjax.geometry import quaternion, so3

SMALL = (96, 72)


def _no_render(*args, **kwargs):
    raise AssertionError("a frame was rendered")


def test_grid_names():
    assert len(synthetic.GRID) == 32 and len(set(synthetic.GRID)) == 32
    assert synthetic.GRID[0] == "traj1-none-empty" and synthetic.GRID[-1] == "traj4-both-objects"
    with pytest.raises(ValueError, match="traj1-none-empty"):
        synthetic.sequence("traj5-none-empty")


def test_every_name_addressable_without_rendering(monkeypatch):
    monkeypatch.setattr(render, "render_frame", _no_render)
    for name in synthetic.GRID:
        seq = synthetic.sequence(name, duration=3.0, resolution=SMALL, cache=False)
        assert set(seq.cameras) == set(synthetic.CAMERAS)
        assert seq.stereo_pairs["multispectral"] == ("visible_left", "thermal_left")
        assert len(seq.cameras["visible_left"].images) == 60  # 3 s at 20 Hz
        cls = name.split("-")[1]
        want = {"none": set(), "visible": {"visible"}, "thermal": {"thermal"}}.get(
            cls, {"visible", "thermal"}
        )
        assert set(seq.metadata["interference"]) == want
        for a, b in seq.metadata["interference"].values():
            # Each window covers 30-40 % of the duration, inside the sequence.
            assert 0.3 * 3.0 - 1e-9 <= b - a <= 0.4 * 3.0 + 1e-9 and 0.0 <= a < b <= 3.0
        assert seq.cameras["thermal_left"].resolution == (48, 38)


def test_default_durations_and_timestamps(monkeypatch):
    monkeypatch.setattr(render, "render_frame", _no_render)
    seq = synthetic.sequence("traj2-visible-objects", resolution=SMALL, cache=False)
    assert seq.cameras["visible_left"].resolution == SMALL
    ns = seq.metadata["imu_ns"]
    assert ns.dtype == np.int64 and np.all(np.diff(ns) == 5_000_000)  # exactly 200 Hz
    np.testing.assert_array_equal(seq.imu.timestamps, ns / 1e9)
    assert seq.imu.timestamps[-1] == 90.0  # traj2's default duration
    fns = seq.metadata["frame_ns"]
    assert np.all(np.diff(fns) == 50_000_000)
    np.testing.assert_array_equal(seq.cameras["thermal_right"].timestamps, fns / 1e9)


@pytest.mark.parametrize("name", sorted(trajectories.PRESETS))
def test_trajectory_derivatives_speed_and_room(name):
    dt = 0.005
    t = np.arange(0.0, trajectories.default_duration(name), dt)
    k = trajectories.kinematics(name, t)
    p, v, a, w = (np.asarray(x) for x in (k.positions, k.velocities, k.accelerations,
                                           k.angular_velocities))  # fmt: skip
    # Central differences have error dt²/6 |p'''| <= 4e-6 * 1 m/s³: 1e-5 is a tight bound.
    np.testing.assert_allclose((p[2:] - p[:-2]) / (2 * dt), v[1:-1], atol=1e-5)
    np.testing.assert_allclose((v[2:] - v[:-2]) / (2 * dt), a[1:-1], atol=1e-5)
    r = np.asarray(quaternion.to_matrix(k.quaternions))
    rel = np.einsum("nji,njk->nik", r[:-1], r[1:])  # R_kᵀ R_{k+1} = Exp(w dt) to O(dt²)
    w_fd = np.asarray(so3.log(rel)) / dt
    # Midpoint rule: Log(R_kᵀR_{k+1})/dt = w(t + dt/2) + O(dt²); compare with the average.
    np.testing.assert_allclose(w_fd, 0.5 * (w[:-1] + w[1:]), atol=2e-5)
    speed = np.linalg.norm(v[:, :2], axis=1)
    assert speed.min() >= 0.2 and speed.max() <= 1.0
    lo, hi = np.array(scene.ROOM_LO), np.array(scene.ROOM_HI)
    assert np.all(p > lo + [1.0, 1.0, 0.1]) and np.all(p < hi - [1.0, 1.0, 0.1])
    # The body yaw follows the heading: body x axis parallel to the planar velocity.
    heading = v[:, :2] / speed[:, None]
    np.testing.assert_array_less(0.999, np.sum(r[:, :2, 0] * heading, axis=1))
    for objects in (False, True):
        fp = scene.box_footprints(scene.build_scene(0, objects=objects))
        lo_fp, hi_fp = fp.min(axis=1), fp.max(axis=1)
        # Clearance of at least 0.4 m (robot half-width ~0.25 m) to every box's bounding square.
        gap = np.maximum(lo_fp[None] - p[::20, None, :2], p[::20, None, :2] - hi_fp[None])
        assert np.all(np.max(gap, axis=-1) > 0.4)


def test_imu_matches_ground_truth_model(monkeypatch):
    monkeypatch.setattr(render, "render_frame", _no_render)
    seq = synthetic.sequence("traj3-none-empty", duration=20.0, resolution=SMALL, cache=False)
    kin = seq.metadata["kinematics"]
    ideal = imu_model.ideal_measurements(kin)
    gt = seq.groundtruth
    np.testing.assert_array_equal(gt.trajectory.positions, np.asarray(kin.positions))
    res_g = np.asarray(seq.imu.gyro) - np.asarray(ideal.gyro) - gt.gyro_bias
    res_a = np.asarray(seq.imu.accel) - np.asarray(ideal.accel) - gt.accel_bias
    noise = imu_model.MTI_G_710
    # White-noise std sigma / sqrt(dt); 4000 samples x 3 axes: sample std within 5 % (~6 sigma).
    np.testing.assert_allclose(res_g.std(), float(noise.gyro_noise_density) / np.sqrt(0.005),
                               rtol=0.05)  # fmt: skip
    np.testing.assert_allclose(res_a.std(), float(noise.accel_noise_density) / np.sqrt(0.005),
                               rtol=0.05)  # fmt: skip


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_cache_roundtrip_ffc_and_determinism(tmp_path, monkeypatch):
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path))
    seq = synthetic.sequence("traj1-none-empty", duration=12.0, resolution=SMALL)
    frozen = seq.metadata["ffc_frames"]["thermal_left"]
    assert frozen, "a 12 s sequence has at least one flat-field correction"
    i = frozen[0]
    th = seq.cameras["thermal_left"].images
    assert th[i].dtype == np.uint16 and th[i].max() <= 16383
    np.testing.assert_array_equal(th[i], th[i - 1])  # FFC: the frame repeats the last image
    vis = seq.cameras["visible_left"].images
    assert not np.array_equal(vis[i], vis[i - 1])  # visible keeps running
    img0 = vis[0]
    files = sorted((tmp_path / "synthetic").glob("*/visible_left/000000.png"))
    assert len(files) == 1
    # A fresh sequence object reads the cache: rendering would raise.
    monkeypatch.setattr(render, "render_frame", _no_render)
    again = synthetic.sequence("traj1-none-empty", duration=12.0, resolution=SMALL)
    np.testing.assert_array_equal(again.cameras["visible_left"].images[0], img0)
    monkeypatch.undo()
    monkeypatch.setenv("MSJAX_CACHE", "off")
    fresh = synthetic.sequence("traj1-none-empty", duration=12.0, resolution=SMALL)
    assert fresh.metadata["world"].cache_dir is None
    np.testing.assert_array_equal(fresh.cameras["visible_left"].images[0], img0)  # same seed
    other = synthetic.sequence("traj1-none-empty", seed=1, duration=12.0, resolution=SMALL)
    assert not np.array_equal(other.cameras["visible_left"].images[0], img0)
    assert not np.array_equal(other.cameras["thermal_left"].images[0], th[0])


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_render_all_fills_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path))
    seq = synthetic.sequence("traj4-both-objects", duration=0.2, resolution=SMALL)
    synthetic.render_all(seq, progress=False)
    for cam in synthetic.CAMERAS:
        assert len(list((tmp_path / "synthetic").glob(f"*/{cam}/*.png"))) == 4
    with pytest.raises(ValueError, match="caching is off"):
        synthetic.render_all(synthetic.sequence("traj4-both-objects", duration=0.2,
                                                resolution=SMALL, cache=False))  # fmt: skip


def test_frame_labels_shapes():
    seq = synthetic.sequence("traj2-none-objects", duration=1.0, resolution=SMALL, cache=False)
    lab = synthetic.frame_labels(seq, "thermal_left", 3)
    w, h = seq.cameras["thermal_left"].resolution
    assert lab.depth.shape == (h, w) and lab.flow.shape == (h, w, 2)
    assert np.all(lab.depth > 0.05) and lab.image.dtype == np.uint16
    assert lab.edges.dtype == bool and lab.keypoint_map.sum() == len(lab.keypoints)
    last = synthetic.frame_labels(seq, "visible_left", 19)
    assert not last.flow_valid.any()  # no next frame
    with pytest.raises(ValueError, match="unknown camera"):
        synthetic.frame_labels(seq, "cam0", 0)


def test_simulate_writes_euroc_that_reads_back_identical(tmp_path, monkeypatch, capsys):
    """`msjax simulate NAME --out DIR` -> EuRoC folder -> `euroc.read_sequence`: same arrays."""
    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["simulate", "traj1-none-empty", "--out", str(out), "--duration", "0.3",
            "--resolution", f"{SMALL[0]}x{SMALL[1]}", "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    assert "wrote traj1-none-empty" in capsys.readouterr().out
    back = euroc.read_sequence(out)
    monkeypatch.setattr(render, "render_frame", _no_render)  # the reference comes from the cache
    ref = synthetic.sequence("traj1-none-empty", duration=0.3, resolution=SMALL)
    assert back.name == ref.name and dict(back.stereo_pairs) == dict(ref.stereo_pairs)
    assert list(back.cameras) == list(ref.cameras)
    for name, cam in ref.cameras.items():
        got = back.cameras[name]
        assert got.modality == cam.modality and got.resolution == cam.resolution
        np.testing.assert_array_equal(got.timestamps, cam.timestamps)
        assert [float(v) for v in got.camera] == [float(v) for v in cam.camera]
        for a, b in zip(got.body_from_camera, cam.body_from_camera, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert len(got.images) == len(cam.images) == 6
        for i in range(len(cam.images)):
            assert got.images[i].dtype == cam.images[i].dtype
            np.testing.assert_array_equal(got.images[i], cam.images[i])
    for a, b in zip(back.imu, ref.imu, strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    for a, b in zip(back.groundtruth.trajectory, ref.groundtruth.trajectory, strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    for field in ("velocities", "gyro_bias", "accel_bias"):
        np.testing.assert_array_equal(
            getattr(back.groundtruth, field), np.asarray(getattr(ref.groundtruth, field))
        )


def test_simulate_writes_kitti_that_reads_back(tmp_path, monkeypatch, capsys):
    """`msjax simulate NAME --format kitti` -> `kitti.read_odometry`: the visible pair's frames
    bit for bit, its times, intrinsics and baseline, and the left camera's ground truth."""
    from msjax.data import kitti
    from msjax.geometry import se3

    monkeypatch.setenv("MSJAX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["simulate", "traj1-none-empty", "--out", str(out), "--duration", "0.3",
            "--resolution", f"{SMALL[0]}x{SMALL[1]}", "--format", "kitti", "--quiet"]  # fmt: skip
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "visible_left (image_0) and visible_right (image_1)" in printed and "no IMU" in printed
    back = kitti.read_odometry(out)
    monkeypatch.setattr(render, "render_frame", _no_render)  # the reference comes from the cache
    ref = synthetic.sequence("traj1-none-empty", duration=0.3, resolution=SMALL)
    left, right = ref.cameras["visible_left"], ref.cameras["visible_right"]
    for got, cam in ((back.cameras["cam0"], left), (back.cameras["cam1"], right)):
        np.testing.assert_array_equal(got.timestamps, cam.timestamps)
        assert [float(v) for v in got.camera] == [float(v) for v in cam.camera]
        assert len(got.images) == len(cam.images) == 6
        for i in range(6):
            np.testing.assert_array_equal(got.images[i], cam.images[i])
    offset = np.asarray(right.body_from_camera.translation - left.body_from_camera.translation)
    assert back.metadata["baseline_m"] == pytest.approx(np.linalg.norm(offset), abs=1e-12)
    # Frames lie on ground-truth samples (the IMU grid): the left camera's poses relative to
    # frame 0's, by se3 from the body's.
    gt = ref.groundtruth.trajectory
    index = np.searchsorted(np.asarray(gt.timestamps), left.timestamps - 1e-9)
    poses = [se3.compose(se3.Pose(quaternion.to_matrix(gt.quaternions[k]), gt.positions[k]),
                         left.body_from_camera) for k in index]  # fmt: skip
    for k, pose in enumerate(poses):
        rel = se3.compose(se3.inverse(poses[0]), pose)
        np.testing.assert_allclose(back.groundtruth.trajectory.positions[k], rel.translation,
                                   atol=1e-12)  # fmt: skip
        np.testing.assert_allclose(
            quaternion.to_matrix(back.groundtruth.trajectory.quaternions[k]), rel.rotation,
            atol=1e-12,
        )


def test_simulate_rejects_bad_arguments(tmp_path):
    for argv in (["simulate", "traj9-none-empty", "--out", str(tmp_path)],
                 ["simulate", "traj1-none-empty", "--out", str(tmp_path), "--duration", "-1"],
                 ["simulate", "traj1-none-empty", "--out", str(tmp_path), "--resolution", "big"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code not in (0, None)

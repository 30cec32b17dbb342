"""`msjax run --rerun`: the recording of `msjax.studies.viewer`, read back with rerun's own reader.

Default pass, nothing compiled: the real front-end on the exactly known plane scene of
`tests.vision` (three frames, the visible and thermal pairs), with hand-made trajectories (the
true poses) and covariances, written with lossless images and read back chunk by chunk
(`rerun.chunk.RrdReader`). Every logged value is checked against its source: the paths and
positions, the covariance rebuilt from its ellipsoid, the images against `Frontend.rectified`,
the numbers of tracked and matched features, and the stereo points, which projected into frame
k + 1 with the true pose land where the front-end tracked them. Slow pass: the same on a real
`run_sequence(..., details=True)` and `msjax run --rerun` end to end.
"""

import sys

import cv2
import numpy as np
import pytest

from msjax import cli, files, vision
from msjax.data import synthetic, tum
from msjax.geometry import quaternion
from msjax.studies import viewer
from msjax.vio import pipeline

rr = pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is part of [dev]")
from rerun.chunk import RrdReader  # noqa: E402

STEP = np.array([0.02, 0.0, 0.03])  # the plane scene's rig motion per frame (visible_left axes)


def _read(path) -> dict[str, dict[str, list]]:
    """{entity: {column: values in frame order}} of a recording (static entities: one row)."""
    rows: dict[str, list[tuple]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "log_time")]
        cols = {n: batch.column(n).to_pylist() for n in names}
        for i in range(batch.num_rows):
            rows.setdefault(chunk.entity_path, []).append({n: cols[n][i] for n in names})
    out = {}
    for entity, items in rows.items():
        items.sort(key=lambda r: r.get("frame", -1))
        out[entity] = {n: [r[n] for r in items] for n in items[0]}
    return out


def _plane_result(plane):
    """A `run_sequence`-shaped result on the plane scene: the front-end's arrays of the visible
    and thermal pairs, the true body poses as every trajectory, SPD covariances."""
    from msjax.kinematics import Trajectory
    from msjax.vio import vo_runner

    n = len(plane.cameras["visible_left"].timestamps)
    times = np.asarray(plane.cameras["visible_left"].timestamps, np.float64)
    r_bv = np.asarray(plane.cameras["visible_left"].body_from_camera.rotation, np.float64)
    # The rig moves by STEP per frame in visible_left's axes; the world is the body at frame 0.
    truth = Trajectory(times, np.arange(n)[:, None] * (r_bv @ STEP)[None],
                       np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))  # fmt: skip
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, 6, 6))
    cov = a @ np.swapaxes(a, 1, 2) * 1e-4 + 1e-6 * np.eye(6)
    fronts = {m: vo_runner.frontend_arrays(plane, m, n, progress=False, workers=1)
              for m in ("visible", "thermal")}  # fmt: skip
    trajs = {"visible": {"vo": truth, "ekf": truth}, "union": {"vo": truth, "ekf": truth}}
    return {"frames": n, "trajectories": trajs, "groundtruth": truth,
            "details": {"frontend": fronts, "pose_covariance": {"visible": cov, "union": cov},
                        "frontend_options": None}}  # fmt: skip


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from tests.vision import plane_sequence

    seq = plane_sequence(frames=3, step=STEP)
    result = _plane_result(seq)
    path = tmp_path_factory.mktemp("viewer") / "run.rrd"
    counts = viewer.write_recording(path, seq, result, images="png", table="the table")
    return seq, result, path, counts, _read(path)


def _check_recording(seq, result, path, counts, rec, configs, methods, modalities, max_px):
    """Every logged entity against the result it came from (module docstring)."""
    n = result["frames"]
    assert files.is_own_file(path)
    gt = result["groundtruth"]
    np.testing.assert_allclose(rec["/world/groundtruth"]["LineStrips3D:strips"][0][0],
                               gt.positions, rtol=1e-6, atol=1e-6)  # fmt: skip
    for config in configs:
        for method in methods:
            traj = result["trajectories"][config][method]
            logged = rec[f"/world/{config}/{method}/position"]
            assert logged["frame"] == list(range(n))
            np.testing.assert_allclose(np.asarray(logged["Points3D:positions"])[:, 0],
                                       traj.positions, rtol=1e-6, atol=1e-6)  # fmt: skip
            np.testing.assert_allclose(rec[f"/world/{config}/{method}/path"][
                "LineStrips3D:strips"][0][0], traj.positions, rtol=1e-6, atol=1e-6)  # fmt: skip
        # The ellipsoid gives back the position covariance: C = R diag(h / s)^2 R^T.
        ell = rec[f"/world/{config}/ekf/covariance"]
        cov = result["details"]["pose_covariance"][config]
        for k in (0, n - 1):
            half = np.asarray(ell["Ellipsoids3D:half_sizes"][k][0]) / viewer.ELLIPSOID_SCALE
            xyzw = np.asarray(ell["Ellipsoids3D:quaternions"][k][0], np.float64)
            r = np.asarray(quaternion.to_matrix(xyzw[[3, 0, 1, 2]] / np.linalg.norm(xyzw)))
            np.testing.assert_allclose(r @ np.diag(half**2) @ r.T, cov[k][:3, :3],
                                       rtol=1e-4, atol=1e-5 * np.trace(cov[k][:3, :3]))
    assert counts["ellipsoids"] == len(configs) * n and counts["frames"] == n
    fronts = result["details"]["frontend"]
    assert sorted(fronts) == sorted(modalities)
    assert counts["images"] == 2 * len(modalities) * n
    tracked_total = 0
    for m, arrays in fronts.items():
        fe = vision.Frontend(seq.rig, m)
        for side, image in zip(("left", "right"), fe.rectified(seq.frame(n - 1, fe.cameras)),
                               strict=True):  # fmt: skip
            blob = rec[f"/frontend/{m}/{side}"]["EncodedImage:blob"][n - 1][0]
            decoded = cv2.imdecode(np.frombuffer(bytes(blob), np.uint8), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(decoded, image)
        tracked = rec[f"/frontend/{m}/left/tracked"]
        matched = rec[f"/frontend/{m}/right/matched"]
        assert tracked["frame"] == list(range(1, n))
        for k in range(1, n):
            assert len(tracked["Points2D:positions"][k - 1]) == arrays.mask[k - 1].sum() > 0
            assert len(matched["Points2D:positions"][k - 1]) == arrays.mask_right[k - 1].sum()
            tracked_total += int(arrays.mask[k - 1].sum())
    assert counts["tracked"] == tracked_total
    # The stereo points, projected into frame k + 1 with the true pose, land on the features
    # tracked there; a wrong transform (a missing T_bc, a transposed rotation) puts them tens
    # of pixels off.
    arrays = fronts["visible"]
    cam, bc = arrays.camera, arrays.body_from_camera
    def pixels(world, k):  # world points seen from frame k with the true pose
        r_wb = np.asarray(quaternion.to_matrix(np.asarray(gt.quaternions)[k]))
        body = (world - np.asarray(gt.positions)[k]) @ r_wb  # R_wb^T (p_w - t_wb)
        c = (body - np.asarray(bc.translation)) @ np.asarray(bc.rotation)
        return np.stack([float(cam.fx) * c[:, 0] / c[:, 2] + float(cam.cx),
                         float(cam.fy) * c[:, 1] / c[:, 2] + float(cam.cy)], -1)  # fmt: skip

    errors, starts = [], []
    for k in range(1, n):
        world = np.asarray(rec[f"/world/{configs[0]}/points/visible"]["Points3D:positions"][k - 1])
        tracked = np.asarray(rec["/frontend/visible/left/tracked"]["Points2D:positions"][k - 1])
        errors.append(np.linalg.norm(pixels(world, k) - tracked, axis=1))
        # Each track runs from the point's pixel at frame k - 1 to where it was tracked at k.
        tracks = np.asarray(rec["/frontend/visible/left/tracks"]["LineStrips2D:strips"][k - 1])
        np.testing.assert_array_equal(tracks[:, 1], tracked)
        starts.append(np.linalg.norm(tracks[:, 0] - pixels(world, k - 1), axis=1))
    for e in (np.concatenate(errors), np.concatenate(starts)):
        assert np.median(e) < max_px, np.percentile(e, [50, 90])


def test_recording_holds_the_run(recorded):
    seq, result, path, counts, rec = recorded
    assert rec["/summary"]["TextDocument:text"] == [["the table"]]
    _check_recording(seq, result, path, counts, rec, ["visible", "union"], ["vo", "ekf"],
                     ["visible", "thermal"], max_px=0.1)  # fmt: skip
    assert "/world/union/points/thermal" in rec and "/world/visible/points/thermal" not in rec


@pytest.mark.slow
def test_recording_of_a_real_run(tmp_path):
    # EKF pose (mm) + triangulation + tracking on the rendered world: median 0.18 px measured.
    seq = synthetic.sequence("traj1-none-empty", duration=0.3, resolution=(320, 240),
                             cache=False)  # fmt: skip
    result = pipeline.run_sequence(seq, ["visible", "union"], progress=False, details=True)
    path = tmp_path / "run.rrd"
    counts = viewer.write_recording(path, seq, result, images="png")
    _check_recording(seq, result, path, counts, _read(path), ["visible", "union"],
                     ["ins", "vo", "ekf"], ["visible", "thermal"], max_px=1.0)  # fmt: skip


def test_ellipsoid_axes_lie_on_the_quadric(rng):
    a = rng.standard_normal((3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    half, q = viewer.ellipsoid(cov)
    r = np.asarray(quaternion.to_matrix(q))
    assert np.linalg.det(r) == pytest.approx(1.0)
    for i in range(3):
        x = r[:, i] * half[i]
        assert x @ np.linalg.solve(cov, x) == pytest.approx(viewer.ELLIPSOID_SCALE**2)


def test_without_rerun_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    assert not viewer.available()
    assert cli.main(["run", "--out", str(tmp_path / "o"), "--rerun", str(tmp_path / "r.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--rerun needs the optional rerun-sdk" in err and len(err.splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_bad_rerun_paths_refused_before_work(tmp_path, capsys):
    (tmp_path / "theirs.rrd").write_bytes(b"RRF2 someone else's recording")
    for argv, words in (
        (["--rerun", str(tmp_path / "theirs.rrd")], "msjax did not write it"),
        (["--rerun", str(tmp_path / "o" / "r.rrd")], "inside --out"),
        (["--rerun", str(tmp_path)], "is a folder"),
        (["--rerun", str(tmp_path / "s.json"), "--json", str(tmp_path / "s.json")],
         "is the --json file"),
    ):  # fmt: skip
        code = cli.main(["run", "--out", str(tmp_path / "o"), *argv])
        err = capsys.readouterr().err.strip()
        assert code == 2 and words in err and len(err.splitlines()) == 1, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["theirs.rrd"]


@pytest.mark.slow
def test_msjax_run_rerun_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["run", "--duration", "0.3", "--resolution", "320x240", "--config", "visible",
            "--quiet", "--out", "out", "--rerun", "run.rrd"]  # fmt: skip
    assert cli.main(argv) == 0
    assert "wrote the Rerun recording run.rrd: 6 frames" in capsys.readouterr().out
    rec = _read(tmp_path / "run.rrd")
    ekf = tum.read_tum(tmp_path / "out" / "visible_ekf.tum")
    logged = np.asarray(rec["/world/visible/ekf/position"]["Points3D:positions"])[:, 0]
    np.testing.assert_allclose(logged, ekf.positions, atol=1e-5)
    assert len(rec["/frontend/visible/left"]["EncodedImage:blob"]) == 6
    # A second run replaces its own recording.
    assert cli.main(argv) == 0

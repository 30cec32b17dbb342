"""TUM trajectory reader/writer: scalar-last file order, exact round trip, evo compatibility."""

import numpy as np
import pytest
from evo.tools import file_interface

from msjax.data import Trajectory
from msjax.data._text import DataFormatError
from msjax.data.tum import read_tum, write_tum


def _trajectory(rng, n=20):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = 1403715273.0 + np.cumsum(rng.uniform(0.01, 0.1, n))
    return Trajectory(t, rng.normal(size=(n, 3)), q)


def test_round_trip_exact_and_evo_reads_it(tmp_path, rng):
    traj = _trajectory(rng)
    path = tmp_path / "t.txt"
    write_tum(path, traj)
    back = read_tum(path)
    for a, b in zip(traj, back, strict=True):
        np.testing.assert_array_equal(a, b)  # repr precision: bit-identical
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_array_equal(evo_traj.timestamps, traj.timestamps)
    np.testing.assert_array_equal(evo_traj.positions_xyz, traj.positions)
    np.testing.assert_array_equal(evo_traj.orientations_quat_wxyz, traj.quaternions)


def test_scalar_last_order(tmp_path):
    path = tmp_path / "t.txt"
    # A unit quaternion (norm 1 to 1e-15): files with |q| off by more than 1e-3 are refused.
    path.write_text("0 1 2 3 0.1 0.3 0.5 0.806225774829855\n")
    np.testing.assert_array_equal(read_tum(path).quaternions,
                                  [[0.806225774829855, 0.1, 0.3, 0.5]])


def test_bad_rows(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0\n")
    with pytest.raises(DataFormatError, match=r"t\.txt:2"):
        read_tum(path)


def test_real_files(shared_data):
    fx = shared_data / "evo_fixtures"
    gt = read_tum(fx / "freiburg1_xyz-groundtruth.txt")
    assert gt.num_poses == 3000  # 3003 lines minus 3 comment lines
    np.testing.assert_array_equal(gt.positions[0], [1.3563, 0.6305, 1.6380])
    np.testing.assert_array_equal(gt.quaternions[0], [-0.3986, 0.6132, 0.5962, -0.3311])
    assert read_tum(fx / "freiburg1_xyz-rgbdslam.txt").num_poses == 788
    # V102.txt logs 4 poses twice at one stamp: strict mode names the first, keep_first drops them
    with pytest.raises(DataFormatError, match=r"V102\.txt:433: duplicated"):
        read_tum(fx / "V102.txt")
    est = read_tum(fx / "V102.txt", duplicates="keep_first")
    assert est.num_poses == 807 - 4 and np.all(np.diff(est.timestamps) > 0)


def test_real_euroc_original_groundtruth_gzipped(shared_data):
    traj = read_tum(shared_data / "euroc_v101_stereo" / "groundtruth"
                    / "V1_01_easy_original_tum.txt.gz")  # fmt: skip
    # The folder's README: 28,712 rows at 200 Hz over 143.6 s.
    assert traj.num_poses == 28712
    duration = float(traj.timestamps[-1] - traj.timestamps[0])
    assert abs(duration - 143.6) < 0.1
    # Quaternions are stored as written (6 decimals; the file's worst row is 2.1e-5 off unit
    # norm): readers do not renormalise, metrics and filters do.
    np.testing.assert_allclose(np.linalg.norm(traj.quaternions, axis=1), 1.0, atol=5e-5)


@pytest.mark.parametrize(
    ("row", "message"),
    [("1 1 2 3 0 0 0 0", r"t\.txt:3: quaternion \[0\.0, 0\.0, 0\.0, 0\.0\] is zero"),
     ("1 1 2 3 0 0 0 2", r"t\.txt:3: quaternion .* is norm 2\.0, not unit"),
     ("1 1 2 3 0 0 0 nan", r"t\.txt:3: non-finite value 'nan'"),
     ("1 1 2 3 0 0 0 1e400", r"t\.txt:3: non-finite value '1e400'")],
    ids=["zero", "norm 2", "nan", "overflow"],
)
def test_rows_that_are_no_rotation_are_refused(tmp_path, row, message):
    # What makes `msjax eval` refuse such a file (exit 2, the message naming file:line).
    path = tmp_path / "t.txt"
    path.write_text(f"# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n{row}\n")
    with pytest.raises(DataFormatError, match=message):
        read_tum(path)


def test_small_norm_drift_is_accepted_as_printed(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("0 0 0 0 0 0 0.7071 0.7071\n")  # |q| - 1 = -1.5e-5, within 1e-3
    np.testing.assert_array_equal(read_tum(path).quaternions, [[0.7071, 0, 0, 0.7071]])

"""Containers of msjax.data.sequence: `Trajectory.checked` and lazily read image files."""

import cv2
import numpy as np
import pytest

from msjax.data import DataFormatError, LazyImages, Trajectory
from msjax.errors import InputError


def test_checked_trajectory_refuses_rows_that_are_no_rotation():
    t, p = np.arange(3.0), np.zeros((3, 3))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    traj = Trajectory.checked(t, p, q)
    assert traj.num_poses == 3 and traj.quaternions.dtype == np.float64
    for bad, message in (([0.0, 0, 0, 0], "row 1: quaternion .* is zero"),
                         ([np.nan, 0, 0, 0], "row 1: non-finite"),
                         ([1.01, 0, 0, 0], "row 1: quaternion .* norm 1.01")):  # fmt: skip
        q_bad = q.copy()
        q_bad[1] = bad
        with pytest.raises(InputError, match=message):
            Trajectory.checked(t, p, q_bad)
    with pytest.raises(DataFormatError, match=r"f\.txt:7: quaternion"):
        Trajectory.checked(t, p, q * 0, path="f.txt", lines=[7, 8, 9])
    with pytest.raises(InputError, match="duplicated timestamp"):
        Trajectory.checked([0.0, 1.0, 1.0], p, q)
    with pytest.raises(InputError, match="shapes"):
        Trajectory.checked(t, p[:2], q)


def test_lazy_files_name_the_bad_frame(tmp_path):
    paths = []
    for i, shape in enumerate([(4, 5), (4, 5), (5, 5)]):
        paths.append(str(tmp_path / f"{i}.png"))
        cv2.imwrite(paths[-1], np.zeros(shape, np.uint8))
    paths.append(str(tmp_path / "missing.png"))
    images = LazyImages.from_files(paths)
    assert images[1].shape == (4, 5)
    with pytest.raises(DataFormatError, match=r"2\.png: frame 2: image \(5, 5\) uint8, expected"):
        images[2]
    with pytest.raises(DataFormatError, match=r"missing\.png: image file \(frame 3\) does not"):
        images[3]
    with pytest.raises(IndexError):  # an index out of range is the caller's bug, not bad data
        images[4]
    typed = LazyImages.from_files(paths[:1], dtype=np.uint16)
    with pytest.raises(DataFormatError, match="expected \\(4, 5\\) uint16"):
        typed[0]

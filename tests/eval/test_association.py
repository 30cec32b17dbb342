"""Timestamp association and RPE pose pairs of msjax.eval.association (evo's rules).

`tests/eval/test_metrics.py` compares `associate` with evo on real and synthetic trajectories;
here the edge cases of evo's rules are spelt out by hand (ties, the inclusive `max_diff`, reuse
of a pose of the longer trajectory, which side is shifted by `offset`) and checked against evo
on many small random cases, and `pairs_by_index` / `pairs_by_path` against hand-made pairs and
evo's `filter_pairs_by_index` / `filter_pairs_by_path`.
"""

import numpy as np
import pytest
from evo.core import filters, sync
from evo.core.trajectory import PoseTrajectory3D

from msjax.errors import InputError
from msjax.eval import association
from msjax.kinematics import Trajectory


def _traj(stamps):
    """A trajectory whose x coordinate is its row index (to see which rows were taken)."""
    t = np.asarray(stamps, float)
    n = t.size
    p = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=-1)
    return Trajectory(t, p, np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))


def _pairs(ref_stamps, est_stamps, **kwargs):
    ri, ei = association.associate(_traj(ref_stamps), _traj(est_stamps), **kwargs)
    assert ri.dtype == ei.dtype == np.int64 and ri.shape == ei.shape
    return ri.tolist(), ei.tolist()


def test_nearest_stamp_within_an_inclusive_tolerance():
    # Equal lengths: each est stamp looks for the nearest ref stamp. 2.02 is 20 ms away (no
    # pair), 10.0 is beyond the reference.
    assert _pairs([0, 1, 2, 3, 4], [0.004, 1.0, 2.02, 2.995, 10.0]) == ([0, 1, 3], [0, 1, 3])
    # |diff| == max_diff is accepted (binary-exact stamps); a tie goes to the earlier stamp.
    assert _pairs([0.0, 0.5, 1.0], [0.25], max_diff=0.25) == ([0], [0])
    assert _pairs([0.0, 0.5, 1.0], [0.75], max_diff=0.25) == ([1], [0])
    with pytest.raises(association.AssociationError):
        _pairs([0.0, 0.5, 1.0], [0.25], max_diff=0.24)
    # An exact match is found however tight the tolerance is.
    assert _pairs([0.0, 0.1, 0.2], [0.1], max_diff=0.0) == ([1], [0])


def test_the_shorter_trajectory_is_walked_and_long_poses_may_repeat():
    # est is longer: each ref stamp takes its nearest est stamp (1.004 beats 0.995).
    assert _pairs([1.0, 2.0], [0.9, 0.995, 1.004, 2.5]) == ([0], [2])
    # ref is longer: each est stamp takes its nearest ref stamp; both est stamps near 1.0 take
    # the same ref pose (evo does not make the pairs unique).
    assert _pairs([0.0, 1.002, 5.0], [1.0, 1.005]) == ([1, 1], [0, 1])
    # Equal lengths walk est; ref pose 0 serves both est stamps (ordered along est).
    assert _pairs([0.0, 3.0], [0.001, 0.003]) == ([0, 0], [0, 1])
    # Unsorted stamps on the longer side: evo's linear search, the nearest one still wins.
    assert _pairs([2.0, 1.003, 0.999], [1.0]) == ([2], [0])


def test_offset_is_added_to_the_estimate_stamps():
    ref, est = [10.0, 11.0, 12.0], [0.0, 1.0, 2.0]
    assert _pairs(ref, est, offset=10.0) == ([0, 1, 2], [0, 1, 2])
    # With a longer estimate (the other branch, which shifts the reference by -offset instead).
    assert _pairs([10.0, 11.0], [0.0, 0.5, 1.0, 1.5, 2.0], offset=10.0) == ([0, 1], [0, 2])
    with pytest.raises(association.AssociationError):
        _pairs(ref, est, offset=-10.0)  # the wrong sign moves the estimate away
    sub_ref, sub_est = association.synchronize(_traj(ref), _traj([0.0, 2.0]), offset=10.0)
    np.testing.assert_array_equal(sub_ref.timestamps, [10.0, 12.0])
    np.testing.assert_array_equal(sub_ref.positions[:, 0], [0.0, 2.0])  # rows 0 and 2
    np.testing.assert_array_equal(sub_est.timestamps, [0.0, 2.0])  # unshifted, as given


def test_no_overlap_and_empty_trajectories_raise_with_the_ranges():
    assert issubclass(association.AssociationError, InputError)  # bad input: exit code 2
    message = (r"^found no matching timestamps between reference \(0\.000000\.\.2\.000000 s\) "
               r"and estimate \(5\.000000\.\.6\.500000 s\) with max\. time diff 0\.01 s and "
               r"time offset 0\.25 s$")  # fmt: skip
    with pytest.raises(association.AssociationError, match=message):
        association.associate(_traj([0.0, 1.0, 2.0]), _traj([5.0, 6.5]), offset=0.25)
    with pytest.raises(association.AssociationError,
                       match=r"empty trajectory \(reference 0, estimate 2 poses\)"):  # fmt: skip
        association.associate(_traj([]), _traj([0.0, 1.0]))
    bad = Trajectory(np.zeros((2, 1)), np.zeros((2, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="timestamps must be 1-D"):
        association.associate(bad, _traj([0.0, 1.0]))


def _evo(stamps):
    n = len(stamps)
    return PoseTrajectory3D(np.zeros((n, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
                            np.asarray(stamps, float))  # fmt: skip


def test_random_small_cases_pair_the_same_stamps_as_evo(rng):
    # Stamps on a 5 ms grid with 10 ms tolerance: many ties, equal and boundary differences.
    agreed = 0
    for _ in range(200):
        n_ref, n_est = rng.integers(1, 8, size=2)
        ref = np.sort(rng.choice(40, n_ref, replace=False)) * 0.005
        est = np.sort(rng.choice(40, n_est, replace=False)) * 0.005
        if rng.uniform() < 0.2:
            est = rng.permutation(est)
        offset = float(rng.choice([0.0, 0.005, -0.0125]))
        try:
            r_evo, e_evo = sync.associate_trajectories(_evo(ref), _evo(est), max_diff=0.01,
                                                       offset_2=offset)  # fmt: skip
        except sync.SyncException:
            with pytest.raises(association.AssociationError):
                _pairs(ref, est, offset=offset)
            continue
        ri, ei = _pairs(ref, est, offset=offset)
        np.testing.assert_array_equal(ref[ri], r_evo.timestamps)
        np.testing.assert_array_equal(est[ei], e_evo.timestamps)
        agreed += 1
    assert agreed > 100  # most cases do pair up, so the comparison is not vacuous


def test_pairs_by_index():
    np.testing.assert_array_equal(association.pairs_by_index(7, 3), [[0, 3], [3, 6]])
    np.testing.assert_array_equal(association.pairs_by_index(7, 3, all_pairs=True),
                                  [[0, 3], [1, 4], [2, 5], [3, 6]])  # fmt: skip
    np.testing.assert_array_equal(association.pairs_by_index(6, 2.0), [[0, 2], [2, 4]])
    for n, delta in ((2, 3), (0, 1), (1, 1)):
        for every in (False, True):
            out = association.pairs_by_index(n, delta, all_pairs=every)
            assert out.shape == (0, 2) and out.dtype == np.int64
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="delta must be a positive integer"):
            association.pairs_by_index(5, bad)


def test_pairs_by_path_uses_travelled_distance():
    # Steps 0.5, 1.0, 0.7, 0.9 along x: with delta 1.2 the walk reaches 1.5 at pose 2, restarts
    # at 0 there, and reaches 1.6 at pose 4.
    x = np.array([0.0, 0.5, 1.5, 2.2, 3.1])
    p = np.stack([x, np.zeros(5), np.zeros(5)], axis=-1)
    np.testing.assert_array_equal(association.pairs_by_path(p, 1.2), [[0, 2], [2, 4]])
    # All pairs: for each i the later pose whose path from i is nearest 1.2 (0 -> 1.5 m,
    # 1 -> 1.0 m, 2 -> 1.6 m (0.7 m is farther from 1.2), 3 -> 0.9 m), kept within tol.
    np.testing.assert_array_equal(
        association.pairs_by_path(p, 1.2, tol=0.35, all_pairs=True), [[0, 2], [1, 2], [3, 4]]
    )
    np.testing.assert_array_equal(
        association.pairs_by_path(p, 1.2, tol=0.25, all_pairs=True), [[1, 2]]
    )
    # The travelled path, not the straight distance: around three sides of a unit square.
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(association.pairs_by_path(square, 3.0), [[0, 3]])
    np.testing.assert_array_equal(association.pairs_by_path(square, 3.0, all_pairs=True),
                                  [[0, 3]])  # fmt: skip
    assert association.pairs_by_path(square, 10.0).shape == (0, 2)
    assert association.pairs_by_path(np.zeros((0, 3)), 1.0).shape == (0, 2)
    with pytest.raises(ValueError, match="delta must be a positive path length"):
        association.pairs_by_path(square, 0.0)
    with pytest.raises(ValueError, match=r"positions must have shape \(n, 3\), got \(4, 2\)"):
        association.pairs_by_path(square[:, :2], 1.0)


def test_pairs_match_evo_filters_on_random_walks(rng):
    for _ in range(10):
        n = int(rng.integers(2, 40))
        p = np.cumsum(rng.normal(size=(n, 3)) * 0.3, axis=0)
        poses = [np.block([[np.eye(3), p[i][:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
                 for i in range(n)]  # fmt: skip
        delta_i = int(rng.integers(1, 6))
        delta_m = float(rng.uniform(0.3, 3.0))
        for every in (False, True):
            np.testing.assert_array_equal(
                association.pairs_by_index(n, delta_i, all_pairs=every),
                np.asarray(filters.filter_pairs_by_index(poses, delta_i, all_pairs=every),
                           np.int64).reshape(-1, 2),
            )  # fmt: skip
            np.testing.assert_array_equal(
                association.pairs_by_path(p, delta_m, tol=0.1 * delta_m, all_pairs=every),
                np.asarray(filters.filter_pairs_by_path(poses, delta_m, tol=0.1 * delta_m,
                                                        all_pairs=every),
                           np.int64).reshape(-1, 2),
            )  # fmt: skip

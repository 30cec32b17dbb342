"""Pairing at the Python boundary: timestamp association and RPE pose pairs, exactly as evo.

These functions decide *which* poses are compared; their output sizes depend on the data, so they
are numpy (not jit-able). The metrics in `msjax.eval.metrics` then take the chosen indices as
arrays and are pure JAX. Both mirror evo 1.x line by line (`evo/core/sync.py`
`matching_time_indices` / `associate_trajectories`, and `evo/core/filters.py`
`filter_pairs_by_index` / `filter_pairs_by_path`), so that msjax and evo compare the same poses.
"""

import numpy as np

from msjax.errors import InputError
from msjax.kinematics import Trajectory


class AssociationError(InputError):
    """No pair of timestamps lies within the allowed difference, or no RPE pair exists."""


def _matching_time_indices(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float, offset_2: float
) -> tuple[list[int], list[int]]:
    """evo's `matching_time_indices`: nearest stamp of `stamps_2 + offset_2` for each stamp_1."""
    idx_1: list[int] = []
    idx_2: list[int] = []
    stamps_2 = np.array(stamps_2, dtype=np.float64) + offset_2
    if not np.all(np.diff(stamps_2) >= 0):
        # evo's linear fallback for unsorted stamps (first minimum wins).
        for i, stamp in enumerate(stamps_1):
            diffs = np.abs(stamps_2 - stamp)
            j = int(np.argmin(diffs))
            if diffs[j] <= max_diff:
                idx_1.append(i)
                idx_2.append(j)
        return idx_1, idx_2
    n2 = len(stamps_2)
    for i, stamp in enumerate(stamps_1):
        if stamp < stamps_2[0] - max_diff or stamp > stamps_2[-1] + max_diff:
            continue
        j = min(int(np.searchsorted(stamps_2, stamp, side="right")), n2 - 1)
        diff_ub = stamps_2[j] - stamp
        diff_lb = stamp - stamps_2[j - 1] if j > 0 else float("inf")
        if diff_ub <= max_diff and diff_ub < diff_lb:
            best = j
        elif diff_lb <= max_diff and diff_lb <= diff_ub:
            best = j - 1
        else:
            continue
        idx_1.append(i)
        idx_2.append(best)
    return idx_1, idx_2


def associate(
    ref: Trajectory, est: Trajectory, *, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the poses of `ref` and `est` paired by nearest timestamp (evo's association).

    Exactly `evo.core.sync.associate_trajectories(ref, est, max_diff=max_diff, offset_2=offset)`
    with the default nearest-time method: starting from the trajectory with fewer poses (`est`
    on a tie), each of its stamps is paired with the nearest stamp of the other within
    `max_diff`; `est`'s stamps are shifted by `+offset` first. A pose of the longer trajectory
    may be used twice, as in evo.

    Args:
        ref: reference trajectory (timestamps in seconds).
        est: estimated trajectory (timestamps in seconds).
        max_diff: largest accepted time difference, s.
        offset: time added to `est`'s timestamps, s.

    Returns:
        `(ref_idx, est_idx)`, two (m,) int arrays, ordered along the shorter trajectory.

    Raises:
        AssociationError: when no timestamps pair up.
    """
    t_ref = np.asarray(ref.timestamps, dtype=np.float64)
    t_est = np.asarray(est.timestamps, dtype=np.float64)
    if t_ref.ndim != 1 or t_est.ndim != 1:
        raise ValueError("associate: timestamps must be 1-D arrays")
    if t_ref.size == 0 or t_est.size == 0:
        raise AssociationError(
            f"associate: empty trajectory (reference {t_ref.size}, estimate {t_est.size} poses)"
        )
    second_longer = t_est.size > t_ref.size
    if second_longer:
        short_idx, long_idx = _matching_time_indices(t_ref, t_est, max_diff, offset)
        ref_idx, est_idx = short_idx, long_idx
    else:
        short_idx, long_idx = _matching_time_indices(t_est, t_ref, max_diff, -offset)
        ref_idx, est_idx = long_idx, short_idx
    if not short_idx:
        raise AssociationError(
            f"found no matching timestamps between reference ({t_ref[0]:.6f}..{t_ref[-1]:.6f} s) "
            f"and estimate ({t_est[0]:.6f}..{t_est[-1]:.6f} s) with max. time diff {max_diff} s "
            f"and time offset {offset} s"
        )
    return np.asarray(ref_idx, dtype=np.int64), np.asarray(est_idx, dtype=np.int64)


def synchronize(
    ref: Trajectory, est: Trajectory, *, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """The associated sub-trajectories `(ref[ref_idx], est[est_idx])` of `associate` (numpy)."""
    ref_idx, est_idx = associate(ref, est, max_diff=max_diff, offset=offset)
    take = lambda traj, idx: Trajectory(*(np.asarray(x)[idx] for x in traj))  # noqa: E731
    return take(ref, ref_idx), take(est, est_idx)


def pairs_by_index(
    num_poses: int, delta: int | float, *, all_pairs: bool = False
) -> np.ndarray:
    """RPE pose pairs `delta` frames apart (evo's `filter_pairs_by_index`).

    Args:
        num_poses: number of (associated) poses n.
        delta: index distance, a whole number >= 1 (an integer-valued float such as 2.0 is
            accepted).
        all_pairs: every `(i, i + delta)`; otherwise consecutive pairs of `0, delta, 2 delta...`.

    Returns:
        (m, 2) int array of `(i, j)` pairs (m may be 0).
    """
    if int(delta) != delta or delta < 1:
        raise ValueError(f"delta must be a positive integer number of frames, got {delta}")
    delta = int(delta)
    if all_pairs:
        i = np.arange(max(num_poses - delta, 0))
        return np.stack([i, i + delta], axis=-1).astype(np.int64)
    ids = np.arange(0, num_poses, delta)
    return np.stack([ids[:-1], ids[1:]], axis=-1).astype(np.int64).reshape(-1, 2)


def pairs_by_path(
    positions: np.ndarray, delta: float, *, tol: float = 0.0, all_pairs: bool = False
) -> np.ndarray:
    """RPE pose pairs `delta` metres of travelled path apart (evo's `filter_pairs_by_path`).

    Consecutive mode: walk along the path from the last chosen pose, summing step lengths, and
    choose the first pose where the sum reaches `delta` (the sum restarts at 0 there, as in evo).
    All-pairs mode: for each i, the later pose j whose accumulated path from i is nearest to
    `delta`, kept when within `tol`.

    Args:
        positions: (n, 3) positions (metres) of the trajectory that defines the pairs.
        delta: path length, metres, > 0.
        tol: absolute tolerance of all-pairs mode, metres (evo passes `delta * rel_delta_tol`).
        all_pairs: see above.

    Returns:
        (m, 2) int array of `(i, j)` pairs (m may be 0).
    """
    if not delta > 0:
        raise ValueError(f"delta must be a positive path length in metres, got {delta}")
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[-1] != 3:
        raise ValueError(f"positions must have shape (n, 3), got {p.shape}")
    pairs: list[tuple[int, int]] = []
    if p.shape[0] == 0:
        return np.zeros((0, 2), np.int64)
    if all_pairs:
        distances = np.concatenate(([0.0], np.cumsum(np.linalg.norm(p[:-1] - p[1:], axis=1))))
        for i in range(distances.size - 1):
            offset = i + 1
            from_here = distances[offset:] - distances[i]
            k = int(np.argmin(np.abs(from_here - delta)))
            if np.abs(from_here[k] - delta) > tol:
                continue
            pairs.append((i, k + offset))
    else:
        steps = np.linalg.norm(p[1:] - p[:-1], axis=1)
        ids = [0]
        current = 0.0
        for i, step in enumerate(steps, start=1):
            current += float(step)
            if current >= delta:
                ids.append(i)
                current = 0.0
        pairs = list(zip(ids, ids[1:], strict=False))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)

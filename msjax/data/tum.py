"""TUM RGB-D trajectory files: `timestamp tx ty tz qx qy qz qw` per line (Sturm et al. 2012).

The file stores the quaternion scalar-LAST (`qx qy qz qw`); msjax is scalar-first `[w, x, y, z]`,
so readers and writers reorder. Poses are body-to-world (`T_wb`), timestamps in seconds. Files
are readable by `evo` (`evo.tools.file_interface.read_tum_trajectory_file`).

Public names: `read_tum`, `write_tum`.
"""

import os
from typing import Literal

import numpy as np

from msjax.data._text import (
    PathLike,
    check_increasing,
    first_of_duplicates,
    format_float,
    read_table,
)
from msjax.data.sequence import Trajectory


def read_tum(path: PathLike, *, duplicates: Literal["raise", "keep_first"] = "raise") -> Trajectory:
    """Read a TUM trajectory file (whitespace separated, `#` comments, `.gz` allowed).

    Args:
        path: the file; each row `t x y z qx qy qz qw` (seconds, metres, unit quaternion).
        duplicates: "raise" (default) rejects a row whose time equals the previous row's;
            "keep_first" drops such rows and keeps the first (some estimators, e.g. the
            `evo` fixture `V102.txt`, log a pose twice at one stamp). Decreasing times always
            raise.

    Returns:
        `Trajectory` with numpy float64 arrays: timestamps (n,), positions (n, 3),
        quaternions (n, 4) scalar-first `[w, x, y, z]`.

    Raises:
        DataFormatError: a row without 8 finite numbers, times not strictly increasing, or a
            quaternion that is zero or more than 1e-3 from unit norm (`Trajectory.checked`;
            smaller drift is accepted as stored), naming file:line.
        FileNotFoundError: no such file.
    """
    table = read_table(path, columns=8)
    v, lines = table.values, table.lines
    if duplicates == "keep_first":
        keep = first_of_duplicates(v[:, 0])
        v, lines = v[keep], lines[keep]
    elif duplicates != "raise":
        raise ValueError(f"duplicates must be 'raise' or 'keep_first', got {duplicates!r}")
    check_increasing(path, v[:, 0], lines)
    quaternions = np.concatenate([v[:, 7:8], v[:, 4:7]], axis=1)
    return Trajectory.checked(v[:, 0], v[:, 1:4], quaternions, path=path, lines=lines)


def write_tum(path: PathLike, trajectory: Trajectory) -> None:
    """Write a trajectory as a TUM file, at full float64 precision (`repr`), scalar-last.

    Args:
        path: output file (parent folders are created).
        trajectory: body-to-world poses; quaternions scalar-first `[w, x, y, z]`.
    """
    t, p, q = (np.asarray(x, dtype=np.float64) for x in trajectory)
    if t.ndim != 1 or p.shape != (t.shape[0], 3) or q.shape != (t.shape[0], 4):
        raise ValueError(
            f"trajectory: shapes {t.shape}, {p.shape}, {q.shape} are not (n,), (n, 3), (n, 4)"
        )
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    rows = np.concatenate([t[:, None], p, q[:, 1:4], q[:, 0:1]], axis=1)
    with open(path, "w", encoding="utf-8") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for row in rows:
            f.write(" ".join(format_float(x) for x in row) + "\n")

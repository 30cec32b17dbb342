"""Kinematics and trajectory containers: the neutral floor between `geometry` and the rest.

`Trajectory` (timestamped poses, what estimators output and data files hold) and `Kinematics`
(a continuous body motion sampled with its derivatives, what a simulator knows exactly) are
pytrees of arrays; `msjax.filters`, `msjax.eval`, `msjax.data` and above all use them, and
they need only `msjax.geometry` and `msjax.errors` (DESIGN.md §1).
"""

import os
from collections.abc import Sequence as SequenceOf
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.errors import DataFormatError, InputError
from msjax.geometry import quaternion, se3

QUATERNION_TOL = 1e-3
"""Largest `| |q| - 1 |` of a trajectory row that `Trajectory.checked` accepts (printing to 6-7
digits, as TUM and EuRoC files do, drifts by ~1e-7; a hand-typed `0.7071` by ~1e-5); a larger
deviation, a zero or a non-finite quaternion is refused, naming the row."""


class Trajectory(NamedTuple):
    """Poses `T_wb` of a body b in a world frame w at increasing timestamps.

    A pytree of arrays (numpy or JAX), so it passes through `jit` and `vmap`.

    Attributes:
        timestamps: (n,) seconds, strictly increasing.
        positions: (n, 3) `p_wb`, the body origin in the world frame (metres).
        quaternions: (n, 4) `q_wb`, Hamilton `[w, x, y, z]`, body-to-world rotation.
    """

    timestamps: Float[ArrayLike, " n"]
    positions: Float[ArrayLike, "n 3"]
    quaternions: Float[ArrayLike, "n 4"]

    @classmethod
    def checked(
        cls,
        timestamps: ArrayLike | SequenceOf[float],
        positions: ArrayLike | SequenceOf[SequenceOf[float]],
        quaternions: ArrayLike | SequenceOf[SequenceOf[float]],
        *,
        path: str | os.PathLike | None = None,
        lines: ArrayLike | SequenceOf[int] | None = None,
        name: str = "trajectory",
    ) -> "Trajectory":
        """A validated trajectory of numpy float64 arrays, from rows read or built by hand.

        Checks shapes `(n,)`, `(n, 3)`, `(n, 4)`, finite values, strictly increasing times, and
        quaternions within `QUATERNION_TOL` of unit norm (a zero, a non-finite or a
        far-from-unit quaternion is no rotation and is refused). Accepted rows are kept as
        given, not renormalised, so a file reads back exactly as printed; the consumers
        (`to_matrix` via `metrics`, `eval`) normalise. The plain
        constructor checks nothing (it also builds pytrees inside `jit`); loaders and callers
        at the Python boundary use this one.

        Args:
            timestamps, positions, quaternions: the rows (seconds, metres, `[w, x, y, z]`).
            path, lines: the file and the (n,) 1-based line of each row, for the message:
                then a `DataFormatError` "<path>:<line>: ..."; else `InputError` naming
                `name` and the 0-based row.

        Raises:
            DataFormatError (with `path`) or InputError: the first bad row.
        """
        t = np.asarray(timestamps, dtype=np.float64)
        p = np.asarray(positions, dtype=np.float64)
        q = np.asarray(quaternions, dtype=np.float64)
        n = t.shape[0] if t.ndim == 1 else -1
        if t.ndim != 1 or p.shape != (n, 3) or q.shape != (n, 4):
            raise InputError(
                f"{os.fspath(path) if path is not None else name}: shapes {t.shape}, {p.shape}, "
                f"{q.shape} are not (n,), (n, 3), (n, 4)"
            )
        line_of = None if lines is None else np.asarray(lines).reshape(-1)

        def fail(i: int, message: str) -> InputError:
            if path is not None:
                where = f"{os.fspath(path)}:{int(line_of[i])}" if line_of is not None else (
                    f"{os.fspath(path)}: row {i}"
                )
                return DataFormatError(f"{where}: {message}")
            return InputError(f"{name} row {i}: {message}")

        finite = np.isfinite(t) & np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
        if not finite.all():
            raise fail(int(np.argmin(finite)), "non-finite value")
        if n > 1 and np.any(t[1:] <= t[:-1]):
            i = int(np.argmax(t[1:] <= t[:-1])) + 1
            kind = "duplicated" if t[i] == t[i - 1] else "decreasing"
            raise fail(i, f"{kind} timestamp {float(t[i])!r} after {float(t[i - 1])!r}")
        with np.errstate(over="ignore", invalid="ignore"):
            big = np.max(np.abs(q), axis=1, initial=0.0)
            norm = big * np.linalg.norm(q / np.where(big > 0, big, 1.0)[:, None], axis=1)
        bad = ~(np.abs(norm - 1.0) <= QUATERNION_TOL)
        if bad.any():
            i = int(np.argmax(bad))
            what = "zero" if norm[i] == 0 else f"norm {float(norm[i])!r}, not unit (to 1e-3)"
            raise fail(i, f"quaternion {q[i].tolist()} is {what}: no rotation")
        return cls(t.copy(), p.copy(), q.copy())

    @property
    def num_poses(self) -> int:
        """Number of poses n (`len()` would count the three fields of the tuple)."""
        return int(np.shape(self.timestamps)[0])

    @property
    def rotations(self) -> Float[Array, "n 3 3"]:
        """(n, 3, 3) rotation matrices `R_wb`."""
        return quaternion.to_matrix(self.quaternions)

    def poses(self) -> se3.Pose:
        """The poses as an `se3.Pose` batch (body-to-world: `x_w = R x_b + p`)."""
        return se3.Pose(self.rotations, jnp.asarray(self.positions))

    @classmethod
    def from_poses(cls, timestamps, poses: se3.Pose) -> "Trajectory":
        """Build from timestamps and body-to-world `se3.Pose`s."""
        return cls(
            jnp.asarray(timestamps),
            jnp.asarray(poses.translation),
            quaternion.from_matrix(poses.rotation),
        )

    @classmethod
    def from_matrices(cls, timestamps, matrices) -> "Trajectory":
        """Build from timestamps and (n, 4, 4) body-to-world homogeneous matrices."""
        return cls.from_poses(timestamps, se3.from_matrix(jnp.asarray(matrices)))

    def as_matrices(self) -> Float[Array, "n 4 4"]:
        """(n, 4, 4) body-to-world homogeneous matrices."""
        return se3.as_matrix(self.poses())

    def to_numpy(self) -> "Trajectory":
        """A copy with numpy float64 arrays (for writers and printing)."""
        return Trajectory(*(np.asarray(x, dtype=np.float64) for x in self))

    def slice(self, start: int, stop: int | None = None) -> "Trajectory":
        """Poses `start:stop` (Python slicing semantics)."""
        return Trajectory(*(np.asarray(x)[start:stop] for x in self))



class Kinematics(NamedTuple):
    """Samples of a continuous body trajectory (what a simulator knows exactly).

    Attributes:
        timestamps: (n,) seconds, increasing.
        quaternions: (n, 4) `q_wb`, `[w, x, y, z]`, body-to-world.
        positions: (n, 3) `p_wb`, world frame (m).
        velocities: (n, 3) `ṗ`, world frame (m/s).
        accelerations: (n, 3) `p̈`, world frame (m/s²), gravity not included.
        angular_velocities: (n, 3) `w_t`, **body frame** (rad/s), `[w_t]x = R_wbᵀ Ṙ_wb`.
    """

    timestamps: Float[Array, " n"]
    quaternions: Float[Array, "n 4"]
    positions: Float[Array, "n 3"]
    velocities: Float[Array, "n 3"]
    accelerations: Float[Array, "n 3"]
    angular_velocities: Float[Array, "n 3"]

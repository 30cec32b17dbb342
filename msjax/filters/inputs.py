"""The filter's inputs: IMU steps and measurement rows scattered onto the step grid (DESIGN.md §5).

Every caller of `eskf.run` builds its `RunInputs` here: the pipeline, the Monte-Carlo and
fault studies, the tuning batches, the real-data experiments and the tests.

- `scatter`: pure `jnp`, jit-, vmap- and differentiable w.r.t. the measurements and their
  covariances. Measurement rows (one row per measured interval, s slots per row in the slotted
  form) go to the filter steps `step`; a row whose step is `>= n` is dropped, so callers pad the
  rows to a fixed count (static shapes) with `step = n`.
- `make_inputs`: the Python boundary (DESIGN.md §15): IMU timestamps and rows as numpy arrays,
  checked, with errors that name the offending index; then `scatter`.

Step k integrates IMU sample k over `dt[k]`; a measurement at step k is applied after that
prediction, so with n + 1 timestamps a row for the interval ending at `t_{k+1}` has `step = k`.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.errors import InputError


class RunInputs(NamedTuple):
    """Per-IMU-sample inputs of `eskf.run` (n steps, measurement slots of size m).

    Two forms: one measurement slot per step (`z` (n, m), the default), or s slots per step
    (`z` (n, s, m), `z_cov` (n, s, m, m), `has_measurement` (n, s)), which `run` applies one
    after the other within the step (each with its own gate), before the clone.

    Attributes:
        dt: (n,) step lengths (s); step k propagates sample k over `dt[k]`.
        gyro: (n, 3) measured body rate `w_m` (rad/s).
        accel: (n, 3) measured specific force `a_m`, body frame (m/s²).
        z: (n, m) or (n, s, m) measurement(s) after step k's prediction (zero where
            `has_measurement` is off).
        z_cov: (n, m, m) or (n, s, m, m) noise covariance R (units of z squared; the identity
            where `has_measurement` is off).
        has_measurement: (n,) or (n, s) bool, whether slot k (slot j of step k) holds a
            measurement.
        clone_after: (n,) bool, whether to clone the pose at the end of step k.
    """

    dt: Float[Array, " n"]
    gyro: Float[Array, "n 3"]
    accel: Float[Array, "n 3"]
    z: Float[Array, "n ... m"]
    z_cov: Float[Array, "n ... m m"]
    has_measurement: Bool[Array, "n ..."]
    clone_after: Bool[Array, " n"]


def scatter(
    dt: Float[ArrayLike, " n"],
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    step: Int[ArrayLike, " r"],
    z: Float[ArrayLike, "r ... m"],
    z_cov: Float[ArrayLike, "r ... m m"],
    mask: Bool[ArrayLike, "r ..."] | None = None,
    clone: Bool[ArrayLike, " r"] | Bool[ArrayLike, ""] | None = None,
) -> RunInputs:
    """`RunInputs` from IMU steps and measurement rows (pure; module docstring).

    Args:
        dt, gyro, accel: (n,), (n, 3), (n, 3) the IMU steps.
        step: (r,) distinct filter step of each row, in `[0, n)`; rows with `step >= n` are
            dropped (padding).
        z: (r, m) one slot per row, or (r, s, m) s slots per row (the slotted form of
            `RunInputs`).
        z_cov: (r, m, m) or (r, s, m, m) their noise covariances.
        mask: (r,) or (r, s) bool, which rows (slots) hold a measurement (default: all). A
            masked-off entry stores z = 0 and R = I, so nothing of it reaches the filter or its
            gradient.
        clone: (r,) bool or a bool for all rows: clone the pose after the row's step (default:
            the rows with a measurement in any slot, as relative-pose measurements need).

    Returns:
        `RunInputs` of n steps.
    """
    dt = jnp.asarray(dt)
    n = dt.shape[0]
    z, z_cov = jnp.asarray(z), jnp.asarray(z_cov)
    step = jnp.asarray(step)
    lead = z.shape[:-1]
    m = z.shape[-1]
    mask = jnp.ones(lead, bool) if mask is None else jnp.asarray(mask, bool)
    if step.shape != lead[:1] or mask.shape != lead or z_cov.shape != (*lead, m, m):
        raise InputError(
            f"rows must be step (r,), z (r, [s,] m), z_cov (r, [s,] m, m), mask (r, [s]); got "
            f"{step.shape}, {z.shape}, {z_cov.shape}, {mask.shape}"
        )
    eye = jnp.eye(m, dtype=z_cov.dtype)
    z_rows = jnp.where(mask[..., None], z, 0.0)
    cov_rows = jnp.where(mask[..., None, None], z_cov, eye)
    per_step = lead[1:]
    z_full = jnp.zeros((n, *per_step, m), z.dtype).at[step].set(z_rows, mode="drop")
    cov_full = jnp.broadcast_to(eye, (n, *per_step, m, m))
    cov_full = cov_full.at[step].set(cov_rows, mode="drop")
    has = jnp.zeros((n, *per_step), bool).at[step].set(mask, mode="drop")
    if clone is None:
        clone_rows = mask.reshape(lead[0], -1).any(axis=1)
    else:
        clone_rows = jnp.broadcast_to(jnp.asarray(clone, bool), lead[:1])
    clone_after = jnp.zeros((n,), bool).at[step].set(clone_rows, mode="drop")
    return RunInputs(
        dt, jnp.asarray(gyro), jnp.asarray(accel), z_full, cov_full, has, clone_after
    )


def check_timestamps(timestamps: Float[ArrayLike, " n"]) -> np.ndarray:
    """`timestamps` as float64 numpy, or `InputError` naming the first bad index.

    They must be (n,) with n >= 2, finite and strictly increasing.
    """
    t = np.asarray(timestamps, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"timestamps must have shape (n,) with n >= 2, got {t.shape}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise InputError(f"timestamps[{bad[0]}] is not finite ({t[bad[0]]})")
    steps = np.diff(t)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0])
        kind = "duplicated" if steps[i] == 0 else "decreasing"
        raise InputError(
            f"timestamps must be strictly increasing: {kind} at index {i + 1} "
            f"({t[i + 1]!r} after {t[i]!r})"
        )
    return t


def make_inputs(
    timestamps: Float[ArrayLike, " n"],
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    *,
    step: Int[ArrayLike, " r"] | None = None,
    z: Float[ArrayLike, "r ... m"] | None = None,
    z_cov: Float[ArrayLike, "r ... m m"] | None = None,
    mask: Bool[ArrayLike, "r ..."] | None = None,
    clone: Bool[ArrayLike, " r"] | Bool[ArrayLike, ""] | None = None,
    measurement_dim: int | None = None,
) -> RunInputs:
    """`RunInputs` from IMU timestamps and measurement rows, checked (DESIGN.md §15).

    n samples give n - 1 steps (step k integrates sample k over `[t_k, t_{k+1}]`), and a row
    with `step = k` is applied at `t_{k+1}`.

    Args:
        timestamps: (n,) IMU sample times (s), finite and strictly increasing.
        gyro, accel: (n, 3) IMU samples (NaN / Inf samples are allowed: `run` skips and counts
            them).
        step, z, z_cov, mask, clone: the measurement rows as in `scatter`, with distinct steps
            in `[0, n - 1)`; None for no measurements.
        measurement_dim: m when there are no rows (the measurement model's `dim`).

    Raises:
        InputError: naming the offending index for non-finite, duplicated or decreasing
            timestamps, and for shapes or rows that do not fit.
    """
    t = check_timestamps(timestamps)
    g, a = np.asarray(gyro), np.asarray(accel)
    n = t.shape[0]
    if g.shape != (n, 3) or a.shape != (n, 3):
        raise InputError(f"gyro and accel must have shape ({n}, 3), got {g.shape}, {a.shape}")
    if z is None:
        if measurement_dim is None:
            raise InputError("give the measurement rows (step, z, z_cov) or measurement_dim")
        m = int(measurement_dim)
        step, z, z_cov = np.zeros(0, int), np.zeros((0, m)), np.zeros((0, m, m))
    elif step is None or z_cov is None:
        raise InputError("measurement rows need step, z and z_cov together")
    rows = np.asarray(step)
    z, z_cov = np.asarray(z, np.float64), np.asarray(z_cov, np.float64)
    if rows.ndim != 1 or not np.issubdtype(rows.dtype, np.integer) and rows.size:
        raise InputError(f"step must be an (r,) integer array, got {rows.dtype} {rows.shape}")
    rows = rows.astype(np.int64)
    bad = np.flatnonzero((rows < 0) | (rows >= n - 1))
    if bad.size:
        raise InputError(f"row {bad[0]}: step {rows[bad[0]]} outside the {n - 1} steps")
    order = np.sort(rows)
    dup = np.flatnonzero(order[1:] == order[:-1])
    if dup.size:
        raise InputError(f"two measurement rows at step {order[dup[0]]}: put them in slots")
    m = z.shape[-1] if z.ndim else 0
    if z.ndim not in (2, 3) or z.shape[0] != rows.shape[0] or z_cov.shape != (*z.shape, m):
        raise InputError(
            f"z must be ({rows.shape[0]}, [s,] m) and z_cov ({rows.shape[0]}, [s,] m, m), got "
            f"{z.shape} and {z_cov.shape}"
        )
    if mask is not None and np.shape(mask) != z.shape[:-1]:
        raise InputError(f"mask must have shape {z.shape[:-1]}, got {np.shape(mask)}")
    steps = np.diff(t)
    return scatter(steps, g[:-1], a[:-1], rows, z, z_cov, mask, clone)

"""Self-initialisation of the filter without ground truth, from VO motions and the IMU.

`static_initialization` (`filters.measurements`) serves a platform at rest. A platform that
moves from the start is initialised from its first frames (the visual-inertial alignment of
VINS-Mono, Qin et al. 2018 §V, with the metric scale that stereo VO already has):

1. The IMU is preintegrated between consecutive frames (`preintegration.preintegrate`).
2. Gyro bias: one Gauss-Newton step on `Σ_k |Log(ΔR_k(b)ᵀ R_kᵀ R_{k+1})|²`, the VO's relative
   rotations against the preintegrated ones, with Forster's bias Jacobian (the deltas are then
   bias-corrected to first order, `preintegration.bias_corrected`).
3. Gravity and velocities in the VO frame, by linear least squares over all frames:
   `p_{k+1} - p_k = v_k Δt + ½ g Δt² + R_k Δp_k` and `v_{k+1} - v_k = g Δt + R_k Δv_k`;
   then `g` is rescaled to `|g|` and the velocities solved again with it held.
4. The world frame: the VO frame turned by the smallest rotation that takes `g` to
   `[0, 0, -|g|]` (yaw and position stay the VO's, which is what `msjax eval --align posyaw`
   leaves free).

The accelerometer bias is left at zero (over a second or two it is not separable from the
attitude; the filter's prior covers it). Inputs are host arrays; the result is a
`NominalState` to start `eskf.run` from, plus what the fit saw.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Int

from msjax.errors import InputError
from msjax.filters import preintegration
from msjax.filters.state import NominalState, make_state
from msjax.geometry import quaternion, so3

_PREINTEGRATE = jax.jit(jax.vmap(preintegration.preintegrate))
_CORRECT = jax.jit(jax.vmap(preintegration.bias_corrected, in_axes=(0, None, None)))


class Initialization(NamedTuple):
    """The result of `visual_inertial` (all in float64 numpy).

    Attributes:
        nominal: the state at frame 0 in the gravity-aligned world (`R_wv` times the VO's pose,
            the velocity, the gyro bias; accelerometer bias zero).
        world_from_vo: (3, 3) `R_wv`.
        gravity_vo: (3,) gravity in the VO frame, scaled to `|g|` (m/s²).
        velocities: (K, 3) world-frame velocities at the frames (m/s).
        gyro_bias: (3,) rad/s.
        gravity_misfit: `| |g_ls| - |g| |` of the unconstrained least squares (m/s²), a check.
        rotation_residual: RMS rotation residual after the bias fit (rad).
    """

    nominal: NominalState
    world_from_vo: np.ndarray
    gravity_vo: np.ndarray
    velocities: np.ndarray
    gyro_bias: np.ndarray
    gravity_misfit: float
    rotation_residual: float


def _intervals(imu_times: np.ndarray, gyro: np.ndarray, accel: np.ndarray, index: np.ndarray):
    """The samples of each frame interval, padded with dt = 0 (skipped) to one length."""
    dt = np.diff(imu_times)
    lengths = np.diff(index)
    width = int(lengths.max())
    k = lengths.size
    g, a, d = np.zeros((k, width, 3)), np.zeros((k, width, 3)), np.zeros((k, width))
    for i, (start, n) in enumerate(zip(index[:-1], lengths, strict=True)):
        span = slice(start, start + n)
        g[i, :n], a[i, :n], d[i, :n] = gyro[span], accel[span], dt[span]
    return g, a, d


def _align_to_down(g: np.ndarray) -> np.ndarray:
    """The smallest rotation R with `R g/|g| = [0, 0, -1]`."""
    u = g / np.linalg.norm(g)
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(u, down)
    s, c = np.linalg.norm(axis), float(u @ down)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return np.asarray(so3.exp(jnp.asarray(axis / s * np.arctan2(s, c))))


def visual_inertial(
    vo_rotations: Float[ArrayLike, "k 3 3"],
    vo_positions: Float[ArrayLike, "k 3"],
    frame_index: Int[ArrayLike, " k"],
    imu_times: Float[ArrayLike, " n"],
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    *,
    gravity_norm: float = 9.81,
) -> Initialization:
    """The start state from K >= 3 VO body poses and the IMU between them (module note).

    Args:
        vo_rotations, vo_positions: `R_vb`, `p_vb` of the body at each frame in the VO frame
            (e.g. the chained stereo VO from the identity), metric.
        frame_index: (K,) each frame's IMU sample index (frames lie on IMU samples), increasing.
        imu_times, gyro, accel: the IMU samples (s, rad/s, m/s²).
        gravity_norm: `|g|` (m/s²).

    Raises:
        InputError: fewer than 3 frames, frames not increasing, or no motion to align with (the
            least squares is rank deficient).
    """
    r = np.asarray(vo_rotations, np.float64)
    p = np.asarray(vo_positions, np.float64)
    idx = np.asarray(frame_index, np.int64)
    t = np.asarray(imu_times, np.float64)
    k = idx.shape[0]
    if k < 3 or r.shape != (k, 3, 3) or p.shape != (k, 3):
        raise InputError(f"visual-inertial initialisation needs K >= 3 poses, got {k}")
    if np.any(np.diff(idx) <= 0) or idx[0] < 0 or idx[-1] >= t.shape[0]:
        raise InputError("frame_index must increase within the IMU samples")
    g_in, a_in, d_in = _intervals(t, np.asarray(gyro, np.float64), np.asarray(accel, np.float64),
                                  idx)  # fmt: skip
    pre = _PREINTEGRATE(g_in, a_in, d_in)
    rel = np.einsum("kji,kjl->kil", r[:-1], r[1:])  # R_kᵀ R_{k+1}
    # Gyro bias: r_k = Log(ΔR_kᵀ R_kᵀ R_{k+1}) ≈ J_k δb.
    d_rot = np.asarray(pre.delta_rotation)
    resid = np.asarray(so3.log(jnp.asarray(np.einsum("kji,kjl->kil", d_rot, rel))))
    jac = np.asarray(pre.d_rotation_d_gyro_bias)
    bias = np.linalg.lstsq(jac.reshape(-1, 3), resid.reshape(-1), rcond=None)[0]
    pre = _CORRECT(pre, jnp.asarray(bias), jnp.zeros(3))
    after = np.asarray(so3.log(jnp.asarray(np.einsum("kji,kjl->kil",
                                                     np.asarray(pre.delta_rotation), rel))))
    dv, dp = np.asarray(pre.delta_velocity), np.asarray(pre.delta_position)
    dt = np.asarray(pre.delta_time)
    rdv, rdp = np.einsum("kij,kj->ki", r[:-1], dv), np.einsum("kij,kj->ki", r[:-1], dp)
    eye = np.eye(3)

    def solve(g_fixed: np.ndarray | None):
        cols = 3 * k + (3 if g_fixed is None else 0)
        rows, rhs = [], []
        for i in range(k - 1):
            a_p, a_v = np.zeros((3, cols)), np.zeros((3, cols))
            a_p[:, 3 * i:3 * i + 3] = dt[i] * eye
            a_v[:, 3 * i:3 * i + 3], a_v[:, 3 * i + 3:3 * i + 6] = -eye, eye
            b_p, b_v = p[i + 1] - p[i] - rdp[i], rdv[i].copy()
            if g_fixed is None:
                a_p[:, 3 * k:] = 0.5 * dt[i] ** 2 * eye
                a_v[:, 3 * k:] = -dt[i] * eye
            else:
                b_p = b_p - 0.5 * dt[i] ** 2 * g_fixed
                b_v = b_v + dt[i] * g_fixed
            rows += [a_p, a_v]
            rhs += [b_p, b_v]
        a, b = np.concatenate(rows), np.concatenate(rhs)
        x, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
        if rank < cols:
            raise InputError("visual-inertial initialisation: no motion to align with "
                             f"(rank {rank} of {cols})")  # fmt: skip
        return x

    x = solve(None)
    g_ls = x[3 * k:]
    g_vo = gravity_norm * g_ls / np.linalg.norm(g_ls)
    v_vo = solve(g_vo).reshape(k, 3)
    r_wv = _align_to_down(g_vo)
    q0 = np.asarray(quaternion.from_matrix(jnp.asarray(r_wv @ r[0])))
    nominal = make_state(r_wv @ p[0], q0, velocity=r_wv @ v_vo[0], gyro_bias=bias,
                         gravity=(0.0, 0.0, -gravity_norm))  # fmt: skip
    return Initialization(
        nominal, r_wv, g_vo, v_vo @ r_wv.T, bias,
        float(abs(np.linalg.norm(g_ls) - gravity_norm)),
        float(np.sqrt(np.mean(np.sum(after * after, axis=1)))),
    )  # fmt: skip

"""Body-frame VO measurements: the container, camera to body motion, chaining, union fusion.

The measurement space is `RelativePose`'s (`msjax.filters.measurements`): a body motion
`z = [t_b, Log(R_b)]` between frames k and k+1 with its (6, 6) covariance. `body_measurement`
turns a camera motion `T_c = T_{c_k c_{k+1}}` and its covariance (of δ in `T_c = T̂_c Exp(δ)`)
into the body motion `T_b = T_bc T_c T_bc⁻¹`, its covariance `J C Jᵀ` with J the closed-form
Jacobian of the exact map. `compose_trajectory` chains body motions into a trajectory (thesis
eq. 38-39 as corrected in DESIGN.md §16), `fill_constant_velocity` fills unmeasured pairs,
`chain_with_covariance` gives the chained covariance of the absolute-pose model, and `fuse_vo`
is the per-pair fusion of two configurations' motions ("union").

Re-exported by `msjax.vio.visual`.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.geometry import se3, so3
from msjax.vio.stereo_vo import VOStatus

__all__ = [
    "BATCH",
    "VisualMeasurements",
    "body_measurement",
    "body_measurements",
    "chain_with_covariance",
    "compose_trajectory",
    "fill_constant_velocity",
    "from_body_motions",
    "fuse_vo",
]

BATCH = 32
"""Frame pairs per back-end call (and per chunk of the other per-pair computations): the pairs
are padded to a multiple of it, so one compilation serves every sequence length."""


class VisualMeasurements(NamedTuple):
    """VO of one stereo configuration over the N - 1 frame pairs (numpy).

    Attributes:
        z: (N-1, 6) body motions `[t_b (m), Log(R_b) (rad)]` (`RelativePose` format).
        z_cov: (N-1, 6, 6) their covariance.
        ok: (N-1,) bool, whether the pair gives a measurement (front-end and VO ok, finite,
            at least `min_inliers` BA inliers).
        frontend_status: (N-1,) int `vision.FrontendStatus` codes (0 ok).
        vo_status: (N-1,) int `stereo_vo.VOStatus` codes (0 ok; a pair whose front-end failed
            enters the back-end fully masked and comes out `too_few_points`).
        num_inliers: (N-1,) int.
        timing: seconds of the front-end and the back-end.
        gyro_consistency: `gyro_consistency` of the VO before the check (None: no IMU or too
            few measured pairs); above `GYRO_CONSISTENCY` no pair is measured.
        features: (N-1, F) the pair features of the learned noise model
            (`msjax.vio.noise.FEATURES`, 0 where not measured); None for simulated VO.
        frontend: the stacked front-end output (`msjax.vio.vo_runner.FrontendArrays`) where
            it was kept (`visual_measurements(..., keep_frontend=True)`, for viewers); None
            otherwise.
    """

    z: np.ndarray
    z_cov: np.ndarray
    ok: np.ndarray
    frontend_status: np.ndarray
    vo_status: np.ndarray
    num_inliers: np.ndarray
    timing: dict[str, float]
    gyro_consistency: float | None = None
    features: np.ndarray | None = None
    frontend: Any = None


def from_body_motions(
    z: ArrayLike, z_cov: ArrayLike, ok: ArrayLike | None = None
) -> VisualMeasurements:
    """`VisualMeasurements` from body motions (e.g. simulated VO); statuses ok where `ok`."""
    z, z_cov = np.asarray(z, np.float64), np.asarray(z_cov, np.float64)
    m = z.shape[0]
    good = np.ones(m, bool) if ok is None else np.asarray(ok, bool)
    return VisualMeasurements(
        z, z_cov, good, np.zeros(m, int), np.where(good, VOStatus.ok, VOStatus.ba_failed),
        np.zeros(m, int), {},
    )  # fmt: skip


# --------------------------------------------------------------------------- conversion


def body_measurement(
    motion: se3.Pose, covariance: Float[ArrayLike, "6 6"], body_from_camera: se3.Pose
) -> tuple[Float[Array, "6"], Float[Array, "6 6"]]:
    """A camera motion and its covariance as the body's `RelativePose` measurement.

    `T_b = T_bc T_c T_bc⁻¹` (the body at k+1 in the body frame at k), z = `[t_b, Log(R_b)]`.
    The covariance is pushed through the map `δ -> z(T̂_c Exp(δ)) ⊖ z(T̂_c)` (the `RelativePose`
    residual: translation difference, right rotation error), whose Jacobian at 0 is closed
    form: `T_bc T̂_c Exp(δ) T_bc⁻¹ = T̂_b Exp(Ad_{T_bc} δ)`, and for `T̂_b Exp(ε)` the translation
    moves by `R̂_b ε_ρ` and the right rotation error is `ε_φ`, so `J = diag(R̂_b, I) Ad_{T_bc}`
    and `R = J C Jᵀ` (equal to `jax.jacfwd` of the exact map, tested; the closed form compiles
    in a tenth of the time).

    Args:
        motion: `T_{c_k c_{k+1}}` (x_k = R x_{k+1} + t), camera frame, metres.
        covariance: (6, 6) covariance of δ = [rho, phi] in `motion = motion_hat · Exp(δ)`.
        body_from_camera: `T_bc`, camera to body.

    Returns:
        `(z (6,), R (6, 6))` (m and rad). Pure; jit- and vmap-able.
    """
    cov = jnp.asarray(covariance)
    t_b = se3.compose(se3.compose(body_from_camera, motion), se3.inverse(body_from_camera))
    z0 = jnp.concatenate([t_b.translation, so3.log(t_b.rotation)])
    ad = se3.adjoint(body_from_camera)
    jac = jnp.concatenate([t_b.rotation @ ad[:3], ad[3:]], 0)  # diag(R̂_b, I) Ad_{T_bc}
    r = jac @ cov @ jac.T
    return z0, 0.5 * (r + r.T)


body_measurements = jax.jit(jax.vmap(body_measurement, in_axes=(0, 0, None)))
"""`body_measurement` over a batch of motions and covariances (one `body_from_camera`), jitted."""


def _compose_z(pose: se3.Pose, z: Array) -> se3.Pose:
    """`pose · T(z)` with `T(z) = (Exp(z[3:]), z[:3])`: p + R t, R R_z (eq. 38-39 corrected)."""
    return se3.Pose(pose.rotation @ so3.exp(z[3:]), pose.translation + pose.rotation @ z[:3])


@jax.jit
def _chain(start: se3.Pose, zs: Array) -> se3.Pose:
    def step(pose, z):
        new = _compose_z(pose, z)
        return new, new

    _, poses = jax.lax.scan(step, start, zs)
    return se3.Pose(
        jnp.concatenate([start.rotation[None], poses.rotation]),
        jnp.concatenate([start.translation[None], poses.translation]),
    )


def compose_trajectory(start: se3.Pose, zs: Float[ArrayLike, "m 6"]) -> se3.Pose:
    """Chain body motions from a start pose: `p_t = p_{t-1} + R_{t-1} t`, `R_t = R_{t-1} R`.

    Args:
        start: body-to-world pose of frame 0.
        zs: (m, 6) body motions `[t_b, Log(R_b)]` of the pairs (k, k+1).

    Returns:
        (m + 1) body-to-world poses (thesis eq. 38-39 corrected, DESIGN.md §16).
    """
    z = np.asarray(zs, np.float64)
    if z.ndim != 2 or z.shape[-1] != 6:
        raise ValueError(f"zs must have shape (m, 6), got {z.shape}")
    m = z.shape[0]
    # Identity motions pad the chain to a multiple of BATCH: one compilation per BATCH.
    z = np.concatenate([z, np.zeros(((-m) % BATCH, 6))])
    poses = _chain(se3.Pose(jnp.asarray(start.rotation), jnp.asarray(start.translation)), z)
    return se3.Pose(poses.rotation[: m + 1], poses.translation[: m + 1])


def fill_constant_velocity(zs: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Body motions with each unmeasured pair replaced by the last measured one (identity first).

    Args:
        zs: (m, 6) body motions; ok: (m,) bool, which are measured.

    Returns:
        (m, 6) motions for the VO chain.
    """
    out = np.array(zs, dtype=np.float64)
    last = np.zeros(6)
    for k in range(out.shape[0]):
        if ok[k]:
            last = out[k]
        else:
            out[k] = last
    return out


@jax.jit
def chain_with_covariance(start: se3.Pose, zs: Array, covs: Array):
    """Chained absolute poses `[p, Log R]` and their `[δp world, δθ right]` covariance (first
    order, closed form: `se3.compose_covariance`), from the exact start (zero covariance)."""

    def step(carry, x):
        pose, cov = carry
        z, c = x
        new = _compose_z(pose, z)
        cov = se3.compose_covariance(cov, pose.rotation, z[:3], so3.exp(z[3:]), c)
        return (new, cov), (jnp.concatenate([new.translation, so3.log(new.rotation)]), cov)

    cov0 = jnp.zeros((6, 6), zs.dtype)
    _, (z_abs, cov_abs) = jax.lax.scan(step, (start, cov0), (zs, covs))
    return z_abs, cov_abs


# --------------------------------------------------------------------------- union fusion


@jax.jit
def _fuse_pairs(za: Array, ca: Array, zb: Array, cb: Array, gate: Array):
    """Vmapped over pairs: information-weighted mean of a and b (linearised at a), its NIS."""

    def one(za, ca, zb, cb):
        r = se3.vector_boxminus(zb, za)
        s = ca + cb
        chol = jnp.linalg.cholesky(s)
        ok = jnp.all(jnp.isfinite(chol))
        chol = jnp.where(ok, chol, jnp.eye(6, dtype=s.dtype))
        white = jax.scipy.linalg.solve_triangular(chol, r, lower=True)
        nis = jnp.where(ok, jnp.sum(white * white), jnp.inf)
        gain = jax.scipy.linalg.cho_solve((chol, True), ca.T).T  # Ca S⁻¹ (S symmetric)
        fused = se3.vector_boxplus(za, gain @ r)
        smaller_a = jnp.trace(ca) <= jnp.trace(cb)
        return jnp.where(nis <= gate, fused, jnp.where(smaller_a, za, zb))

    return jax.vmap(one)(za, ca, zb, cb)


def fuse_vo(slots: list[VisualMeasurements], gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pair, one body motion from one or two slots (module docstring, "union"), and `ok`.

    Both measured: their information-weighted mean `z_a ⊕ C_a (C_a + C_b)⁻¹ (z_b ⊖ z_a)` if the
    difference passes the chi-square `gate`, else the one with the smaller covariance trace;
    one measured: that one.
    """
    if len(slots) == 1:
        return slots[0].z, slots[0].ok
    if len(slots) != 2:
        raise ValueError(f"fuse_vo takes one or two slots, got {len(slots)}")
    a, b = slots
    m = a.z.shape[0]
    pad = (-m) % BATCH  # one compilation per BATCH of pairs

    def ext(x, fill):
        return np.concatenate([x, np.broadcast_to(fill, (pad, *x.shape[1:]))])

    eye = np.eye(6)
    fused = np.asarray(_fuse_pairs(ext(a.z, 0.0), ext(a.z_cov, eye), ext(b.z, 0.0),
                                   ext(b.z_cov, eye), np.asarray(gate)))[:m]  # fmt: skip
    both = (a.ok & b.ok)[:, None]
    z = np.where(both, fused, np.where(a.ok[:, None], a.z, b.z))
    return z, a.ok | b.ok

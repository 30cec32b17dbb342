"""The motion-only BA problem: its traced inputs, whitened and robust residuals, IRLS warm start.

`Problem` (the pytree the solver takes as `args`), `whitened` (reprojection residuals whitened
by the pixel noise and, optionally, each point's depth uncertainty), `robust_residuals` (the
square-rooted robust residuals least-squares minimises) and `irls_warm_start` (the IRLS
Gauss-Newton steps that start it). The cost, the parameterisation and the solver are described
in `msjax.ba.motion_only`, whose `solve` is the entry point.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

from msjax.ba import robust as robust_lib
from msjax.geometry import se3

_MIN_DEPTH = 1e-6
"""Points at or behind this depth (metres) in the camera are left out of the residuals."""
_PRIOR = 1e-6
"""Weight of the Tikhonov residual `_PRIOR · δ` (whitened units; see the module note of
`msjax.ba.motion_only`)."""


class Problem(NamedTuple):
    """Traced inputs of the residual function (a pytree, so it is `args` of the solver)."""

    pose0: se3.Pose
    points_w: Array  # (n, 3)
    observations: Array  # (n, 3) [u_L, u_R, v]; mono problems have u_R masked
    valid: Array  # (n, 3) bool, per residual component
    camera: tuple[Array, Array, Array, Array]
    baseline: Array
    scale: Array
    kernel: Array  # int, robust.NAMES index
    depth_sigma: Array  # (n,) relative depth std along each point's ray (0: exact point)


def whitened(pose: se3.Pose, p: Problem) -> tuple[Array, Array]:
    """Whitened residuals `e` (n, 3), zero where invalid, and the per-component validity.

    With `depth_sigma` s_i > 0 the point is `X_i (1 + ε)`, ε ~ N(0, s_i²) (its depth along the
    ray from the origin of the points' frame is uncertain), so the residual `r` has covariance
    `σ² I + s_i² g gᵀ`, `g = ∂π(T X_i (1 + ε))/∂ε`, and is whitened by its inverse square root
    in closed form (rank-one): `e = (r - k (a·r) a) / σ`, `a = s_i g / σ`, `q = |a|²`,
    `k = 1 / (sqrt(1 + q) (1 + sqrt(1 + q)))`. At s_i = 0 this is `r / σ` exactly.
    """
    fx, fy, cx, cy = p.camera
    xc = se3.transform_points(pose, p.points_w)
    z = xc[:, 2]
    front = z > _MIN_DEPTH
    zs = jnp.where(front, z, 1.0)  # double-where: invalid points never divide by ~0
    u = fx * xc[:, 0] / zs + cx
    v = fy * xc[:, 1] / zs + cy
    pred = jnp.stack([u, u - fx * p.baseline / zs, v], axis=-1)
    valid = p.valid & front[:, None]
    r = jnp.where(valid, pred - p.observations, 0.0)
    # g: the pixel motion of a depth scaling of the point, w = R X the direction it moves in.
    w = xc - pose.translation[None, :]
    du = fx * (w[:, 0] * zs - xc[:, 0] * w[:, 2]) / (zs * zs)
    dv = fy * (w[:, 1] * zs - xc[:, 1] * w[:, 2]) / (zs * zs)
    g = jnp.stack([du, du + fx * p.baseline * w[:, 2] / (zs * zs), dv], axis=-1)
    a = jnp.where(valid, (p.depth_sigma / p.scale)[:, None] * g, 0.0)
    root = jnp.sqrt(1.0 + jnp.sum(a * a, axis=-1))
    k = 1.0 / (root * (1.0 + root))
    r = r - (k * jnp.sum(a * r, axis=-1))[:, None] * a
    e = jnp.where(valid, r / p.scale, 0.0)
    return e, valid


def robust_residuals(delta: Array, p: Problem) -> Array:
    """Square-rooted robust residuals at `pose0 · Exp(delta)`, flattened, plus the prior."""
    e, _ = whitened(se3.compose(p.pose0, se3.exp(delta)), p)
    _, root = robust_lib.select(p.kernel, jnp.sum(e * e, axis=-1))
    return jnp.concatenate([(root[:, None] * e).reshape(-1), _PRIOR * delta])


def irls_warm_start(p: Problem, steps: Array, tol: Array) -> se3.Pose:
    """Up to `steps` damped IRLS Gauss-Newton steps from `p.pose0` (no gradients flow here).

    Each step freezes the kernel weights `w_i = rho'(s_i)` and solves
    `(JᵀWJ + μ diag(JᵀWJ)) δ = -JᵀWe` by Cholesky, `T <- T · Exp(δ)`, keeping the step only if
    the robust cost drops (μ shrinks tenfold, else grows tenfold), as `geometry.pnp`'s
    `refine_gauss_newton` does for plain least squares; it stops once an accepted step is below
    `tol` (max-norm). IRLS converges quickly (its fixed point is the robust optimum), where LM
    on square-rooted residuals converges only linearly: their Jacobian is a poor model of
    Huber's linear branch and of Cauchy's tail.
    """
    dtype = p.points_w.dtype
    eye6 = jnp.eye(6, dtype=dtype)

    def cost_of(e):
        # Invalid components are 0, so a fully invalid point has s = 0 and rho(0) = 0.
        kernel, _ = robust_lib.select(p.kernel, jnp.sum(e * e, axis=-1))
        return jnp.sum(kernel.rho), kernel.weight

    def step(carry):
        pose, mu, k, _ = carry
        e, jac = jax.linearize(
            lambda eps: whitened(se3.compose(pose, se3.exp(eps)), p)[0], jnp.zeros(6, dtype)
        )
        cost, w = cost_of(e)
        j = jax.vmap(jac, out_axes=-1)(eye6).reshape(-1, 6)  # (3n, 6)
        wr = jnp.broadcast_to(w[:, None], e.shape).reshape(-1)
        h = (j * wr[:, None]).T @ j
        g = j.T @ (wr * e.reshape(-1))
        damped = h + mu * jnp.diag(jnp.diag(h)) + (1e-12 * jnp.trace(h) + _PRIOR**2) * eye6
        chol = jax.scipy.linalg.cho_factor(damped, lower=True)
        delta = -jax.scipy.linalg.cho_solve(chol, g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        cand = se3.compose(pose, se3.exp(delta))
        new_cost, _ = cost_of(whitened(cand, p)[0])
        # Accept a rise within rounding of the cost (16 ulp): near the optimum the decrease of
        # a step is below it (~1e-14 of the cost for |δ| ~ 1e-10 on a weak axis), and IRLS,
        # a majorise-minimise step for Huber and Cauchy, keeps converging there.
        slack = 16.0 * jnp.finfo(dtype).eps * jnp.abs(cost)
        accept = (new_cost <= cost + slack) & jnp.isfinite(new_cost)
        pose = jax.tree.map(lambda c, o: jnp.where(accept, c, o), cand, pose)
        mu = jnp.where(accept, jnp.maximum(mu * 0.1, 1e-12), jnp.minimum(mu * 10.0, 1e12))
        # Converged: an accepted step below tol, or no descent left at the largest damping.
        small = jnp.max(jnp.abs(delta)) < tol
        return pose, mu, k + 1, (accept & small) | (mu >= 1e12)

    def cond(carry):
        return (carry[2] < steps) & ~carry[3]

    init = (p.pose0, jnp.asarray(1e-4, dtype), jnp.zeros((), steps.dtype), jnp.asarray(False))
    return jax.lax.while_loop(cond, step, init)[0]

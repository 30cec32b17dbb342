"""PnP refinement: damped Gauss-Newton on the reprojection error, and the implicit gradient.

- `refine_gauss_newton`: damped Gauss-Newton on the reprojection error with right
  perturbations `T <- T · Exp(δξ)` (DESIGN.md §2), accepting a step only if the cost decreases.
- `with_implicit_gradient`: a refined pose's derivative as that of the least-squares optimum
  (implicit function theorem), independent of the iterations that found it.

Poses are world-to-camera, `x_c = R x_w + t` (OpenCV). `msjax.geometry.pnp` re-exports both.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry import se3, so3
from msjax.geometry.arrays import as_float, check_last_dims
from msjax.geometry.camera import PinholeCamera, project


def _reprojection(pose: se3.Pose, points_w: Array, pixels: Array, camera: PinholeCamera):
    """Camera-frame points (n, 3) and pixel residuals (n, 2) of a pose."""
    xc = jnp.einsum("ij,nj->ni", pose.rotation, points_w) + pose.translation[None, :]
    return xc, project(camera, xc) - pixels


def refine_gauss_newton(
    pose: se3.Pose,
    points_w: Float[ArrayLike, "n 3"],
    pixels: Float[ArrayLike, "n 2"],
    camera: PinholeCamera,
    mask: Bool[ArrayLike, " n"],
    *,
    num_steps: int = 5,
    min_depth: float = 1e-9,
) -> se3.Pose:
    """Refine a world-to-camera pose by damped Gauss-Newton on the squared reprojection error.

    Args:
        pose: initial world-to-camera pose (`x_c = R x_w + t`).
        points_w: (n, 3) world points.
        pixels: (n, 2) observed pixels.
        camera: intrinsics (scalars).
        mask: (n,) which correspondences to use; points at or behind the camera
            (`Z_c <= min_depth`) are left out of each step.
        num_steps: number of (static) Gauss-Newton steps.

    Returns:
        The refined pose. A step `δξ = [δρ, δφ]` solves the damped normal equations
        `(JᵀJ + μ diag(JᵀJ)) δξ = -Jᵀr` by Cholesky and is applied on the right,
        `T <- T · Exp(δξ)`; it is kept if the masked cost decreases, or if the step is below
        `sqrt(eps) (1 + |t|)` (then the cost is flat to rounding), and no masked point moves
        behind the camera (then μ shrinks; otherwise μ grows tenfold). The result is therefore
        never worse than the input beyond rounding and never NaN, and once converged the pose
        is the optimum to rounding, not only to the `sqrt(eps)` that a strict cost decrease
        resolves. Unbatched: `jax.vmap` it.

    The Jacobian is `∂π/∂x_c · [R, -R [x_w]x]` (Barfoot 2017 §7.3; Levenberg-Marquardt damping
    as in Nocedal & Wright 2006 §10.3).
    """
    pw, px = as_float(points_w), as_float(pixels)
    dtype = jnp.result_type(pw, px, pose.rotation, pose.translation)
    pw, px = pw.astype(dtype), px.astype(dtype)
    check_last_dims("points_w", pw, (3,))
    check_last_dims("pixels", px, (2,))
    m = jnp.asarray(mask, dtype=bool)
    pose = se3.Pose(jnp.asarray(pose.rotation, dtype), jnp.asarray(pose.translation, dtype))
    fx, fy = (jnp.asarray(v, dtype) for v in camera[:2])
    eye6 = jnp.eye(6, dtype=dtype)

    def cost_of(p: se3.Pose):
        xc, r = _reprojection(p, pw, px, camera)
        front = m & (xc[:, 2] > min_depth)
        cost = jnp.sum(jnp.where(front, jnp.sum(r * r, -1), 0.0))
        return cost, jnp.sum(front), xc, r, front

    def step(carry, _):
        p, mu = carry
        cost, n_front, xc, r, front = cost_of(p)
        z = jnp.where(front, xc[:, 2], 1.0)
        zero = jnp.zeros_like(z)
        dproj = jnp.stack(
            [
                jnp.stack([fx / z, zero, -fx * xc[:, 0] / (z * z)], -1),
                jnp.stack([zero, fy / z, -fy * xc[:, 1] / (z * z)], -1),
            ],
            -2,
        )  # (n, 2, 3)
        a = jnp.einsum("nij,jk->nik", dproj, p.rotation)
        jac = jnp.concatenate([a, -jnp.einsum("nij,njk->nik", a, so3.hat(pw))], -1)  # (n, 2, 6)
        jac = jnp.where(front[:, None, None], jac, 0.0)
        res = jnp.where(front[:, None], r, 0.0)
        h = jnp.einsum("nia,nib->ab", jac, jac)
        g = jnp.einsum("nia,ni->a", jac, res)
        damped = h + mu * jnp.diag(jnp.diag(h)) + 1e-12 * jnp.trace(h) * eye6
        chol = jax.scipy.linalg.cho_factor(damped, lower=True)
        delta = -jax.scipy.linalg.cho_solve(chol, g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        cand = se3.compose(p, se3.exp(delta))
        new_cost, new_front, *_ = cost_of(cand)
        # A step below sqrt(eps) of the pose's scale is kept even when the cost does not fall:
        # near the optimum the cost is flat to rounding (its noise, from residuals that cancel
        # pixel coordinates, is far above eps), so a cost comparison alone would stall the pose
        # at ~sqrt(eps) of it, where the gradient-based step converges it to rounding. Such a
        # step can raise the cost by at most |g| sqrt(eps), nothing an estimate notices.
        tiny = jnp.linalg.norm(delta) <= jnp.sqrt(jnp.finfo(dtype).eps) * (
            1.0 + jnp.linalg.norm(p.translation)
        )
        accept = ((new_cost < cost) | tiny) & (new_front >= n_front)
        accept = accept & jnp.all(jnp.isfinite(cand.rotation))
        accept = accept & jnp.all(jnp.isfinite(cand.translation))
        p = jax.tree.map(lambda c, o: jnp.where(accept, c, o), cand, p)
        mu = jnp.where(accept, jnp.maximum(mu * 0.1, 1e-10), jnp.minimum(mu * 10.0, 1e10))
        return (p, mu), None

    (pose, _), _ = jax.lax.scan(step, (pose, jnp.asarray(1e-4, dtype)), None, length=num_steps)
    return pose


def with_implicit_gradient(
    pose: se3.Pose,
    points_w: Float[ArrayLike, "n 3"],
    pixels: Float[ArrayLike, "n 2"],
    camera: PinholeCamera,
    mask: Bool[ArrayLike, " n"],
    *,
    min_depth: float = 1e-9,
) -> se3.Pose:
    """`pose`, unchanged in value, with the derivative of the least-squares optimum.

    For a pose `T` that minimises `c(ξ) = ½ Σ_mask |π(T Exp(ξ) x_w) - u|²` at `ξ = 0` (a converged
    `refine_gauss_newton`), the implicit function theorem gives the optimum's derivative with
    respect to the data `θ = (points_w, pixels, camera)` as `dξ*/dθ = -H⁻¹ ∂²c/∂ξ∂θ`, with `H` the
    exact Hessian `∂²c/∂ξ²` at `ξ = 0`. This returns `T · Exp(δ - sg(δ))` with
    `δ = -sg(H)⁻¹ ∇_ξ c(0; θ)`: its value is `T` exactly and its derivative is that of the
    optimum, whatever iterations produced `T` (their path carries no gradient: `T` is under
    `stop_gradient`). The inlier `mask` and the in-front test are held fixed (discrete).

    How close this is to the derivative of the whole computation that produced `T` depends on
    convergence: if `T` is `k` pixels-worth of step from the optimum, the two differ by the
    derivative of that residual step. A refinement that has stalled at rounding (a further step
    is rejected because the cost no longer decreases) makes them agree to rounding.

    Args:
        pose: the refined world-to-camera pose (`x_c = R x_w + t`).
        points_w, pixels, camera, mask: the refinement's inputs (`mask` the points it used).
        min_depth: points with `Z_c <= min_depth` are left out, as in `refine_gauss_newton`.

    Returns:
        The pose with the implicit derivative attached. If `H` is not positive definite (fewer
        than three usable points) the attached derivative is zero.
    """
    pw, px = as_float(points_w), as_float(pixels)
    dtype = jnp.result_type(pw, px, pose.rotation, pose.translation)
    pw, px = pw.astype(dtype), px.astype(dtype)
    m = jnp.asarray(mask, dtype=bool)
    base = jax.lax.stop_gradient(
        se3.Pose(jnp.asarray(pose.rotation, dtype), jnp.asarray(pose.translation, dtype))
    )
    camera = PinholeCamera(*(jnp.asarray(v, dtype) for v in camera))

    def cost(xi, pw_, px_, cam_):
        xc, r = _reprojection(se3.compose(base, se3.exp(xi)), pw_, px_, cam_)
        front = m & (xc[:, 2] > min_depth)
        return 0.5 * jnp.sum(jnp.where(front, jnp.sum(r * r, -1), 0.0))

    zero = jnp.zeros(6, dtype)
    grad = jax.grad(cost)(zero, pw, px, camera)
    hess = jax.hessian(cost)(zero, *jax.lax.stop_gradient((pw, px, camera)))
    chol, _ = jax.scipy.linalg.cho_factor(hess, lower=True)
    # A factor with NaN (H not positive definite) is swapped for I before the solve, so that
    # neither the value nor the reverse pass meets a NaN (the double-where trick).
    pd = jnp.all(jnp.isfinite(chol))
    chol = jnp.where(pd, chol, jnp.eye(6, dtype=dtype))
    delta = -jax.scipy.linalg.cho_solve((chol, True), grad)
    delta = jnp.where(pd, delta, jnp.zeros_like(delta))
    return se3.compose(base, se3.exp(delta - jax.lax.stop_gradient(delta)))

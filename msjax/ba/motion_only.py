"""Motion-only bundle adjustment: one camera pose from known 3D points, mono or stereo.

Minimises the robust reprojection cost (thesis eq. 37, DESIGN.md §6)

    C(T) = Σ_i rho(||e_i(T)||²),   e_i = (π(T X_i) - x_i) / σ,

over the world-to-camera pose `T` (`x_c = R x_w + t`), where `π` gives the left pixel `(u, v)`
(mono) or `(u_L, u_R, v)` with `u_R = u_L - f_x b / Z` (rectified stereo rig of baseline `b`),
`σ = scale` pixels whitens the residuals, and `rho` is a kernel of `msjax.ba.robust` with its
threshold at one `σ` in whitened units. So `scale` is both the pixel noise standard deviation
the covariance assumes and the Huber / Cauchy threshold.

Parameterisation: the solver optimises `δ ∈ R⁶` (`[rho, phi]`, se3 tangent) in
`T = T_0 · Exp(δ)` around the initial pose (no re-linearisation is needed: `Exp` is global and
the solution is a few tens of degrees from `T_0` at most). Robust kernels enter as
square-rooted residuals `ẽ_i = sqrt(rho(s_i) / s_i) e_i`, `s_i = ||e_i||²`, so `Σ ||ẽ_i||²`
equals the robust cost exactly and `optimistix.LevenbergMarquardt` minimises it directly
(rather than by IRLS or the Triggs correction, both approximations of the same stationary
point). A tiny Tikhonov residual `1e-6 δ` keeps the normal equations regular when every
correspondence is masked; it moves a well-posed solution by ~1e-12 of the noise.

Covariance: of the right perturbation `T = T̂ · Exp(δ)` at the optimum, Gauss-Newton
`(JᵀWJ)⁻¹` with `J = ∂e/∂δ` by `jax.jacfwd` and `W` the kernel weights `rho'(s_i)`
(`msjax.ba.covariance.gauss_newton`), optionally scaled by `s² = SSE / (m - 6)`.

Gradients of the solution w.r.t. points, observations, pose0 and the camera flow through
`optimistix.ImplicitAdjoint` (implicit function theorem at the optimum, no unrolling).
"""

import functools
import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.ba import covariance as cov_lib
from msjax.ba import robust as robust_lib
from msjax.ba.motion_problem import Problem, irls_warm_start, robust_residuals, whitened
from msjax.errors import InputError
from msjax.geometry import se3, so3
from msjax.geometry.camera import PinholeCamera
from msjax.status import Code, Status

MIN_POINTS = 3
"""Fewest valid correspondences `solve` accepts (6 unknowns, 2 or 3 residuals per point)."""
ROTATION_TOL = 1e-6
"""Largest `max |R0ᵀR0 - I|` of pose0's rotation `solve` accepts (`so3.is_rotation`): float64
drift after thousands of compositions is ~1e-12, a float32 rotation's ~1e-7."""


class BAStatus(Status):
    """Outcome of `solve`; compare with `==`: `result.status == BAStatus.ok`."""

    ok = Code(0, "")
    not_converged = Code(1, "Levenberg-Marquardt reached max_steps before converging.")
    singular_covariance = Code(
        2, "The Gauss-Newton information J^T W J is singular or ill-conditioned."
    )
    too_few_points = Code(
        3, "Fewer than 3 valid correspondences (mask, finite, in front of the camera)."
    )
    too_few_inliers = Code(
        4, "Too few correspondences fit the solution (fewer than 3 or min_inlier_ratio)."
    )
    nonfinite = Code(5, "The solver returned a non-finite pose.")
    invalid_input = Code(
        6,
        "pose0's rotation is not a finite rotation (|R^T R - I| > 1e-6 or det R <= 0), or scale "
        "is not a finite positive number.",
    )


class BAResult(NamedTuple):
    """Result of `solve`.

    Attributes:
        pose: world-to-camera `se3.Pose` (`x_c = R x_w + t`), rotation (3, 3), translation (3,);
            `pose0` when the status is `too_few_points`, `too_few_inliers`, `nonfinite` or
            `invalid_input`.
        covariance: (6, 6) covariance of `δ = [rho, phi]` in `pose = pose_hat · Exp(δ)`
            (metres², rad²); `1e6 · I` when it is not valid.
        cost: final robust cost `Σ rho(s_i)` in whitened units (pixels² / scale²).
        num_steps: solver steps taken.
        result: the `optimistix.RESULTS` of the solve.
        status: int `BAStatus` code.
        num_inliers: valid points whose residual norm is below `inlier_threshold · scale`.
    """

    pose: se3.Pose
    covariance: Float[Array, "6 6"]
    cost: Float[Array, ""]
    num_steps: Int[Array, ""]
    result: optx.RESULTS
    status: Int[Array, ""]
    num_inliers: Int[Array, ""]



def _solve_optimistix(fn, y0, args, *, max_steps, rtol, atol):
    solver: optx.LevenbergMarquardt = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol: optx.Solution = optx.least_squares(
        fn, solver, y0, args, max_steps=max_steps, adjoint=optx.ImplicitAdjoint(), throw=False
    )
    return sol.value, sol.result, jnp.asarray(sol.stats["num_steps"])


def _solve_jaxopt(fn, y0, args, *, max_steps, rtol, atol):
    with warnings.catch_warnings():
        # jaxopt warns on import that it is unmaintained; it is only the cross-check backend.
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt

    # Stopping: jaxopt's Madsen-Nielsen test is |g|_inf <= gtol or |Δx| <= xtol (|x| - xtol)
    # (jaxopt 0.8 subtracts xtol, where its docstring adds it), so near x = 0 (δ around a
    # good start) only the gradient test can fire. gtol = atol · min_i (JᵀJ)_ii at the start:
    # then every diagonal-Newton step |g_i| / (JᵀJ)_ii is below atol, the step tolerance of
    # the optimistix backend. (A plain gtol = atol would need |g| ~ 1e-8 where rounding in
    # the cost, ~1e-14 of ~100, already rejects steps near 1e-11 on the stiffest axis.)
    jac0 = jax.jacfwd(fn)(y0, args)
    gtol = atol * jnp.min(jnp.sum(jac0 * jac0, axis=0))
    lm = jaxopt.LevenbergMarquardt(
        residual_fun=fn,
        maxiter=max_steps,
        stop_criterion="madsen-nielsen",
        xtol=atol,
        gtol=gtol,
        solver="cholesky",
        materialize_jac=True,
        implicit_diff=True,
        jit=True,
    )
    del rtol  # jaxopt has no relative tolerance on δ (δ is ~0 here anyway)
    # jaxopt (0.8.5) mixes bool and float inside LM, which strict dtype promotion refuses;
    # standard promotion is what it was written for (results unchanged).
    with jax.numpy_dtype_promotion("standard"):
        value, state = lm.run(y0, args)
    steps = jnp.asarray(state.iter_num)
    result = optx.RESULTS.where(
        steps < max_steps,
        optx.RESULTS.successful,
        optx.RESULTS.nonlinear_max_steps_reached,
    )
    return value, result, steps


def solve(
    pose0: se3.Pose,
    points_w: Float[ArrayLike, "n 3"],
    observations: Float[ArrayLike, "n d"],
    mask: Bool[ArrayLike, " n"],
    camera: PinholeCamera,
    *,
    stereo: bool = False,
    baseline: Float[ArrayLike, ""] | None = None,
    mask_right: Bool[ArrayLike, " n"] | None = None,
    robust: str | None = "huber",
    scale: Float[ArrayLike, ""] = 1.0,
    max_steps: int = 100,
    warm_steps: int = 30,
    rtol: Float[ArrayLike, ""] = 1e-6,
    atol: Float[ArrayLike, ""] = 1e-6,
    scale_covariance: bool = False,
    inlier_threshold: Float[ArrayLike, ""] = 3.0,
    min_inlier_ratio: Float[ArrayLike, ""] = 0.25,
    depth_sigma: Float[ArrayLike, " n"] | None = None,
    backend: str = "optimistix",
    throw: bool = False,
) -> BAResult:
    """Refine a world-to-camera pose by robust motion-only bundle adjustment (thesis eq. 37).

    Args:
        pose0: initial world-to-camera pose (`x_c = R x_w + t`), rotation (3, 3), translation (3,).
        points_w: (n, 3) world points, metres.
        observations: (n, 2) left pixels `(u, v)` (mono) or (n, 3) `[u_L, u_R, v]` (stereo,
            rectified rig: `u_R = u_L - f_x b / Z`).
        mask: (n,) which correspondences are real (padding False). Non-finite inputs and points
            at or behind the camera are left out too.
        camera: pinhole intrinsics of the (left, rectified) camera, scalar fields.
        stereo: observations carry the right column.
        baseline: `b` in metres, required when `stereo`.
        mask_right: (n,) stereo only: which `u_R` are real (False, or a non-finite `u_R`: that
            point uses its left pixel only). None: all where `mask`.
        robust: "huber", "cauchy" or None (plain least squares).
        scale: `σ` in pixels: the noise standard deviation used to whiten and the kernel
            threshold (see the module note); > 0. A Python number <= 0 or non-finite raises
            `ValueError` at once; a traced one gives the status `invalid_input`.
        max_steps: most Levenberg-Marquardt steps (static).
        rtol, atol: optimistix's Cauchy termination: every component of the step `Δδ`
            below `atol + rtol |δ|` (metres, radians) and of the whitened residual change
            below `atol + rtol |r|`. The default 1e-6 stops after ~3-5 LM steps from the
            IRLS start, within ~1e-7 of a 1e-13 solve (measured; the noise floor of a
            60-point problem is ~1e-4 rad): 1e-8 took ~12-25 steps for the same answer,
            the residual test being the binding one near rounding level.
        warm_steps: most IRLS Gauss-Newton steps before the LM solve (0: none).
        scale_covariance: multiply the covariance by `s² = SSE / (m - 6)` (static).
        inlier_threshold: residual norm, in multiples of `scale`, below which a point counts
            as an inlier (3: about 99% of 2-d and 97% of 3-d Gaussian inliers).
        min_inlier_ratio: fewest inliers as a fraction of the valid points; below it (or below
            3) the status is `too_few_inliers`.
        depth_sigma: optional (n,) relative standard deviation `σ_Z / Z` of each point's
            depth along its ray from the origin of the points' frame (a triangulated point:
            `σ_d / d`, its disparity's noise over its disparity). Each residual is then whitened
            by `σ² I + s² g gᵀ` (`whitened`), so an uncertain depth loosens the residual only
            along the image direction a depth error moves the point: far stereo points keep
            constraining the rotation without biasing the translation. None: exact points.
        backend: "optimistix" (default) or "jaxopt" (`jaxopt.LevenbergMarquardt`, Cholesky
            normal equations, implicit differentiation; a cross-check), static.
        throw: raise (`equinox.error_if`) when the status is not `ok`.

    Returns:
        `BAResult`. The pose is `pose0` (and the covariance `1e6 · I`) on `too_few_points`,
        `too_few_inliers`, `nonfinite` and `invalid_input`; on `not_converged` and
        `singular_covariance` it is the last iterate. Never NaN for finite `pose0` and camera.
        `invalid_input` (checked in jit, it takes precedence over every other status): pose0's
        rotation is not a rotation to `ROTATION_TOL` (`so3.is_rotation`: non-finite, not
        orthogonal, or a reflection) or its translation is not finite, or `scale` is not
        finite and positive. A concrete (not traced) `pose0` is not rejected at the call: the
        status reports it, under `jit` and `vmap` alike. Unbatched; `jax.vmap` over
        problems of the same padded n (`in_axes=(0, 0, 0, 0, None)`).

    Compilation: one compiled solver per (n, dtype, max_steps, scale_covariance, backend)
    serves mono and stereo problems and every kernel: a mono problem is solved as a stereo
    one with every `u_R` masked, and the kernel is a traced index (`robust.select`).
    """
    if backend not in ("optimistix", "jaxopt"):
        raise InputError(f"backend must be 'optimistix' or 'jaxopt', got {backend!r}")
    if isinstance(scale, int | float) and not (math.isfinite(scale) and scale > 0):
        raise InputError(f"scale must be a finite number of pixels > 0, got {scale!r}")
    kernel = robust_lib.index(robust)
    d = 3 if stereo else 2
    shapes = (jnp.shape(points_w), jnp.shape(observations), jnp.shape(mask))
    n = shapes[0][0] if len(shapes[0]) == 2 else -1
    if shapes[0] != (n, 3) or shapes[1] != (n, d) or shapes[2] != (n,):
        raise InputError(
            f"solve takes points_w (n, 3), observations (n, {d}) ({'stereo' if stereo else 'mono'}"
            f") and mask (n,); got {shapes[0]}, {shapes[1]}, {shapes[2]}"
        )
    if stereo and baseline is None:
        raise InputError("baseline is required when stereo=True")
    if mask_right is not None and not stereo:
        raise InputError("mask_right is only meaningful with stereo=True")
    if mask_right is not None and jnp.shape(mask_right) != (n,):
        raise InputError(f"mask_right must be ({n},), got {jnp.shape(mask_right)}")
    if jnp.shape(pose0.rotation) != (3, 3) or jnp.shape(pose0.translation) != (3,):
        raise InputError(
            f"pose0 must be one pose, rotation (3, 3) and translation (3,); got "
            f"{jnp.shape(pose0.rotation)}, {jnp.shape(pose0.translation)}"
        )
    if any(jnp.shape(c) != () for c in camera):
        raise InputError("camera fields must be scalars (vmap for one camera per problem)")
    dtype = jnp.result_type(points_w, observations, pose0.rotation, pose0.translation, float)
    obs = jnp.asarray(observations, dtype)
    m = jnp.asarray(mask, bool)
    if stereo:
        right = m if mask_right is None else jnp.asarray(mask_right, bool)
    else:
        # [u, u, v]: u_R a masked placeholder. concatenate and `&` keep a vmapped batch axis
        # where it is (first), so mono and stereo calls share one compiled batched solver.
        obs = jnp.concatenate([obs[:, :1], obs], axis=1)
        right = m & False

    def f(x):
        return jnp.asarray(x, dtype)

    res = _solve(
        se3.Pose(f(pose0.rotation), f(pose0.translation)),
        f(points_w),
        obs,
        m,
        right,
        tuple(f(c) for c in camera),
        f(0.0 if baseline is None else baseline),
        jnp.asarray(kernel, jnp.int32),
        f(scale),
        f(rtol),
        f(atol),
        f(inlier_threshold),
        f(min_inlier_ratio),
        jnp.asarray(warm_steps, jnp.int32),
        jnp.zeros(n, dtype) if depth_sigma is None else f(jnp.broadcast_to(depth_sigma, (n,))),
        max_steps=max_steps,
        scale_covariance=scale_covariance,
        backend=backend,
    )
    if throw:
        pose = BAStatus.check(res.pose, res.status, "motion-only BA failed")
        res = res._replace(pose=pose)
    return res


@functools.partial(jax.jit, static_argnames=("max_steps", "scale_covariance", "backend"))
def _solve(
    pose0: se3.Pose,
    pw: Array,
    obs: Array,
    mask: Array,
    mask_right: Array,
    camera: tuple[Array, Array, Array, Array],
    baseline: Array,
    kernel: Array,
    sigma: Array,
    rtol: Array,
    atol: Array,
    inlier_threshold: Array,
    min_inlier_ratio: Array,
    warm_steps: Array,
    depth_sigma: Array,
    *,
    max_steps: int,
    scale_covariance: bool,
    backend: str,
) -> BAResult:
    """`solve` on validated inputs in the stereo layout (obs (n, 3), dtype-converted)."""
    dtype = pw.dtype
    n = pw.shape[0]
    input_ok = (
        so3.is_rotation(pose0.rotation, ROTATION_TOL)
        & jnp.all(jnp.isfinite(pose0.translation))
        & jnp.isfinite(sigma)
        & (sigma > 0)
    )
    # An invalid start is replaced by the identity so that the solve runs NaN-free; its result
    # is discarded (status invalid_input, pose0 returned).
    pose0_in = pose0
    pose0 = jax.tree.map(
        lambda a, b: jnp.where(input_ok, a, b),
        pose0,
        se3.Pose(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype)),
    )
    sigma = jnp.where(input_ok, sigma, 1.0)
    left_ok = jnp.isfinite(obs[:, 0]) & jnp.isfinite(obs[:, 2])
    m = mask & jnp.isfinite(pw).all(-1) & left_ok
    mr = m & mask_right & jnp.isfinite(obs[:, 1])
    valid = jnp.stack([m, mr, m], axis=-1)
    # Padding gets a harmless point in front of the camera so no branch ever sees NaN.
    pw = jnp.where(m[:, None], pw, jnp.asarray([0.0, 0.0, 1.0], dtype))
    obs = jnp.where(valid, obs, 0.0)
    depth_sigma = jnp.where(m & jnp.isfinite(depth_sigma), jnp.maximum(depth_sigma, 0.0), 0.0)
    problem = Problem(pose0, pw, obs, valid, camera, baseline, sigma, kernel, depth_sigma)

    # Warm start by IRLS (outside the differentiated path), then the exact robust problem
    # around it: the optimum does not depend on where the solver starts, so ImplicitAdjoint
    # gives the full derivative of the solution (and none w.r.t. pose0, correctly).
    start = irls_warm_start(jax.lax.stop_gradient(problem), warm_steps, 0.1 * atol)
    start = jax.lax.stop_gradient(start)
    problem = problem._replace(pose0=start)
    run = _solve_optimistix if backend == "optimistix" else _solve_jaxopt
    delta, result, steps = run(
        robust_residuals, jnp.zeros(6, dtype), problem, max_steps=max_steps, rtol=rtol, atol=atol
    )
    finite_delta = jnp.all(jnp.isfinite(delta))
    delta = jnp.where(finite_delta, delta, 0.0)
    pose_hat = se3.compose(start, se3.exp(delta))

    # Covariance of the right perturbation at the optimum, T = T̂ · Exp(ε).
    def whitened_at(eps):
        return whitened(se3.compose(pose_hat, se3.exp(eps)), problem)[0].reshape(-1)

    e_hat, valid_hat = whitened(pose_hat, problem)
    s = jnp.sum(e_hat * e_hat, axis=-1)
    kern, _ = robust_lib.select(kernel, s)
    jac = jax.jacfwd(whitened_at)(jnp.zeros(6, dtype))
    weights = jnp.broadcast_to(kern.weight[:, None], (n, 3)).reshape(-1)
    cov, cov_status = cov_lib.gauss_newton(
        jac,
        e_hat.reshape(-1),
        weights=weights,
        mask=valid_hat.reshape(-1),
        scale_by_residuals=scale_covariance,
    )

    point_ok = jnp.any(valid_hat, axis=-1)
    n_valid = jnp.sum(m)
    inliers = point_ok & (s < inlier_threshold * inlier_threshold)
    num_inliers = jnp.sum(inliers)
    cost = jnp.sum(jnp.where(point_ok, kern.rho, 0.0))
    need = jnp.maximum(MIN_POINTS, min_inlier_ratio * n_valid.astype(dtype))

    status = jnp.where(
        cov_status == cov_lib.CovarianceStatus.ok, BAStatus.ok, BAStatus.singular_covariance
    )
    status = jnp.where(result == optx.RESULTS.successful, status, BAStatus.not_converged)
    status = jnp.where(num_inliers.astype(dtype) >= need, status, BAStatus.too_few_inliers)
    status = jnp.where(finite_delta, status, BAStatus.nonfinite)
    status = jnp.where(n_valid >= MIN_POINTS, status, BAStatus.too_few_points)
    status = jnp.where(input_ok, status, BAStatus.invalid_input)
    failed = (
        (status == BAStatus.too_few_points)
        | (status == BAStatus.too_few_inliers)
        | (status == BAStatus.nonfinite)
        | (status == BAStatus.invalid_input)
    )
    pose = jax.tree.map(lambda a, b: jnp.where(failed, a, b), pose0_in, pose_hat)
    cov = jnp.where(failed, cov_lib.INVALID_VARIANCE * jnp.eye(6, dtype=dtype), cov)
    return BAResult(
        pose=pose,
        covariance=cov,
        cost=cost,
        num_steps=steps,
        result=result,
        status=status,
        num_inliers=num_inliers,
    )

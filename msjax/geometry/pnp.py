"""Perspective-n-point: minimal P3P (Lambda Twist), a linear DLT initialiser, and GN refinement.

Every pose here is world-to-camera, `x_c = R x_w + t` (OpenCV), as a `se3.Pose`. Degenerate
inputs never produce NaN: they give `valid = False` and the identity pose.

- `p3p`: Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective Three Point
  (P3P) Solver", ECCV 2018 (Algorithm 1), batched over leading axes, up to four solutions.
- `dlt_pnp`: the normalised direct linear transform for `P = [R | t]` (Hartley & Zisserman 2003,
  §7.1 and Algorithm 4.2), with the rotation projected onto SO(3).
- `refine_gauss_newton`: damped Gauss-Newton on the reprojection error with right
  perturbations `T <- T · Exp(δξ)` (DESIGN.md §2), accepting a step only if the cost decreases.
- `with_implicit_gradient`: a refined pose's derivative as that of the least-squares optimum
  (implicit function theorem), independent of the iterations that found it.

`refine_gauss_newton` and `with_implicit_gradient` live in `msjax.geometry.pnp_refine`; this
module re-exports them.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry import quaternion, se3
from msjax.geometry.arrays import as_float, check_last_dims, cross
from msjax.geometry.pnp_refine import refine_gauss_newton, with_implicit_gradient

__all__ = ["P3PSolutions", "dlt_pnp", "p3p", "refine_gauss_newton", "with_implicit_gradient"]


class P3PSolutions(NamedTuple):
    """Up to four P3P poses per problem; invalid slots hold the identity pose.

    Attributes:
        rotation: (..., 4, 3, 3) world-to-camera rotations `R`.
        translation: (..., 4, 3) translations `t` (units of the world points).
        valid: (..., 4) which slots are real solutions with positive depths.
    """

    rotation: Float[Array, "*b 4 3 3"]
    translation: Float[Array, "*b 4 3"]
    valid: Bool[Array, "*b 4"]


def _tolerances(dtype) -> tuple[float, float]:
    """(degeneracy threshold on squared relative quantities, solution-check tolerance)."""
    if jnp.dtype(dtype) == jnp.float64:
        return 1e-12, 1e-6
    return 1e-6, 1e-3


def _safe(d: Array, tiny: float) -> Array:
    """`d` with near-zero entries replaced by one (callers mask those results as invalid)."""
    return jnp.where(jnp.abs(d) > tiny, d, 1.0)


def _dot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b, axis=-1)


def _cofactor(d: Array) -> Array:
    """Cofactor matrix of a 3x3 `d`: column j is the cross product of the other two columns."""
    c0, c1, c2 = d[:, 0], d[:, 1], d[:, 2]
    return jnp.stack([cross(c1, c2), cross(c2, c0), cross(c0, c1)], axis=1)


def _cubic_root(c3: Array, c2: Array, c1: Array, c0: Array, tiny: float) -> Array:
    """One real root of `c3 g³ + c2 g² + c1 g + c0` (Cardano, or the largest trigonometric root
    when all three are real), polished by two guarded Newton steps (Lambda Twist §3.3)."""
    inv = 1.0 / _safe(c3, tiny)
    p, q, r = c2 * inv, c1 * inv, c0 * inv
    a = q - p * p / 3.0
    b = (2.0 * p * p * p - 9.0 * p * q) / 27.0 + r
    disc = b * b / 4.0 + a * a * a / 27.0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    cardano = jnp.cbrt(-0.5 * b + sq) + jnp.cbrt(-0.5 * b - sq) - p / 3.0
    a_neg = jnp.where(a < 0.0, a, -1.0)
    cos_arg = jnp.clip(1.5 * b / a_neg * jnp.sqrt(-3.0 / a_neg), -1.0, 1.0)
    trig = 2.0 * jnp.sqrt(-a_neg / 3.0) * jnp.cos(jnp.arccos(cos_arg) / 3.0) - p / 3.0
    g = jnp.where(disc > 0.0, cardano, trig)
    for _ in range(2):
        f = ((g + p) * g + q) * g + r
        df = (3.0 * g + 2.0 * p) * g + q
        g_new = g - f / _safe(df, tiny)
        f_new = ((g_new + p) * g_new + q) * g_new + r
        g = jnp.where(jnp.abs(f_new) < jnp.abs(f), g_new, g)
    return g


def _null_vector(m: Array, tiny: float) -> Array:
    """Unit null vector of a rank-2 3x3 matrix: the largest cross product of two of its rows."""
    r0, r1, r2 = m[0], m[1], m[2]
    cands = jnp.stack([cross(r0, r1), cross(r0, r2), cross(r1, r2)])
    norms = jnp.sum(cands * cands, axis=-1)
    v = cands[jnp.argmax(norms)]
    return v / jnp.sqrt(jnp.maximum(jnp.max(norms), tiny))


def _eig_known_zero(d0: Array, tiny: float) -> tuple[Array, Array, Array, Array]:
    """Nonzero eigenpairs `(sigma1, e1, sigma2, e2)`, `|sigma1| >= |sigma2|`, of a symmetric 3x3
    matrix with one zero eigenvalue (Lambda Twist §3.4, with a sign error of the paper fixed)."""
    p1 = -jnp.trace(d0)
    p0 = (
        d0[0, 0] * d0[1, 1] + d0[0, 0] * d0[2, 2] + d0[1, 1] * d0[2, 2]
        - d0[0, 1] ** 2 - d0[0, 2] ** 2 - d0[1, 2] ** 2
    )  # fmt: skip
    disc = jnp.sqrt(jnp.maximum(0.25 * p1 * p1 - p0, 0.0))
    s_a, s_b = -0.5 * p1 + disc, -0.5 * p1 - disc
    swap = jnp.abs(s_a) < jnp.abs(s_b)
    sig1, sig2 = jnp.where(swap, s_b, s_a), jnp.where(swap, s_a, s_b)
    eye = jnp.eye(3, dtype=d0.dtype)
    return sig1, _null_vector(d0 - sig1 * eye, tiny), sig2, _null_vector(d0 - sig2 * eye, tiny)


def _refine_lambdas(
    lam: Array,
    a: tuple[Array, Array, Array],
    b: tuple[Array, Array, Array],
    tiny: float,
    steps: int = 5,
) -> Array:
    """Newton steps on the three distance equations, each kept only if it lowers the residual.

    `lam` (k, 3) depths, `a = (a12, a13, a23)` squared distances, `b = (b12, b13, b23)` cosines.
    """
    a12, a13, a23 = a
    b12, b13, b23 = b

    def residual(lm):
        l1, l2, l3 = lm[:, 0], lm[:, 1], lm[:, 2]
        return jnp.stack(
            [
                l1 * l1 - 2.0 * b12 * l1 * l2 + l2 * l2 - a12,
                l1 * l1 - 2.0 * b13 * l1 * l3 + l3 * l3 - a13,
                l2 * l2 - 2.0 * b23 * l2 * l3 + l3 * l3 - a23,
            ],
            axis=-1,
        )

    def step(_, lm):
        r = residual(lm)
        l1, l2, l3 = lm[:, 0], lm[:, 1], lm[:, 2]
        # Jacobian / 2 = [[x11, x12, 0], [x21, 0, x23], [0, x32, x33]]; Cramer's rule.
        x11, x12 = l1 - b12 * l2, l2 - b12 * l1
        x21, x23 = l1 - b13 * l3, l3 - b13 * l1
        x32, x33 = l2 - b23 * l3, l3 - b23 * l2
        det = x11 * x23 * x32 + x12 * x21 * x33
        h = 0.5 / _safe(det, tiny)
        r1, r2, r3 = r[:, 0], r[:, 1], r[:, 2]
        new = lm + h[:, None] * jnp.stack(
            [
                -x23 * x32 * r1 - x12 * x33 * r2 + x12 * x23 * r3,
                -x21 * x33 * r1 + x11 * x33 * r2 - x11 * x23 * r3,
                x21 * x32 * r1 - x11 * x32 * r2 - x12 * x21 * r3,
            ],
            axis=-1,
        )
        better = jnp.sum(residual(new) ** 2, -1) < jnp.sum(r * r, -1)
        return jnp.where(better[:, None], new, lm)

    return jax.lax.fori_loop(0, steps, step, lam)


def _p3p_single(points_w: Array, bear: Array):
    """Lambda Twist for one problem: (3, 3) world points and (3, 3) bearings (rows)."""
    dtype = points_w.dtype
    degenerate_tol, check_tol = _tolerances(dtype)
    tiny = float(jnp.finfo(dtype).tiny) ** 0.5
    x = bear / jnp.sqrt(jnp.maximum(_dot(bear, bear), tiny))[:, None]
    # Scale the world to unit size so that every threshold below is relative.
    d12, d13, d23 = points_w[0] - points_w[1], points_w[0] - points_w[2], points_w[1] - points_w[2]
    a_raw = jnp.stack([_dot(d12, d12), _dot(d13, d13), _dot(d23, d23)])
    k = 1.0 / jnp.sqrt(jnp.maximum(jnp.max(a_raw), tiny))
    d12, d13 = d12 * k, d13 * k
    a12, a13, a23 = a_raw[0] * k * k, a_raw[1] * k * k, a_raw[2] * k * k
    b12, b13, b23 = _dot(x[0], x[1]), _dot(x[0], x[2]), _dot(x[1], x[2])
    normal = cross(d12, d13)
    n2 = _dot(normal, normal)
    ok_input = (
        (jnp.min(jnp.stack([a12, a13, a23])) > degenerate_tol)
        & (n2 > degenerate_tol * a12 * a13)  # not collinear: sin² of the angle at point 0
        & (jnp.min(1.0 - jnp.stack([b12, b13, b23]) ** 2) > degenerate_tol)
        & jnp.all(jnp.isfinite(points_w))
        & jnp.all(jnp.isfinite(bear))
    )

    # The two conics D1 (eq. 12 - eq. 23 combination) and D2; find a degenerate D1 + gamma D2.
    zero = jnp.zeros_like(a12)
    d1 = jnp.array(
        [[a23, -a23 * b12, zero], [-a23 * b12, a23 - a12, a12 * b23], [zero, a12 * b23, -a12]]
    )
    d2 = jnp.array(
        [[a23, zero, -a23 * b13], [zero, -a13, a13 * b23], [-a23 * b13, a13 * b23, a23 - a13]]
    )
    cof1, cof2 = _cofactor(d1), _cofactor(d2)
    c3, c0 = _dot(d2[:, 0], cof2[:, 0]), _dot(d1[:, 0], cof1[:, 0])
    c2, c1 = jnp.sum(d1 * cof2), jnp.sum(d2 * cof1)
    gamma = _cubic_root(c3, c2, c1, c0, tiny)
    sig1, e1, sig2, e2 = _eig_known_zero(d1 + gamma * d2, tiny)
    ratio = -sig2 / _safe(sig1, tiny)
    ok_lines = (ratio >= 0.0) & (jnp.abs(sig1) > tiny)
    s = jnp.sqrt(jnp.maximum(ratio, 0.0))

    # The degenerate conic is a pair of lines u . lambda = 0 with u = e1 -+ s e2 (eq. 28).
    u = e1[None, :] - jnp.array([1.0, -1.0], dtype)[:, None] * s * e2[None, :]  # (2, 3)
    solve_for_2 = jnp.abs(u[:, 0]) < jnp.abs(u[:, 1])
    # Branch A: lambda1 = w0 lambda2 + w1 lambda3, tau = lambda3 / lambda2.
    wa0, wa1 = -u[:, 1] / _safe(u[:, 0], tiny), -u[:, 2] / _safe(u[:, 0], tiny)
    qa = (
        (a13 - a12) * wa1 * wa1 + 2.0 * a12 * b13 * wa1 - a12,
        -2.0 * a13 * b12 * wa1 + 2.0 * a12 * b13 * wa0 - 2.0 * wa0 * wa1 * (a12 - a13),
        (a13 - a12) * wa0 * wa0 - 2.0 * a13 * b12 * wa0 + a13,
    )
    # Branch B: lambda2 = w0 lambda1 + w1 lambda3, tau = lambda3 / lambda1.
    wb0, wb1 = -u[:, 0] / _safe(u[:, 1], tiny), -u[:, 2] / _safe(u[:, 1], tiny)
    qb = (
        -a13 * wb1 * wb1 + 2.0 * a13 * b23 * wb1 - a13 + a23,
        2.0 * a13 * b23 * wb0 - 2.0 * a23 * b13 - 2.0 * a13 * wb0 * wb1,
        -a13 * wb0 * wb0 + a23,
    )
    qa_, qb_, qc_ = (jnp.where(solve_for_2, vb, va) for va, vb in zip(qa, qb, strict=True))
    w0 = jnp.where(solve_for_2, wb0, wa0)
    w1 = jnp.where(solve_for_2, wb1, wa1)
    ok_u = jnp.maximum(jnp.abs(u[:, 0]), jnp.abs(u[:, 1])) > tiny

    # Both roots of the quadratic in tau, in the cancellation-free form.
    disc = qb_ * qb_ - 4.0 * qa_ * qc_
    ok_disc = disc >= -jnp.sqrt(jnp.finfo(dtype).eps) * (qb_ * qb_ + 4.0 * jnp.abs(qa_ * qc_))
    half = -0.5 * (qb_ + jnp.where(qb_ >= 0.0, 1.0, -1.0) * jnp.sqrt(jnp.maximum(disc, 0.0)))
    taus = jnp.stack([half / _safe(qa_, tiny), qc_ / _safe(half, tiny)], axis=-1)  # (2, 2)
    ok_tau = jnp.stack([jnp.abs(qa_) > tiny, jnp.abs(half) > tiny], axis=-1) & (taus > 0.0)
    ok = (ok_lines & ok_u & ok_disc)[:, None] & ok_tau  # (2, 2)

    # Depths from the tau ratio and the remaining distance equation, then the line.
    branch_b = solve_for_2[:, None]
    b_free = jnp.where(branch_b, b13, b23)
    a_free = jnp.where(branch_b, a13, a23)
    denom = taus * (taus - 2.0 * b_free) + 1.0
    lam_free = jnp.sqrt(a_free / jnp.maximum(denom, tiny))  # lambda1 (B) or lambda2 (A)
    lam3 = taus * lam_free
    lam_solved = w0[:, None] * lam_free + w1[:, None] * lam3  # lambda2 (B) or lambda1 (A)
    lam1 = jnp.where(branch_b, lam_free, lam_solved)
    lam2 = jnp.where(branch_b, lam_solved, lam_free)
    lam = jnp.stack([lam1, lam2, lam3], axis=-1).reshape(4, 3)
    ok = ok.reshape(4) & (lam_solved.reshape(4) > 0.0)
    lam = jnp.where(ok[:, None], lam, 1.0)
    lam = _refine_lambdas(lam, (a12, a13, a23), (b12, b13, b23), tiny)

    # Pose (eq. 5): R maps [d12, d13, d12 x d13] onto [v1, v2, v1 x v2]. The inverse of
    # X = [d12, d13, n] has the closed-form rows (d13 x n, n x d12, n) / |n|².
    v1 = lam[:, :1] * x[0][None] - lam[:, 1:2] * x[1][None]
    v2 = lam[:, :1] * x[0][None] - lam[:, 2:3] * x[2][None]
    y = jnp.stack([v1, v2, cross(v1, v2)], axis=-1)  # (4, 3, 3), columns
    x_inv = jnp.stack([cross(d13, normal), cross(normal, d12), normal]) / _safe(n2, tiny)
    rot = jnp.einsum("kij,jl->kil", y, x_inv)
    gram = jnp.einsum("kji,kjl->kil", rot, rot) - jnp.eye(3, dtype=dtype)[None]
    resid = jnp.stack(
        [
            jnp.sum(v1 * v1, -1) - a12,
            jnp.sum(v2 * v2, -1) - a13,
            jnp.sum((v1 - v2) ** 2, -1) - a23,
        ],
        axis=-1,
    )
    ok = (
        ok
        & ok_input
        & (jnp.max(jnp.abs(gram), axis=(-2, -1)) < check_tol)
        & (jnp.max(jnp.abs(resid), axis=-1) < check_tol)
        & (jnp.min(lam, axis=-1) > tiny)
        & jnp.all(jnp.isfinite(rot), axis=(-2, -1))
    )
    # Re-orthonormalise (a no-op to rounding on exact solutions), then undo the world scaling.
    rot = quaternion.to_matrix(quaternion.from_matrix(jnp.where(ok[:, None, None], rot, 1.0)))
    t = (lam[:, :1] * x[0][None] - jnp.einsum("kij,j->ki", rot, points_w[0] * k)) / k
    ok = ok & jnp.all(jnp.isfinite(t), axis=-1) & (jnp.linalg.det(rot) > 0.0)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (4, 3, 3))
    rot = jnp.where(ok[:, None, None], rot, eye)
    t = jnp.where(ok[:, None], t, 0.0)
    return rot, t, ok


def p3p(points_w: Float[ArrayLike, "*b 3 3"], bearings: Float[ArrayLike, "*b 3 3"]) -> P3PSolutions:
    """All world-to-camera poses that map three world points onto three bearing rays.

    Args:
        points_w: (..., 3, 3) three world points (rows), any length unit.
        bearings: (..., 3, 3) their bearing vectors in the camera frame (rows; normalised
            here), e.g. `camera.bearings(camera, pixels)`.

    Returns:
        `P3PSolutions` with four slots per problem; each valid slot satisfies
        `lambda_i bearings_i = R points_w_i + t` with `lambda_i > 0` for all three points.
        Coincident or collinear world points, coincident bearings, non-finite inputs and
        configurations without a positive-depth solution give `valid = False` in every slot
        and the identity pose.

    Implements Lambda Twist (Persson & Nordberg, ECCV 2018, Algorithm 1): the cubic for a
    degenerate conic `D1 + gamma D2`, its eigen-decomposition into two lines, the two
    line-conic intersections (up to four depth triples), five Newton refinements of the depths,
    and the pose from the depths.
    """
    pw, br = as_float(points_w), as_float(bearings)
    dtype = jnp.result_type(pw, br)
    check_last_dims("points_w", pw, (3, 3))
    check_last_dims("bearings", br, (3, 3))
    solve = jnp.vectorize(_p3p_single, signature="(3,3),(3,3)->(4,3,3),(4,3),(4)")
    rot, t, ok = solve(pw.astype(dtype), br.astype(dtype))
    return P3PSolutions(rot, t, ok)


def dlt_pnp(
    points_w: Float[ArrayLike, "n 3"],
    normalized: Float[ArrayLike, "n 2"],
    mask: Bool[ArrayLike, " n"],
) -> tuple[se3.Pose, Bool[Array, ""]]:
    """World-to-camera pose from n >= 6 correspondences by the normalised linear DLT.

    Args:
        points_w: (n, 3) world points (non-coplanar for a unique solution).
        normalized: (n, 2) normalised image coordinates `(X_c / Z_c, Y_c / Z_c)`, e.g.
            `camera.normalize_pixels(camera, pixels)`.
        mask: (n,) which correspondences to use.

    Returns:
        `(pose, valid)`: the pose with its rotation projected onto SO(3) (SVD, determinant
        fixed) and `t` rescaled by the mean singular value; `valid` is False (and the pose the
        identity) with fewer than six masked points, coplanar or otherwise rank-deficient
        points (second-smallest singular value below a relative threshold), or non-finite input.
        Exact on noiseless non-planar data. Unbatched: `jax.vmap` it for batches.

    Implements Hartley & Zisserman 2003, §7.1 (DLT for the camera matrix) with the data
    normalisation of Algorithm 4.2 (centroid at 0, mean distance sqrt(3) resp. sqrt(2)).
    """
    pw, uv = as_float(points_w), as_float(normalized)
    dtype = jnp.result_type(pw, uv)
    pw, uv = pw.astype(dtype), uv.astype(dtype)
    check_last_dims("points_w", pw, (3,))
    check_last_dims("normalized", uv, (2,))
    m = jnp.asarray(mask, dtype=bool)
    if pw.ndim != 2 or uv.shape != (pw.shape[0], 2) or m.shape != (pw.shape[0],):
        raise ValueError(
            f"dlt_pnp takes points_w (n, 3), normalized (n, 2), mask (n,); got {pw.shape}, "
            f"{uv.shape}, {m.shape}"
        )
    finite = jnp.isfinite(pw).all(-1) & jnp.isfinite(uv).all(-1)
    m = m & finite
    pw = jnp.where(m[:, None], pw, 0.0)
    uv = jnp.where(m[:, None], uv, 0.0)
    w = m.astype(dtype)
    count = jnp.sum(w)
    cnt = jnp.maximum(count, 1.0)
    tiny = float(jnp.finfo(dtype).tiny) ** 0.5

    cw = jnp.sum(w[:, None] * pw, 0) / cnt
    ci = jnp.sum(w[:, None] * uv, 0) / cnt
    mean_w = jnp.sum(w * jnp.linalg.norm(pw - cw[None, :], axis=-1)) / cnt
    mean_i = jnp.sum(w * jnp.linalg.norm(uv - ci[None, :], axis=-1)) / cnt
    sw = jnp.sqrt(3.0) / jnp.maximum(mean_w, tiny)
    si = jnp.sqrt(2.0) / jnp.maximum(mean_i, tiny)
    xh = jnp.concatenate([(pw - cw[None, :]) * sw, jnp.ones_like(pw[:, :1])], -1)  # (n, 4)
    un = (uv - ci[None, :]) * si
    zeros = jnp.zeros_like(xh)
    rows_u = jnp.concatenate([xh, zeros, -un[:, :1] * xh], -1)
    rows_v = jnp.concatenate([zeros, xh, -un[:, 1:] * xh], -1)
    a = jnp.concatenate([rows_u, rows_v], 0) * jnp.concatenate([w, w])[:, None]  # (2n, 12)
    if a.shape[0] < 12:  # static: keep the SVD square so the last row of vt is the null vector
        a = jnp.concatenate([a, jnp.zeros((12 - a.shape[0], 12), dtype)], 0)
    _, sv, vt = jnp.linalg.svd(a, full_matrices=False)
    pn = vt[-1].reshape(3, 4)

    # Undo the normalisations: P = T_img⁻¹ Pn T_world (both inverses in closed form).
    t_world = jnp.concatenate(
        [jnp.concatenate([sw * jnp.eye(3, dtype=dtype), -sw * cw[:, None]], 1),
         jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype)], 0
    )  # fmt: skip
    t_img_inv = jnp.array(
        [[1.0 / si, 0.0, ci[0]], [0.0, 1.0 / si, ci[1]], [0.0, 0.0, 1.0]], dtype=dtype
    )
    p = t_img_inv @ pn @ t_world
    det = jnp.linalg.det(p[:, :3])
    p = jnp.where(det < 0.0, -p, p)
    u, s, vh = jnp.linalg.svd(p[:, :3])
    fix = jnp.where(jnp.linalg.det(u @ vh) < 0.0, -1.0, 1.0)
    rot = (u * jnp.stack([jnp.ones_like(fix), jnp.ones_like(fix), fix])[None, :]) @ vh
    scale = jnp.mean(s)
    t = p[:, 3] / _safe(scale, tiny)
    degenerate_tol, _ = _tolerances(dtype)
    valid = (
        (count >= 6)
        & (sv[-2] > jnp.sqrt(degenerate_tol) * sv[0])
        & (jnp.abs(det) > tiny)
        & (scale > tiny)
        & jnp.all(jnp.isfinite(rot))
        & jnp.all(jnp.isfinite(t))
    )
    ident = se3.identity((), dtype)
    pose = se3.Pose(jnp.where(valid, rot, ident.rotation), jnp.where(valid, t, ident.translation))
    return pose, valid

"""Batched P3P-RANSAC in JAX: draw all minimal samples at once, solve, score, refine.

`pnp_ransac` is one jitted function (`num_hypotheses`, `chunk_size`, `min_inliers` and
`refine_steps` are static; the threshold and confidence are traced), so it `vmap`s over
problems of equal padded size. It draws minimal samples in chunks of `chunk_size`, all solved
and scored at once, and stops once the samples drawn reach eq. 13's count at the best
hypothesis' inlier ratio (adaptive termination, as OpenCV's and every RANSAC since Fischler
and Bolles), or at `num_hypotheses`. `required_iterations` (thesis eq. 13) and
`achieved_confidence` say how many were needed and what confidence the samples drawn buy at the
measured inlier ratio. Under `vmap` the loop runs until every problem of the batch has stopped.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from msjax.geometry import se3
from msjax.geometry.arrays import as_float, check_last_dims
from msjax.geometry.camera import PinholeCamera, bearings, normalize_pixels, project
from msjax.geometry.pnp import dlt_pnp, p3p, refine_gauss_newton, with_implicit_gradient
from msjax.status import Code, Status

_MIN_DEPTH = 1e-9
_REFINE_ROUNDS = 2


def required_iterations(
    inlier_ratio: Float[ArrayLike, "*#b"],
    sample_size: int,
    confidence: Float[ArrayLike, "*#b"],
) -> Float[Array, "*#b"]:
    """Number of random minimal samples needed to draw one all-inlier sample with a confidence.

    Args:
        inlier_ratio: `w` in [0, 1], the fraction of inliers.
        sample_size: `s`, points per minimal sample (3 for P3P).
        confidence: `p` in [0, 1), the probability of at least one all-inlier sample.

    Returns:
        `N = ln(1 - p) / ln(1 - w^s)` (thesis eq. 13), not rounded, and at least 1 (one sample
        is always drawn). Edge cases: `w = 1` gives 1; `w = 0` (or `w^s` below the dtype's
        resolution) and `p = 1` give `+inf`, which callers cap. Broadcasts over its arguments.
    """
    w = as_float(inlier_ratio)
    s = jnp.asarray(sample_size, dtype=w.dtype)
    p = jnp.asarray(confidence, dtype=w.dtype)
    ws = jnp.clip(w, 0.0, 1.0) ** s
    certain = ws >= 1.0
    hopeless = ws <= 0.0
    # log1p keeps ln(1 - w^s) accurate when w^s is tiny.
    denom = jnp.log1p(-jnp.where(certain | hopeless, 0.5, ws))
    n = jnp.log1p(-jnp.clip(p, 0.0, 1.0)) / denom
    n = jnp.where(hopeless, jnp.inf, n)
    return jnp.where(certain, 1.0, jnp.maximum(n, 1.0))


def achieved_confidence(
    inlier_ratio: Float[ArrayLike, "*#b"],
    sample_size: int,
    iterations: Float[ArrayLike, "*#b"],
) -> Float[Array, "*#b"]:
    """Probability that `iterations` random minimal samples include an all-inlier one.

    Returns `1 - (1 - w^s)^N` (eq. 13 solved for `p`), in [0, 1]; `w = 1` with `N >= 1` gives 1,
    `N = 0` or `w = 0` gives 0. Broadcasts over its arguments.
    """
    w = as_float(inlier_ratio)
    s = jnp.asarray(sample_size, dtype=w.dtype)
    n = jnp.asarray(iterations, dtype=w.dtype)
    ws = jnp.clip(w, 0.0, 1.0) ** s
    certain = ws >= 1.0
    # 1 - exp(N ln(1 - w^s)) without cancellation for small w^s.
    conf = -jnp.expm1(n * jnp.log1p(-jnp.where(certain, 0.5, ws)))
    return jnp.where(certain, jnp.where(n >= 1.0, 1.0, 0.0), conf)


class RansacStatus(Status):
    """Outcome of `pnp_ransac`; compare with `==`: `result.status == RansacStatus.successful`."""

    successful = Code(0, "")
    too_few_points = Code(1, "Fewer valid correspondences than max(4, min_inliers).")
    no_consensus = Code(2, "No hypothesis (after refinement) reached min_inliers inliers.")


class RansacResult(NamedTuple):
    """Result of `pnp_ransac`; on failure the pose is the identity and `inliers` all False.

    Attributes:
        pose: world-to-camera `se3.Pose` (`x_c = R x_w + t`), rotation (3, 3), translation (3,).
        inliers: (n,) bool, valid points in front of the camera with reprojection error below
            the threshold under `pose`.
        num_inliers: int, `inliers.sum()`.
        inlier_ratio: `num_inliers / (number of valid points)`.
        required_iterations: eq. 13 at `inlier_ratio` for 3-point samples and the confidence.
        confidence: the confidence achieved by the samples drawn at `inlier_ratio`.
        status: int `RansacStatus` code.
        num_samples: minimal samples drawn (a multiple of the chunk size, at most
            `num_hypotheses` rounded up to one; 0 when too few points are valid).
    """

    pose: se3.Pose
    inliers: Bool[Array, " n"]
    num_inliers: Int[Array, ""]
    inlier_ratio: Float[Array, ""]
    required_iterations: Float[Array, ""]
    confidence: Float[Array, ""]
    status: Int[Array, ""]
    num_samples: Int[Array, ""]


def _score(rot: Array, trans: Array, points_w: Array, pixels: Array, camera, mask, thr2):
    """Inlier masks (k, n) and MSAC costs (k,) of k poses; elementwise so XLA fuses it."""
    x = points_w[None, :, :]
    r = rot[:, None, :, :]
    xc = [
        r[..., i, 0] * x[..., 0] + r[..., i, 1] * x[..., 1] + r[..., i, 2] * x[..., 2]
        + trans[:, None, i]
        for i in range(3)
    ]  # fmt: skip
    uv = project(camera, jnp.stack(xc, axis=-1), min_depth=_MIN_DEPTH)
    err2 = jnp.sum((uv - pixels[None]) ** 2, axis=-1)
    front = xc[2] > _MIN_DEPTH
    inl = mask[None, :] & front & (err2 < thr2)
    # MSAC (Torr & Zisserman 2000): inliers cost their squared error, the rest the threshold.
    cost = jnp.sum(jnp.where(inl, err2, jnp.where(mask[None, :], thr2, 0.0)), axis=-1)
    return inl, cost


def _minimal_samples(key: PRNGKeyArray, mask: Array, count: int) -> Array:
    """(count, 3) indices of three distinct valid points each, uniformly over all such triples.

    The valid indices are moved to the front by a stable sort; the k-th pick is uniform over the
    `n_valid - k` valid points not yet picked, mapped past the earlier picks (sampling without
    replacement in O(1) per pick; with fewer than 3 valid points the picks repeat).
    """
    order = jnp.argsort(~mask, stable=True)
    nv = jnp.sum(mask)
    u = jax.random.uniform(key, (count, 3))
    span = jnp.maximum(nv - jnp.arange(3), 1)[None, :]
    r = jnp.minimum(jnp.floor(u * span.astype(u.dtype)).astype(nv.dtype), span - 1)
    i0, i1, i2 = r[:, 0], r[:, 1], r[:, 2]
    i1 = i1 + (i1 >= i0).astype(r.dtype)
    lo, hi = jnp.minimum(i0, i1), jnp.maximum(i0, i1)
    i2 = i2 + (i2 >= lo).astype(r.dtype)
    i2 = i2 + (i2 >= hi).astype(r.dtype)
    picks = jnp.clip(jnp.stack([i0, i1, i2], axis=-1), 0, mask.shape[0] - 1)
    return order[picks]


@functools.partial(
    jax.jit, static_argnames=("num_hypotheses", "chunk_size", "min_inliers", "refine_steps")
)
def pnp_ransac(
    key: PRNGKeyArray,
    points_w: Float[ArrayLike, "n 3"],
    pixels: Float[ArrayLike, "n 2"],
    camera: PinholeCamera,
    mask: Bool[ArrayLike, " n"],
    *,
    num_hypotheses: int = 256,
    threshold_px: Float[ArrayLike, ""] = 2.0,
    confidence: Float[ArrayLike, ""] = 0.9999,
    min_inliers: int = 10,
    refine_steps: int = 5,
    chunk_size: int = 32,
) -> RansacResult:
    """Robust world-to-camera pose from 3D-2D correspondences by batched P3P-RANSAC.

    Args:
        key: PRNG key for the minimal samples.
        points_w: (n, 3) world points.
        pixels: (n, 2) their observed pixels.
        camera: pinhole intrinsics (scalar fields).
        mask: (n,) which correspondences are real (padding is False); masked points are never
            sampled, never counted, never inliers.
        num_hypotheses: most minimal samples drawn (static); each gives up to four P3P poses.
        threshold_px: inlier threshold on the reprojection error, pixels (traced).
        confidence: `p` of eq. 13, for the termination and the reported
            `required_iterations` (traced); 1.0 draws all `num_hypotheses`.
        min_inliers: fewest inliers of a successful result (static; at least 4 is enforced).
        refine_steps: Gauss-Newton steps of the final refinement (static).
        chunk_size: minimal samples solved and scored together per loop step (static, at most
            `num_hypotheses`). On 200 points with 10 % outliers and 1 px noise one or two
            chunks of 32 end the search; on this CPU 32 beat 16 there (1.1 against 1.6 ms per
            problem: fewer loop steps of small operations).

    Returns:
        `RansacResult`. Status `too_few_points` when fewer than `max(4, min_inliers)` points are
        valid, `no_consensus` when the final pose has fewer than that many inliers; both give
        the identity pose and no inliers.

    Algorithm (thesis §3.2 and eq. 13; Fischler & Bolles 1981 with MSAC scoring): chunks of
    samples of three distinct valid points are drawn (uniformly, without replacement), solved
    by batched Lambda Twist P3P, and every solution is scored on all points (inlier: in front of
    the camera and error below the threshold), until the samples drawn reach eq. 13 at the best
    inlier ratio so far. The lowest MSAC cost wins; it is compared with a
    DLT pose on its inliers, and the better one is refined by Gauss-Newton on its inliers
    with the inlier set recomputed after each of two rounds. Wrap in `jax.vmap` (with
    `in_axes=(0, 0, 0, None, 0)`) for batches.

    Derivatives: the search and the refinement's iterations carry none. The pose's derivative
    with respect to `points_w`, `pixels` and `camera` is that of the least-squares optimum on
    the set the last round fitted (`pnp.with_implicit_gradient`); it equals the derivative of
    this whole function wherever the discrete choices (sample, inlier sets) are locally fixed
    and the last round's `refine_steps` converged.
    """
    pw, px = as_float(points_w), as_float(pixels)
    dtype = jnp.result_type(pw, px)
    pw, px = pw.astype(dtype), px.astype(dtype)
    check_last_dims("points_w", pw, (3,))
    check_last_dims("pixels", px, (2,))
    n = pw.shape[0]
    m = jnp.asarray(mask, dtype=bool)
    if pw.ndim != 2 or px.shape != (n, 2) or m.shape != (n,):
        raise ValueError(
            f"pnp_ransac takes points_w (n, 3), pixels (n, 2), mask (n,); got {pw.shape}, "
            f"{px.shape}, {m.shape}"
        )
    if n < 3:
        raise ValueError(f"pnp_ransac needs at least 3 correspondence slots, got n = {n}")
    camera = PinholeCamera(*(jnp.asarray(v, dtype) for v in camera))
    m = m & jnp.isfinite(pw).all(-1) & jnp.isfinite(px).all(-1)
    pw = jnp.where(m[:, None], pw, 0.0)
    px = jnp.where(m[:, None], px, 0.0)
    need = max(4, min_inliers)
    thr = jnp.asarray(threshold_px, dtype)
    thr2 = thr * thr
    n_valid = jnp.sum(m)

    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    chunk = min(chunk_size, num_hypotheses)
    max_chunks = -(-num_hypotheses // chunk)
    conf = jnp.asarray(confidence, dtype)

    # The search for the best minimal-sample pose is discrete: no gradient flows through it
    # (which also keeps reverse-mode differentiation away from its while loop); gradients of
    # the result flow through the DLT and Gauss-Newton steps that follow.
    pw_s, px_s, cam_s = jax.lax.stop_gradient((pw, px, camera))

    def draw(carry):
        i, best_cost, best_rot, best_trans, best_count = carry
        idx = _minimal_samples(jax.random.fold_in(key, i), m, chunk)
        sols = p3p(pw_s[idx], bearings(cam_s, px_s)[idx])
        rot = sols.rotation.reshape(-1, 3, 3)
        trans = sols.translation.reshape(-1, 3)
        distinct = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        sample_ok = jnp.all(m[idx], axis=-1) & distinct
        ok = (sols.valid & sample_ok[:, None]).reshape(-1)
        inl, cost = _score(rot, trans, pw_s, px_s, cam_s, m, thr2)
        cost = jnp.where(ok, cost, jnp.inf)
        j = jnp.argmin(cost)
        better = cost[j] < best_cost
        return (
            i + 1,
            jnp.where(better, cost[j], best_cost),
            jnp.where(better, rot[j], best_rot),
            jnp.where(better, trans[j], best_trans),
            jnp.where(better, jnp.sum(inl[j]), best_count),
        )

    def more(carry):
        i, _, _, _, count = carry
        ratio = count.astype(dtype) / jnp.maximum(n_valid, 1).astype(dtype)
        # Too few valid points: no sample is drawn (the status is too_few_points anyway).
        enough = n_valid >= need
        needed = required_iterations(ratio, 3, conf)
        return enough & (i < max_chunks) & ((i * chunk).astype(dtype) < needed)

    init = (
        jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, dtype), jnp.eye(3, dtype=dtype),
        jnp.zeros(3, dtype), jnp.zeros((), n_valid.dtype),
    )  # fmt: skip
    drawn, best_cost, best_rot, best_trans, _ = jax.lax.while_loop(more, draw, init)
    num_samples = drawn * chunk
    any_ok = jnp.isfinite(best_cost)
    hyp = se3.Pose(best_rot, best_trans)
    hyp_inl, hyp_cost = _score(hyp.rotation[None], hyp.translation[None], pw, px, camera, m, thr2)

    # Local optimisation: DLT on the hypothesis' inliers, keep the better of the two.
    dlt, dlt_ok = dlt_pnp(pw, normalize_pixels(camera, px), hyp_inl[0])
    dlt_inl, dlt_cost = _score(dlt.rotation[None], dlt.translation[None], pw, px, camera, m, thr2)
    use_dlt = dlt_ok & (dlt_cost[0] < hyp_cost[0])
    chosen = jax.tree.map(lambda a, b: jnp.where(use_dlt, a, b), dlt, hyp)
    chosen_inl = jnp.where(use_dlt, dlt_inl[0], hyp_inl[0])
    # Refine on the inliers and re-select them, twice: the first pass often gains inliers that
    # a noisy minimal-sample pose had missed (as in LO-RANSAC, Chum et al. 2003).
    def lo_round(_, carry):
        pose, inl, _ = carry
        fitted = inl
        pose = refine_gauss_newton(pose, pw_s, px_s, cam_s, fitted, num_steps=refine_steps)
        inl = _score(pose.rotation[None], pose.translation[None], pw_s, px_s, cam_s, m, thr2)[0][0]
        return pose, inl, fitted

    # A loop rather than two inlined rounds: one copy of the refinement to compile. The
    # iterations carry no gradient; the derivative is attached afterwards, as that of the
    # least-squares optimum on the set the last round fitted (implicit function theorem), so
    # it does not depend on how many steps found the optimum.
    refined, inl, fitted = jax.lax.fori_loop(
        0, _REFINE_ROUNDS, lo_round, jax.lax.stop_gradient((chosen, chosen_inl, chosen_inl))
    )
    refined = with_implicit_gradient(refined, pw, px, camera, fitted)

    count = jnp.sum(inl)
    consensus = jnp.where(
        any_ok & (count >= need), RansacStatus.successful, RansacStatus.no_consensus
    )
    status = jnp.where(n_valid < need, RansacStatus.too_few_points, consensus)
    success = status == RansacStatus.successful
    ident = se3.identity((), dtype)
    pose = jax.tree.map(lambda a, b: jnp.where(success, a, b), refined, ident)
    inl = inl & success
    count = jnp.sum(inl)
    ratio = count.astype(dtype) / jnp.maximum(n_valid, 1).astype(dtype)
    return RansacResult(
        pose=pose,
        inliers=inl,
        num_inliers=count,
        inlier_ratio=ratio,
        required_iterations=required_iterations(ratio, 3, conf),
        confidence=achieved_confidence(ratio, 3, num_samples.astype(dtype)),
        status=status,
        num_samples=num_samples,
    )

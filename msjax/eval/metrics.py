"""Trajectory metrics: ATE, RPE, KITTI drift, NEES and its chi-square band (DESIGN.md §10).

The numbers are those of `evo` (Grupp 2017, `evo.core.metrics`) and of the KITTI odometry devkit
(Geiger et al. 2012, `evaluate_odometry.cpp`), computed as pure JAX functions: they jit, vmap and
differentiate, so ATE RMSE or KITTI drift can serve as a training or tuning loss. Which poses are
compared (timestamp association, RPE pairs by path length) is decided at the Python boundary by
`msjax.eval.association`; RPE by frames needs only the (static) number of poses.

Conventions (evo's): `ref` and `est` are body-to-world poses `Q_i` and `P_i` at the same times.
The estimate is aligned to the reference (`P'_i = S P_i`, `S` from Umeyama with `src = est`,
`dst = ref`); APE's translation error is `|p'_i - q_i|` and its rotation error the angle of
`R'_iᵀ R^Q_i`; the RPE error pose is `E_ij = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)`.

Inputs: a `Trajectory`, an (n, 4, 4) array of homogeneous body-to-world matrices, or (for
translation-only metrics) an (n, 3) array of positions. Quaternions are normalised first, as evo
does. Nothing here returns NaN for degenerate input; flags say when a result is not meaningful.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.data.sequence import Trajectory
from msjax.eval import association
from msjax.filters.gate import chi2_ppf
from msjax.geometry import quaternion
from msjax.geometry.alignment import Similarity, umeyama

STATISTICS = ("rmse", "mean", "median", "std", "min", "max", "sse")
KITTI_SEGMENTS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
# The KITTI set scaled by 1/100: an indoor run of a few tens of metres (the thesis's room, EuRoC
# Vicon room) holds many 1..8 m segments, as a KITTI drive holds 100..800 m ones.
SHORT_SEGMENTS = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)

TrajectoryLike = Trajectory | ArrayLike


class AteResult(NamedTuple):
    """Absolute trajectory error.

    Attributes:
        errors: (n,) per-pose error, metres (translation) or degrees (rotation); 0 where masked.
        stats: evo's statistics of `errors` (see `statistics`).
        alignment: the `Similarity` applied to the estimate (`valid` False when the alignment
            was degenerate and the identity was used).
        aligned_positions: (n, 3) aligned estimate positions, metres.
    """

    errors: Float[Array, " n"]
    stats: dict[str, Float[Array, ""]]
    alignment: Similarity
    aligned_positions: Float[Array, "n 3"]


class RpeResult(NamedTuple):
    """Relative pose error.

    Attributes:
        errors: (m,) per-pair error, metres or degrees.
        stats: evo's statistics of `errors`.
        pairs: (m, 2) the `(i, j)` index pairs compared.
    """

    errors: Float[Array, " m"]
    stats: dict[str, Float[Array, ""]]
    pairs: Int[Array, "m 2"]


class KittiResult(NamedTuple):
    """KITTI odometry drift over all segments (devkit `saveStats` averages).

    Attributes:
        translation_percent: mean over segments of `|t_err| / length`, in percent.
        rotation_deg_per_m: mean over segments of `angle(R_err) / length`, degrees per metre.
        per_length_translation: (L,) the same per segment length (0 where no segment).
        per_length_rotation: (L,) degrees per metre per segment length.
        counts: (L,) number of segments of each length.
        lengths: (L,) the segment lengths, metres.
        valid: at least one segment exists (else the averages are 0).
    """

    translation_percent: Float[Array, ""]
    rotation_deg_per_m: Float[Array, ""]
    per_length_translation: Float[Array, " L"]
    per_length_rotation: Float[Array, " L"]
    counts: Int[Array, " L"]
    lengths: Float[Array, " L"]
    valid: Bool[Array, ""]


class NeesResult(NamedTuple):
    """Normalised estimation error squared per sample.

    Attributes:
        values: (...,) `eᵀ P⁻¹ e`; 0 where `valid` is False.
        valid: (...,) the covariance was symmetric positive definite and everything finite.
    """

    values: Float[Array, "*b"]
    valid: Bool[Array, "*b"]


# --------------------------------------------------------------------------- helpers


def _safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm with a finite (zero) gradient at 0 (double-where trick)."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _rotation_angle(r: Array) -> Array:
    """Rotation angle in [0, pi]: `atan2(|vee(R - Rᵀ)| / 2, (tr R - 1) / 2)` of (..., 3, 3) R.

    The `atan2` form is accurate at every angle, unlike `arccos((tr R - 1) / 2)` near 0.
    """
    v = jnp.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        axis=-1,
    )
    c = 0.5 * (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0)
    return jnp.arctan2(0.5 * _safe_norm(v), c)


def _as_poses(x: TrajectoryLike, name: str, *, need_rotation: bool) -> tuple[Array | None, Array]:
    """(n, 3, 3) rotations (or None) and (n, 3) positions of a trajectory-like input."""
    if isinstance(x, Trajectory):
        p = jnp.asarray(x.positions)
        q = jnp.asarray(x.quaternions)
        if q.ndim != 2 or q.shape[-1] != 4 or p.ndim != 2 or p.shape[-1] != 3:
            raise ValueError(f"{name}: Trajectory needs (n, 3) positions and (n, 4) quaternions")
        return quaternion.to_matrix(quaternion.normalize(q)), p
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    if a.ndim == 3 and a.shape[-2:] == (4, 4):
        return a[:, :3, :3], a[:, :3, 3]
    if a.ndim == 2 and a.shape[-1] == 3:
        if need_rotation:
            raise ValueError(f"{name}: a rotation metric needs a Trajectory or (n, 4, 4) poses")
        return None, a
    raise ValueError(
        f"{name} must be a Trajectory, (n, 4, 4) poses or (n, 3) positions, got {a.shape}"
    )


def _same_length(ref_p: Array, est_p: Array) -> None:
    if ref_p.shape[0] != est_p.shape[0]:
        raise ValueError(
            f"ref and est must have the same number of poses (associate them first): "
            f"{ref_p.shape[0]} != {est_p.shape[0]}"
        )


def statistics(
    errors: Float[ArrayLike, " n"], *, mask: Bool[ArrayLike, " n"] | None = None
) -> dict[str, Float[Array, ""]]:
    """evo's `get_all_statistics` of an error vector: rmse, mean, median, std, min, max, sse.

    `std` is the population standard deviation (numpy's default `ddof=0`, as evo), `median` the
    mean of the two middle values for even counts (numpy's). Differentiable (the median through
    a sort).

    Args:
        errors: (n,) errors.
        mask: (n,) which entries count; default all.

    Returns:
        A dict of 0-d arrays in evo's key order; all 0 when no entry counts.
    """
    e = jnp.asarray(errors)
    if not jnp.issubdtype(e.dtype, jnp.floating):
        e = e.astype(jnp.result_type(float))
    if e.ndim != 1:
        raise ValueError(f"errors must have shape (n,), got {e.shape}")
    m = jnp.ones(e.shape, bool) if mask is None else jnp.asarray(mask, bool)
    if m.shape != e.shape:
        raise ValueError(f"mask must have shape {e.shape}, got {m.shape}")
    n = e.shape[0]
    if n == 0:
        zero = jnp.zeros((), e.dtype)
        return dict.fromkeys(STATISTICS, zero)
    count = jnp.sum(m)
    c = jnp.maximum(count, 1).astype(e.dtype)
    e0 = jnp.where(m, e, 0.0)
    sse = jnp.sum(e0 * e0)
    mean = jnp.sum(e0) / c
    dev = jnp.where(m, e - mean, 0.0)
    var = jnp.sum(dev * dev) / c
    big = jnp.finfo(e.dtype).max
    srt = jnp.sort(jnp.where(m, e, big))
    lo = srt[jnp.clip((count - 1) // 2, 0, n - 1)]
    hi = srt[jnp.clip(count // 2, 0, n - 1)]
    any_ = count > 0
    safe_sqrt = lambda v: jnp.where(v > 0, jnp.sqrt(jnp.where(v > 0, v, 1.0)), 0.0)  # noqa: E731
    out = {
        "rmse": safe_sqrt(sse / c),
        "mean": mean,
        "median": 0.5 * (lo + hi),
        "std": safe_sqrt(var),
        "min": jnp.min(jnp.where(m, e, big)),
        "max": jnp.max(jnp.where(m, e, -big)),
        "sse": sse,
    }
    return {k: jnp.where(any_, v, 0.0) for k, v in out.items()}


# --------------------------------------------------------------------------- ATE


def ate(
    ref: TrajectoryLike,
    est: TrajectoryLike,
    *,
    align: str = "se3",
    relation: str = "translation",
    mask: Bool[ArrayLike, " n"] | None = None,
) -> AteResult:
    """Absolute trajectory (pose) error after alignment, as evo's `APE` (`evo_ape`).

    The estimate is first aligned to the reference: "se3" Umeyama rigid fit (`evo_ape -a`),
    "sim3" with scale (`-as`), "origin" `S = Q_0 P_0⁻¹` so that the first poses coincide
    (`--align_origin`), or "none". Then per pose i (Grupp 2017; Sturm et al. 2012 eq. 3):
    "translation" `|p'_i - q_i|` (evo's translation part, metres) or "rotation_angle_deg"
    `angle(R'_iᵀ R^Q_i)` in degrees.

    Args:
        ref: reference trajectory (n poses), body-to-world, metres.
        est: estimate at the same times (n poses).
        align: "se3" | "sim3" | "origin" | "none". Static.
        relation: "translation" | "rotation_angle_deg". Static.
        mask: (n,) poses to use for alignment and statistics (padded inputs); default all.

    Returns:
        An `AteResult`. Differentiable w.r.t. both trajectories (the Umeyama fit included).
    """
    if align not in ("se3", "sim3", "origin", "none"):
        raise ValueError(f"align must be se3, sim3, origin or none, got {align!r}")
    if relation not in ("translation", "rotation_angle_deg"):
        raise ValueError(f"relation must be translation or rotation_angle_deg, got {relation!r}")
    need_rot = relation != "translation" or align == "origin"
    r_ref, p_ref = _as_poses(ref, "ref", need_rotation=need_rot)
    r_est, p_est = _as_poses(est, "est", need_rotation=need_rot)
    _same_length(p_ref, p_est)
    dtype = jnp.result_type(p_ref, p_est)
    p_ref, p_est = p_ref.astype(dtype), p_est.astype(dtype)
    n = p_ref.shape[0]
    m = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    if align in ("se3", "sim3"):
        s = umeyama(p_est, p_ref, with_scale=align == "sim3", mask=m)
    elif align == "origin":
        assert r_ref is not None and r_est is not None
        if n == 0:
            raise ValueError("align='origin' needs at least one pose")
        rot = r_ref[0] @ r_est[0].T
        s = Similarity(rot, p_ref[0] - rot @ p_est[0], jnp.ones((), dtype), jnp.ones((), bool))
    else:
        s = Similarity(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype), jnp.ones((), dtype),
                       jnp.ones((), bool))
    # evo: scale the positions, then left-multiply the poses by [R t; 0 1].
    aligned = s.scale * jnp.einsum("ij,nj->ni", s.rotation, p_est) + s.translation[None]
    if relation == "translation":
        errors = _safe_norm(aligned - p_ref)
    else:
        assert r_ref is not None and r_est is not None
        r_aligned = jnp.einsum("ij,njk->nik", s.rotation, r_est)
        errors = jnp.rad2deg(_rotation_angle(jnp.swapaxes(r_aligned, -1, -2) @ r_ref))
    errors = jnp.where(m, errors, 0.0)
    return AteResult(errors, statistics(errors, mask=m), s, aligned)


# --------------------------------------------------------------------------- RPE


def rpe_pairs(
    est_or_ref: TrajectoryLike,
    *,
    delta: float = 1,
    unit: str = "frames",
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
) -> np.ndarray:
    """The RPE index pairs of evo's `id_pairs_from_delta` (numpy, Python boundary).

    Args:
        est_or_ref: the trajectory that defines the pairs (evo: the estimate, by default).
        delta: frames (integer) or metres of travelled path.
        unit: "frames" | "m".
        all_pairs: all pairs instead of consecutive ones.
        rel_delta_tol: all-pairs tolerance in metres as a fraction of `delta` (unit "m").

    Returns:
        (m, 2) int array of `(i, j)`.

    Raises:
        AssociationError: when no pair exists (as evo).
    """
    _, p = _as_poses(est_or_ref, "trajectory", need_rotation=False)
    if unit == "frames":
        if int(delta) != delta:
            raise ValueError(f"delta must be an integer number of frames, got {delta}")
        pairs = association.pairs_by_index(int(p.shape[0]), int(delta), all_pairs=all_pairs)
    elif unit == "m":
        pairs = association.pairs_by_path(
            np.asarray(p), float(delta), tol=float(delta) * rel_delta_tol, all_pairs=all_pairs
        )
    else:
        raise ValueError(f"unit must be frames or m, got {unit!r}")
    if pairs.shape[0] == 0:
        raise association.AssociationError(
            f"delta = {delta} ({unit}) produced no pose pair among {p.shape[0]} poses - try a "
            f"lower value or a less strict tolerance"
        )
    return pairs


def rpe(
    ref: TrajectoryLike,
    est: TrajectoryLike,
    *,
    delta: float = 1,
    unit: str = "frames",
    all_pairs: bool = False,
    relation: str = "translation",
    rel_delta_tol: float = 0.1,
    pairs: Int[ArrayLike, "m 2"] | None = None,
    pairs_from_reference: bool = False,
    scale: Float[ArrayLike, ""] | None = None,
) -> RpeResult:
    """Relative pose error, as evo's `RPE` (`evo_rpe`; Sturm et al. 2012 eq. 1).

    For each pair (i, j): `E_ij = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)` with Q the reference and P the
    estimate; "translation" `|t(E_ij)|` (metres) or "rotation_angle_deg" `angle(R(E_ij))`.
    Pairs come from `rpe_pairs` on the estimate (or the reference), unless given.

    Args:
        ref, est: associated trajectories (n poses each).
        delta, unit, all_pairs, rel_delta_tol: pair selection, see `rpe_pairs`.
        relation: "translation" | "rotation_angle_deg". Static.
        pairs: (m, 2) precomputed pairs; required for jit/grad with unit "m" (the pairs depend
            on the data); with unit "frames" they depend on n only and jit is fine.
        pairs_from_reference: choose pairs on `ref` instead of `est` (evo's option).
        scale: optional factor on the estimate's positions (a Sim(3) alignment's scale; the
            rigid part of an alignment cancels in the RPE).

    Returns:
        An `RpeResult`.
    """
    if relation not in ("translation", "rotation_angle_deg"):
        raise ValueError(f"relation must be translation or rotation_angle_deg, got {relation!r}")
    r_ref, p_ref = _as_poses(ref, "ref", need_rotation=True)
    r_est, p_est = _as_poses(est, "est", need_rotation=True)
    assert r_ref is not None and r_est is not None
    _same_length(p_ref, p_est)
    if scale is not None:
        p_est = jnp.asarray(scale) * p_est
    if pairs is None:
        pairs = rpe_pairs(
            p_ref if pairs_from_reference else p_est,
            delta=delta,
            unit=unit,
            all_pairs=all_pairs,
            rel_delta_tol=rel_delta_tol,
        )
    ij = jnp.asarray(pairs)
    if ij.ndim != 2 or ij.shape[-1] != 2:
        raise ValueError(f"pairs must have shape (m, 2), got {ij.shape}")
    i, j = ij[:, 0], ij[:, 1]

    def rel(r, p):
        rt_i = jnp.swapaxes(r[i], -1, -2)
        return rt_i @ r[j], jnp.einsum("mab,mb->ma", rt_i, p[j] - p[i])

    rq, tq = rel(r_ref, p_ref)
    rp, tp = rel(r_est, p_est)
    rq_t = jnp.swapaxes(rq, -1, -2)
    if relation == "translation":
        errors = _safe_norm(jnp.einsum("mab,mb->ma", rq_t, tp - tq))
    else:
        errors = jnp.rad2deg(_rotation_angle(rq_t @ rp))
    return RpeResult(errors, statistics(errors), ij)


# --------------------------------------------------------------------------- KITTI


def kitti_drift(
    ref: TrajectoryLike,
    est: TrajectoryLike,
    *,
    lengths: tuple[float, ...] | str = KITTI_SEGMENTS,
    step: int = 10,
) -> KittiResult:
    """KITTI odometry drift: mean relative translation (%) and rotation (deg/m) error over segments.

    The devkit's `calcSequenceErrors` (Geiger et al. 2012): for every first frame `f = 0, step,
    2 step, ...` and every length L, the last frame is the first `l` whose ground-truth path
    distance from `f` exceeds L; with `E = (P_f⁻¹ P_l)⁻¹ (Q_f⁻¹ Q_l)`, the segment's errors are
    `|t(E)| / L` and `angle(R(E)) / L`. Results average over all segments (`saveStats`). Poses
    are paired by index (associate first).

    Args:
        ref: ground truth (n poses), metres.
        est: estimate (n poses).
        lengths: segment lengths in metres, or "kitti" (100..800 m) or "short" (1..8 m,
            `SHORT_SEGMENTS`, for indoor runs). Static.
        step: frames between segment starts (devkit: 10). Static.

    Returns:
        A `KittiResult`; `valid` is False (and the averages 0) when the ground truth is shorter
        than every segment length.
    """
    if isinstance(lengths, str):
        table = {"kitti": KITTI_SEGMENTS, "short": SHORT_SEGMENTS}
        if lengths not in table:
            raise ValueError(f"lengths must be 'kitti', 'short' or a tuple, got {lengths!r}")
        lengths = table[lengths]
    if len(lengths) == 0 or min(lengths) <= 0 or step < 1:
        raise ValueError(f"need positive segment lengths and step >= 1: {lengths}, {step}")
    r_ref, p_ref = _as_poses(ref, "ref", need_rotation=True)
    r_est, p_est = _as_poses(est, "est", need_rotation=True)
    assert r_ref is not None and r_est is not None
    _same_length(p_ref, p_est)
    dtype = jnp.result_type(p_ref, p_est)
    n = p_ref.shape[0]
    lens = jnp.asarray(lengths, dtype)
    steps = _safe_norm(p_ref[1:] - p_ref[:-1])
    dist = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(steps)])
    first = jnp.arange(0, n, step)
    # dist is non-decreasing, so the first l >= f with dist[l] > dist[f] + L is a search.
    target = dist[first][:, None] + lens[None, :]
    last = jnp.searchsorted(dist, target, side="right")
    ok = last < n
    last = jnp.minimum(last, n - 1)
    f = jnp.broadcast_to(first[:, None], last.shape)

    def rel(r, p):
        rt = jnp.swapaxes(r[f], -1, -2)
        return rt @ r[last], jnp.einsum("...ab,...b->...a", rt, p[last] - p[f])

    rg, tg = rel(r_ref, p_ref)
    re, te = rel(r_est, p_est)
    re_t = jnp.swapaxes(re, -1, -2)
    t_err = _safe_norm(jnp.einsum("...ab,...b->...a", re_t, tg - te)) / lens[None, :]
    r_err = _rotation_angle(re_t @ rg) / lens[None, :]
    t_err, r_err = jnp.where(ok, t_err, 0.0), jnp.where(ok, r_err, 0.0)
    counts = jnp.sum(ok, axis=0)
    total = jnp.sum(counts)
    per = lambda e: jnp.sum(e, axis=0) / jnp.maximum(counts, 1).astype(dtype)  # noqa: E731
    mean = lambda e: jnp.sum(e) / jnp.maximum(total, 1).astype(dtype)  # noqa: E731
    deg = 180.0 / np.pi
    return KittiResult(
        translation_percent=100.0 * mean(t_err),
        rotation_deg_per_m=deg * mean(r_err),
        per_length_translation=100.0 * per(t_err),
        per_length_rotation=deg * per(r_err),
        counts=counts,
        lengths=lens,
        valid=total > 0,
    )


# --------------------------------------------------------------------------- NEES


def nees(
    errors: Float[ArrayLike, "*b d"], covariances: Float[ArrayLike, "*b d d"]
) -> NeesResult:
    """Normalised estimation error squared `eᵀ P⁻¹ e` by a Cholesky solve (Bar-Shalom 2001 §5.4).

    Args:
        errors: (..., d) estimation errors `x̂ - x` (any consistent units).
        covariances: (..., d, d) the estimator's covariances of those errors.

    Returns:
        A `NeesResult`; where P is not symmetric positive definite (or anything is non-finite)
        the value is 0 and `valid` False, with finite gradients everywhere.
    """
    e = jnp.asarray(errors)
    p = jnp.asarray(covariances)
    if e.ndim < 1 or p.shape[-2:] != (e.shape[-1], e.shape[-1]) or p.shape[:-2] != e.shape[:-1]:
        raise ValueError(
            f"errors (..., d) and covariances (..., d, d) disagree: {e.shape}, {p.shape}"
        )
    d = e.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(d, dtype=p.dtype), p.shape)
    sym = jnp.max(jnp.abs(p - jnp.swapaxes(p, -1, -2)), axis=(-1, -2)) <= 1e3 * jnp.finfo(
        p.dtype
    ).eps * jnp.max(jnp.abs(p), axis=(-1, -2))
    chol0 = jnp.linalg.cholesky(jax.lax.stop_gradient(jnp.where(jnp.isfinite(p), p, 0.0)))
    valid = sym & jnp.all(jnp.isfinite(chol0), axis=(-1, -2)) & jnp.all(jnp.isfinite(e), -1)
    valid = valid & jnp.all(jnp.isfinite(p), axis=(-1, -2))
    p_safe = jnp.where(valid[..., None, None], p, eye)
    e_safe = jnp.where(valid[..., None], e, 0.0)
    chol = jnp.linalg.cholesky(p_safe)
    z = jax.scipy.linalg.solve_triangular(chol, e_safe[..., None], lower=True)[..., 0]
    return NeesResult(jnp.where(valid, jnp.sum(z * z, axis=-1), 0.0), valid)


def anees(
    nees_values: Float[ArrayLike, "*runs n"], *, mask: Bool[ArrayLike, "*runs n"] | None = None
) -> Float[Array, " n"]:
    """Average NEES over Monte-Carlo runs at each time step (Bar-Shalom 2001 eq. 5.4.2-5).

    Args:
        nees_values: (runs, n) NEES per run and time step, or (n,) for a single run.
        mask: which values count (e.g. `NeesResult.valid`); default all.

    Returns:
        (n,) the mean over runs (0 where no run counts). Compare with `chi2_band(d, runs)`.
    """
    v = jnp.asarray(nees_values)
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2:
        raise ValueError(f"nees_values must have shape (runs, n) or (n,), got {v.shape}")
    m = jnp.ones(v.shape, bool) if mask is None else jnp.asarray(mask, bool).reshape(v.shape)
    count = jnp.sum(m, axis=0)
    return jnp.sum(jnp.where(m, v, 0.0), axis=0) / jnp.maximum(count, 1).astype(v.dtype)


def chi2_band(
    dof: int, num_runs: int, *, confidence: float = 0.95
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Two-sided band of the ANEES of `num_runs` consistent runs (Bar-Shalom 2001 §5.4.2).

    `N · ANEES ~ chi²(dof · N)`, so the band is `[F⁻¹(a/2), F⁻¹(1 - a/2)] / N` with
    `a = 1 - confidence` and F the chi-square CDF with `dof · N` degrees of freedom.

    Args:
        dof: dimension d of the error state compared.
        num_runs: number N of Monte-Carlo runs averaged.
        confidence: probability mass inside the band.

    Returns:
        `(lower, upper)` as 0-d arrays.
    """
    if dof < 1 or num_runs < 1 or not 0.0 < confidence < 1.0:
        raise ValueError(f"need dof >= 1, num_runs >= 1, 0 < confidence < 1: {dof}, "
                         f"{num_runs}, {confidence}")
    a = 1.0 - confidence
    q = chi2_ppf(jnp.asarray([0.5 * a, 1.0 - 0.5 * a]), jnp.asarray(float(dof * num_runs)))
    return q[0] / num_runs, q[1] / num_runs

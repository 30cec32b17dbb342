"""ATE and RPE as evo computes them, evo's statistics, and the trajectory-input helpers.

`ate` (after an SE(3), Sim(3) or origin alignment), `rpe_pairs` and `rpe`, `statistics`, and
the helpers that read a trajectory-like input (also used by `msjax.eval.drift`). Conventions
and accepted inputs: the module note of `msjax.eval.metrics`, which re-exports these names.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.eval import association
from msjax.geometry import quaternion
from msjax.geometry.alignment import Similarity, umeyama, yaw_alignment
from msjax.kinematics import Trajectory

STATISTICS = ("rmse", "mean", "median", "std", "min", "max", "sse")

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


# --------------------------------------------------------------------------- helpers


def safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm with a finite (zero) gradient at 0 (double-where trick)."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def rotation_angle(r: Array) -> Array:
    """Rotation angle in [0, pi]: `atan2(|vee(R - Rᵀ)| / 2, (tr R - 1) / 2)` of (..., 3, 3) R.

    The `atan2` form is accurate at every angle, unlike `arccos((tr R - 1) / 2)` near 0.
    """
    v = jnp.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        axis=-1,
    )
    c = 0.5 * (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0)
    return jnp.arctan2(0.5 * safe_norm(v), c)


def as_poses(x: TrajectoryLike, name: str, *, need_rotation: bool) -> tuple[Array | None, Array]:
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


def same_length(ref_p: Array, est_p: Array) -> None:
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

ALIGNMENTS = ("se3", "sim3", "posyaw", "origin", "none")


def ate(
    ref: TrajectoryLike,
    est: TrajectoryLike,
    *,
    align: str = "se3",
    relation: str = "translation",
    mask: Bool[ArrayLike, " n"] | None = None,
    n_to_align: int | None = None,
) -> AteResult:
    """Absolute trajectory (pose) error after alignment, as evo's `APE` (`evo_ape`).

    The estimate is first aligned to the reference: "se3" Umeyama rigid fit (`evo_ape -a`),
    "sim3" with scale (`-as`), "posyaw" a yaw about z and a translation (the 4-DoF alignment
    of visual-inertial estimates, `geometry.alignment.yaw_alignment`), "origin"
    `S = Q_0 P_0⁻¹` so that the first poses coincide (`--align_origin`), or "none". Then per
    pose i (Grupp 2017; Sturm et al. 2012 eq. 3): "translation" `|p'_i - q_i|` (evo's
    translation part, metres) or "rotation_angle_deg" `angle(R'_iᵀ R^Q_i)` in degrees.

    Args:
        ref: reference trajectory (n poses), body-to-world, metres.
        est: estimate at the same times (n poses).
        align: "se3" | "sim3" | "posyaw" | "origin" | "none". Static.
        relation: "translation" | "rotation_angle_deg". Static.
        mask: (n,) poses to use for alignment and statistics (padded inputs); default all.
        n_to_align: fit the se3, sim3 or posyaw alignment to the first `n_to_align` poses only
            (evo's `--n_to_align`; the errors are still over all poses). Static.

    Returns:
        An `AteResult`. Differentiable w.r.t. both trajectories (the Umeyama fit included).
    """
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    if n_to_align is not None and n_to_align < 1:
        raise ValueError(f"n_to_align must be >= 1, got {n_to_align}")
    if relation not in ("translation", "rotation_angle_deg"):
        raise ValueError(f"relation must be translation or rotation_angle_deg, got {relation!r}")
    need_rot = relation != "translation" or align == "origin"
    r_ref, p_ref = as_poses(ref, "ref", need_rotation=need_rot)
    r_est, p_est = as_poses(est, "est", need_rotation=need_rot)
    same_length(p_ref, p_est)
    dtype = jnp.result_type(p_ref, p_est)
    p_ref, p_est = p_ref.astype(dtype), p_est.astype(dtype)
    n = p_ref.shape[0]
    m = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    m_fit = m if n_to_align is None else m & (jnp.arange(n) < n_to_align)
    if align in ("se3", "sim3"):
        s = umeyama(p_est, p_ref, with_scale=align == "sim3", mask=m_fit)
    elif align == "posyaw":
        s = yaw_alignment(p_est, p_ref, mask=m_fit)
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
        errors = safe_norm(aligned - p_ref)
    else:
        assert r_ref is not None and r_est is not None
        r_aligned = jnp.einsum("ij,njk->nik", s.rotation, r_est)
        errors = jnp.rad2deg(rotation_angle(jnp.swapaxes(r_aligned, -1, -2) @ r_ref))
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
    _, p = as_poses(est_or_ref, "trajectory", need_rotation=False)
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
    r_ref, p_ref = as_poses(ref, "ref", need_rotation=True)
    r_est, p_est = as_poses(est, "est", need_rotation=True)
    assert r_ref is not None and r_est is not None
    same_length(p_ref, p_est)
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
        errors = safe_norm(jnp.einsum("mab,mb->ma", rq_t, tp - tq))
    else:
        errors = jnp.rad2deg(rotation_angle(rq_t @ rp))
    return RpeResult(errors, statistics(errors), ij)

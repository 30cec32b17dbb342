"""KITTI odometry drift: relative translation and rotation error over path-length segments.

The devkit's `calcSequenceErrors` / `saveStats` (Geiger et al. 2012) as a pure JAX function,
over the KITTI segment lengths or the indoor `SHORT_SEGMENTS`. Conventions and accepted inputs:
the module note of `msjax.eval.metrics`, which re-exports these names.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from msjax.eval.ate_rpe import (
    TrajectoryLike,
    as_poses,
    rotation_angle,
    safe_norm,
    same_length,
)

KITTI_SEGMENTS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
# The KITTI set scaled by 1/100: an indoor run of a few tens of metres (the thesis's room, EuRoC
# Vicon room) holds many 1..8 m segments, as a KITTI drive holds 100..800 m ones.
SHORT_SEGMENTS = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)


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
    r_ref, p_ref = as_poses(ref, "ref", need_rotation=True)
    r_est, p_est = as_poses(est, "est", need_rotation=True)
    assert r_ref is not None and r_est is not None
    same_length(p_ref, p_est)
    dtype = jnp.result_type(p_ref, p_est)
    n = p_ref.shape[0]
    lens = jnp.asarray(lengths, dtype)
    steps = safe_norm(p_ref[1:] - p_ref[:-1])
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
    t_err = safe_norm(jnp.einsum("...ab,...b->...a", re_t, tg - te)) / lens[None, :]
    r_err = rotation_angle(re_t @ rg) / lens[None, :]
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

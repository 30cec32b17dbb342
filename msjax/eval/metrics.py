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

The code: ATE, RPE and `statistics` in `msjax.eval.ate_rpe`, KITTI drift in `msjax.eval.drift`,
NEES / ANEES / `chi2_band` in `msjax.eval.consistency`; this module re-exports them (and
`msjax.filters.gate.chi2_ppf`).
"""

from msjax.eval.ate_rpe import (
    ALIGNMENTS,
    STATISTICS,
    AteResult,
    RpeResult,
    TrajectoryLike,
    ate,
    rpe,
    rpe_pairs,
    statistics,
)
from msjax.eval.consistency import NeesResult, anees, chi2_band, nees
from msjax.eval.drift import KITTI_SEGMENTS, SHORT_SEGMENTS, KittiResult, kitti_drift
from msjax.filters.gate import chi2_ppf

__all__ = [
    "ALIGNMENTS",
    "KITTI_SEGMENTS",
    "SHORT_SEGMENTS",
    "STATISTICS",
    "AteResult",
    "KittiResult",
    "NeesResult",
    "RpeResult",
    "TrajectoryLike",
    "anees",
    "ate",
    "chi2_band",
    "chi2_ppf",
    "kitti_drift",
    "nees",
    "rpe",
    "rpe_pairs",
    "statistics",
]

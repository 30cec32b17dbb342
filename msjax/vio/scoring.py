"""Scoring of one estimated trajectory, and the JSON entries of methods that cannot run.

`evaluate`: ATE after SE(3) Umeyama alignment (evo's `evo_ape -a`, metres), RPE between
consecutive frames (translation, m, and rotation, deg), and drift % (final position error over
distance travelled), in one compiled call per length.
"""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from msjax.data.sequence import Trajectory
from msjax.eval import metrics

ABSENT_NO_IMU = "absent: no IMU"
"""Status of the INS and EKF entries of a sequence without IMU (a VO-only run)."""

ABSENT_NO_START = "absent: the filter could not initialise itself"
"""Status of the INS and EKF entries of a sequence with IMU but no ground truth whose
self-initialisation (`msjax.vio.selfinit`) failed, e.g. a moving start with no motion to
align with; the pipeline result's `init[config]["error"]` says why."""

UNSCORED = "unscored: no ground truth"
"""Status of an estimate (VO) of a sequence without ground truth: computed, metrics None."""


def _stats(result) -> dict[str, float]:
    return {k: float(v) for k, v in result.stats.items() if k != "sse"}


@jax.jit
def _metrics(ref_p, ref_q, est_p, est_q, pairs):
    """ATE (SE(3)), RPE translation and rotation in one compiled call (one per length)."""
    t = jnp.zeros(ref_p.shape[:1], ref_p.dtype)
    ref, est = Trajectory(t, ref_p, ref_q), Trajectory(t, est_p, est_q)
    return (
        metrics.ate(ref, est, align="se3"),
        metrics.rpe(ref, est, pairs=pairs, relation="translation"),
        metrics.rpe(ref, est, pairs=pairs, relation="rotation_angle_deg"),
    )


def evaluate(reference: Trajectory, estimate: Trajectory) -> dict[str, Any]:
    """ATE (SE(3)-aligned), RPE (consecutive frames) and drift % of one estimate (JSON-able).

    Returns:
        `{"ate": {rmse, mean, median, std, min, max} (m), "rpe": {"translation": {...} (m),
        "rotation_deg": {...}}, "drift_percent": float or None (when the reference travels
        less than 1 mm), "final_error_m", "final_rotation_error_deg" (the angle of
        `R_ref⁻¹ R_est` at the last frame), "distance_m", "status": "ok"}`; a non-finite
        estimate gives `"status": "non-finite estimate"` and None metrics.
    """
    p = np.asarray(estimate.positions, np.float64)
    q = np.asarray(estimate.quaternions, np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return {"ate": None, "rpe": None, "drift_percent": None, "final_error_m": None,
                "final_rotation_error_deg": None, "distance_m": None,
                "status": "non-finite estimate"}  # fmt: skip
    ref_p = np.asarray(reference.positions, np.float64)
    ref_q = np.asarray(reference.quaternions, np.float64)
    pairs = metrics.rpe_pairs(ref_p, delta=1)
    ate, rpe_t, rpe_r = _metrics(ref_p, ref_q, p, q, pairs)
    distance = float(np.sum(np.linalg.norm(np.diff(ref_p, axis=0), axis=1)))
    final = float(np.linalg.norm(p[-1] - ref_p[-1]))
    qa, qb = ref_q[-1] / np.linalg.norm(ref_q[-1]), q[-1] / np.linalg.norm(q[-1])
    final_rotation = float(np.degrees(2.0 * np.arccos(min(1.0, abs(float(qa @ qb))))))
    return {
        "ate": _stats(ate),
        "rpe": {"translation": _stats(rpe_t), "rotation_deg": _stats(rpe_r)},
        "drift_percent": 100.0 * final / distance if distance >= 1e-3 else None,
        "final_error_m": final,
        "final_rotation_error_deg": final_rotation,
        "distance_m": distance,
        "status": "ok",
    }


def failed_entry(message: str) -> dict[str, Any]:
    """The entry of a method whose configuration raised (`"status": "failed: <message>"`)."""
    return {"ate": None, "rpe": None, "drift_percent": None, "status": f"failed: {message}"}


def absent_entry(reason: str) -> dict[str, Any]:
    """The entry of a method that cannot run on this sequence (`ABSENT_NO_IMU`, ...)."""
    return {"ate": None, "rpe": None, "drift_percent": None, "status": reason}


def score(reference: Trajectory | None, estimate: Trajectory) -> dict[str, Any]:
    """`evaluate`, or without a reference the `UNSCORED` entry (metrics None)."""
    if reference is not None:
        return evaluate(reference, estimate)
    finite = all(np.all(np.isfinite(np.asarray(x))) for x in estimate[1:])
    status = UNSCORED if finite else "non-finite estimate"
    return {"ate": None, "rpe": None, "drift_percent": None, "final_error_m": None,
            "final_rotation_error_deg": None, "distance_m": None, "status": status}  # fmt: skip

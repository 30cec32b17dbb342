"""Random fault injection for Monte-Carlo studies of the ESKF (DESIGN.md §12, §15; issue 13).

A fault class is a `FaultParams` (traced scalars, so every class runs through one compiled
function), drawn per run from the run's key inside the jitted, vmapped run (`draw`). Shapes are
static: faults are masks over the n IMU steps and the m VO frames of the fault-free run.

- blackout: every frame in one window of `blackout_seconds` (uniform start) is lost (no
  measurement, no clone). VO tracking is lost too: the first frame after the window is only
  cloned (a new reference frame), without a measurement.
- drop: each frame is lost with `drop_probability`; the next delivered frame's relative pose is
  measured from the last delivered frame (as a front end matching against its last image), so
  the clone (taken at delivered frames only) is the right reference.
- duplicate: with `duplicate_probability` a frame's measurement is delivered a second time, one
  IMU step later, with the same frame timestamp. The clone has moved to that frame, so applying it
  again would measure the same motion twice from the wrong reference (a 0.1 s motion against a
  one-step prediction; at a few cm/s that passes the chi-square gate). `deduplicate` rejects a
  measurement whose frame timestamp is not newer than the last delivered one before it reaches
  the filter (DESIGN.md §15, duplicated timestamps); the clone is not touched by the copy.
- imu_spike: with `spike_probability` per sample, `spike_accel` (m/s²) and/or `spike_gyro`
  (rad/s) times U(1, 2) in a random direction is added. The filter's handling is
  `eskf.run(imu_limits=(accel_limit, gyro_limit), hold_skipped=True)`: a sample beyond the
  platform's limits is skipped and counted like a NaN sample (status `IMU_SKIPPED`), the step
  propagated with the last usable sample (so the estimate keeps up with time); a spike inside
  the limits would be absorbed (propagated) and count as not detected.
- imu_nan: with `nan_probability` per sample one of its six values is NaN (skipped as a spike).
- vo_outlier: with `outlier_probability` a measurement is replaced by a wrong relative pose
  (`outlier_translation` m and `outlier_rotation` rad, times U(1, 2), random directions) with the
  nominal, confident covariance; the filter's chi-square gate should reject it.
- jitter: IMU sample k is taken at `t_k + δ_k`, frame j at `t_j + ε_j` (Gaussian,
  `imu_jitter`, `vo_jitter` s, clipped to 0.4 IMU steps), the filter uses the nominal times.
  The true values at the jittered times are first/second order expansions of the truth
  (`a(t+δ)` by linear interpolation of the ideal samples; `p + v ε + ½ a ε²`, `R Exp(ω ε)`).

Only the relative-pose (stochastic cloning) VO model is supported.

The fault model (`FaultOptions`, `draw`, `simulate_run`, ...) lives in
`msjax.studies.fault_model` and is re-exported here; this module holds a fault study's per-run
and per-class statistics.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from msjax.eval import metrics
from msjax.filters import eskf
from msjax.studies.fault_model import (
    CLASSES,
    POSE_DOF,
    FaultDraw,
    FaultOptions,
    FaultParams,
    deduplicate,
    draw,
    simulate_run,
)

DIVERGENCE_SIGMAS = 30.0
"""A run diverged when a position error component exceeds 10 x its own 3-sigma (or non-finite)."""


def summarize_run(
    out: eskf.RunOutputs,
    pose_error: Float[Array, "n 6"],
    faults: FaultDraw,
    delivered: Bool[Array, " n"],
    inputs: eskf.RunInputs,
    frame_steps: Array,
) -> dict:
    """Per-run counts and NEES of a faulty run (jit/vmap-able).

    Args:
        out: `eskf.run`'s outputs; pose_error: (n, 6) `[p - p̂, Log(R̂ᵀ R)]` per step.
        faults, delivered, inputs: from `simulate_run`; frame_steps: (m,) filter step of
            each frame.

    Returns:
        Dict of arrays: `nees`, `nees_valid` (n,); scalars `non_finite`, `diverged`,
        `max_sigma_ratio` (largest |position error| / its σ, per axis), `final_position_error`,
        injected / handled counts per fault (`outliers`, `outliers_gated`, `inliers_gated`,
        `spikes`, `spikes_skipped`, `nans`, `nans_skipped`, `duplicates`,
        `duplicates_rejected`, `frames_lost`, `imu_skipped`).
    """
    status = out.status
    finite = jnp.all(jnp.isfinite(out.covariance_diag)) & jnp.all(jnp.isfinite(pose_error))
    finite = finite & jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in out.states]))
    sigma = jnp.sqrt(jnp.maximum(out.covariance_diag[:, :3], 1e-300))
    ratio = jnp.max(jnp.where(jnp.isfinite(pose_error[:, :3]), jnp.abs(pose_error[:, :3]), jnp.inf)
                    / sigma)  # fmt: skip
    nees = metrics.nees(pose_error, out.pose_covariance)
    gated = (status & eskf.GATED) != 0
    skipped = (status & eskf.IMU_SKIPPED) != 0
    frame_gated = gated[frame_steps]
    measured = faults.delivered & ~faults.reinit
    dup_steps = jnp.minimum(frame_steps + 1, status.shape[0] - 1)
    nan_any = jnp.any(faults.nan, axis=-1)

    def count(mask):
        return jnp.sum(mask).astype(jnp.int32)

    return {
        "nees": nees.values,
        "nees_valid": nees.valid,
        "non_finite": ~finite,
        "diverged": ~finite | (ratio > DIVERGENCE_SIGMAS),
        "max_sigma_ratio": ratio,
        "final_position_error": jnp.linalg.norm(pose_error[-1, :3]),
        "outliers": count(faults.outlier),
        "outliers_gated": count(faults.outlier & frame_gated),
        "inliers_gated": count(measured & ~faults.outlier & frame_gated),
        "spikes": count(faults.spike),
        "spikes_skipped": count(faults.spike & skipped),
        "nans": count(nan_any),
        "nans_skipped": count(nan_any & skipped),
        "duplicates": count(faults.duplicate),
        "duplicates_rejected": count(
            faults.duplicate & delivered[dup_steps] & ~inputs.has_measurement[dup_steps]
        ),  # fmt: skip
        "frames_lost": count(~faults.delivered),
        "imu_skipped": count(skipped),
    }


class ClassReport(NamedTuple):
    """Statistics of the runs of one fault class.

    Attributes:
        name: the class; runs: its run count; diverged, non_finite: runs.
        anees: time average of the per-step ANEES of the 6-dof pose error; anees_band: its 95%
            chi-square band for `runs` (`metrics.chi2_band(6, runs)`).
        gated: fraction of the class's injected gross faults that the filter rejected (VO
            outliers by the chi-square gate, IMU spikes and NaN samples skipped, duplicates
            rejected by timestamp); None where the class injects none of them.
        counts: totals of `summarize_run`'s counts; max_sigma_ratio: worst position error in σ.
        final_position_error: mean over runs (m).
    """

    name: str
    runs: int
    diverged: int
    non_finite: int
    anees: float
    anees_band: tuple[float, float]
    gated: float | None
    counts: dict
    max_sigma_ratio: float
    final_position_error: float

    def to_json(self) -> dict:
        """JSON-serialisable values."""
        return {**self._asdict(), "anees_band": list(self.anees_band)}


_GROSS = (("outliers", "outliers_gated"), ("spikes", "spikes_skipped"),
          ("nans", "nans_skipped"), ("duplicates", "duplicates_rejected"))  # fmt: skip
_COUNTS = ("outliers", "outliers_gated", "inliers_gated", "spikes", "spikes_skipped", "nans",
           "nans_skipped", "duplicates", "duplicates_rejected", "frames_lost",
           "imu_skipped")  # fmt: skip


def class_reports(per_run: dict, class_of_run: np.ndarray, classes: tuple[str, ...]) -> list:
    """One `ClassReport` per class from the per-run outputs of `summarize_run` (numpy).

    Bar-Shalom et al. 2001 §5.4 (ANEES and its band).
    """
    reports = []
    for c, name in enumerate(classes):
        sel = class_of_run == c
        runs = int(sel.sum())
        if runs == 0:
            continue
        series = np.asarray(metrics.anees(per_run["nees"][sel], mask=per_run["nees_valid"][sel]))
        lo, hi = (float(b) for b in metrics.chi2_band(POSE_DOF, runs))
        counts = {k: int(per_run[k][sel].sum()) for k in _COUNTS}
        injected = sum(counts[a] for a, _ in _GROSS)
        handled = sum(counts[b] for _, b in _GROSS)
        reports.append(ClassReport(
            name=name, runs=runs, diverged=int(per_run["diverged"][sel].sum()),
            non_finite=int(per_run["non_finite"][sel].sum()), anees=float(series.mean()),
            anees_band=(lo, hi), gated=handled / injected if injected else None, counts=counts,
            max_sigma_ratio=float(per_run["max_sigma_ratio"][sel].max()),
            final_position_error=float(per_run["final_position_error"][sel].mean()),
        ))  # fmt: skip
    return reports


def format_table(reports: list, *, seconds: dict | None = None) -> str:
    """A text table, one row per class: runs, divergences, non-finite, ANEES [band], gated %."""
    head = f"{'class':<11} {'runs':>6} {'diverged':>8} {'non-fin':>7} {'ANEES':>7} " \
           f"{'95% band':>15} {'gated':>7} {'wall s':>7}"  # fmt: skip
    lines = [head]
    for r in reports:
        gated = "-" if r.gated is None else f"{100 * r.gated:.1f}%"
        wall = "" if seconds is None else f"{seconds[r.name]:.1f}"
        band = f"[{r.anees_band[0]:.3f}, {r.anees_band[1]:.3f}]"
        lines.append(f"{r.name:<11} {r.runs:>6} {r.diverged:>8} {r.non_finite:>7} "
                     f"{r.anees:>7.3f} {band:>15} {gated:>7} {wall:>7}")  # fmt: skip
    return "\n".join(lines)


class FaultStudyResult(NamedTuple):
    """A fault study (`montecarlo.study(..., faults=...)`).

    Attributes:
        config: the study's settings (dict of JSON scalars, including the fault options).
        reports: one `ClassReport` per class, in the order of `FaultOptions.classes`.
        wall_seconds: per class, the wall time of its runs after compilation (s).
        total_seconds: wall time of all runs after compilation (s).
        compile_seconds: time to compile the one chunk function shared by all classes.
    """

    config: dict
    reports: list
    wall_seconds: dict
    total_seconds: float
    compile_seconds: float

    def to_json(self) -> dict:
        """JSON-serialisable summary (one entry per class)."""
        import platform

        return {
            **self.config,
            "classes": {
                r.name: {**r.to_json(), "wall_seconds": self.wall_seconds[r.name]}
                for r in self.reports
            },  # fmt: skip
            "total_seconds": self.total_seconds,
            "compile_seconds": self.compile_seconds,
            "devices": len(jax.devices()),
            "machine": f"{platform.machine()} {platform.system()} {platform.python_version()}",
        }

    def table(self) -> str:
        """`format_table` of the reports with their wall times."""
        return format_table(self.reports, seconds=self.wall_seconds)


__all__ = ["CLASSES", "ClassReport", "FaultDraw", "FaultOptions", "FaultParams",
           "FaultStudyResult", "class_reports", "deduplicate", "draw", "format_table",
           "simulate_run", "summarize_run"]  # fmt: skip

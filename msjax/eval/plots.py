"""Evaluation figures as PNG files (matplotlib, Agg backend): top view, axis errors, drift, NEES.

Python-boundary code: every function takes numpy-convertible data and a path, writes one PNG
and returns the path. Empty input raises a `ValueError` naming the argument, before any file is
written. The Agg backend is selected on the figure itself (`FigureCanvasAgg`), so importing this
module never changes the user's global matplotlib backend.
"""

import os
from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from msjax.kinematics import Trajectory

PathLike = str | os.PathLike


def _figure(rows: int = 1, cols: int = 1, *, size=(7.0, 5.0)):
    fig = Figure(figsize=size, dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig: Figure, path: PathLike) -> PathLike:
    fig.savefig(os.fspath(path), format="png")
    return path


def _positions(traj: Trajectory, name: str) -> np.ndarray:
    p = np.asarray(traj.positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[-1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{name}: need a non-empty trajectory with (n, 3) positions")
    return p


def _top_view(ax, trajectories: Mapping[str, Trajectory], reference: str | None) -> None:
    for name, traj in trajectories.items():
        p = _positions(traj, f"trajectory {name!r}")
        style = {"color": "k", "linestyle": "--", "linewidth": 1.5} if name == reference else {}
        ax.plot(p[:, 0], p[:, 1], label=name, **style)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def plot_top_view(
    trajectories: Mapping[str, Trajectory], path: PathLike, *, reference: str | None = None
) -> PathLike:
    """Top view (x-y plane) of several trajectories, the reference drawn dashed black.

    Args:
        trajectories: by name, trajectories in one world frame (align them first), metres.
        path: the PNG to write.
        reference: the name of the ground truth among `trajectories`, if any.

    Returns:
        `path`.
    """
    if not trajectories:
        raise ValueError("plot_top_view: trajectories is empty")
    if reference is not None and reference not in trajectories:
        raise ValueError(f"plot_top_view: reference {reference!r} is not among the trajectories")
    fig, axes = _figure()
    _top_view(axes[0, 0], trajectories, reference)
    axes[0, 0].set_title("top view")
    return _save(fig, path)


def plot_axis_errors(
    ref: Trajectory, est_by_name: Mapping[str, Trajectory], path: PathLike
) -> PathLike:
    """Per-axis position error `p_est - p_ref` (x, y, z) against time, one line per method.

    Args:
        ref: reference trajectory (n poses).
        est_by_name: by name, estimates associated with `ref` (n poses each, same frame).
        path: the PNG to write.

    Returns:
        `path`.
    """
    p_ref = _positions(ref, "ref")
    if not est_by_name:
        raise ValueError("plot_axis_errors: est_by_name is empty")
    t = np.asarray(ref.timestamps, dtype=np.float64)
    t = t - t[0]
    fig, axes = _figure(3, 1, size=(7.0, 6.0))
    for name, est in est_by_name.items():
        p = _positions(est, f"estimate {name!r}")
        if p.shape != p_ref.shape:
            raise ValueError(
                f"plot_axis_errors: estimate {name!r} has {p.shape[0]} poses, ref {p_ref.shape[0]}"
            )
        for k in range(3):
            axes[k, 0].plot(t, p[:, k] - p_ref[:, k], label=name)
    for k, axis in enumerate("xyz"):
        axes[k, 0].set_ylabel(f"{axis} error (m)")
        axes[k, 0].grid(True, alpha=0.3)
    axes[2, 0].set_xlabel("time (s)")
    axes[0, 0].legend(loc="best", fontsize="small")
    return _save(fig, path)


def plot_drift(
    distance: np.ndarray, error_by_name: Mapping[str, np.ndarray], path: PathLike
) -> PathLike:
    """Position error against travelled distance, one line per method.

    Args:
        distance: (n,) travelled path length along the reference, metres.
        error_by_name: by name, (n,) position errors (metres) at those distances.
        path: the PNG to write.

    Returns:
        `path`.
    """
    d = np.asarray(distance, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError("plot_drift: distance must be a non-empty (n,) array")
    if not error_by_name:
        raise ValueError("plot_drift: error_by_name is empty")
    fig, axes = _figure()
    ax = axes[0, 0]
    for name, err in error_by_name.items():
        e = np.asarray(err, dtype=np.float64)
        if e.shape != d.shape:
            raise ValueError(f"plot_drift: errors {name!r} have shape {e.shape}, not {d.shape}")
        ax.plot(d, e, label=name)
    ax.set_xlabel("distance travelled (m)")
    ax.set_ylabel("position error (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def plot_nees(
    times: np.ndarray, nees: np.ndarray, band: tuple[float, float], path: PathLike
) -> PathLike:
    """(A)NEES against time with its chi-square band (e.g. `metrics.chi2_band`) shaded.

    Args:
        times: (n,) seconds.
        nees: (n,) NEES or ANEES values.
        band: `(lower, upper)` of the consistency band.
        path: the PNG to write.

    Returns:
        `path`.
    """
    t = np.asarray(times, dtype=np.float64)
    v = np.asarray(nees, dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError("plot_nees: times must be a non-empty (n,) array")
    if v.shape != t.shape:
        raise ValueError(f"plot_nees: nees has shape {v.shape}, times {t.shape}")
    lo, hi = (float(b) for b in band)
    if not lo <= hi:
        raise ValueError(f"plot_nees: band must be (lower, upper) with lower <= upper: {band}")
    fig, axes = _figure()
    ax = axes[0, 0]
    ax.axhspan(lo, hi, color="tab:green", alpha=0.2, label=f"band [{lo:.3g}, {hi:.3g}]")
    ax.plot(t, v, color="tab:blue", label="NEES")
    inside = float(np.mean((v >= lo) & (v <= hi)))
    ax.set_title(f"{100 * inside:.1f}% inside the band")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("NEES")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def plot_evaluation(
    ref: Trajectory, est_aligned: Trajectory, errors: np.ndarray, path: PathLike
) -> PathLike:
    """The `msjax eval` figure: top view of reference and aligned estimate, and ATE against time.

    Args:
        ref: associated reference (n poses).
        est_aligned: the aligned estimate (n poses).
        errors: (n,) per-pose ATE, metres.
        path: the PNG to write.

    Returns:
        `path`.
    """
    p_ref = _positions(ref, "ref")
    e = np.asarray(errors, dtype=np.float64)
    if e.shape != (p_ref.shape[0],):
        raise ValueError(
            f"plot_evaluation: errors have shape {e.shape}, ref has {p_ref.shape[0]} poses"
        )
    fig, axes = _figure(1, 2, size=(11.0, 4.5))
    _top_view(axes[0, 0], {"reference": ref, "estimate": est_aligned}, "reference")
    axes[0, 0].set_title("top view (aligned)")
    t = np.asarray(ref.timestamps, dtype=np.float64)
    ax = axes[0, 1]
    ax.plot(t - t[0], e, color="tab:red")
    ax.axhline(float(np.sqrt(np.mean(e * e))), color="k", linestyle=":", label="RMSE")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ATE (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def plot_top_view_panels(
    panels: Mapping[str, Mapping[str, Trajectory]],
    path: PathLike,
    *,
    reference: Trajectory | None = None,
    title: str | None = None,
) -> PathLike:
    """Top views side by side, one panel per group (e.g. per camera configuration: its INS, VO
    and EKF), each with the reference drawn dashed black (the thesis's per-sequence figure).

    Args:
        panels: by panel title, trajectories by name, in one world frame (metres).
        path: the PNG to write.
        reference: the ground truth, drawn in every panel (None: none).
        title: the figure's title.

    Returns:
        `path`.
    """
    if not panels or not all(panels.values()):
        raise ValueError("plot_top_view_panels: panels is empty or has an empty panel")
    cols = min(len(panels), 3)
    rows = -(-len(panels) // cols)
    fig, axes = _figure(rows, cols, size=(4.2 * cols, 3.8 * rows))
    for k, (name, trajs) in enumerate(panels.items()):
        ax = axes[k // cols, k % cols]
        ref = {} if reference is None else {"ground truth": reference}
        _top_view(ax, {**ref, **trajs}, None if reference is None else "ground truth")
        ax.set_title(name)
    for k in range(len(panels), rows * cols):
        axes[k // cols, k % cols].set_axis_off()
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_error_against_time(
    ref: Trajectory, groups: Mapping[str, Mapping[str, Trajectory]], path: PathLike,
    *, title: str | None = None,
) -> PathLike:  # fmt: skip
    """Position error norm `|p_est - p_ref|` against time: one panel per group (e.g. "VO",
    "EKF"), one line per estimate in it (e.g. per camera configuration, the thesis's error
    per modality).

    Args:
        ref: reference trajectory (n poses).
        groups: by panel title, estimates by name associated with `ref` (n poses each).
        path: the PNG to write.
        title: the figure's title.

    Returns:
        `path`.
    """
    p_ref = _positions(ref, "ref")
    if not groups or not all(groups.values()):
        raise ValueError("plot_error_against_time: groups is empty or has an empty group")
    t = np.asarray(ref.timestamps, dtype=np.float64)
    t = t - t[0]
    fig, axes = _figure(len(groups), 1, size=(7.0, 2.8 * len(groups) + 0.6))
    for k, (group, ests) in enumerate(groups.items()):
        ax = axes[k, 0]
        for name, est in ests.items():
            p = _positions(est, f"estimate {name!r}")
            if p.shape != p_ref.shape:
                raise ValueError(f"plot_error_against_time: estimate {name!r} has "
                                 f"{p.shape[0]} poses, ref {p_ref.shape[0]}")  # fmt: skip
            ax.plot(t, np.linalg.norm(p - p_ref, axis=-1), label=name)
        ax.set_ylabel(f"{group} position error (m)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    axes[-1, 0].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)

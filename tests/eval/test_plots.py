"""msjax.eval.plots: each figure is written as a valid PNG of plausible size; empty input raises."""

import numpy as np
import pytest

from msjax.data.sequence import Trajectory
from msjax.eval import plots

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _traj(rng, n=50, shift=0.0):
    t = np.arange(n) * 0.1
    p = np.cumsum(rng.normal(size=(n, 3)), axis=0) + shift
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return Trajectory(t, p, q)


def _check_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    # A 700x500 px figure with lines, axes and text compresses to tens of kB; a blank or broken
    # canvas would be a few kB at most.
    assert 10_000 < len(data) < 2_000_000


def test_plots_write_pngs(tmp_path, rng):
    ref, est = _traj(rng), _traj(rng, shift=0.5)
    out = plots.plot_top_view({"gt": ref, "vo": est}, tmp_path / "top.png", reference="gt")
    assert out == tmp_path / "top.png"
    _check_png(out)
    _check_png(plots.plot_axis_errors(ref, {"vo": est}, tmp_path / "axes.png"))
    d = np.linspace(0, 10, 50)
    _check_png(plots.plot_drift(d, {"vo": 0.01 * d, "ins": 0.1 * d**2}, tmp_path / "drift.png"))
    nees = rng.chisquare(3, size=50)
    _check_png(plots.plot_nees(ref.timestamps, nees, (2.0, 4.0), tmp_path / "nees.png"))
    err = np.linalg.norm(est.positions - ref.positions, axis=1)
    _check_png(plots.plot_evaluation(ref, est, err, tmp_path / "eval.png"))


def test_plots_reject_empty_input(tmp_path, rng):
    ref = _traj(rng)
    empty = Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="trajectories is empty"):
        plots.plot_top_view({}, tmp_path / "a.png")
    with pytest.raises(ValueError, match="non-empty trajectory"):
        plots.plot_top_view({"x": empty}, tmp_path / "a.png")
    with pytest.raises(ValueError, match="not among"):
        plots.plot_top_view({"x": ref}, tmp_path / "a.png", reference="gt")
    with pytest.raises(ValueError, match="est_by_name is empty"):
        plots.plot_axis_errors(ref, {}, tmp_path / "b.png")
    with pytest.raises(ValueError, match="distance"):
        plots.plot_drift(np.zeros(0), {"x": np.zeros(0)}, tmp_path / "c.png")
    with pytest.raises(ValueError, match="error_by_name is empty"):
        plots.plot_drift(np.ones(3), {}, tmp_path / "c.png")
    with pytest.raises(ValueError, match="times"):
        plots.plot_nees(np.zeros(0), np.zeros(0), (1.0, 2.0), tmp_path / "d.png")
    with pytest.raises(ValueError, match="lower <= upper"):
        plots.plot_nees(np.ones(3), np.ones(3), (2.0, 1.0), tmp_path / "d.png")
    assert not any(tmp_path.iterdir())  # nothing written on bad input

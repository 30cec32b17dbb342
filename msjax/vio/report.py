"""Reporting of a `msjax.vio.pipeline.run_sequence` result: JSON summary, table, files.

`summary` keeps the JSON part (`{"sequence", "seed", "frames", "results"}`), `format_table`
prints it as the table of `msjax run`, and `write_outputs` writes TUM trajectories, PNG plots
and `summary.json`.
"""

from collections.abc import Mapping
from typing import Any

from msjax.data.sequence import Trajectory
from msjax.vio.pipeline import METHODS

SUMMARY_KEYS = ("sequence", "seed", "frames", "results")
"""The JSON-able part of `run_sequence`'s result (the `msjax run` summary)."""


def summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """`{"sequence", "seed", "frames", "results"}` of a `run_sequence` result (plain JSON)."""
    return {k: result[k] for k in SUMMARY_KEYS}


def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _used(entry: Mapping[str, Any]) -> str:
    """"measured/pairs" of each modality slot of a VO or EKF entry ("-" for INS)."""
    slots = (entry.get("counts") or {}).get("slots")
    if not slots:
        return "-"
    return "+".join(f"{slot['measured']}/{slot['pairs']}" for slot in slots)


def format_table(result: Mapping[str, Any]) -> str:
    """One text table: rows configuration x method; ATE RMSE, RPE, drift %, VO pairs used, status.

    "VO used" is, per modality, how many frame pairs gave a VO measurement out of all pairs
    (the EKF row repeats its configuration's VO count; gating is in the JSON counts).
    """
    head = ("config", "method", "ATE rmse (m)", "RPE (m/frame)", "RPE (deg/frame)", "drift %",
            "VO used", "status")  # fmt: skip
    rows = []
    for config, by_method in result["results"].items():
        for method in METHODS:
            r = by_method[method]
            rpe = r.get("rpe") or {}
            used = "-" if method == "ins" else _used(by_method["vo"])
            rows.append((
                config, method, _cell(r["ate"] and r["ate"]["rmse"], ".4f"),
                _cell(rpe.get("translation", {}).get("rmse"), ".5f"),
                _cell(rpe.get("rotation_deg", {}).get("rmse"), ".4f"),
                _cell(r.get("drift_percent"), ".2f"), used, r["status"],
            ))  # fmt: skip
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h)
              for i, h in enumerate(head)]  # fmt: skip

    def line(cells):
        return "  ".join(
            c.ljust(w) if i in (0, 1, 7) else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    title = f"{result['sequence']} (seed {result['seed']}, {result['frames']} frames)"
    return "\n".join([title, line(head), line(["-" * w for w in widths]), *map(line, rows)])


def write_outputs(result: Mapping[str, Any], out_dir: str, *, json_path: str | None = None):
    """TUM trajectories, PNG plots and `summary.json` of a `run_sequence` result.

    Writes into `out_dir` (created): `groundtruth.tum`, `ins.tum`, `<config>_vo.tum`,
    `<config>_ekf.tum` (`msjax.data.tum`), `<config>_top_view.png` (all methods vs ground
    truth), `<config>_errors.png` (per-axis position error against time), `top_view.png`
    (the EKF of every configuration), `summary.json` (and a copy at `json_path`).

    Returns:
        The list of written paths.
    """
    import json
    import os

    from msjax.data import tum
    from msjax.eval import plots

    os.makedirs(out_dir, exist_ok=True)
    written = []
    gt = result["groundtruth"]

    def tum_out(name: str, traj: Trajectory) -> None:
        path = os.path.join(out_dir, f"{name}.tum")
        tum.write_tum(path, traj.to_numpy())
        written.append(path)

    tum_out("groundtruth", gt)
    ekfs = {}
    for config, trajs in result["trajectories"].items():
        if "ins" in trajs and not any(p.endswith("ins.tum") for p in written):
            tum_out("ins", trajs["ins"])
        for method in ("vo", "ekf"):
            if method in trajs:
                tum_out(f"{config}_{method}", trajs[method])
        if "ekf" in trajs:
            ekfs[f"{config} ekf"] = trajs["ekf"]
        ests = {m: trajs[m] for m in METHODS if m in trajs}
        path = os.path.join(out_dir, f"{config}_top_view.png")
        plots.plot_top_view({"ground truth": gt, **ests}, path, reference="ground truth")
        written.append(path)
        path = os.path.join(out_dir, f"{config}_errors.png")
        plots.plot_axis_errors(gt, ests, path)
        written.append(path)
    if ekfs:
        path = os.path.join(out_dir, "top_view.png")
        plots.plot_top_view({"ground truth": gt, **ekfs}, path, reference="ground truth")
        written.append(path)
    text = json.dumps(summary(result), indent=2, allow_nan=False)
    for path in [os.path.join(out_dir, "summary.json")] + ([json_path] if json_path else []):
        parent = os.path.dirname(os.path.abspath(path))
        os.makedirs(parent, exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(text + "\n")
        written.append(path)
    return written

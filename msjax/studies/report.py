"""Reporting of a `msjax.vio.pipeline.run_sequence` result: JSON summary, table, files.

`summary` keeps the JSON part (`{"sequence", "seed", "frames", "results"}`), `format_table`
prints it as the table of `msjax run`, and `write_outputs` writes TUM trajectories, PNG plots
and `summary.json` (each file atomically, `msjax.files`).

A VO or EKF entry that the pipeline scored `"ok"` but that used no measurement at all (VO:
no frame pair measured in any modality slot; EKF: no VO measurement accepted, so it is the
INS alone) says so: its status becomes `NO_MEASUREMENTS` in the summary and the table
(`entry_status`), and `any_measured` is False when no configuration has a VO or EKF estimate
from a measurement (then `msjax run` exits with code 1).

A sequence without IMU or ground truth (`msjax.vio.pipeline`'s module note) gives entries whose
status says why they are empty: `ABSENT_NO_IMU` / `ABSENT_NO_START` (INS, EKF: not run) and
`UNSCORED` (a VO estimate without ground truth to score it against). Neither is a failure: an
`UNSCORED` VO entry that measured pairs counts as an estimate for `any_measured`; the table
prints "-" for the missing metrics and the status in full, the files omit what does not exist
(no `groundtruth.tum` without ground truth, no `ins.tum` / `<config>_ekf.tum` without IMU).
"""

import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from msjax.data.sequence import Trajectory
from msjax.vio.pipeline import ABSENT_NO_IMU, ABSENT_NO_START, METHODS, UNSCORED

SUMMARY_KEYS = ("sequence", "seed", "frames", "results")
"""The JSON-able part of `run_sequence`'s result (the `msjax run` summary)."""
PARAMS_FILE = "params.eqx"
"""The file of `write_outputs` holding the run's filter parameters (`msjax.vio.params.save`)."""

NO_MEASUREMENTS = "no measurements"
"""Status of a VO / EKF entry that used no VO measurement (it is not an estimate from VO)."""

ESTIMATED = ("ok", UNSCORED)
"""Statuses of an entry that is an estimate (scored, or computed without ground truth)."""


def kind(method: str) -> str:
    """"ins", "vo" or "ekf": what a result's method is (a learned method `M` is a VO, `M+ekf`
    an EKF; `msjax.vio.pipeline.run_sequence(learned=...)`)."""
    if method in METHODS:
        return method
    return "ekf" if method.endswith("+ekf") else "vo"


def _measured(method: str, entry: Mapping[str, Any]) -> int | None:
    """VO measurements a VO entry made / an EKF entry accepted (None: no counts recorded)."""
    counts = entry.get("counts") or {}
    method = kind(method)
    if method == "vo" and counts.get("slots") is not None:
        return sum(int(slot["measured"]) for slot in counts["slots"])
    if method == "ekf" and counts.get("used") is not None:
        return sum(int(u) for u in counts["used"])
    return None


def entry_status(method: str, entry: Mapping[str, Any]) -> str:
    """The reported status of one method's entry: the pipeline's, or `NO_MEASUREMENTS` for an
    estimated (`ESTIMATED`) VO or EKF entry whose counts show that it used no measurement."""
    status = entry["status"]
    if status in ESTIMATED and kind(method) in ("vo", "ekf") and _measured(method, entry) == 0:
        return NO_MEASUREMENTS
    return status


def summary(result: Mapping[str, Any]) -> dict[str, Any]:
    """`{"sequence", "seed", "frames", "results"}` of a `run_sequence` result (plain JSON),
    each entry's status as `entry_status` reports it."""
    out = {k: result[k] for k in SUMMARY_KEYS}
    out["results"] = {
        config: {m: {**e, "status": entry_status(m, e)} for m, e in by_method.items()}
        for config, by_method in result["results"].items()
    }
    if result.get("init"):  # self-initialised starts (no ground truth)
        out["init"] = result["init"]
    if result.get("input"):  # what reading the input did (a bag's time policy)
        out["input"] = result["input"]
    return out


def any_measured(result: Mapping[str, Any]) -> bool:
    """Whether some configuration has a VO or EKF estimate (`ESTIMATED`: "ok", or `UNSCORED`
    without ground truth) from measurements."""
    return any(
        entry_status(m, by_method[m]) in ESTIMATED
        for by_method in result["results"].values()
        for m in ("vo", "ekf")
        if m in by_method
    )


def summary_json(result: Mapping[str, Any]) -> str:
    """The text of `summary.json`: `summary(result)` with the msjax marker
    (`msjax.files.mark_json`), indented, strict JSON (no NaN)."""
    from msjax import files

    return json.dumps(files.mark_json(summary(result), "run"), indent=2, allow_nan=False) + "\n"


def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def _used(entry: Mapping[str, Any]) -> str:
    """The "measured/pairs" of each modality slot of a VO or EKF entry ("-" for INS)."""
    slots = (entry.get("counts") or {}).get("slots")
    if not slots:
        return "-"
    return "+".join(f"{slot['measured']}/{slot['pairs']}" for slot in slots)


def format_table(result: Mapping[str, Any]) -> str:
    """One text table: rows configuration x method; ATE RMSE, RPE, drift %, VO pairs used, status.

    "VO used" is, per modality, how many frame pairs gave a VO measurement out of all pairs
    (the EKF row repeats its configuration's VO count, a learned method's `M+ekf` row its `M`
    row's count, "-" when the EKF is absent; gating is in the JSON counts). Rows follow the
    result's methods: ins, vo, ekf, then the learned methods' `M` and `M+ekf`. After the
    table, when `result["timing"]` has them, one line of the VO's frame pairs per second
    (front-end + back-end, `run_sequence`'s `frames_per_second`) per configuration.
    """
    head = ("config", "method", "ATE rmse (m)", "RPE (m/frame)", "RPE (deg/frame)", "drift %",
            "VO used", "status")  # fmt: skip
    rows = []
    for config, by_method in result["results"].items():
        order = [m for m in METHODS if m in by_method] + [m for m in by_method
                                                          if m not in METHODS]  # fmt: skip
        for method in order:
            r = by_method[method]
            rpe = r.get("rpe") or {}
            absent = r["status"] in (ABSENT_NO_IMU, ABSENT_NO_START)
            source = method.removesuffix("+ekf") if method.endswith("+ekf") else (
                "vo" if method == "ekf" else method)  # the row whose VO counts it shows
            used = "-" if method == "ins" or absent else _used(by_method.get(source, {}))
            rows.append((
                config, method, _cell(r["ate"] and r["ate"]["rmse"], ".4f"),
                _cell(rpe.get("translation", {}).get("rmse"), ".5f"),
                _cell(rpe.get("rotation_deg", {}).get("rmse"), ".4f"),
                _cell(r.get("drift_percent"), ".2f"), used, entry_status(method, r),
            ))  # fmt: skip
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h)
              for i, h in enumerate(head)]  # fmt: skip

    def line(cells):
        return "  ".join(
            c.ljust(w) if i in (0, 1, 7) else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    title = f"{result['sequence']} (seed {result['seed']}, {result['frames']} frames)"
    table = [title, line(head), line(["-" * w for w in widths]), *map(line, rows)]
    timing = result.get("timing") or {}
    fps = [f"{c} {t['frames_per_second']:.2f}" for c, t in timing.items()
           if t.get("frames_per_second") is not None]  # fmt: skip
    if fps:
        table.append("VO frame pairs per second (front-end + back-end, compilation included): "
                     + ", ".join(fps))  # fmt: skip
    for config, init in (result.get("init") or {}).items():
        table.append(f"{config}: {_init_line(init)}")
    return "\n".join(table)


def _init_line(init: Mapping[str, Any]) -> str:
    """How a run without ground truth found its start (`msjax.vio.selfinit`)."""
    if "error" in init:
        return f"no start state: {init['error']}"
    misfit = init.get("gravity_misfit")
    check = "" if misfit is None else f", |g| misfit {misfit:.3f} m/s²"
    speed = float(np.linalg.norm(init["velocity"]))
    return (f"self-initialised ({init['method']}, {init['frames']} frames{check}): "
            f"speed {speed:.2f} m/s")


def write_outputs(result: Mapping[str, Any], out_dir, *, json_path=None):
    """TUM trajectories, PNG plots and `summary.json` of a `run_sequence` result.

    Each file is written atomically (`msjax.files.atomic_path`); the folder as a whole is the
    caller's (`msjax run` fills a `msjax.files.atomic_dir`). Writes into `out_dir` (created):
    `groundtruth.tum`, `ins.tum` (`<config>_ins.tum` of a self-initialised run, whose INS
    starts per configuration), `<config>_vo.tum`,
    `<config>_ekf.tum` (`msjax.data.tum`), `<config>_top_view.png` (all methods vs ground
    truth), `<config>_errors.png` (per-axis position error against time), `top_view.png`
    (the EKF of every configuration), `PARAMS_FILE` (the filter's `VioParams`, when the run
    had an IMU; `msjax.vio.params.load`), `summary.json` (and a copy at `json_path`). Without
    ground truth (`result["groundtruth"]` None) there is no `groundtruth.tum` and no
    `<config>_errors.png`, and the top views show the estimates alone; without EKF
    trajectories (no IMU) `top_view.png` shows every configuration's VO.

    Returns:
        The list of written paths.
    """
    import os

    from msjax import files
    from msjax.data import tum
    from msjax.eval import plots

    os.makedirs(out_dir, exist_ok=True)
    written = []
    gt = result["groundtruth"]

    def tum_out(name: str, traj: Trajectory) -> None:
        path = os.path.join(out_dir, f"{name}.tum")
        with files.atomic_path(path) as tmp:
            tum.write_tum(tmp, traj.to_numpy())
        written.append(path)

    def plot_out(path: str, plot, *args, **kwargs) -> None:
        with files.atomic_path(path) as tmp:
            plot(*args, tmp, **kwargs)
        written.append(path)

    if gt is not None:
        tum_out("groundtruth", gt)
    ref = {} if gt is None else {"ground truth": gt}
    reference = None if gt is None else "ground truth"
    ekfs, vos = {}, {}
    for config, trajs in result["trajectories"].items():
        if "ins" in trajs and config in (result.get("init") or {}):
            tum_out(f"{config}_ins", trajs["ins"])  # each configuration's own start
        elif "ins" in trajs and not any(p.endswith("ins.tum") for p in written):
            tum_out("ins", trajs["ins"])
        for method in trajs:  # vo, ekf and the learned methods' M, M+ekf
            if method != "ins":
                tum_out(f"{config}_{method}", trajs[method])
        if "ekf" in trajs:
            ekfs[f"{config} ekf"] = trajs["ekf"]
        if "vo" in trajs:
            vos[f"{config} vo"] = trajs["vo"]
        ests = dict(trajs)
        if not ests:
            continue
        plot_out(os.path.join(out_dir, f"{config}_top_view.png"), plots.plot_top_view,
                 {**ref, **ests}, reference=reference)  # fmt: skip
        if gt is not None:
            plot_out(os.path.join(out_dir, f"{config}_errors.png"), plots.plot_axis_errors, gt,
                     ests)  # fmt: skip
    if ekfs or vos:
        plot_out(os.path.join(out_dir, "top_view.png"), plots.plot_top_view,
                 {**ref, **(ekfs or vos)}, reference=reference)  # fmt: skip
    if result.get("params") is not None:  # the filter's parameters, for `msjax run --params`
        from msjax.vio import params as vio_params

        written.append(str(vio_params.save(os.path.join(out_dir, PARAMS_FILE), result["params"])))
    text = summary_json(result)
    for path in [os.path.join(out_dir, "summary.json")] + ([json_path] if json_path else []):
        files.atomic_write(path, text)
        written.append(path)
    return written

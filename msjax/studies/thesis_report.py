"""The report of `msjax study thesis` (`msjax.studies.thesis`): `results.json` and `report.md`.

`results(plan, summaries, failed, ...)` gathers the finished sequences' summaries and the
per-class means; `markdown(results)` writes them as the report: the plan and wall times, one
overview table (the ATE of every configuration and method per class), with learned methods a
table of the held-out trajectory 4 alone (the learned methods trained on trajectories 1-3),
then per class (interference x round, e.g. `none-empty`) a table of every configuration and
method, each cell the mean over the class's finished sequences of ATE RMSE (m, SE(3)-aligned),
RPE per frame (m, deg) and drift (% of distance), and the class's figures (top view and error
against time per sequence).
"""

import math
from collections.abc import Mapping, Sequence
from typing import Any

from msjax.data import synthetic
from msjax.studies.report import ESTIMATED, NO_MEASUREMENTS, entry_status
from msjax.vio.pipeline import LEARNED_CONFIG, METHODS

CLASSES = tuple(f"{c}-{r}" for r in synthetic.ROUNDS for c in synthetic.INTERFERENCE)
"""The grid's classes (interference x round), in the thesis's order."""
HELD_OUT = "traj4"
"""The trajectory the learned methods did not train on (`msjax.studies.learned`)."""
METRICS = ("ate_rmse_m", "rpe_translation_m", "rpe_rotation_deg", "drift_percent")
"""The per-class means of every configuration and method."""


def class_of(name: str) -> str:
    """`"none-empty"` for `traj1-none-empty`."""
    _, cls, rnd = synthetic.parse_name(name)
    return f"{cls}-{rnd}"


def _metrics(entry: Mapping[str, Any]) -> dict[str, float | None]:
    rpe = entry.get("rpe") or {}
    ate = entry.get("ate") or {}
    return {
        "ate_rmse_m": ate.get("rmse"),
        "rpe_translation_m": (rpe.get("translation") or {}).get("rmse"),
        "rpe_rotation_deg": (rpe.get("rotation_deg") or {}).get("rmse"),
        "drift_percent": entry.get("drift_percent"),
    }


def methods_of(plan_configs: Sequence[str], learned: Sequence[str]) -> list[tuple[str, str]]:
    """The (configuration, method) rows of a plan: ins, vo, ekf per configuration, and each
    learned method's `M` and `M+ekf` in `LEARNED_CONFIG`."""
    rows = []
    for config in plan_configs:
        rows += [(config, m) for m in METHODS]
        if config == LEARNED_CONFIG:
            rows += [(config, f"{m}{s}") for m in learned for s in ("", "+ekf")]
    return rows


def class_means(summaries: Mapping[str, Any], rows: Sequence[tuple[str, str]]) -> dict:
    """`{class: {"sequences": [...], "means": {config: {method: {metric: mean or None, "n":
    scored sequences, "not_ok": [(sequence, status)]}}}}}` over each class's finished sequences.

    The means are over the entries that are estimates (`ESTIMATED`, and `NO_MEASUREMENTS`: a VO
    or EKF that measured nothing, i.e. the INS, which is what that method gave); a failed or
    absent entry adds no number and is listed in `not_ok` (as is `NO_MEASUREMENTS`)."""
    out: dict[str, Any] = {}
    for cls in CLASSES:
        names = [n for n in summaries if class_of(n) == cls]
        if not names:
            continue
        block: dict[str, Any] = {}
        for config, method in rows:
            values: dict[str, list[float]] = {k: [] for k in METRICS}
            not_ok = []
            for name in names:
                entry = summaries[name]["results"].get(config, {}).get(method)
                if entry is None:
                    not_ok.append((name, "absent"))
                    continue
                status = entry_status(method, entry)
                if status not in ESTIMATED:
                    not_ok.append((name, status))
                if status not in (*ESTIMATED, NO_MEASUREMENTS):  # failed, absent: no numbers
                    continue
                for k, v in _metrics(entry).items():
                    if v is not None and math.isfinite(v):
                        values[k].append(float(v))
            cell: dict[str, Any] = {k: (sum(v) / len(v) if v else None)
                                    for k, v in values.items()}  # fmt: skip
            cell["n"] = len(values["ate_rmse_m"])
            cell["not_ok"] = not_ok
            block.setdefault(config, {})[method] = cell
        out[cls] = {"sequences": names, "means": block}
    return out


def results(
    plan: Any,
    summaries: Mapping[str, Any],
    failed: Mapping[str, str],
    *,
    weights: Mapping[str, str],
    reused: Sequence[str],
    wall_s: float,
) -> dict[str, Any]:
    """The content of `results.json`: the plan, the weights' SHA-256, which sequences were
    reused / failed, this invocation's wall time, the worker seconds of all finished sequences
    (rendering, running, files; whichever invocation ran them), each sequence's summary and
    the class means."""
    rows = methods_of(plan.configs, plan.methods)
    return {
        "plan": plan.as_dict(),
        "weights_sha256": dict(weights),
        "finished": list(summaries),
        "reused": list(reused),
        "failed": dict(failed),
        "missing": [n for n in plan.sequences if n not in summaries and n not in failed],
        "wall_s": wall_s,
        "sequence_s": {part: sum(float((s.get("wall_s") or {}).get(part, 0.0))
                                 for s in summaries.values())
                       for part in ("render", "run", "files")},  # fmt: skip
        "classes": class_means(summaries, rows),
        "sequences": dict(summaries),
    }


def sequence_line(summary: Mapping[str, Any]) -> str:
    """One progress line: wall times, and the EKF ATE of each configuration."""
    wall = summary.get("wall_s") or {}
    ates = []
    for config, by_method in summary["results"].items():
        for method in by_method:
            if method == "ekf" or method.endswith("+ekf"):
                ate = by_method[method].get("ate") or {}
                label = config if method == "ekf" else method
                ates.append(f"{label} {ate['rmse']:.3f}" if "rmse" in ate else f"{label} -")
    return (f"render {wall.get('render', 0):.0f} s, run {wall.get('run', 0):.0f} s; "
            f"EKF ATE (m) {', '.join(ates)}")  # fmt: skip


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
            *("| " + " | ".join(r) + " |" for r in rows)]  # fmt: skip


def markdown(res: Mapping[str, Any]) -> str:
    """`report.md` of a study's `results` (module docstring)."""
    plan = res["plan"]
    classes = res["classes"]
    rows = methods_of(plan["configs"], plan["methods"])
    w, h = plan["resolution"]
    lines = [
        "# msjax study thesis",
        "",
        f"{len(res['finished'])} of {len(plan['sequences'])} sequences finished "
        f"({len(res['reused'])} reused from an earlier invocation"
        + (f", {len(res['failed'])} failed" if res["failed"] else "")
        + (f", {len(res['missing'])} not run yet" if res["missing"] else "") + "). "
        f"{plan['duration']:g} s each at {w}x{h}, world seed {plan['seed']}; configurations "
        f"{', '.join(plan['configs'])}; methods classical"
        + "".join(f", {m}" for m in plan["methods"]) + ". "
        f"This invocation: {res['wall_s']:.0f} s wall time; the finished sequences took "
        f"{sum(res['sequence_s'].values()):.0f} s of worker time (rendering "
        f"{res['sequence_s']['render']:.0f} s).",
        "",
        "Each cell is the mean over a class's finished sequences (trajectories 1-4) of the ATE "
        "RMSE (m, after an SE(3) alignment), the RPE per frame pair (m and deg, RMSE) and the "
        "drift (final position error, % of the distance travelled). `results.json` holds every "
        "sequence's full summary; `sequences/<name>/` its TUM trajectories and figures.",
        "",
    ]
    if res["failed"]:
        lines += ["## Failed sequences", ""]
        lines += [f"- {n}: {e}" for n, e in res["failed"].items()] + [""]
    if classes:
        lines += ["## ATE RMSE (m) per class", ""]
        body = []
        for config, method in rows:
            cells = []
            for cls in CLASSES:
                if cls in classes:
                    cells.append(_fmt(classes[cls]["means"][config][method]["ate_rmse_m"],
                                      ".3f"))  # fmt: skip
            body.append([config, method, *cells])
        lines += _table(["config", "method", *(c for c in CLASSES if c in classes)], body)
        lines.append("")
    held_out = [n for n in res["finished"] if n.startswith(HELD_OUT)]
    if plan["methods"] and held_out:
        lines += [
            f"## Held out: {HELD_OUT}", "",
            f"The learned methods trained on trajectories 1-3 of every class "
            f"(`msjax.studies.learned`), so only {HELD_OUT} is new to them. ATE RMSE (m) there:",
            "",
        ]  # fmt: skip
        body = []
        for config, method in rows:
            if config == LEARNED_CONFIG:
                cells = []
                for n in held_out:
                    entry = res["sequences"][n]["results"][config].get(method) or {}
                    cells.append(_fmt((entry.get("ate") or {}).get("rmse"), ".3f"))
                body.append([config, method, *cells])
        lines += _table(["config", "method", *(class_of(n) for n in held_out)], body) + [""]
    for cls in CLASSES:
        if cls not in classes:
            continue
        block = classes[cls]
        lines += [f"## {cls}", "", f"Sequences: {', '.join(block['sequences'])}.", ""]
        body, notes = [], []
        for config, method in rows:
            cell = block["means"][config][method]
            body.append([config, method, _fmt(cell["ate_rmse_m"], ".4f"),
                         _fmt(cell["rpe_translation_m"], ".5f"),
                         _fmt(cell["rpe_rotation_deg"], ".4f"),
                         _fmt(cell["drift_percent"], ".2f"), str(cell["n"])])  # fmt: skip
            for name, status in cell["not_ok"]:
                notes.append(f"- {name} {config} {method}: {status}")
        lines += _table(["config", "method", "ATE (m)", "RPE (m/frame)", "RPE (deg/frame)",
                         "drift %", "n"], body)  # fmt: skip
        lines.append("")
        if notes:
            lines += ["Entries that are not a scored estimate:", "", *notes, ""]
        for name in block["sequences"]:
            lines += [f"![{name}: top view](sequences/{name}/top_view.png)",
                      f"![{name}: position error against time](sequences/{name}/errors.png)",
                      ""]  # fmt: skip
    return "\n".join(lines)


__all__ = ["CLASSES", "HELD_OUT", "METRICS", "class_means", "class_of", "markdown", "methods_of",
           "results", "sequence_line"]  # fmt: skip

"""Grid study: every synthetic grid sequence x every camera configuration through `run_sequence`.

The thesis's comparison (DESIGN.md §7, §8): 4 trajectories x 4 interference classes (`none`,
`visible`, `thermal`, `both`) x 2 rounds (`empty`, `objects`) = 32 sequences, each run through
INS alone, VO alone and the EKF for the configurations visible, thermal, multispectral, fourway
and union (`msjax.vio.pipeline`). Prints a markdown table of the ATE RMSE (m, SE(3)-aligned)
per configuration and method, averaged over the four trajectories of each class and round, and
checks issue 5's acceptance:

1. every configuration runs to the end (status ok for INS, VO and EKF) on every sequence; a VO
   and EKF that ran but were given no VO measurement (`msjax.studies.report.NO_MEASUREMENTS`, e.g. a
   VO that reported `inconsistent_with_gyro` for every pair) ran to the end and say so;
2. on `*-none-*` sequences, EKF ATE < min(VO ATE, INS ATE) (per sequence and configuration);
   where the configuration's VO measured no pair at all (its status counts say why, e.g.
   `inconsistent_with_gyro`, `msjax.vio.visual.GYRO_CONSISTENCY`), the EKF must fall back to the
   INS: EKF ATE <= INS ATE (they are then the same integration; such cases are listed);
3. `union` (EKF) is never worse than the best single modality (visible, thermal EKF) by more
   than 10% on any class (mean over the class's sequences).

    python benchmarks/grid.py [--quick] [--duration S] [--resolution WxH] [--sequences a,b]
        [--seed K] [--out NAME]

Sequences run in an order that covers every class early (traj1 of every class first); the JSON
(`benchmarks/results/grid.json`; `--out NAME`: `benchmarks/results/NAME.json`, e.g. for another
world `--seed`, so the committed seed-0 study stays) is rewritten after each sequence, so an
interrupted study keeps what it finished. Rendered frames are cached (`MSJAX_CACHE`), so a rerun
skips rendering.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.data import synthetic  # noqa: E402
from msjax.studies import report  # noqa: E402
from msjax.vio import pipeline  # noqa: E402

SINGLE = ("visible", "thermal")
"""The single modalities `union` is compared with (check 3)."""


def _order(names):
    by_traj = sorted(names, key=lambda n: (int(n.split("-")[0][4:]), synthetic.GRID.index(n)))
    return by_traj


def _class_of(name: str) -> str:
    _, cls, rnd = synthetic.parse_name(name)
    return f"{cls}-{rnd}"


def _ate(entry) -> float | None:
    return None if entry.get("ate") is None else float(entry["ate"]["rmse"])


def table(per_sequence: dict) -> str:
    """Markdown: rows config/method, columns class-round, cells the mean ATE (m) (n runs)."""
    classes = [f"{c}-{r}" for r in synthetic.ROUNDS for c in synthetic.INTERFERENCE]
    classes = [c for c in classes if any(_class_of(s) == c for s in per_sequence)]
    lines = ["| config | method | " + " | ".join(classes) + " |",
             "|---|---|" + "---|" * len(classes)]  # fmt: skip
    for config in pipeline.CONFIGS:
        for method in pipeline.METHODS:
            cells = []
            for cls in classes:
                vals = [_ate(r["results"][config][method]) for s, r in per_sequence.items()
                        if _class_of(s) == cls and config in r["results"]]  # fmt: skip
                good = [v for v in vals if v is not None]
                cell = f"{np.mean(good):.3f}" if good else "-"
                if len(good) < len(vals):
                    cell += f" ({len(vals) - len(good)} failed)"
                cells.append(cell)
            lines.append(f"| {config} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _measured(res: dict) -> int:
    """VO pairs measured over the slots of one configuration's result (0 when unknown)."""
    slots = (res["vo"].get("counts") or {}).get("slots", [])
    return sum(int(slot.get("measured", 0)) for slot in slots)


def checks(per_sequence: dict) -> dict:
    """The three acceptance checks (module docstring), with the offending cases listed."""
    not_ok = [(s, c, m, r["results"][c][m]["status"]) for s, r in per_sequence.items()
              for c in r["results"] for m in pipeline.METHODS
              if r["results"][c][m]["status"] not in ("ok", report.NO_MEASUREMENTS)]  # fmt: skip
    ekf_not_best, fell_back = [], []
    for s, r in per_sequence.items():
        if _class_of(s).startswith("none-"):
            for c, res in r["results"].items():
                e, v, i = (_ate(res[m]) for m in ("ekf", "vo", "ins"))
                if None in (e, v, i):
                    ekf_not_best.append((s, c, e, v, i))
                elif _measured(res) == 0:  # the VO said it sees nothing: the EKF is the INS
                    fell_back.append((s, c, e, i))
                    if not e <= i:  # type: ignore[operator]
                        ekf_not_best.append((s, c, e, v, i))
                elif not e < min(v, i):  # type: ignore[operator]
                    ekf_not_best.append((s, c, e, v, i))
    union_worse = []
    for cls in sorted({_class_of(s) for s in per_sequence}):
        runs = [r for s, r in per_sequence.items() if _class_of(s) == cls]

        def mean_ekf(config, runs=runs):
            vals = [_ate(r["results"][config]["ekf"]) for r in runs if config in r["results"]]
            return None if not vals or None in vals else float(np.mean(vals))

        union = mean_ekf("union")
        singles = [v for v in (mean_ekf(c) for c in SINGLE) if v is not None]
        if union is None or not singles or union > 1.1 * min(singles):
            union_worse.append((cls, union, min(singles) if singles else None))
    return {
        "all_finish": {"pass": not not_ok, "failures": not_ok},
        "ekf_beats_vo_and_ins_on_none": {
            "pass": not ekf_not_best,
            "failures": ekf_not_best,
            "fell_back_to_ins": fell_back,
        },
        "union_within_10pct_of_best_single": {"pass": not union_worse, "failures": union_worse},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 sequences, 1 s each")
    parser.add_argument("--duration", type=float, default=6.0, help="seconds per sequence (6)")
    parser.add_argument("--resolution", default="640x480", help="visible WxH (640x480)")
    parser.add_argument("--sequences", default=None, help="comma list (default: all 32)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="grid",
                        help="results name: benchmarks/results/<OUT>.json (grid)")  # fmt: skip
    args = parser.parse_args()
    names = args.sequences.split(",") if args.sequences else list(synthetic.GRID)
    duration = args.duration
    if args.quick:
        names, duration = ["traj1-none-empty", "traj1-both-objects"], 1.0
    names = _order(names)
    res = tuple(int(v) for v in args.resolution.lower().split("x"))
    per_sequence: dict = {}
    start = time.perf_counter()
    for i, name in enumerate(names):
        t0 = time.perf_counter()
        seq = synthetic.sequence(name, seed=args.seed, duration=duration, resolution=res)
        synthetic.render_all(seq, progress=False)
        t1 = time.perf_counter()
        out = pipeline.run_sequence(seq, pipeline.CONFIGS, seed=args.seed, progress=False)
        t2 = time.perf_counter()
        per_sequence[name] = {**report.summary(out), "render_s": t1 - t0, "run_s": t2 - t1}
        ekf = {c: _ate(r["ekf"]) for c, r in out["results"].items()}
        print(f"[{i + 1}/{len(names)}] {name}: render {t1 - t0:.0f} s, run {t2 - t1:.0f} s, "
              f"EKF ATE {ekf}", flush=True)  # fmt: skip
        write_results(args.out, {
            "machine": machine(), "quick": args.quick, "duration_s": duration, "resolution": res,
            "seed": args.seed, "sequences": per_sequence, "checks": checks(per_sequence),
            "table": table(per_sequence), "elapsed_s": time.perf_counter() - start,
        })  # fmt: skip
    print()
    print(table(per_sequence))
    print()
    for name, c in checks(per_sequence).items():
        print(f"{name}: {'PASS' if c['pass'] else 'FAIL'}")
        for f in c["failures"][:12]:
            print("   ", f)
        for f in c.get("fell_back_to_ins", []):
            print("    VO measured nothing, EKF = INS:", f)


if __name__ == "__main__":
    main()

"""`msjax tune`: fit the filter's parameters (`VioParams`) by gradient through the graph.

Register with `add_parser(subparsers)`; `run_command(args)` returns 0 and raises
`msjax.errors.InputError` for bad input (`msjax.cli.main`: one line, exit code 2).

Each training and hold-out sequence is prepared once (`msjax.vio.graph.prepare_batch`: the
OpenCV front-end, RANSAC and the decision of which pairs measure), then `msjax.vio.tune.fit`
runs Adam on the mean loss over the training sequences and configurations, evaluates the
hold-out loss every `--eval-every` steps (progress bar) and keeps the parameters with the best
hold-out loss (the training loss without `--holdout`), which it writes to `--out` in the format
of `msjax.vio.params.save` (`msjax run --params FILE` takes it). It prints one line per
evaluation and a summary, and writes JSON (`--json`) with `initial_loss`, `final_loss`,
`holdout_initial`, `holdout_final`, `steps`, `best_step`, `seconds`, the history, the
sequences and the fitted values.

Sequences: synthetic grid names, each optionally `NAME@SEED` for another world seed than
`--seed`, and EuRoC folders (`--euroc DIR`, repeatable; `--holdout-euroc DIR`). `--model` picks
the VO noise model: `hessian` (the BA covariance; fits the IMU noise and initial sigmas),
`scaled` (also one factor per modality) or `heteroscedastic` (also a network on per-pair
features, `msjax.vio.noise`); `--fit` overrides what is fitted (`msjax.vio.tune.GROUPS`).
`--loss` is a kind (`ate`, `log_ate`, `rpe`, `nll`, `vo_nll`) or weighted kinds,
`log_ate,nll:0.1`; `vo_nll` alone (the VO errors' likelihood against the true motions) runs
without the filter, hundreds of steps a second.
"""

import argparse
import json
import os
import sys
from typing import Any

from msjax.errors import InputError

MODELS = {
    "hessian": ("imu", "initial"),
    "scaled": ("imu", "initial", "scale"),
    "heteroscedastic": ("imu", "initial", "scale", "network"),
}
"""`--model`: what each fits by default (`--fit` overrides)."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the `tune` sub-command (`func=run_command`)."""
    from msjax.cli.args import (
        duration_float,
        finite_float,
        int_range,
        positive_int,
        resolution,
        seed_int,
    )

    p = subparsers.add_parser(
        "tune",
        help="fit the filter's parameters by gradient through BA and the EKF",
        description=(__doc__ or "").split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--sequences", action="append", default=None,
                   help="training grid sequences, comma-separated or repeated, NAME[@SEED]")
    p.add_argument("--euroc", action="append", default=None, metavar="DIR",
                   help="a training EuRoC/ASL folder (repeatable)")
    p.add_argument("--holdout", action="append", default=None,
                   help="hold-out grid sequences, as --sequences")
    p.add_argument("--holdout-euroc", action="append", default=None, metavar="DIR",
                   help="a hold-out EuRoC/ASL folder (repeatable)")
    p.add_argument("--duration", type=duration_float, default=4.0,
                   help="synthetic sequence length, seconds (4)")
    p.add_argument("--resolution", type=resolution, default=None,
                   help="synthetic visible WxH (640x480, as msjax run)")
    p.add_argument("--frames", type=int_range(2), default=None, help="the first N frames only")
    p.add_argument("--seed", type=seed_int, default=0,
                   help="world seed of names without @SEED, and the RANSAC seed (0)")
    p.add_argument("--config", action="append", default=None,
                   help="configuration(s), comma-separated or repeated (visible)")
    p.add_argument("--model", choices=list(MODELS), default="hessian",
                   help="VO noise model: hessian, scaled or heteroscedastic (hessian)")
    p.add_argument("--fit", default=None,
                   help="what to fit, comma-separated among imu, initial, scale, network "
                   "(default: the model's)")
    p.add_argument("--loss", default="ate",
                   help="ate, log_ate, rpe, nll, vo_nll, or weighted kinds such as log_ate,nll:0.1 "
                   "(ate)")
    p.add_argument("--steps", type=int_range(0, 100_000), default=100,
                   help="Adam steps (100)")
    p.add_argument("--lr", type=finite_float(0.0, 10.0, above=True), default=1e-2,
                   help="Adam's learning rate (0.01)")
    p.add_argument("--eval-every", type=positive_int, default=10,
                   help="steps between hold-out evaluations (10)")
    p.add_argument("--width", type=positive_int, default=16,
                   help="hidden units of the heteroscedastic network (16)")
    p.add_argument("--inflate-only", action="store_true",
                   help="the heteroscedastic network never shrinks the BA covariance")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="start from these parameters (msjax.vio.params.save; default: the "
                   "preset of the data's IMU)")
    p.add_argument("--out", required=True, metavar="FILE", help="where to write the parameters")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the summary here")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out / --json file msjax did not write")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_command)
    return p  # fmt: skip


def _names(values: list[str] | None, default_seed: int, flag: str) -> list[tuple[str, int]]:
    from msjax.cli.args import MAX_SEED
    from msjax.data import synthetic

    out = []
    for value in values or ():
        for item in (s.strip() for s in value.split(",")):
            if not item:
                continue
            name, _, seed_text = item.partition("@")
            if name not in synthetic.GRID:
                raise InputError(f"{flag}: unknown sequence {name!r}; valid names: "
                                 + ", ".join(synthetic.GRID))  # fmt: skip
            seed = default_seed
            if seed_text:
                if not seed_text.isdigit() or int(seed_text) > MAX_SEED:
                    raise InputError(f"{flag}: {item!r}: the seed after @ must be an integer in "
                                     f"[0, {MAX_SEED}]")  # fmt: skip
                seed = int(seed_text)
            out.append((name, seed))
    return out


def parse_loss(text: str) -> dict[str, float]:
    """`--loss`: "kind" or "kind[:weight],..." as the weights of `graph.estimate_loss`.

    Raises:
        InputError: an unknown kind, a weight that is not a finite number > 0, or a repeat.
    """
    import math

    from msjax.vio import graph

    weights: dict[str, float] = {}
    for part in (s.strip() for s in text.split(",")):
        if not part:
            continue
        kind, _, w = part.partition(":")
        if kind not in graph.LOSSES:
            raise InputError(f"--loss: unknown kind {kind!r}; valid: {', '.join(graph.LOSSES)}")
        try:
            weight = float(w) if w else 1.0
        except ValueError:
            raise InputError(f"--loss: weight of {kind!r} must be a number, got {w!r}") from None
        if not (math.isfinite(weight) and weight > 0):
            raise InputError(f"--loss: weight of {kind!r} must be finite and > 0, got {w}")
        if kind in weights:
            raise InputError(f"--loss: {kind!r} given twice")
        weights[kind] = weight
    if not weights:
        raise InputError(f"--loss {text!r}: names no loss; valid: {', '.join(graph.LOSSES)}")
    return weights


def _configs(values: list[str] | None) -> list[str]:
    from msjax.vio import pipeline

    chosen = [c.strip() for v in (values or ["visible"]) for c in v.split(",") if c.strip()]
    for c in chosen:
        if c not in pipeline.CONFIGS:
            raise InputError(f"unknown --config {c!r}; valid: {', '.join(pipeline.CONFIGS)}")
    if not chosen:
        raise InputError(f"--config: names no configuration; valid: {', '.join(pipeline.CONFIGS)}")
    return chosen


def run_command(args: argparse.Namespace) -> int:
    """Run `msjax tune` from parsed arguments (module note); returns 0."""
    from msjax import files
    from msjax.cli.commands import load_params

    train = _names(args.sequences, args.seed, "--sequences")
    hold = _names(args.holdout, args.seed, "--holdout")
    euroc_train, euroc_hold = list(args.euroc or ()), list(args.holdout_euroc or ())
    if not train and not euroc_train:
        raise InputError("give training data: --sequences NAMES and/or --euroc DIR")
    for flag, folders in (("--euroc", euroc_train), ("--holdout-euroc", euroc_hold)):
        for folder in folders:
            if not os.path.isdir(folder):
                raise InputError(f"{flag} {folder}: not a folder")
    configs = _configs(args.config)
    kind = parse_loss(args.loss)
    groups = MODELS[args.model]
    if args.fit is not None:
        from msjax.vio import tune

        groups = tuple(g.strip() for g in args.fit.split(",") if g.strip())
        bad = [g for g in groups if g not in tune.GROUPS]
        if bad or not groups:
            raise InputError(f"--fit {args.fit!r}: valid groups are {', '.join(tune.GROUPS)}")
        if "network" in groups and args.model != "heteroscedastic":
            raise InputError("--fit network needs --model heteroscedastic")
    start = load_params(args.params)
    inputs = [*euroc_train, *euroc_hold, args.params]
    out = files.check_output_file(args.out, what="--out", inputs=inputs,
                                  overwrite=args.overwrite or _own_params(args.out))  # fmt: skip
    if args.json is not None:
        files.check_output_file(args.json, what="--json", inputs=inputs, overwrite=args.overwrite)
        if os.path.realpath(args.json) == os.path.realpath(args.out):
            raise InputError(f"--json {args.json}: is also --out")
    result, summary = _fit(args, train, hold, euroc_train, euroc_hold, configs, kind, groups,
                           start)  # fmt: skip
    from msjax.vio import params as vio_params

    vio_params.save(out, result.params)
    text = json.dumps(files.mark_json(summary, "tune"), indent=2)
    if args.json is not None:
        files.atomic_write(args.json, text)
    print(format_summary(summary))
    print(f"wrote {out}" + (f" and {args.json}" if args.json else ""))
    return 0


def _own_params(path: str) -> bool:
    """Whether `path` is a parameter file msjax wrote (replaced without --overwrite)."""
    from msjax.nets import checkpoint
    from msjax.vio import params as vio_params

    if not os.path.isfile(path):
        return False
    try:
        return checkpoint.read_header(path).get("model") == vio_params.CHECKPOINT_NAME
    except ValueError:
        return False


def _fit(args, train, hold, euroc_train, euroc_hold, configs, kind, groups, start):
    import jax
    import numpy as np

    from msjax.data import euroc, synthetic
    from msjax.vio import graph, noise, tune
    from msjax.vio import params as vio_params

    def sequences(names, folders):
        for name, seed in names:
            yield f"{name}@{seed}", synthetic.sequence(
                name, seed=seed, duration=args.duration, resolution=args.resolution
            )
        for folder in folders:
            yield folder, euroc.read_sequence(folder)

    first: list[Any] = []  # the first sequence: its data source gives the default parameters

    def batches(names, folders, what):
        out, labels = [], []
        for label, seq in sequences(names, folders):
            if not first:
                first.append(seq)
            for c in configs:
                try:
                    out.append(graph.prepare_batch(seq, c, frames=args.frames, seed=args.seed,
                                                   progress=not args.quiet))  # fmt: skip
                except ValueError as e:
                    raise InputError(f"{what} {label}, --config {c}: {e}") from None
                labels.append(f"{label}:{c}")
        return out, labels

    train_b, train_labels = batches(train, euroc_train, "training sequence")
    hold_b, hold_labels = batches(hold, euroc_hold, "hold-out sequence")
    params = start
    if params is None:
        try:
            params = vio_params.for_sequence(first[0])
        except ValueError as e:
            raise InputError(f"{e}") from None
    if args.model == "heteroscedastic" and params.vo_noise is None:
        meas = [tune.measure_stack(s) for s in tune.group_batches(train_b)]
        feats = np.concatenate([np.asarray(m.features)[np.asarray(m.measured)] for m in meas])
        if feats.shape[0] == 0:
            raise InputError("--model heteroscedastic: no training pair measures, so there is "
                             "nothing to learn the noise from")  # fmt: skip
        params = params.replace(vo_noise=noise.HeteroscedasticNoise.init(
            jax.random.key(args.seed), feats, width=args.width,
            inflate_only=args.inflate_only))  # fmt: skip

    def show(entry):
        if args.quiet:
            return
        hold_text = "" if entry["holdout"] is None else f"  holdout {entry['holdout']:.6g}"
        print(f"step {entry['step']:>6}  train {entry['train']:.6g}{hold_text}", file=sys.stderr)

    result = tune.fit(params, train_b, hold_b, kind=kind, groups=groups, steps=args.steps,
                      learning_rate=args.lr, eval_every=args.eval_every,
                      progress=not args.quiet, callback=show)  # fmt: skip
    summary = {
        "initial_loss": result.initial_loss,
        "final_loss": result.final_loss,
        "holdout_initial": result.holdout_initial,
        "holdout_final": result.holdout_final,
        "steps": result.steps,
        "best_step": result.best_step,
        "seconds": result.seconds,
        "loss": kind,
        "model": args.model,
        "fit": list(groups),
        "configs": configs,
        "train": train_labels,
        "holdout": hold_labels,
        "history": result.history,
        "params": result.params.as_dict(),
    }
    return result, summary


def format_summary(summary: dict[str, Any]) -> str:
    """What `msjax tune` prints at the end: the losses before and after and the fitted values."""

    def f(x):
        return "-" if x is None else f"{x:.6g}"

    p = summary["params"]
    lines = [
        f"msjax tune: {summary['model']} model, fitted {', '.join(summary['fit'])} on "
        f"{len(summary['train'])} training run(s) (sequence x configuration) in "
        f"{summary['seconds']:.1f} s",
        f"  train loss    {f(summary['initial_loss'])} -> {f(summary['final_loss'])}",
        f"  holdout loss  {f(summary['holdout_initial'])} -> {f(summary['holdout_final'])}"
        f"  (best at step {summary['best_step']} of {summary['steps']})",
        "  imu noise     " + ", ".join(f"{k} {v:.4g}" for k, v in p["imu_noise"].items()),
        "  vo scale      " + ", ".join(f"{k} {v:.4g}" for k, v in p["vo_variance_scale"].items()),
    ]
    return "\n".join(lines)

"""`msjax train MODEL`: train one of the thesis's networks on synthetic grid sequences.

Register with `add_parser(subparsers)`; `run_command(args)` returns the exit code (0; 1 when
training stopped on a non-finite loss) and raises `msjax.errors.InputError` for bad input or a
`faithful` model that does not fit in this machine's memory (`msjax.cli.main`: one line, exit
code 2). Arguments are checked by the shared argparse types of `msjax.cli`.

Output folder (`msjax.files`): `--out` is msjax train's own folder (marker file); its own
earlier output is replaced as a whole (emptied before training starts), a non-empty folder
msjax train did not write is refused unless `--overwrite`, and `--resume` keeps what is there.
Before resuming, every checkpoint in `--out` is verified (magic, header, payload checksum): a
half-written or garbage checkpoint is refused with its name (exit 2) before any work, so a
resumed run never starts from it. Checkpoints and `summary.json` are written atomically.

MODEL is a key of `msjax.nets.registry.REGISTRY`: flow, deepvio, abstraction,
autoencoder-alexnet, autoencoder-inception, fusenet, vonet, latentnet, convnet. Each runs its
stages in order (`registry.run`; e.g. deepvio: flow networks, then the joint pose stage) on the
recipe's synthetic sequences (`registry.Recipe`: small = traj1 and traj2 without interference,
2 s, 96x72; the last 20% of each sequence held out), with tqdm progress bars, validation and a
checkpoint `<stage>.eqx` every `every` steps in `--out` (default `./msjax-out/train/MODEL`),
`--resume` continuing each stage from its checkpoint. It writes `summary.json` there (and to
`--json PATH`) with at least `model, config, steps, initial_loss, final_loss, validation`, and
prints a summary: one row per stage (steps, initial and final training loss, the main
validation metric before and after) and the last stage's validation metrics before / after.

`--config faithful` builds the thesis's layer tables. Before any data is rendered, the memory
of one training step is estimated from the abstract model (`registry.estimate_memory`: parameters,
gradients and Adam moments, plus every intermediate of the loss's forward pass kept for the
backward pass, an upper bound); when it exceeds the memory available (`/proc/meminfo`
MemAvailable) the command refuses with both numbers (exit 2) instead of swapping or being
killed. Otherwise it runs, slowly: the faithful recipes are a CPU starting point, not the
thesis's months of GPU training.
"""

import argparse
import json
import math
import os
import pathlib
from typing import Any

import numpy as np

from msjax.errors import InputError

_MAIN_METRIC = ("pose_error_t", "epe", "epe_visible", "loss", "ssim_loss", "pose")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the `train` sub-command on an argparse `subparsers` object (`func=run_command`)."""
    from msjax.cli.args import duration_float, finite_float, positive_int, seed_int
    from msjax.nets.registry import REGISTRY

    p = subparsers.add_parser(
        "train",
        help="train a network of thesis chapters 4-5 on synthetic sequences",
        description=(__doc__ or "").split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "model", metavar="MODEL", choices=list(REGISTRY), help="one of: " + ", ".join(REGISTRY)
    )
    p.add_argument(
        "--config",
        choices=("small", "faithful"),
        default="small",
        help="layer sizes: small (CPU, seconds) or faithful (thesis tables)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="total optimiser steps over all stages (recipe's default)",
    )
    p.add_argument(
        "--seed",
        type=seed_int,
        default=0,
        help="seed of initialisation, batch order and dropout (0)",
    )
    p.add_argument("--data-seed", type=seed_int, default=0, help="world seed of the sequences (0)")
    p.add_argument(
        "--sequences",
        default=None,
        help="comma-separated synthetic grid sequences (recipe's default)",
    )
    p.add_argument("--duration", type=duration_float, default=None, help="seconds per sequence")
    p.add_argument("--batch-size", type=positive_int, default=None, help="pairs per step")
    p.add_argument(
        "--lr",
        type=finite_float(0.0, 10.0, above=True),
        default=None,
        help="initial learning rate, in (0, 10]",
    )
    p.add_argument(
        "--out",
        default=None,
        help="folder for checkpoints and summary.json (./msjax-out/train/MODEL)",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue every stage from its checkpoint in --out"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="use a non-empty --out folder msjax train did not write (replaced as a whole)",
    )
    p.add_argument("--json", default=None, metavar="PATH", help="also write the summary here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_command)
    return p  # fmt: skip


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.4g}"


def _main_metric(metrics: dict[str, float]) -> str | None:
    return next((m for m in _MAIN_METRIC if m in metrics), None)


def format_summary(summary: dict[str, Any]) -> str:
    """The table `msjax train` prints: per stage steps, training loss first -> last and the
    main validation metric before -> after; then the last stage's validation metrics."""
    lines = [
        f"{summary['model']} ({summary['config']}), {summary['steps']} steps, "
        f"seed {summary['seed']}: {summary['status']}",
        f"{'stage':<10} {'steps':>6} {'loss first':>11} {'loss last':>10} "
        f"{'validation metric':>22} {'before':>9} {'after':>9}",
    ]
    for st in summary["stages"]:
        metric = _main_metric(st["validation"]) or "-"
        lines.append(
            f"{st['name']:<10} {st['steps']:>6} {_fmt(st['initial_loss']):>11} "
            f"{_fmt(st['final_loss']):>10} {metric:>22} "
            f"{_fmt(st['initial_validation'].get(metric)):>9} "
            f"{_fmt(st['validation'].get(metric)):>9}"
        )
    last = summary["stages"][-1]
    if last["validation"]:
        lines.append(f"validation of the last stage ({summary['data']['valid_pairs']} held-out "
                     "pairs), before -> after:")  # fmt: skip
        for k, v in last["validation"].items():
            lines.append(f"  {k:<24} {_fmt(last['initial_validation'].get(k)):>10} -> {_fmt(v)}")
    base = summary.get("baselines")
    if base:
        lines.append(f"baselines on the same pairs: zero motion t {_fmt(base['zero_motion_t'])} "
                     f"r {_fmt(base['zero_motion_r'])}; the training set's mean motion t "
                     f"{_fmt(base['mean_motion_t'])} r {_fmt(base['mean_motion_r'])}: "
                     + ("beaten in t and r" if base["beats_mean_motion"]
                        else "NOT beaten in both t and r"))  # fmt: skip
    return "\n".join(lines)


def _mem_available() -> int | None:
    try:
        for line in pathlib.Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _write_method(args, recipe, out: pathlib.Path, model, state, summary) -> None:
    """For a model `msjax run --method` runs: its weights with a covariance head fitted by
    NLL on the held-out pairs, as `out/method.eqx` (`msjax run --method M --weights FILE`)."""
    from msjax.nets import registry
    from msjax.vio import learned

    if args.model not in learned.METHODS:
        return
    valid = registry.load_pairs(recipe, seed=args.data_seed)[1]
    method = learned.new(args.model, args.config, recipe.resolution, model, state)
    inputs = learned.Inputs(*(np.asarray(x, np.float32)
                              for x in (valid.visible, valid.thermal, valid.imu)))  # fmt: skip
    method, fit = learned.fit_covariance(method, inputs, np.asarray(valid.pose))
    path = learned.save(out / "method.eqx", method, {"summary": summary, "covariance": fit})
    print(f"wrote {path}, its weights with a covariance head fitted on the held-out pairs: "
          f"msjax run --method {args.model} --weights {path}")


def run_command(args: argparse.Namespace) -> int:
    """Run `msjax train` from parsed arguments; prints the summary; returns the exit code."""
    from msjax import files
    from msjax.data import synthetic
    from msjax.nets import checkpoint, registry

    entry = registry.REGISTRY[args.model]
    recipe = entry.recipes[args.config]
    changes: dict[str, Any] = {}
    if args.sequences is not None:
        names = tuple(s.strip() for s in args.sequences.split(",") if s.strip())
        bad = [n for n in names if n not in synthetic.GRID]
        if bad or not names:
            raise InputError(f"unknown --sequences {bad or args.sequences!r}; valid names: "
                             + ", ".join(synthetic.GRID))  # fmt: skip
        changes["sequences"] = names
    if args.duration is not None:
        changes["duration"] = float(args.duration)
    if args.batch_size is not None:
        changes["batch_size"] = int(args.batch_size)
    if args.lr is not None:
        changes["learning_rate"] = float(args.lr)
    recipe = recipe._replace(**changes)
    out = pathlib.Path(args.out if args.out is not None else os.path.join(
        "msjax-out", "train", args.model))  # fmt: skip
    keep = bool(args.resume)
    # Resuming adopts a folder of checkpoints written before output folders had a marker.
    adopt = args.overwrite or (keep and out.is_dir() and any(out.glob("*.eqx")))
    files.check_output_dir(out, command="train", overwrite=adopt)
    if args.json is not None:
        files.check_output_file(args.json, what="--json", overwrite=args.overwrite)
        if files.is_inside(args.json, out):
            raise InputError(f"--json {args.json}: is inside --out {out}, which already "
                             "holds summary.json")  # fmt: skip
    if args.resume and not out.is_dir():
        print(f"msjax train: nothing to resume in {out}; starting afresh")
    elif args.resume:
        for path in sorted(p for p in out.glob("*.eqx") if ".tmp-" not in p.name):
            try:
                checkpoint.read_header(path)
            except ValueError as e:
                raise InputError(f"--resume: {e}; delete it or train without --resume") from e
    if args.config == "faithful":
        need = registry.estimate_memory(args.model, "faithful", batch_size=recipe.batch_size)
        have = _mem_available()
        if have is not None and need["total"] > have:
            gib = {k: f"{v / 2**30:.1f} GiB" for k, v in need.items()}
            raise InputError(
                f"{args.model} faithful needs about {gib['total']} for one training step of "
                f"batch {recipe.batch_size} (parameters, gradients and Adam moments "
                f"{gib['optimizer']}, activations up to {gib['activations']}) but "
                f"{have / 2**30:.1f} GiB are available; try a smaller --batch-size or a "
                "machine with more memory"
            )
    files.prepare_output_dir(out, command="train", overwrite=adopt, keep=keep)
    try:
        summary, model, state = registry.train(
            args.model, args.config, steps=args.steps, seed=args.seed, out=out,
            resume=args.resume, progress=not args.quiet, data_seed=args.data_seed,
            recipe=recipe,
        )  # fmt: skip
    except ModuleNotFoundError as e:
        raise InputError(f"{args.model}: needs a package that is not installed ({e})") from e
    except ValueError as e:
        # A checkpoint of another run (model, config, seed or batch size) in --out; anything
        # else is an internal failure.
        if str(e).startswith("checkpoint "):
            raise InputError(f"--resume: {e}") from e
        raise
    text = json.dumps(files.mark_json(summary, "train"), indent=2) + "\n"
    files.atomic_write(out / "summary.json", text)
    if args.json is not None:
        files.atomic_write(args.json, text)
    print(format_summary(summary))
    print(f"wrote {out / 'summary.json'} and {len(summary['stages'])} checkpoint(s) to {out}")
    if summary["status"] == "successful":
        _write_method(args, recipe, out, model, state, summary)
    if summary["status"] != "successful":
        print(f"msjax train: {summary['message']}")
        return 1
    return 0

"""`msjax montecarlo`: the command line of the Monte-Carlo studies (`msjax.studies.montecarlo`).

The drift and consistency study prints ANEES with its band, the final position error and the
time per run, and writes JSON (`--json`) and PNG plots (`--plot`); `--faults` runs the fault
study (`msjax.studies.faults`) and prints one row per fault class. Outputs are checked before
any work and written atomically; a file msjax did not write is replaced only with `--overwrite`.

`--coordinator HOST:PORT --num-processes N --process-id I` runs the study as one of N JAX
processes (`jax.distributed`, on one machine or several): the runs are sharded over the devices
of all processes, and process 0 prints and writes the results, which every process computes.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
from typing import Any

import jax
import numpy as np

from msjax import files
from msjax.errors import InputError
from msjax.studies import faults as fault_injection
from msjax.studies.montecarlo import StudyResult, study

MAX_RUNS = 1_000_000
"""Most `--runs` (and `--chunk`): a million 30 s runs already take hours and gigabytes."""
MAX_SEED = 2**32 - 1
"""Largest `--seed`, as every msjax command (`msjax.cli.MAX_SEED`)."""


def plot_paths(path: str | pathlib.Path) -> list[pathlib.Path]:
    """The three PNGs `write_plots` writes for `path` (a file stem, a `.png` name or a folder):
    `<stem>_distance.png`, `<stem>_time.png`, `<stem>_nees.png` (in a folder: `montecarlo_*`)."""
    base = pathlib.Path(path)
    if base.is_dir() or str(path).endswith(("/", "\\")):
        base = base / "montecarlo"
    elif base.suffix.lower() == ".png":
        base = base.with_suffix("")
    return [pathlib.Path(f"{base}_{kind}.png") for kind in ("distance", "time", "nees")]


def write_plots(result: StudyResult, path: str | pathlib.Path) -> list[pathlib.Path]:
    """PNG figures of a study: drift vs time and vs distance (mean ± std), ANEES with its band.

    `path` is a file stem or a folder (`plot_paths` names the three files). Each is written
    atomically and marked as msjax's (`msjax.files.mark_png`). Returns the written paths.
    """
    from msjax.eval import plots

    if str(path).endswith(("/", "\\")):
        pathlib.Path(path).mkdir(parents=True, exist_ok=True)
    written = plot_paths(path)
    if not written[0].parent.is_dir():
        raise FileNotFoundError(f"msjax montecarlo: plot folder {written[0].parent} does not exist")
    mean, std = result.position_error_mean, result.position_error_std
    curves = {"mean": mean, "mean + std": mean + std, "mean - std": np.maximum(mean - std, 0.0)}
    # Against time: the same drift plot with time on the x axis (heading in degrees beside).
    heading = np.degrees(result.heading_error_mean)
    figures: list[tuple[Any, tuple]] = [
        (plots.plot_drift, (result.distance, curves)),
        (plots.plot_drift, (result.times, {**curves, "heading mean (deg)": heading})),
        (plots.plot_nees, (result.times, result.anees_series, result.anees_band)),
    ]
    for target, (plot, args) in zip(written, figures, strict=True):
        with files.atomic_path(target) as tmp:
            plot(*args, tmp)
            tmp.write_bytes(files.mark_png(tmp.read_bytes(), "montecarlo"))
    return written


def _json_text(report: dict) -> str:
    return json.dumps(files.mark_json(report, "montecarlo"), indent=2) + "\n"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the `montecarlo` command to an argparse subparsers object; returns its parser."""
    p = subparsers.add_parser(
        "montecarlo",
        help="Monte-Carlo drift and consistency study of the ESKF on simulated IMU + VO",
        description="Runs N seeded ESKF runs (simulated IMU and VO on a synthetic grid "
        "sequence's trajectory, nothing rendered) in one vmap per chunk, sharded over all "
        "devices, and reports drift statistics and the ANEES of the pose error with its band.",
    )
    p.add_argument("--runs", type=int, default=200, help="number of runs (200)")
    p.add_argument("--sequence", default="traj1-none-empty", help="grid sequence name")
    p.add_argument("--seconds", type=float, default=30.0, help="duration per run, s (30)")
    p.add_argument("--rate", type=float, default=200.0, help="IMU rate, Hz (200)")
    p.add_argument("--vo-rate", type=float, default=10.0, help="VO frame rate, Hz (10)")
    p.add_argument("--mode", default="relative", help="relative (cloning) or absolute")
    p.add_argument("--seed", type=int, default=0, help="random seed (0)")
    p.add_argument("--chunk", type=int, default=256, help="runs per jitted call (256)")
    p.add_argument("--json", default=None, help="write the statistics as JSON to this path")
    p.add_argument("--plot", default=None, help="write PNGs to this stem or folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace --json/--plot files that msjax did not write")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_fault_arguments(p)
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="run as one of several JAX processes (jax.distributed): process 0's "
                   "address; with --num-processes and --process-id")  # fmt: skip
    p.add_argument("--num-processes", type=int, default=None, help="number of JAX processes")
    p.add_argument("--process-id", type=int, default=None, help="this process's rank, 0..N-1")
    p.set_defaults(func=run_command)
    return p


def _add_fault_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--faults", action="store_true",
                   help="fault-injection study: runs split over the fault classes, one table row "
                   "each (relative mode)")  # fmt: skip
    names = ",".join(fault_injection.CLASSES)
    p.add_argument("--fault-classes", default=names,
                   help=f"comma-separated fault classes (all: {names})")  # fmt: skip


def _distributed(args: argparse.Namespace) -> tuple[int, int]:
    """Checks `--coordinator/--num-processes/--process-id`, joins the processes when given, and
    returns `(process id, process count)` ((0, 1) alone)."""
    given = [args.coordinator is not None, args.num_processes is not None,
             args.process_id is not None]  # fmt: skip
    if not any(given):
        return 0, 1
    if not all(given):
        raise InputError("msjax montecarlo: --coordinator, --num-processes and --process-id "
                         "go together")  # fmt: skip
    host, _, port = str(args.coordinator).rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"msjax montecarlo: --coordinator must be HOST:PORT, got "
                         f"{args.coordinator!r}")  # fmt: skip
    if not 1 <= args.num_processes <= 4096:
        raise InputError(f"msjax montecarlo: --num-processes must be in [1, 4096], got "
                         f"{args.num_processes}")  # fmt: skip
    if not 0 <= args.process_id < args.num_processes:
        raise InputError(f"msjax montecarlo: --process-id must be in [0, {args.num_processes}), "
                         f"got {args.process_id}")  # fmt: skip
    jax.distributed.initialize(coordinator_address=args.coordinator,
                               num_processes=args.num_processes, process_id=args.process_id)
    return args.process_id, args.num_processes


def _faults_command(args: argparse.Namespace, rank: int = 0) -> int:
    """`msjax montecarlo --faults`: the fault study's table, and its JSON with `--json`."""
    if args.plot is not None:
        raise InputError("msjax montecarlo: --plot is not available with --faults")
    classes = tuple(c.strip() for c in str(args.fault_classes).split(",") if c.strip())
    options = fault_injection.FaultOptions(classes=classes)
    try:
        result = study(jax.random.key(args.seed), num_runs=args.runs, sequence=args.sequence,
                       seconds=args.seconds, imu_rate=args.rate, vo_rate=args.vo_rate,
                       mode=args.mode, chunk_size=args.chunk, progress=not args.quiet,
                       faults=options)  # fmt: skip
    except InputError:
        raise
    except ValueError as err:
        raise InputError(f"msjax montecarlo: {err}") from None
    assert isinstance(result, fault_injection.FaultStudyResult)
    if rank != 0:
        print(f"process {rank}: done (process 0 prints and writes the results)")
        return 0
    print(f"{args.runs} runs over {len(classes)} fault classes, {args.sequence}, "
          f"{args.seconds:g} s at {args.rate:g} Hz IMU / {args.vo_rate:g} Hz VO")  # fmt: skip
    print(result.table())
    print(f"  {result.total_seconds:.1f} s for the runs, compile {result.compile_seconds:.1f} s; "
          f"divergence: {result.config['divergence']}")  # fmt: skip
    if args.json is not None:
        files.atomic_write(args.json, _json_text(result.to_json()))
        print(f"  wrote {args.json}")
    return 0


def run_command(args: argparse.Namespace) -> int:
    """Run `msjax montecarlo` from parsed arguments; prints a summary; returns 0."""
    # Integers in range, as the other commands' (`msjax.cli.int_range`): 10**12 runs was a
    # MemoryError (exit 1) listing the chunk starts; a seed above 2**32 - 1 was taken silently.
    for name, count, least, top in (("--runs", args.runs, 1, MAX_RUNS),
                                    ("--chunk", args.chunk, 1, MAX_RUNS),
                                    ("--seed", args.seed, 0, MAX_SEED)):  # fmt: skip
        if count < least:
            raise InputError(f"msjax montecarlo: {name} must be >= {least}, got {count}")
        if count > top:
            raise InputError(f"msjax montecarlo: {name} must be <= {top}, got {count}")
    # Non-finite or absurd numbers are refused here, before any compilation (one line, exit 2
    # through `msjax.cli.main`); the study's own checks cover their consistency.
    for option, value, most in (("--seconds", args.seconds, 3600.0),
                                ("--rate", args.rate, 100_000.0),
                                ("--vo-rate", args.vo_rate, 1000.0)):  # fmt: skip
        if not (math.isfinite(value) and 0.0 < value <= most):
            raise InputError(f"msjax montecarlo: {option} must be in (0, {most:g}], got {value}")
    rank, processes = _distributed(args)
    if rank != 0:  # every process computes the results; process 0 prints and writes them
        args.json = args.plot = None
        args.quiet = True
    if args.json is not None and not pathlib.Path(args.json).parent.is_dir():
        raise InputError(f"msjax montecarlo: folder of --json {args.json} does not exist")
    if args.json is not None:
        files.check_output_file(args.json, what="--json", overwrite=args.overwrite)
    plot = None if args.plot is None else pathlib.Path(args.plot)
    if plot is not None and not (plot.is_dir() or str(args.plot).endswith(("/", "\\"))
                                 or plot.parent.is_dir()):  # fmt: skip
        raise InputError(f"msjax montecarlo: folder of --plot {args.plot} does not exist")
    if plot is not None and not getattr(args, "faults", False):
        for path in plot_paths(args.plot):
            files.check_output_file(path, what="--plot", overwrite=args.overwrite)
    if getattr(args, "faults", False):
        return _faults_command(args, rank)
    try:
        result = study(
            jax.random.key(args.seed),
            num_runs=args.runs,
            sequence=args.sequence,
            seconds=args.seconds,
            imu_rate=args.rate,
            vo_rate=args.vo_rate,
            mode=args.mode,
            chunk_size=args.chunk,
            progress=not args.quiet,
        )
    except ValueError as err:
        raise InputError(f"msjax montecarlo: {err}") from None
    assert isinstance(result, StudyResult)  # no faults: the drift study
    if rank != 0:
        print(f"process {rank} of {processes}: done (process 0 prints and writes the results)")
        return 0
    report = result.to_json()
    lo, hi = result.anees_band
    where = f", {processes} processes, {len(jax.devices())} devices" if processes > 1 else ""
    print(f"{result.config['runs']} runs, {args.mode} mode, {args.sequence}, {args.seconds:g} s "
          f"at {args.rate:g} Hz IMU / {args.vo_rate:g} Hz VO{where}")  # fmt: skip
    print(f"  ANEES (6-dof pose) {result.anees:.3f}, 95% band [{lo:.3f}, {hi:.3f}], "
          f"{100 * result.fraction_inside_band:.1f}% of steps inside")  # fmt: skip
    m, s = result.final_position_error
    print(f"  final position error {m:.4f} ± {s:.4f} m after {result.distance[-1]:.2f} m; "
          f"heading {math.degrees(result.heading_error_mean[-1]):.3f} deg")  # fmt: skip
    ms = 1e3 * result.seconds_per_run
    print(f"  {ms:.2f} ms per run, compile {result.compile_seconds:.1f} s")
    if args.json is not None:
        files.atomic_write(args.json, _json_text(report))
        print(f"  wrote {args.json}")
    if args.plot is not None:
        for path in write_plots(result, args.plot):
            print(f"  wrote {path}")
    return 0

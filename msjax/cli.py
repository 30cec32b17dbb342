"""The `msjax` command line.

Commands that exist today (`msjax --help` lists them):
- `msjax info`: versions, devices and precision of the installed stack.
- `msjax ransac`: the seeded PnP-RANSAC accuracy study on synthetic 3D-2D problems.
- `msjax eval REF EST`: evo-compatible ATE / RPE / KITTI drift of two trajectory files.
- `msjax simulate NAME --out DIR`: render a synthetic grid sequence into an EuRoC/ASL folder.
- `msjax montecarlo`: ESKF drift and consistency over many simulated runs in one `vmap`.
- `msjax run`: the VIO pipeline (`msjax.vio.pipeline`): INS alone, VO alone and the EKF for
  every camera configuration on the embedded synthetic sequence (default `traj1-none-empty`,
  8 s at 640x480, rendered deterministically and cached), any grid sequence (`--sequence`), an
  EuRoC folder (`--euroc`) or a KITTI odometry folder (`--kitti`, VO only: KITTI odometry has no
  IMU; without ground truth the VO is computed and written but not scored); prints one table
  (and the VO's frame pairs per second) and writes TUM trajectories, PNG plots and
  `summary.json` to `./msjax-out/` (`--out`; its own earlier output there is replaced as a
  whole, another folder needs `--overwrite`). A VO or EKF row that used no measurement says
  `no measurements`; when no configuration measured anything the command exits with code 1.
  Compiled programs are kept in the msjax cache (`<cache>/jax`), so a second run compiles
  little.
- `msjax train MODEL`: train one of the networks of thesis chapters 4-5 (`msjax.nets`) on
  rendered synthetic sequences, with checkpoints, `--resume` and a JSON summary.

Errors (DESIGN.md §15), the same for every command (`main`): bad input or arguments print one
line `msjax <command>: <what>: <problem>` on stderr and exit with code 2 (`msjax.errors.InputError`
and its subclasses, a missing or unreadable input file, an argparse error); any other exception
is an internal failure: exit 1 and one line, the traceback only with `msjax --debug ...` or
`MSJAX_DEBUG=1`; Ctrl-C exits 130 (outputs are written atomically, `msjax.files`, so none is left
half-written). Arguments and output paths are checked before any work starts; the shared
argparse types (`positive_int`, `finite_float`, ...) reject NaN, Inf and out-of-range values.
Output folders follow `msjax.files`: a command replaces its own earlier output as a whole, and
refuses a non-empty folder it did not write unless `--overwrite`.
"""

import argparse
import glob
import json
import math
import os
import pathlib
import platform
import re
import sys
import traceback
import warnings
from collections.abc import Callable, Sequence
from typing import NoReturn

from msjax.errors import InputError

MAX_DURATION = 3600.0
"""Longest synthetic sequence, s (`--duration`): an hour at 20 fps is 72 000 rendered frames."""
MAX_SIDE = 4096
"""Largest side of a synthetic `--resolution`, px."""
MAX_SEED = 2**32 - 1
"""Largest `--seed` (seeds are non-negative 32-bit integers)."""


def int_range(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in `[lo, hi]` (either bound may be None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if lo is not None and value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise argparse.ArgumentTypeError(f"must be <= {hi}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


positive_int = int_range(1)
"""An argparse type: an integer >= 1."""
seed_int = int_range(0, MAX_SEED)
"""An argparse type: a seed, an integer in [0, 2**32 - 1]."""


def finite_float(
    lo: float | None = None, hi: float | None = None, *, above: bool = False, below: bool = False
) -> Callable[[str], float]:
    """An argparse type: a finite float (never NaN or Inf) in `[lo, hi]`.

    `above=True` makes the lower bound strict (`> lo`), `below=True` the upper one (`< hi`).
    """

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if lo is not None and (value <= lo if above else value < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if above else '>='} {lo:g}, "
                                             f"got {text}")  # fmt: skip
        if hi is not None and (value >= hi if below else value > hi):
            raise argparse.ArgumentTypeError(f"must be {'<' if below else '<='} {hi:g}, "
                                             f"got {text}")  # fmt: skip
        return value

    parse.__name__ = "number"
    return parse


positive_float = finite_float(0.0, above=True)
"""An argparse type: a finite float > 0."""
duration_float = finite_float(0.0, MAX_DURATION, above=True)
"""An argparse type: a synthetic sequence duration, s, in (0, `MAX_DURATION`]."""


def grid_name(text: str) -> str:
    """An argparse type: the name of a synthetic grid sequence (`msjax.data.synthetic.GRID`)."""
    from msjax.data import synthetic

    if text not in synthetic.GRID:
        raise argparse.ArgumentTypeError(
            f"unknown sequence {text!r}; valid names: traj{{1-4}}-{{none,visible,thermal,both}}"
            "-{empty,objects}, e.g. traj1-none-empty"
        )
    return text


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (`msjax run: argument --seed: ...`), exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {' '.join(message.split())} (see {self.prog} --help)\n")


def _info(args: argparse.Namespace) -> int:
    import jax

    import msjax

    packages: dict[str, str] = {}
    for name in ("jax", "jaxlib", "equinox", "optimistix", "optax", "numpy", "cv2"):
        try:
            module = __import__(name)
            packages[name] = getattr(module, "__version__", "?")
        except ImportError:
            packages[name] = "missing"
    info = {
        "msjax": msjax.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.read("jax_enable_x64")),
    }
    if args.json:
        print(json.dumps({**info, "packages": packages}, indent=2))
    else:
        for key, value in info.items():
            print(f"{key:>12}: {value}")
        for pkg, version in packages.items():
            print(f"{pkg:>12}: {version}")
    return 0


def _ransac(args: argparse.Namespace) -> int:
    from msjax.geometry import _study

    report = _study.pnp_ransac_study(
        trials=args.trials,
        num_points=args.points,
        outlier_ratio=args.outliers,
        noise_px=args.noise,
        num_hypotheses=args.hypotheses,
        threshold_px=args.threshold,
        seed=args.seed,
    )
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(_study.format_report(report))
    return 0


def resolution(text: str) -> tuple[int, int]:
    """An argparse type: `WxH` in pixels, each side in [16, `MAX_SIDE`]."""
    parts = text.strip().lower().split("x")
    try:
        if len(parts) != 2:
            raise ValueError
        w, h = (int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"resolution must be WIDTHxHEIGHT like 640x480, got {text!r}"
        ) from None
    if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
        raise argparse.ArgumentTypeError(
            f"resolution sides must be 16 to {MAX_SIDE} px, got {text!r}"
        )
    return w, h


def _simulate(args: argparse.Namespace) -> int:
    import tempfile

    from msjax import files
    from msjax.data import euroc, synthetic

    files.check_output_dir(args.out, command="simulate", overwrite=args.overwrite)
    with tempfile.TemporaryDirectory() as scratch:
        # Frames are rendered once into the cache (or a scratch cache), then copied out by the
        # writer, so each 4-camera frame is rendered exactly once.
        previous = os.environ.get("MSJAX_CACHE")
        if args.no_cache:
            os.environ["MSJAX_CACHE"] = scratch
        try:
            seq = synthetic.sequence(
                args.name, seed=args.seed, duration=args.duration, resolution=args.resolution
            )
            synthetic.render_all(seq, progress=not args.quiet)
            # The folder is written beside its place, then renamed into it: an interrupted
            # write leaves no half folder, and no earlier run's files sit beside the new ones.
            with files.atomic_dir(args.out, command="simulate", overwrite=args.overwrite) as tmp:
                euroc.write_sequence(seq, tmp)
            base = os.path.join(args.out, "mav0")
        finally:
            if args.no_cache:
                if previous is None:
                    os.environ.pop("MSJAX_CACHE", None)
                else:
                    os.environ["MSJAX_CACHE"] = previous
    cams = ", ".join(f"{n} {c.resolution[0]}x{c.resolution[1]}" for n, c in seq.cameras.items())
    n_frames = len(next(iter(seq.cameras.values())).timestamps)
    imu = seq.imu.num_samples if seq.imu is not None else 0
    print(f"wrote {seq.name} (seed {args.seed}) to {base}")
    print(f"  {n_frames} frames of {cams}; {imu} IMU samples; ground truth at the IMU rate")
    for modality, (t0, t1) in seq.metadata.get("interference", {}).items():  # type: ignore[attr-defined]
        print(f"  {modality} interference from {t0:.1f} s to {t1:.1f} s")
    return 0


RUN_SEQUENCE = "traj1-none-empty"
RUN_DURATION = 8.0  # seconds: the whole default run takes a few minutes on 2 cores


def _config_list(values: list[str] | None) -> list[str] | None:
    """The names of repeated / comma-separated `--config` values; None when not given (all),
    an empty list when given but naming nothing (`--config ""`, refused by `_run`)."""
    if values is None:
        return None
    out: list[str] = []
    for v in values:
        out += [c.strip() for c in v.split(",") if c.strip()]
    return out


def _persistent_compilation_cache() -> None:
    """Keep compiled XLA programs under the msjax cache (`<cache>/jax`), so that a second
    `msjax run` skips most of the first one's compilation; not when `MSJAX_CACHE=off` or when
    the user has set `jax_compilation_cache_dir` already."""
    import jax

    from msjax.data import synthetic

    root = synthetic.cache_root()
    if root is None or getattr(jax.config, "jax_compilation_cache_dir", None):
        return
    jax.config.update("jax_compilation_cache_dir", str(root / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _run(args: argparse.Namespace) -> int:
    from msjax import files
    from msjax.data import euroc, kitti, synthetic
    from msjax.vio import pipeline, report

    configs = _config_list(args.config)
    if args.config is not None and not configs:
        valid = ", ".join(pipeline.CONFIGS)
        raise InputError(f"--config {','.join(args.config)!r}: names no configuration; "
                         f"valid: {valid} (or leave --config out for all)")  # fmt: skip
    for c in configs or ():
        if c not in pipeline.CONFIGS:
            raise InputError(f"unknown --config {c!r}; valid: {', '.join(pipeline.CONFIGS)}")
    for flag, folder in (("--euroc", args.euroc), ("--kitti", args.kitti)):
        if folder is not None and not os.path.isdir(folder):
            raise InputError(f"{flag} {folder}: not a folder")
    params = None
    if args.params is not None:
        from msjax.vio import params as vio_params

        if not os.path.isfile(args.params):
            raise InputError(f"--params {args.params}: no such file")
        try:
            params = vio_params.load(args.params)
        except ValueError as e:
            raise InputError(f"--params {args.params}: {_one_line(e)}") from None
    # Outputs are checked before the work: a long run never ends with an error about them.
    inputs = [args.euroc, args.kitti, args.params]
    files.check_output_dir(args.out, command="run", overwrite=args.overwrite, inputs=inputs)
    if args.json is not None:
        files.check_output_file(args.json, what="--json", overwrite=args.overwrite,
                                inputs=inputs)  # fmt: skip
        if files.is_inside(args.json, args.out):
            raise InputError(f"--json {args.json}: is inside --out {args.out}, which already "
                             "holds summary.json")  # fmt: skip
    if args.euroc is not None:
        seq = euroc.read_sequence(args.euroc)
        # Without imu0/ or ground truth the run is VO only / unscored (msjax.vio.pipeline);
        # present but too short to run on (a header-only csv): said here, naming the data.
        counts = []
        if seq.imu is not None:
            counts.append(("imu0/data.csv: IMU samples", seq.imu.num_samples))
        if seq.groundtruth is not None:
            counts.append(("ground truth: poses", seq.groundtruth.trajectory.num_poses))
        for what, count in counts:
            if count < 2:
                raise InputError(f"--euroc {args.euroc}: {what}: {count}, at least 2 are needed")
    elif args.kitti is not None:
        seq = kitti.read_odometry(args.kitti)
    else:
        duration = RUN_DURATION if args.duration is None else args.duration
        seq = synthetic.sequence(
            args.sequence, seed=args.seed, duration=duration, resolution=args.resolution
        )
    if configs is None:
        configs = list(pipeline.available_configs(seq))
    if params is not None and seq.imu is None:
        raise InputError(f"--params {args.params}: sequence {seq.name!r} has no IMU, so no "
                         "filter runs (VO only); leave --params out")  # fmt: skip
    _persistent_compilation_cache()
    # Every source `msjax run` reads has an IMU preset or no IMU (`params.PRESETS`).
    result = pipeline.run_sequence(
        seq, configs, frames=args.frames, seed=args.seed, progress=not args.quiet,
        model=args.model, workers=args.workers, params=params,
    )  # fmt: skip
    print(report.format_table(result))
    with files.atomic_dir(args.out, command="run", overwrite=args.overwrite,
                          inputs=inputs) as tmp:  # fmt: skip
        written = report.write_outputs(result, tmp)
    if args.json is not None:
        files.atomic_write(args.json, report.summary_json(result))
        written.append(args.json)
    print(f"wrote {len(written)} files to {args.out}")
    if not report.any_measured(result):
        bad = result.get("input_errors") or {}
        if bad:  # nothing measured because an input is bad (an undecodable image): exit 2
            config, message = next(iter(bad.items()))
            raise InputError(f"{message} (configuration {config}; no configuration produced a "
                             "VO or EKF estimate)")  # fmt: skip
        print("msjax run: no configuration produced a VO or EKF estimate from any measurement",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The `msjax` argument parser (one-line argparse errors, exit code 2, on every command)."""
    parser = _Parser(
        prog="msjax",
        description="Multi-spectral visual-inertial odometry in JAX.",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help="print the traceback of an internal error (also MSJAX_DEBUG=1)",
    )
    parser.add_argument(
        "--float32",
        action="store_true",
        help="compute in float32 (default: float64, as the classical estimators are tested)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("info", help="print versions, devices and precision")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_info)

    p = sub.add_parser(
        "ransac",
        help="seeded PnP-RANSAC accuracy study on synthetic 3D-2D correspondences",
        description="Draws random camera poses and 3D points, adds pixel noise and outliers, "
        "runs msjax.geometry.pnp_ransac on all trials in one vmap and prints success rate "
        "and rotation / translation errors.",
    )
    p.add_argument(
        "--trials",
        type=int_range(1, 100_000),
        default=200,
        help="number of seeded problems, 1 to 100000 (200)",
    )
    p.add_argument(
        "--points",
        type=int_range(4, 100_000),
        default=200,
        help="correspondences per problem, 4 to 100000 (200)",
    )
    p.add_argument(
        "--outliers",
        type=finite_float(0.0, 1.0, below=True),
        default=0.5,
        help="outlier fraction in [0, 1) (0.5)",
    )
    p.add_argument(
        "--noise",
        type=finite_float(0.0, 100.0),
        default=1.0,
        help="pixel noise sigma, 0 to 100 px (1.0)",
    )
    p.add_argument(
        "--hypotheses",
        type=int_range(1, 100_000),
        default=256,
        help="most RANSAC hypotheses, 1 to 100000 (256)",
    )
    p.add_argument(
        "--threshold",
        type=finite_float(0.0, 1000.0, above=True),
        default=2.5,
        help="inlier threshold, px, > 0 (2.5)",
    )
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (0)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_ransac)

    p = sub.add_parser(
        "simulate",
        help="render a synthetic grid sequence into an EuRoC/ASL folder",
        description="Renders one of the 32 synthetic sequences traj{1-4}-{none,visible,thermal,"
        "both}-{empty,objects} (4 cameras, 200 Hz IMU, ground truth) and writes it as an "
        "EuRoC/ASL folder (PNG images, csv, YAML) that other VIO tools can read.",
    )
    p.add_argument("name", type=grid_name, help="sequence name, e.g. traj1-none-empty")
    p.add_argument("--out", required=True, help="output folder (mav0/ is created inside)")
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace a non-empty --out folder msjax simulate did not write, as a whole",
    )  # fmt: skip
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (0)")
    p.add_argument(
        "--duration",
        type=duration_float,
        default=None,
        help=f"seconds, at most {MAX_DURATION:g} (preset's own)",
    )
    p.add_argument(
        "--resolution", type=resolution, default=None,
        help="visible WxH (640x480); thermal scales with it",
    )  # fmt: skip
    p.add_argument("--no-cache", action="store_true", help="do not keep rendered frames cached")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)

    p = sub.add_parser(
        "run",
        help="the VIO pipeline: INS, VO and EKF per camera configuration, scored against GT",
        description="Runs INS alone, stereo VO alone and the error-state EKF (IMU + VO) for "
        "every camera configuration (visible, thermal, multispectral, fourway, union) on a "
        f"synthetic grid sequence (default {RUN_SEQUENCE}, {RUN_DURATION:g} s), an EuRoC "
        "folder or a KITTI odometry folder (VO only: no IMU), prints ATE / RPE / drift per "
        "method and configuration, and writes TUM trajectories, PNG plots and summary.json "
        "to --out.",
    )
    p.add_argument(
        "--sequence", type=grid_name, default=RUN_SEQUENCE, help=f"grid name ({RUN_SEQUENCE})"
    )
    p.add_argument("--seed", type=seed_int, default=0, help="sequence and RANSAC seed (0)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--euroc", default=None, help="run on this EuRoC/ASL folder instead")
    source.add_argument(
        "--kitti", default=None, metavar="DIR",
        help="run on this KITTI odometry folder instead (image_0/1 or image_l/r, calib.txt; "
        "optional times.txt and poses.txt): visible VO only",
    )  # fmt: skip
    p.add_argument(
        "--config", action="append", default=None,
        help="configuration(s), repeatable or comma-separated (default: all available)",
    )  # fmt: skip
    p.add_argument(
        "--out",
        default="msjax-out",
        help="output folder (./msjax-out); its own earlier output is replaced",
    )
    p.add_argument("--json", default=None, help="also write the summary JSON here")
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace a non-empty --out folder (or --json file) msjax run did not write",
    )  # fmt: skip
    p.add_argument(
        "--frames", type=int_range(2), default=None, help="use only the first N frames (N >= 2)"
    )
    p.add_argument(
        "--duration", type=duration_float, default=None,
        help=f"synthetic sequence length, seconds, at most {MAX_DURATION:g} ({RUN_DURATION:g})",
    )  # fmt: skip
    p.add_argument(
        "--resolution", type=resolution, default=None,
        help="synthetic visible WxH (640x480); thermal scales with it",
    )  # fmt: skip
    p.add_argument(
        "--model", choices=("relative", "absolute"), default="relative",
        help="EKF measurement: relative pose by cloning (default) or chained absolute pose",
    )  # fmt: skip
    p.add_argument(
        "--workers", type=int_range(1, 256), default=None,
        help="front-end threads (default: one per CPU core, at most 4)",
    )  # fmt: skip
    p.add_argument(
        "--params", default=None, metavar="FILE",
        help="the filter's parameters (IMU noise, initial sigmas, VO noise scale per modality, "
        "gate), a file of msjax.vio.params.save, e.g. the params.eqx of an earlier run "
        "(default: the preset of the data's IMU)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)

    from msjax import montecarlo_command
    from msjax.eval import command as eval_command
    from msjax.nets import command as train_command

    eval_command.add_parser(sub)
    montecarlo_command.add_parser(sub)
    train_command.add_parser(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


_JAX_CACHE_ERROR = re.compile(r"Error reading persistent compilation cache entry for '([^']+)'")


def drop_corrupt_compiled(message: object, folder: str | os.PathLike | None) -> str | None:
    """Delete the compiled-program cache entries a JAX read warning names; returns the name.

    JAX warns on an unreadable entry of its persistent cache, recompiles, and keeps the bad file,
    so every later run would warn again. The entries of that program's name in `folder` (msjax's
    `<cache>/jax`) are removed, so this run writes a good one. None if `message` is no such warning.
    """
    match = _JAX_CACHE_ERROR.search(str(message))
    if match is None or folder is None:
        return None
    for entry in pathlib.Path(folder).glob(f"{glob.escape(match[1])}-*"):
        entry.unlink(missing_ok=True)
    return match[1]


def _own_compile_cache() -> str | None:
    """The compiled-program folder if it is msjax's own (`<cache>/jax`), else None."""
    import jax

    from msjax.data import synthetic

    root = synthetic.cache_root()
    folder = getattr(jax.config, "jax_compilation_cache_dir", None)
    if root is None or folder is None or pathlib.Path(folder) != root / "jax":
        return None
    return str(folder)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # One line per warning (a corrupt cache entry, ...), not Python's two-line format.
    name = drop_corrupt_compiled(message, _own_compile_cache())
    if name is not None:
        message = f"corrupt compiled-program cache entry {name!r} removed; it is compiled anew"
    print(f"msjax: warning: {' '.join(str(message).split())}", file=sys.stderr)


INPUT_ERRORS = (InputError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
                PermissionError)  # fmt: skip
"""Exceptions a command reports as bad input (one line, exit 2)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Run `msjax` with `argv` (default `sys.argv[1:]`); returns the exit code.

    0 success; 1 internal failure (one line; the traceback with `--debug` or `MSJAX_DEBUG=1`);
    2 bad input or arguments (`INPUT_ERRORS`, one line naming the input; argparse errors exit
    through `SystemExit(2)` from `parse_args`, also one line); 130 interrupted (Ctrl-C).
    """
    args = build_parser().parse_args(argv)
    name = f"msjax {args.command}"
    debug = args.debug or os.environ.get("MSJAX_DEBUG", "") not in ("", "0")

    def say(text: str) -> None:
        prefix = f"{name}: "
        print(text if text.startswith(prefix) else prefix + text, file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            import jax

            jax.config.update("jax_enable_x64", not args.float32)
            return int(args.func(args))
        except BrokenPipeError:  # output piped into e.g. `head`
            return 0
        except KeyboardInterrupt:
            say("interrupted (outputs are written atomically: none is left half-written)")
            return 130
        except INPUT_ERRORS as e:
            if debug:
                traceback.print_exc()
            say(_one_line(e))
            return 2
        except SystemExit as e:
            if not isinstance(e.code, str):
                raise
            say(_one_line(e))  # a command's `raise SystemExit("msjax x: message")`
            return 2
        except Exception as e:
            if debug:
                traceback.print_exc()
            say(f"internal error: {type(e).__name__}: {_one_line(e)} (run with --debug or "
                "MSJAX_DEBUG=1 for the traceback)")  # fmt: skip
            return 1


if __name__ == "__main__":
    sys.exit(main())

"""`main`: the `msjax` parser over every command, and the one error convention (described in
`msjax.cli`)."""

import argparse
import glob
import os
import pathlib
import re
import sys
import traceback
import warnings
from collections.abc import Sequence

from msjax.cli.args import (
    MAX_DURATION,
    Parser,
    duration_float,
    finite_float,
    grid_name,
    int_range,
    one_line,
    resolution,
    seed_int,
)
from msjax.cli.commands import (
    RUN_DURATION,
    RUN_SEQUENCE,
    SIMULATE_FORMATS,
    info,
    ransac,
    run,
    simulate,
)
from msjax.errors import InputError


def build_parser() -> argparse.ArgumentParser:
    """The `msjax` argument parser (one-line argparse errors, exit code 2, on every command)."""
    parser = Parser(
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
    p.set_defaults(func=info)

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
    p.set_defaults(func=ransac)

    p = sub.add_parser(
        "simulate",
        help="render a synthetic grid sequence into an EuRoC folder, a ROS bag or a KITTI folder",
        description="Renders one of the 32 synthetic sequences traj{1-4}-{none,visible,thermal,"
        "both}-{empty,objects} (4 cameras, 200 Hz IMU, ground truth) and writes it as an "
        "EuRoC/ASL folder (PNG images, csv, YAML; --format euroc, the default) or as a ROS bag "
        "(--format rosbag2, mcap or rosbag1) with its Kalibr camchain-imucam.yaml and imu.yaml "
        "and the ground truth as a TUM file, that other VIO tools can read, or its visible pair "
        "as a KITTI odometry folder (--format kitti).",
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
    p.add_argument("--format", choices=SIMULATE_FORMATS, default="euroc",
                   help="euroc (default), rosbag2 (sqlite3), mcap, rosbag1 or kitti")
    p.add_argument("--no-cache", action="store_true", help="do not keep rendered frames cached")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=simulate)

    p = sub.add_parser(
        "run",
        help="the VIO pipeline: INS, VO and EKF per camera configuration, scored against GT",
        description="Runs INS alone, stereo VO alone and the error-state EKF (IMU + VO) for "
        "every camera configuration (visible, thermal, multispectral, fourway, union) on a "
        f"synthetic grid sequence (default {RUN_SEQUENCE}, {RUN_DURATION:g} s), an EuRoC "
        "folder, a KITTI odometry folder (VO only: no IMU) or a ROS bag with Kalibr files "
        "(self-initialised, unscored), prints ATE / RPE / drift per "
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
    source.add_argument(
        "--bag", default=None, metavar="PATH",
        help="run on this ROS bag instead (ROS 1 .bag, or a ROS 2 folder, sqlite3 or MCAP), "
        "with --calib and --imu; no ground truth: the filter initialises itself, nothing is "
        "scored",
    )  # fmt: skip
    p.add_argument(
        "--calib", default=None, metavar="CAMCHAIN",
        help="--bag's cameras: a Kalibr camchain-imucam.yaml (its rostopic fields name the "
        "image topics)",
    )  # fmt: skip
    p.add_argument(
        "--imu", default=None, metavar="IMU_YAML",
        help="--bag's IMU: a Kalibr imu.yaml (noise densities for the filter; its rostopic "
        "names the topic); without it and without imu=TOPIC the run is VO only",
    )  # fmt: skip
    p.add_argument(
        "--topics", action="append", default=None, metavar="NAME=TOPIC",
        help="--bag topics replacing the Kalibr files' (cam0=/left/image_raw,imu=/imu), "
        "repeatable or comma-separated",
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
        "--rerun", default=None, metavar="FILE.rrd",
        help="also write a Rerun recording (images with tracked and matched features, stereo "
        "points, trajectories, covariance ellipsoids; needs the optional rerun-sdk: "
        "pip install 'msjax[viewer]'); open it with `rerun FILE.rrd`",
    )  # fmt: skip
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace a non-empty --out folder (or --json / --rerun file) msjax run did not "
        "write",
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
    p.add_argument(
        "--method", action="append", default=None, metavar="NAMES",
        help="methods, comma-separated or repeated: classical (INS, stereo VO, EKF; always "
        "run) and the learned deepvio (its chained motions and the EKF fed with them, in the "
        "multispectral rows; weights from --weights, else the cache, else trained once on the "
        "synthetic trajectories 1-3, a few minutes)",
    )  # fmt: skip
    p.add_argument(
        "--weights", default=None, metavar="FILE",
        help="the learned method's weights (a file msjax run --method or msjax train wrote) "
        "instead of the cached ones",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)

    from msjax.cli import evaluate as eval_command
    from msjax.cli import montecarlo as montecarlo_command
    from msjax.cli import study as study_command
    from msjax.cli import train as train_command
    from msjax.cli import tune as tune_command

    eval_command.add_parser(sub)
    montecarlo_command.add_parser(sub)
    study_command.add_parser(sub)
    train_command.add_parser(sub)
    tune_command.add_parser(sub)
    return parser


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
            say(one_line(e))
            return 2
        except SystemExit as e:
            if not isinstance(e.code, str):
                raise
            say(one_line(e))  # a command's `raise SystemExit("msjax x: message")`
            return 2
        except Exception as e:
            if debug:
                traceback.print_exc()
            say(f"internal error: {type(e).__name__}: {one_line(e)} (run with --debug or "
                "MSJAX_DEBUG=1 for the traceback)")  # fmt: skip
            return 1


if __name__ == "__main__":
    sys.exit(main())

"""The `msjax` command line.

Commands that exist today (`msjax --help` lists them):
- `msjax info`: versions, devices and precision of the installed stack.
- `msjax ransac`: the seeded PnP-RANSAC accuracy study on synthetic 3D-2D problems.
- `msjax eval REF EST`: evo-compatible ATE / RPE / KITTI drift of two trajectory files.
- `msjax simulate NAME --out DIR`: render a synthetic grid sequence into an EuRoC/ASL folder.
- `msjax montecarlo`: ESKF drift and consistency over many simulated runs in one `vmap`.
- `msjax run`: the VIO pipeline (`msjax.vio.pipeline`): INS alone, VO alone and the EKF for
  every camera configuration on the embedded synthetic sequence (default `traj1-none-empty`,
  8 s at 640x480, rendered deterministically and cached), any grid sequence (`--sequence`) or an
  EuRoC folder (`--euroc`); prints one table and writes TUM trajectories, PNG plots and
  `summary.json` to `./msjax-out/` (`--out`). Compiled programs are kept in the msjax cache
  (`<cache>/jax`), so a second run compiles little.
- `msjax train MODEL`: train one of the networks of thesis chapters 4-5 (`msjax.nets`) on
  rendered synthetic sequences, with checkpoints, `--resume` and a JSON summary.
"""

import argparse
import json
import platform
import sys
from collections.abc import Sequence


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

    if not 0.0 <= args.outliers < 1.0:
        raise SystemExit(f"msjax ransac: --outliers must be in [0, 1), got {args.outliers}")
    if args.points < 4 or args.trials < 1:
        raise SystemExit("msjax ransac: need --points >= 4 and --trials >= 1")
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


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"resolution must look like 640x480, got {text!r}"
        ) from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"resolution must be at least 16x16, got {text!r}")
    return w, h


def _simulate(args: argparse.Namespace) -> int:
    import os
    import tempfile

    from msjax.data import euroc, synthetic

    if args.name not in synthetic.GRID:
        raise SystemExit(
            f"msjax simulate: unknown sequence {args.name!r}; valid names: "
            + ", ".join(synthetic.GRID)
        )
    if args.duration is not None and args.duration <= 0:
        raise SystemExit(f"msjax simulate: --duration must be > 0, got {args.duration}")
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
            base = euroc.write_sequence(seq, args.out)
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
    if not values:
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
    import os

    from msjax.data import euroc, synthetic
    from msjax.vio import pipeline, report

    if args.frames is not None and args.frames < 2:
        raise SystemExit(f"msjax run: --frames must be >= 2, got {args.frames}")
    if args.workers is not None and args.workers < 1:
        raise SystemExit(f"msjax run: --workers must be >= 1, got {args.workers}")
    if args.duration is not None and args.duration <= 0:
        raise SystemExit(f"msjax run: --duration must be > 0, got {args.duration}")
    configs = _config_list(args.config)
    for c in configs or ():
        if c not in pipeline.CONFIGS:
            raise SystemExit(
                f"msjax run: unknown --config {c!r}; valid: {', '.join(pipeline.CONFIGS)}"
            )
    if args.euroc is not None:
        if not os.path.isdir(args.euroc):
            raise SystemExit(f"msjax run: --euroc {args.euroc!r} is not a folder")
        seq = euroc.read_sequence(args.euroc)
        if seq.groundtruth is None or seq.imu is None:
            raise SystemExit(f"msjax run: {args.euroc} needs imu0/ and ground truth")
    else:
        if args.sequence not in synthetic.GRID:
            raise SystemExit(
                f"msjax run: unknown sequence {args.sequence!r}; valid names: "
                + ", ".join(synthetic.GRID)
            )
        duration = RUN_DURATION if args.duration is None else args.duration
        seq = synthetic.sequence(
            args.sequence, seed=args.seed, duration=duration, resolution=args.resolution
        )
    if configs is None:
        configs = list(pipeline.available_configs(seq))
    _persistent_compilation_cache()
    result = pipeline.run_sequence(
        seq, configs, frames=args.frames, seed=args.seed, progress=not args.quiet,
        model=args.model, workers=args.workers,
    )  # fmt: skip
    print(report.format_table(result))
    written = report.write_outputs(result, args.out, json_path=args.json)
    print(f"wrote {len(written)} files to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="msjax",
        description="Multi-spectral visual-inertial odometry in JAX.",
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
    p.add_argument("--trials", type=int, default=200, help="number of seeded problems (200)")
    p.add_argument("--points", type=int, default=200, help="correspondences per problem (200)")
    p.add_argument("--outliers", type=float, default=0.5, help="outlier fraction (0.5)")
    p.add_argument("--noise", type=float, default=1.0, help="pixel noise sigma, px (1.0)")
    p.add_argument("--hypotheses", type=int, default=256, help="most RANSAC hypotheses (256)")
    p.add_argument("--threshold", type=float, default=2.5, help="inlier threshold, px (2.5)")
    p.add_argument("--seed", type=int, default=0, help="random seed (0)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_ransac)

    p = sub.add_parser(
        "simulate",
        help="render a synthetic grid sequence into an EuRoC/ASL folder",
        description="Renders one of the 32 synthetic sequences traj{1-4}-{none,visible,thermal,"
        "both}-{empty,objects} (4 cameras, 200 Hz IMU, ground truth) and writes it as an "
        "EuRoC/ASL folder (PNG images, csv, YAML) that other VIO tools can read.",
    )
    p.add_argument("name", help="sequence name, e.g. traj1-none-empty")
    p.add_argument("--out", required=True, help="output folder (mav0/ is created inside)")
    p.add_argument("--seed", type=int, default=0, help="random seed (0)")
    p.add_argument("--duration", type=float, default=None, help="seconds (preset's own)")
    p.add_argument(
        "--resolution", type=_resolution, default=None,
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
        f"synthetic grid sequence (default {RUN_SEQUENCE}, {RUN_DURATION:g} s) or an EuRoC "
        "folder, prints ATE / RPE / drift per method and configuration, and writes TUM "
        "trajectories, PNG plots and summary.json to --out.",
    )
    p.add_argument("--sequence", default=RUN_SEQUENCE, help=f"grid name ({RUN_SEQUENCE})")
    p.add_argument("--seed", type=int, default=0, help="sequence and RANSAC seed (0)")
    p.add_argument("--euroc", default=None, help="run on this EuRoC/ASL folder instead")
    p.add_argument(
        "--config", action="append", default=None,
        help="configuration(s), repeatable or comma-separated (default: all available)",
    )  # fmt: skip
    p.add_argument("--out", default="msjax-out", help="output folder (./msjax-out)")
    p.add_argument("--json", default=None, help="also write the summary JSON here")
    p.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    p.add_argument(
        "--duration", type=float, default=None,
        help=f"synthetic sequence length, seconds ({RUN_DURATION:g})",
    )  # fmt: skip
    p.add_argument(
        "--resolution", type=_resolution, default=None,
        help="synthetic visible WxH (640x480); thermal scales with it",
    )  # fmt: skip
    p.add_argument(
        "--model", choices=("relative", "absolute"), default="relative",
        help="EKF measurement: relative pose by cloning (default) or chained absolute pose",
    )  # fmt: skip
    p.add_argument(
        "--workers", type=int, default=None,
        help="front-end threads (default: one per CPU core, at most 4)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)

    from msjax import montecarlo
    from msjax.eval import command as eval_command
    from msjax.nets import command as train_command

    eval_command.add_parser(sub)
    montecarlo.add_parser(sub)
    train_command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    try:
        return int(args.func(args))
    except BrokenPipeError:  # output piped into e.g. `head`
        return 0


if __name__ == "__main__":
    sys.exit(main())

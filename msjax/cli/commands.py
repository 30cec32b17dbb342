"""The commands `msjax info`, `ransac`, `simulate` and `run` (the others have a module each:
`msjax.cli.evaluate`, `montecarlo`, `train`)."""

import argparse
import json
import os
import platform
import sys
from typing import Any

from msjax.cli.args import one_line
from msjax.errors import InputError


def info(args: argparse.Namespace) -> int:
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


def ransac(args: argparse.Namespace) -> int:
    from msjax.studies import ransac as ransac_study

    report = ransac_study.pnp_ransac_study(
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
        print(ransac_study.format_report(report))
    return 0


def simulate(args: argparse.Namespace) -> int:
    import tempfile

    from msjax import files
    from msjax.data import euroc, kitti_writer, synthetic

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
            fmt = getattr(args, "format", "euroc")
            with files.atomic_dir(args.out, command="simulate", overwrite=args.overwrite) as tmp:
                if fmt == "euroc":
                    euroc.write_sequence(seq, tmp)
                elif fmt == "kitti":  # the visible pair only: KITTI has no IMU or thermal band
                    kitti_writer.write_odometry(seq, tmp)
                else:
                    _write_bag(seq, tmp, fmt)
            base = os.path.join(args.out, "mav0" if fmt == "euroc" else "")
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
    if fmt == "kitti":
        left, right = seq.stereo_pairs["visible"]
        print(f"  {n_frames} frames of {left} (image_0) and {right} (image_1); calib.txt, "
              "times.txt, poses.txt (left camera, KITTI's world); no IMU")  # fmt: skip
    else:
        print(f"  {n_frames} frames of {cams}; {imu} IMU samples; ground truth at the IMU rate")
    for modality, (t0, t1) in seq.metadata.get("interference", {}).items():  # type: ignore[attr-defined]
        print(f"  {modality} interference from {t0:.1f} s to {t1:.1f} s")
    return 0


SIMULATE_FORMATS = ("euroc", "rosbag2", "mcap", "rosbag1", "kitti")


def _write_bag(seq, folder: str | os.PathLike, fmt: str) -> None:
    """`<name>.bag` (ROS 1) or the `<name>` folder (ROS 2), Kalibr files and TUM ground truth."""
    from msjax.data import kalibr, rosbag, tum
    from msjax.vio import params

    bag = os.path.join(folder, seq.name + (".bag" if fmt == "rosbag1" else ""))
    topics = rosbag.write(bag, seq, fmt=fmt)
    kalibr.write_camchain(os.path.join(folder, "camchain-imucam.yaml"), seq.rig,
                          rostopic=topics)  # fmt: skip
    import numpy as np

    noise = params.for_sequence(seq).noise()
    rate = float(1.0 / np.median(np.diff(np.asarray(seq.imu.timestamps))))
    kalibr.write_imu(os.path.join(folder, "imu.yaml"), noise, rostopic=topics["imu"],
                     update_rate=rate)  # fmt: skip
    tum.write_tum(os.path.join(folder, "groundtruth.txt"), seq.groundtruth.trajectory)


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


def persistent_compilation_cache() -> None:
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


def load_params(path: str | None) -> Any:
    """`--params FILE` read (`msjax.vio.params.load`), None when not given.

    Raises:
        InputError: no such file, or not a parameter file (one line naming it).
    """
    if path is None:
        return None
    from msjax.vio import params as vio_params

    if not os.path.isfile(path):
        raise InputError(f"--params {path}: no such file")
    try:
        return vio_params.load(path)
    except ValueError as e:
        raise InputError(f"--params {path}: {one_line(e)}") from None


def _params_line(path: str | None, params: Any, seq: Any) -> str:
    """The line above `msjax run`'s table saying which filter parameters ran."""
    if params is None:
        return "filter parameters: none (no IMU: VO only)"
    noise = "" if params.vo_noise is None else ", with a learned heteroscedastic VO noise model"
    if path is None:
        source = getattr(seq, "metadata", {}).get("source", "")
        return f"filter parameters: the defaults of {source or 'the data source'}{noise}"
    return f"filter parameters: {path}{noise}"


def _method_list(values: list[str] | None) -> list[str]:
    """The learned methods of `--method` (classical is always run), checked before any work.

    Raises:
        InputError: an unknown method (one line naming the valid ones).
    """
    from msjax.vio import learned

    names: list[str] = []
    for v in values or ():
        for name in (m.strip() for m in v.split(",")):
            if not name or name == "classical":
                continue
            if name not in learned.METHODS:
                raise InputError(f"unknown --method {name!r}; valid: classical, "
                                 f"{', '.join(learned.METHODS)}")  # fmt: skip
            if name not in names:
                names.append(name)
    return names


def _learned_methods(args: argparse.Namespace, names: list[str], quiet: bool) -> dict[str, Any]:
    """The learned methods' weights: `--weights`, the cache, or trained now (said)."""
    if not names:
        return {}
    from msjax.studies import learned as learned_study

    out = {}
    for name in names:
        method, source = learned_study.load_or_train(name, weights=args.weights,
                                                     progress=not quiet)  # fmt: skip
        print(f"{name}: weights {source}")
        out[name] = method
    return out


def run(args: argparse.Namespace) -> int:
    from msjax import files
    from msjax.data import euroc, kitti, synthetic
    from msjax.studies import report
    from msjax.vio import pipeline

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
    bag = getattr(args, "bag", None)
    for flag in ("--calib", "--imu", "--topics"):
        if bag is None and getattr(args, flag[2:], None) is not None:
            raise InputError(f"{flag} is for --bag runs; give --bag PATH or leave {flag} out")
    params = load_params(args.params)
    learned_names = _method_list(getattr(args, "method", None))
    weights = getattr(args, "weights", None)
    if weights is not None:
        if len(learned_names) != 1:
            raise InputError("--weights is the weights of one learned --method (e.g. --method "
                             f"deepvio); got {len(learned_names)} learned methods")  # fmt: skip
        if not os.path.isfile(weights):
            raise InputError(f"--weights {weights}: no such file")
    if learned_names and configs is not None and pipeline.LEARNED_CONFIG not in configs:
        raise InputError(f"--method {','.join(learned_names)}: the learned methods' rows join "
                         f"the {pipeline.LEARNED_CONFIG} configuration; add it to --config")
    # Outputs are checked before the work: a long run never ends with an error about them.
    inputs = [args.euroc, args.kitti, args.params, bag, getattr(args, "calib", None),
              getattr(args, "imu", None), weights]  # fmt: skip
    files.check_output_dir(args.out, command="run", overwrite=args.overwrite, inputs=inputs)
    if args.json is not None:
        files.check_output_file(args.json, what="--json", overwrite=args.overwrite,
                                inputs=inputs)  # fmt: skip
        if files.is_inside(args.json, args.out):
            raise InputError(f"--json {args.json}: is inside --out {args.out}, which already "
                             "holds summary.json")  # fmt: skip
    recording = getattr(args, "rerun", None)
    if recording is not None:
        from msjax.studies import viewer

        if not viewer.available():
            raise InputError("--rerun needs the optional rerun-sdk: pip install "
                             "'msjax[viewer]' (or leave --rerun out)")  # fmt: skip
        files.check_output_file(recording, what="--rerun", overwrite=args.overwrite,
                                inputs=inputs)  # fmt: skip
        if files.is_inside(recording, args.out):
            raise InputError(f"--rerun {recording}: is inside --out {args.out}, which "
                             "msjax run replaces as a whole; write it beside")  # fmt: skip
        if args.json is not None and os.path.realpath(recording) == os.path.realpath(args.json):
            raise InputError(f"--rerun {recording}: is the --json file")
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
    elif bag is not None:
        from msjax.cli import bag as bag_input

        seq, bag_params = bag_input.read(args)
        params = params if params is not None else bag_params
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
    if learned_names and pipeline.LEARNED_CONFIG not in configs:
        raise InputError(f"--method {','.join(learned_names)}: sequence {seq.name!r} has no "
                         f"{pipeline.LEARNED_CONFIG} cameras (left visible and left thermal), "
                         "which the learned methods read")  # fmt: skip
    if learned_names and seq.imu is None:
        raise InputError(f"--method {','.join(learned_names)}: sequence {seq.name!r} has no "
                         "IMU, and the learned methods take its samples between the frames")
    persistent_compilation_cache()
    learned = _learned_methods(args, learned_names, args.quiet)
    # Every source `msjax run` reads has an IMU preset or no IMU (`params.PRESETS`).
    result = pipeline.run_sequence(
        seq, configs, frames=args.frames, seed=args.seed, progress=not args.quiet,
        model=args.model, workers=args.workers, params=params, details=recording is not None,
        learned=learned or None,
    )  # fmt: skip
    if bag is not None:  # the bag's time policy and the IMU samples put at frame times
        result["input"] = {"bag": seq.metadata.get("bag", {}),
                           "imu_topic": seq.metadata.get("imu_topic"),
                           "imu_at_frames": seq.metadata.get("imu_at_frames")}  # fmt: skip
        print(bag_input.describe(result["input"]))
    if bag is not None and args.params is None and seq.imu is not None:
        print(f"filter parameters: the IMU noise of {args.imu}, the initial uncertainty of a "
              "self-initialised start")  # fmt: skip
    else:
        print(_params_line(args.params, result.get("params"), seq))
    print(report.format_table(result))
    with files.atomic_dir(args.out, command="run", overwrite=args.overwrite,
                          inputs=inputs) as tmp:  # fmt: skip
        written = report.write_outputs(result, tmp)
    if args.json is not None:
        files.atomic_write(args.json, report.summary_json(result))
        written.append(args.json)
    print(f"wrote {len(written)} files to {args.out}")
    if recording is not None:
        with files.atomic_path(recording) as tmp:
            logged = viewer.write_recording(tmp, seq, result, table=report.format_table(result))
        print(f"wrote the Rerun recording {recording}: {logged['frames']} frames, "
              f"{logged['images']} images, {logged['tracked']} tracked features, "
              f"{logged['ellipsoids']} covariance ellipsoids (open it with `rerun {recording}`)")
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

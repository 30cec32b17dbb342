"""`msjax eval REF EST`: ATE, RPE and KITTI drift of a trajectory file against a reference file.

Register with `add_parser(subparsers)`; `run(args)` returns 0 and raises
`msjax.errors.InputError` (or `FileNotFoundError`) for bad input at the boundary: a missing or
malformed file, no overlapping timestamps, no RPE pair; `msjax.cli.main` prints it on one line
and exits with code 2. Outputs (`--json`, `--plot`) are checked before anything is read: never
one of the input files, never a folder, and an existing file is replaced only when msjax eval
wrote it (a marked JSON or PNG, `msjax.files.is_own_file`) or with `--overwrite`; both are
written atomically.

Pipeline (evo's `evo_ape` / `evo_rpe` defaults): read both files; pair poses by nearest timestamp
within `--max-diff` (by index when either file is in KITTI format, which has no times); align the
estimate (`--align`, fitted to the first `--n-to-align` poses when given); APE translation
statistics; RPE when `--delta` is given (on the aligned estimate, so a Sim(3) scale applies,
as `evo_rpe -as`); KITTI drift when the reference path is at least 100 m long (the devkit's
100..800 m segments), or always with `--kitti` (then a path shorter than 100 m uses
`SHORT_SEGMENTS`, 1..8 m).
"""

import argparse
import json
import math
import os

import numpy as np

from msjax import files
from msjax.errors import InputError
from msjax.eval import association, metrics
from msjax.kinematics import Trajectory

FORMATS = ("tum", "kitti", "euroc")
MAX_DELTA_FRAMES = 1e9
"""Largest `--delta` in frames (a larger one has no pair in any file, and would print as a
300-digit integer)."""


def _infer_format(path: str) -> str:
    return "euroc" if path.lower().endswith((".csv", ".csv.gz")) else "tum"


def read_trajectory(path: str, fmt: str) -> Trajectory:
    """Read a trajectory file in the given format with the msjax readers (raises on bad input)."""
    if not os.path.isfile(path):
        if os.path.isdir(path):
            raise InputError(f"{path}: is a folder, not a trajectory file")
        raise InputError(f"{path}: no such file")
    if fmt == "tum":
        from msjax.data import tum

        # Some estimators log a pose twice at one stamp (evo's V102.txt fixture); a Trajectory's
        # times are strictly increasing, so the first such pose is kept.
        traj = tum.read_tum(path, duplicates="keep_first")
    elif fmt == "kitti":
        from msjax.data import kitti

        traj = kitti.read_poses(path, times=None)
    elif fmt == "euroc":
        from msjax.data import euroc

        traj = euroc.read_groundtruth(path).trajectory
    else:
        raise InputError(f"unknown trajectory format {fmt!r} (expected one of {FORMATS})")
    if traj.num_poses == 0:
        # A file of comments (or nothing) is readable but holds no trajectory; said here,
        # naming the file, rather than later as an anonymous association failure.
        raise InputError(f"{path}: no poses (empty, or only comments) in {fmt} format")
    return traj


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the `eval` sub-command on an argparse `subparsers` object (`func=run`)."""
    from msjax.cli.args import positive_int

    p = subparsers.add_parser(
        "eval",
        help="ATE / RPE / KITTI drift of an estimated trajectory against a reference",
        description=__doc__.split("\n\n", 2)[2] + "\nExit code 0, or 2 for bad input (a "
        "missing or malformed file, no overlapping timestamps, no RPE pair, an output that "
        "is an input or an existing file msjax did not write)."
        if __doc__
        else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("ref", metavar="REF", help="reference (ground-truth) trajectory file")
    p.add_argument("est", metavar="EST", help="estimated trajectory file")
    p.add_argument("--format", choices=FORMATS, help="format of both files (default: from the "
                   "extension, .csv -> euroc, else tum)")
    p.add_argument("--ref-format", choices=FORMATS, help="format of REF (overrides --format)")
    p.add_argument("--est-format", choices=FORMATS, help="format of EST (overrides --format)")
    p.add_argument("--align", choices=metrics.ALIGNMENTS, default="se3",
                   help="alignment of the estimate to the reference (se3); posyaw: a yaw "
                   "about z and a translation, for visual-inertial estimates")
    p.add_argument("--n-to-align", type=positive_int, metavar="N",
                   help="fit the alignment to the first N associated poses only (default all)")
    p.add_argument("--delta", type=float, help="RPE pair distance; RPE is computed only if given")
    p.add_argument("--unit", choices=("frames", "m"), default="frames",
                   help="unit of --delta (frames)")
    p.add_argument("--all-pairs", action="store_true", help="RPE over all pairs, not consecutive")
    p.add_argument("--kitti", action="store_true",
                   help="always compute KITTI drift (short 1..8 m segments below 100 m of path)")
    p.add_argument("--max-diff", type=float, default=0.01,
                   help="largest time difference for association, s (0.01)")
    p.add_argument("--offset", type=float, default=0.0, help="time added to EST's stamps, s (0)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON")
    p.add_argument("--plot", metavar="PATH", help="write a PNG: top view and ATE over time")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --json / --plot file msjax eval did not write")
    p.set_defaults(func=run)
    return p


def _floats(stats) -> dict[str, float]:
    return {k: float(stats[k]) for k in metrics.STATISTICS}


def evaluate(ref: Trajectory, est: Trajectory, args: argparse.Namespace, by_index: bool) -> dict:
    """The results dict of `msjax eval` for two trajectories (raises `AssociationError`)."""
    if by_index:
        if ref.num_poses != est.num_poses:
            raise association.AssociationError(
                f"KITTI poses pair by index, but REF has {ref.num_poses} poses "
                f"and EST {est.num_poses}"
            )
        ref_idx = est_idx = np.arange(ref.num_poses)
    else:
        ref_idx, est_idx = association.associate(
            ref, est, max_diff=args.max_diff, offset=args.offset
        )
    r = Trajectory(*(np.asarray(x, np.float64)[ref_idx] for x in ref))
    e = Trajectory(*(np.asarray(x, np.float64)[est_idx] for x in est))
    n_to_align = getattr(args, "n_to_align", None)
    needed = {"se3": 3, "sim3": 3, "posyaw": 2}.get(args.align, 0)
    used = r.num_poses if n_to_align is None else min(n_to_align, r.num_poses)
    if used < needed:
        raise association.AssociationError(
            f"{args.align} alignment needs >= {needed} pairs, got {used}"
        )
    if n_to_align is not None and args.align in ("origin", "none"):
        raise InputError(f"--n-to-align applies to se3, sim3 and posyaw, not {args.align}")
    ape = metrics.ate(r, e, align=args.align, n_to_align=n_to_align)
    s = ape.alignment
    if not bool(s.valid):
        raise association.AssociationError("degenerate alignment (collinear or static positions)")
    from msjax.geometry import quaternion

    rot_q = quaternion.from_matrix(s.rotation)
    q_aligned = quaternion.multiply(rot_q[None], quaternion.normalize(e.quaternions))
    aligned = Trajectory(e.timestamps, np.asarray(ape.aligned_positions), np.asarray(q_aligned))
    out: dict = {
        "pairs": r.num_poses,
        "ape": _floats(ape.stats),
        "alignment": {
            "rotation": np.asarray(s.rotation).tolist(),
            "translation": np.asarray(s.translation).tolist(),
            "scale": float(s.scale),
        },
    }
    if args.delta is not None:
        delta = int(args.delta) if args.unit == "frames" else args.delta
        if args.unit == "frames" and delta != args.delta:
            raise InputError(f"--delta must be an integer number of frames, got {args.delta}")
        res = metrics.rpe(r, aligned, delta=delta, unit=args.unit, all_pairs=args.all_pairs)
        out["rpe"] = {**_floats(res.stats), "delta": delta, "unit": args.unit,
                      "pairs": int(res.pairs.shape[0])}
    path_length = float(np.sum(np.linalg.norm(np.diff(r.positions, axis=0), axis=1)))
    if args.kitti or path_length >= metrics.KITTI_SEGMENTS[0]:
        which = "kitti" if path_length >= metrics.KITTI_SEGMENTS[0] else "short"
        k = metrics.kitti_drift(r, aligned, lengths=which)
        out["kitti"] = {
            "translation_percent": float(k.translation_percent),
            "rotation_deg_per_m": float(k.rotation_deg_per_m),
            "segments": which,
            "num_segments": int(np.sum(k.counts)),
            "valid": bool(k.valid),
        }
    out["_aligned"] = aligned
    out["_ref"] = r
    out["_errors"] = np.asarray(ape.errors)
    return out


def _table(res: dict) -> str:
    lines = [f"pairs: {res['pairs']}", f"{'metric':<12}" + "".join(
        f"{k:>10}" for k in metrics.STATISTICS)]
    for name in ("ape", "rpe"):
        if name in res:
            lines.append(f"{name + ' (m)':<12}" + "".join(
                f"{res[name][k]:>10.4f}" for k in metrics.STATISTICS))
    if "kitti" in res:
        k = res["kitti"]
        lines.append(f"kitti ({k['segments']}): {k['translation_percent']:.3f} % , "
                     f"{k['rotation_deg_per_m']:.5f} deg/m over {k['num_segments']} segments")
    lines.append(f"alignment scale: {res['alignment']['scale']:.6f}")
    return "\n".join(lines)


def _check_arguments(args: argparse.Namespace) -> None:
    """Numbers and output paths, before any file is read (raises `InputError`)."""
    for name, lo in (("delta", 0.0), ("max_diff", 0.0), ("offset", None)):
        value = getattr(args, name)
        if value is None:
            continue
        option = "--" + name.replace("_", "-")
        if not math.isfinite(value):
            raise InputError(f"{option} must be a finite number, got {value}")
        if lo is not None and (value <= lo if name == "delta" else value < lo):
            raise InputError(f"{option} must be {'>' if name == 'delta' else '>='} {lo:g}, "
                             f"got {value}")  # fmt: skip
    if args.delta is not None and args.unit == "frames" and args.delta != int(args.delta):
        raise InputError(f"--delta must be an integer number of frames, got {args.delta}")
    if args.delta is not None and args.unit == "frames" and args.delta > MAX_DELTA_FRAMES:
        raise InputError(f"--delta must be at most {MAX_DELTA_FRAMES:g} frames, "
                         f"got {args.delta:g}")  # fmt: skip
    inputs = (args.ref, args.est)
    for option in ("json", "plot"):
        path = getattr(args, option)
        if path is not None:
            files.check_output_file(path, what=f"--{option}", inputs=inputs,
                                    overwrite=args.overwrite)  # fmt: skip
    if args.json is not None and args.plot is not None and (
        os.path.realpath(args.json) == os.path.realpath(args.plot)
    ):
        raise InputError(f"--json and --plot are the same file {args.json}")


def run(args: argparse.Namespace) -> int:
    """Run `msjax eval`; prints a table and returns 0 (raises `InputError` on bad input)."""
    _check_arguments(args)
    ref_fmt = args.ref_format or args.format or _infer_format(args.ref)
    est_fmt = args.est_format or args.format or _infer_format(args.est)
    ref = read_trajectory(args.ref, ref_fmt)
    est = read_trajectory(args.est, est_fmt)
    try:
        res = evaluate(ref, est, args, by_index="kitti" in (ref_fmt, est_fmt))
    except ValueError as exc:
        # Every failure here (too few pairs, no overlapping stamps, no RPE pair at this
        # --delta, the metrics' own checks) is about these two inputs: the message names them.
        raise InputError(f"{args.est} against {args.ref}: {exc}") from exc
    aligned, ref_used, errors = res.pop("_aligned"), res.pop("_ref"), res.pop("_errors")
    print(_table(res))
    if args.json:
        files.atomic_write(args.json, json.dumps(files.mark_json(res, "eval"), indent=2) + "\n")
    if args.plot:
        from msjax.eval import plots

        with files.atomic_path(args.plot) as tmp:
            plots.plot_evaluation(ref_used, aligned, errors, tmp)
            tmp.write_bytes(files.mark_png(tmp.read_bytes(), "eval"))
    return 0

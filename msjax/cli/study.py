"""`msjax study thesis`: the thesis's comparison over the synthetic grid, as one report folder.

Register with `add_parser(subparsers)`; `run_command(args)` returns the exit code (0; 1 when a
sequence failed) and raises `msjax.errors.InputError` for bad input (`msjax.cli.main`: one
line, exit code 2). Everything is checked before any work: the sequence, configuration and
method names, `--weights`, `--workers` with `--ray`, Ray being installed, and `--out`.

`--out` (default `./msjax-out/study`) is the study's own folder (`msjax.files` marker): the
same command again reuses every sequence it finished with the same settings and runs the rest
(`msjax.studies.thesis`); a non-empty folder the study did not write is refused unless
`--overwrite`, which replaces it as a whole.
"""

import argparse
import os
import sys

from msjax.cli.args import MAX_DURATION, duration_float, int_range, resolution, seed_int
from msjax.errors import InputError

DEFAULT_OUT = os.path.join("msjax-out", "study")
DEFAULT_DURATION = 4.0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `study` (with its one study, `thesis`) on an argparse `subparsers` object."""
    p = subparsers.add_parser(
        "study", help="the thesis's comparison: grid sequences x configurations x methods, "
        "as a report folder",
        description="Studies that write a report folder.",
    )  # fmt: skip
    studies = p.add_subparsers(dest="study", metavar="STUDY")
    studies.required = True
    t = studies.add_parser(
        "thesis",
        help="grid sequences x camera configurations x methods -> report.md, results.json",
        description="Runs synthetic grid sequences (default all 32: traj1-4 x interference "
        "none/visible/thermal/both x rounds empty/objects) through INS, stereo VO and the EKF "
        "of each camera configuration and through the learned methods, and writes a report "
        "folder: report.md (per-class tables of ATE, RPE and drift, a top view and an error "
        "against time per sequence), results.json, and each sequence's TUM trajectories and "
        "figures. A second invocation reuses the sequences it finished with the same "
        "settings.",
    )  # fmt: skip
    t.add_argument(
        "--sequences", default=None, metavar="NAMES",
        help="comma-separated grid names, e.g. traj1-none-empty,traj4-both-objects (all 32)",
    )  # fmt: skip
    t.add_argument(
        "--configs", default=None, metavar="NAMES",
        help="comma-separated configurations (all five: visible, thermal, multispectral, "
        "fourway, union)",
    )  # fmt: skip
    t.add_argument(
        "--methods", default="classical,deepvio", metavar="NAMES",
        help="comma-separated: classical (always run) and learned methods (deepvio: weights "
        "from --weights, else the cache, else trained once, a few minutes) "
        "(classical,deepvio)",
    )  # fmt: skip
    t.add_argument("--weights", default=None, metavar="FILE",
                   help="the one learned method's weights instead of the cached ones")
    t.add_argument(
        "--duration", type=duration_float, default=DEFAULT_DURATION,
        help=f"seconds per sequence, at most {MAX_DURATION:g} ({DEFAULT_DURATION:g})",
    )  # fmt: skip
    t.add_argument("--resolution", type=resolution, default=None,
                   help="visible WxH (640x480); thermal scales with it")
    t.add_argument("--seed", type=seed_int, default=0, help="world and RANSAC seed (0)")
    t.add_argument(
        "--workers", type=int_range(1, 256), default=1,
        help="worker processes on this machine, one sequence each at a time (1: this process)",
    )  # fmt: skip
    t.add_argument(
        "--ray", default=None, metavar="ADDRESS",
        help="run the sequences as Ray tasks: a cluster's address (auto, HOST:PORT, "
        "ray://HOST:10001) or local (a private local instance); needs the optional ray: "
        "pip install 'msjax[cluster]'",
    )  # fmt: skip
    t.add_argument("--out", default=DEFAULT_OUT, help=f"report folder (./{DEFAULT_OUT})")
    t.add_argument("--overwrite", action="store_true",
                   help="replace a non-empty --out folder msjax study did not write, or start "
                   "afresh in its own (default: reuse what it finished)")
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(func=run_command)
    return p


def _names(text: str | None, valid, what: str) -> list[str] | None:
    if text is None:
        return None
    names: list[str] = []
    for name in (v.strip() for v in text.split(",")):
        if not name:
            continue
        if name not in valid:
            shown = ", ".join(valid) if len(valid) < 10 else "traj{1-4}-{none,visible," \
                "thermal,both}-{empty,objects}"
            raise InputError(f"unknown {what} {name!r}; valid: {shown}")
        if name not in names:
            names.append(name)
    if not names:
        raise InputError(f"--{what} {text!r}: names nothing")
    return names


def run_command(args: argparse.Namespace) -> int:
    from msjax import files
    from msjax.data import synthetic
    from msjax.studies import thesis
    from msjax.vio import learned, pipeline

    sequences = _names(args.sequences, synthetic.GRID, "sequences") or list(synthetic.GRID)
    configs = _names(args.configs, pipeline.CONFIGS, "configs") or list(pipeline.CONFIGS)
    methods = [m for m in _names(args.methods, ("classical", *learned.METHODS), "methods") or []
               if m != "classical"]  # fmt: skip
    if methods and pipeline.LEARNED_CONFIG not in configs:
        raise InputError(f"--methods {','.join(methods)}: the learned methods' rows join the "
                         f"{pipeline.LEARNED_CONFIG} configuration; add it to --configs")
    if args.weights is not None:
        if len(methods) != 1:
            raise InputError("--weights is the weights of one learned method (e.g. --methods "
                             f"classical,deepvio); got {len(methods)} learned methods")
        if not os.path.isfile(args.weights):
            raise InputError(f"--weights {args.weights}: no such file")
    if args.ray is not None:
        if args.workers != 1:
            raise InputError("--workers is for this machine's processes; with --ray the "
                             "cluster's workers run the sequences: give one of them")
        if not thesis.ray_available():
            raise InputError("--ray needs the optional ray: pip install 'msjax[cluster]' (or "
                             "leave --ray out)")
    files.check_output_dir(args.out, command=thesis.COMMAND, overwrite=args.overwrite,
                           inputs=[args.weights])  # fmt: skip
    if args.ray is not None:  # before any JAX work (`thesis.start_ray`)
        thesis.start_ray(args.ray)
    try:
        return _study(args, sequences, configs, methods)
    finally:
        if args.ray is not None:
            import ray

            ray.shutdown()


def _study(args: argparse.Namespace, sequences: list[str], configs: list[str],
           methods: list[str]) -> int:  # fmt: skip
    import jax

    from msjax import files
    from msjax.cli.commands import persistent_compilation_cache
    from msjax.data import synthetic
    from msjax.studies import thesis

    plan = thesis.Plan(tuple(sequences), tuple(configs), tuple(methods), float(args.duration),
                       int(args.seed), args.resolution or synthetic.DEFAULT_RESOLUTION)
    persistent_compilation_cache()
    loaded = {}
    if methods:
        from msjax.studies import learned as learned_study

        for name in methods:
            loaded[name], source = learned_study.load_or_train(
                name, weights=args.weights, progress=not args.quiet)  # fmt: skip
            print(f"{name}: weights {source}")
    out = files.prepare_output_dir(args.out, command=thesis.COMMAND, overwrite=args.overwrite,
                                   keep=not args.overwrite, inputs=[args.weights])  # fmt: skip
    res = thesis.study(
        plan, out, methods=loaded, workers=args.workers, ray=args.ray,
        float32=args.float32,
        compile_cache=getattr(jax.config, "jax_compilation_cache_dir", None),
        progress=not args.quiet,
    )  # fmt: skip
    print(f"wrote {out / 'report.md'} and {out / 'results.json'}: {len(res['finished'])} of "
          f"{len(sequences)} sequences ({len(res['reused'])} reused), {res['wall_s']:.0f} s")
    if res["failed"]:
        print(f"msjax study: {len(res['failed'])} sequences failed (listed in the report); "
              "the same command again retries them", file=sys.stderr)  # fmt: skip
        return 1
    return 0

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
- `msjax study thesis`: grid sequences x camera configurations x methods (classical and the
  learned ones) into one report folder (`report.md`, `results.json`, each sequence's TUM files
  and figures; `msjax.studies.thesis`), in worker processes or on Ray; a second invocation
  reuses the sequences it finished.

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

from msjax.cli.app import INPUT_ERRORS, build_parser, drop_corrupt_compiled, main

__all__ = ["INPUT_ERRORS", "build_parser", "drop_corrupt_compiled", "main"]

"""Fault injection at scale (issue 13 item 6): N ESKF runs split over every fault class.

    python benchmarks/faults.py [--runs 10000] [--seconds 3] [--rate 100] [--chunk 256]

Simulated IMU + relative-pose VO on traj1 (`msjax.studies.montecarlo.study(..., faults=...)`, the
fault model of `msjax.studies.faults`), one compiled chunk function for all classes. Prints the
per-class table and the acceptance checks (0 non-finite, 0 divergences, every class with gross
faults rejected >= 95%, fault-free ANEES inside its 95% chi-square band) and writes
`benchmarks/results/faults.json` with the wall times and the machine description.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

from _common import machine, write_results  # noqa: E402

from msjax.studies import faults, montecarlo  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10_000)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    start = time.perf_counter()
    result = montecarlo.study(jax.random.key(args.seed), num_runs=args.runs,
                              seconds=args.seconds, imu_rate=args.rate, vo_rate=10.0,
                              chunk_size=args.chunk, progress=False,
                              faults=faults.FaultOptions())  # fmt: skip
    wall = time.perf_counter() - start
    print(result.table())
    print(
        f"{args.runs} runs of {args.seconds:g} s at {args.rate:g} Hz: {wall:.1f} s wall "
        f"(compile {result.compile_seconds:.1f} s, runs {result.total_seconds:.1f} s)"
    )
    none = next(r for r in result.reports if r.name == "none")
    checks = {
        "non_finite_zero": all(r.non_finite == 0 for r in result.reports),
        "diverged_zero": all(r.diverged == 0 for r in result.reports),
        "gated_at_least_95": all(r.gated is None or r.gated >= 0.95 for r in result.reports),
        "fault_free_anees_in_band": none.anees_band[0] <= none.anees <= none.anees_band[1],
    }
    for name, ok in checks.items():
        print(f"  {name}: {'pass' if ok else 'FAIL'}")
    path = write_results("faults", {
        "machine": machine(),
        "wall_seconds": wall,
        "checks": checks,
        "study": result.to_json(),
    })  # fmt: skip
    print(f"wrote {path}")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())

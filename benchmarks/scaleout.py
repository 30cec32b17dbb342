"""Scale-out of the Monte-Carlo study (issue 19 item 5): runs per second over devices and processes.

    python benchmarks/scaleout.py [--runs 512] [--seconds 10] [--chunk 256] [--quick]

Runs the same `msjax montecarlo` study (simulated IMU + relative-pose VO on traj1, the ESKF
vmapped over runs) in three layouts on this machine, each in fresh processes:

- one process with one CPU device (the default);
- one process with two forced host devices (`--xla_force_host_platform_device_count=2`), the
  chunk's runs sharded over them;
- two JAX processes (`jax.distributed`, coordinator on 127.0.0.1), one device each, the runs
  sharded over both.

Prints each layout's runs per second (the runs' wall time, compilation apart, from the study's
own `seconds_per_run`) and its ratio to the first, checks that all three give the same ANEES
(the same runs, `fold_in(key, run)`), and writes `benchmarks/results/scaleout.json`
(`scaleout.quick.json` with `--quick`).
"""

import argparse
import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

from _common import machine, write_results  # noqa: E402


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _layout(name: str, args, folder: pathlib.Path) -> dict:
    """Runs one layout's processes together; returns process 0's report plus the wall time."""
    out = folder / f"{name}.json"
    base = [sys.executable, "-m", "msjax", "montecarlo", "--runs", str(args.runs),
            "--seconds", str(args.seconds), "--chunk", str(args.chunk), "--quiet"]  # fmt: skip
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    if name == "two_devices":
        env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    if name == "two_processes":
        address = f"127.0.0.1:{_port()}"
        commands = [[*base, "--coordinator", address, "--num-processes", "2",
                     "--process-id", str(i), *(["--json", str(out)] if i == 0 else [])]
                    for i in (0, 1)]  # fmt: skip
    else:
        commands = [[*base, "--json", str(out)]]
    start = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for c in commands]  # fmt: skip
    texts = [p.communicate(timeout=1800) for p in procs]
    wall = time.perf_counter() - start
    for p, (_, err) in zip(procs, texts, strict=True):
        if p.returncode != 0:
            raise SystemExit(f"{name}: exit {p.returncode}\n{err[-2000:]}")
    report = json.loads(out.read_text())
    return {
        "processes": report["processes"],
        "devices": report["devices"],
        "seconds_per_run": report["seconds_per_run"],
        "runs_per_second": 1.0 / report["seconds_per_run"],
        "compile_seconds": report["compile_seconds"],
        "wall_seconds": wall,
        "anees": report["anees"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=512)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--quick", action="store_true", help="64 runs of 2 s")
    args = parser.parse_args()
    if args.quick:
        args.runs, args.seconds, args.chunk = 64, 2.0, 32
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("one_device", "two_devices", "two_processes"):
            results[name] = r = _layout(name, args, pathlib.Path(tmp))
            ratio = r["runs_per_second"] / results["one_device"]["runs_per_second"]
            print(f"{name:14s} {r['processes']} process(es), {r['devices']} device(s): "
                  f"{r['runs_per_second']:8.1f} runs/s ({1e3 * r['seconds_per_run']:.2f} ms per "
                  f"run), {ratio:.2f}x one device; compile {r['compile_seconds']:.1f} s, "
                  f"wall {r['wall_seconds']:.1f} s")  # fmt: skip
            r["ratio_to_one_device"] = ratio
    anees = [r["anees"] for r in results.values()]
    same = max(anees) - min(anees) <= 1e-9 * abs(anees[0])
    print(f"ANEES {anees[0]:.6f} in every layout: {'yes' if same else 'NO: ' + str(anees)}")
    path = write_results("scaleout", {
        "machine": machine(),
        "quick": args.quick,
        "runs": args.runs,
        "seconds": args.seconds,
        "chunk": args.chunk,
        "layouts": results,
        "same_anees": same,
    })  # fmt: skip
    print(f"wrote {path}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

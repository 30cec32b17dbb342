"""Shared helpers of the benchmark scripts: machine description, timing, result files."""

import json
import os
import pathlib
import platform
import time

import jax
import numpy as np

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def machine(**extra) -> dict:
    """What the numbers were measured on (platform, CPU count, JAX devices, versions)."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_devices": [str(d) for d in jax.devices()],
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "x64": bool(jax.config.read("jax_enable_x64")),
        **extra,
    }


def best_time(fn, *, repeats: int, inner: int = 1) -> float:
    """Best over `repeats` of the mean wall time (s) of `inner` calls of `fn()`, after a warm-up."""
    fn()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return float(best)


def write_results(name: str, payload: dict) -> pathlib.Path:
    """Write `payload` as `benchmarks/results/<name>.json` and return the path.

    A `--quick` run (`payload["quick"]` true) writes `<name>.quick.json` beside the committed
    full results instead of over them.
    """
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / (f"{name}.quick.json" if payload.get("quick") else f"{name}.json")
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


_BOOKKEEPING = ("parameter", "get-tuple-element", "constant", "tuple", "bitcast")


def loop_kernels(compiled) -> dict[str, int]:
    """Kernels per iteration of each `while` loop (a `lax.scan`) of a compiled XLA:CPU program.

    Counts the instructions of every while-body computation in `compiled.as_text()` other than
    bookkeeping (parameters, tuple access, constants, bitcasts): fusions, copies, dots,
    custom calls, nested conditionals. XLA:CPU runs each as its own kernel, so a scan step
    costs at least this many kernel dispatches; with `time_per_step / kernels` it says whether
    a step is bound by dispatch (tens of ns per kernel) or by arithmetic. Returns
    `{body name: kernel count}`.
    """
    import re

    text = compiled.as_text()
    bodies = set(re.findall(r"while\([^)]*\)[^\n]*?body=%?([\w.\-]+)", text))
    counts: dict[str, int] = {}
    for block in re.split(r"\n(?=%|ENTRY)", text):
        name = re.match(r"%?([\w.\-]+)", block)
        if not name or name.group(1) not in bodies:
            continue
        ops = re.findall(r"^\s+(?:ROOT\s+)?%\S+\s*=\s*\S+(?:\{[^}]*\})?\s+([\w\-]+)\(", block, re.M)
        counts[name.group(1)] = sum(op not in _BOOKKEEPING for op in ops)
    return counts


def peer(module: str, extra: str = "bench"):
    """`import module`, or None after printing that the peer is skipped and which extra has it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        print(f"{module}: skipped, not installed (pip install -e \".[{extra}]\" brings it)")
        return None

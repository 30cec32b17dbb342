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
    """Write `payload` as `benchmarks/results/<name>.json` and return the path."""
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path

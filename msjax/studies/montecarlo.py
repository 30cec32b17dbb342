"""Monte-Carlo drift and consistency studies of the ESKF on simulated IMU + VO (DESIGN.md §5, §12).

The runs, their two VO modes and the sample convention are those of `msjax.studies.simulation`
(`simulate_runs`; its public names are re-exported here). `study` runs the ESKF on each and
reduces the per-step pose errors to drift curves and the pose ANEES.

Scale-out: `study` runs the runs in chunks, each one jitted call of a `vmap` over runs. When
`len(jax.devices()) > 1` each chunk is sharded along the run axis over a
`jax.sharding.Mesh` of all devices (runs padded to a multiple of the device count, padding
dropped). Every run's randomness is `fold_in(key, run_index)`, so results do not depend on the
chunking or the device count. Several processes (one per host, or several on one machine): call
`jax.distributed.initialize()` in every process before `study` (under SLURM without arguments, or
with `coordinator_address=..., num_processes=..., process_id=...`; `msjax montecarlo
--coordinator HOST:PORT --num-processes N --process-id I`); `jax.devices()` then lists the
devices of all processes, each process runs its share of every chunk, and every process returns
all runs' statistics, the same as one process would (`tests/test_montecarlo.py` runs two
processes on 127.0.0.1).

Faults (`study(..., faults=FaultOptions(...))`, `msjax montecarlo --faults`,
`msjax.studies.faults`): the runs are split evenly over the fault classes (contiguous run indices,
so run r is the same run whatever the class count's chunking), each class's runs drawing their
faults from their own key inside the one jitted chunk function that all classes share (the class is
a traced `FaultParams`). The filter runs with the chi-square gate and the IMU limits of the options.
"""

from __future__ import annotations

import dataclasses
import functools
import platform
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from msjax.errors import InputError
from msjax.eval import metrics
from msjax.filters import eskf, imu
from msjax.studies import faults as fault_injection
from msjax.studies.simulation import (
    DEFAULT_INITIAL_SIGMA,
    DEFAULT_VO_SIGMA,
    MODES,
    Truth,
    make_config,
    make_scenario,
    model_of,
    pose_and_heading_errors,
    simulate_one,
    simulate_runs,
    trajectory_preset_of,
    truth_arrays,
)

__all__ = [
    "DEFAULT_INITIAL_SIGMA",
    "DEFAULT_VO_SIGMA",
    "MODES",
    "POSE_DOF",
    "StudyResult",
    "Truth",
    "model_of",
    "pose_and_heading_errors",
    "simulate_runs",
    "study",
    "trajectory_preset_of",
]

POSE_DOF = 6
"""Dimension of the pose error `[δp, δθ]` whose NEES is averaged."""


def _chunk_fn(mode: str, model):
    """(key, run indices, scenario, params) -> per-run, per-step errors and NEES."""

    def one(key, index, scen, params):
        inputs, initial, _, _ = simulate_one(jax.random.fold_in(key, index), scen, mode)
        out = eskf.run(params, inputs, initial, model=model)
        kin = scen.kinematics
        e, heading = pose_and_heading_errors(out.states, kin.positions[1:], kin.quaternions[1:])
        nees = metrics.nees(e, out.pose_covariance)
        return {
            "position_error": jnp.linalg.norm(e[:, :3], axis=-1),
            "heading_error": heading,
            "nees": nees.values,
            "nees_valid": nees.valid,
            "status": out.status,
        }

    return jax.vmap(one, in_axes=(None, 0, None, None))


class StudyResult(NamedTuple):
    """Statistics of a Monte-Carlo study (numpy arrays; per step k at `times[k]`).

    Attributes:
        config: the study's settings (dict of JSON scalars).
        times: (n,) s. distance: (n,) m travelled along the truth.
        position_error_mean, position_error_std: (n,) across runs (m).
        heading_error_mean, heading_error_std: (n,) across runs (rad).
        anees_series: (n,) ANEES of the 6-dof pose error at each step.
        anees: the time average of `anees_series`.
        anees_band: `(lo, hi)`, 95% band of the ANEES of `runs` consistent runs
            (`metrics.chi2_band(6, runs)`; conservative for the time average, which varies less).
        fraction_inside_band: share of steps whose ANEES lies in the band.
        final_position_error: (mean, std) at the last step (m).
        seconds_per_run: wall time of the runs after compilation, divided by the runs.
        compile_seconds: time to compile the chunk function.
        status_counts: counts of each status bit over all runs and steps.
        vo_steps: (m,) indices of the VO measurement steps.
    """

    config: dict
    times: np.ndarray
    distance: np.ndarray
    position_error_mean: np.ndarray
    position_error_std: np.ndarray
    heading_error_mean: np.ndarray
    heading_error_std: np.ndarray
    anees_series: np.ndarray
    anees: float
    anees_band: tuple[float, float]
    fraction_inside_band: float
    final_position_error: tuple[float, float]
    seconds_per_run: float
    compile_seconds: float
    status_counts: dict
    vo_steps: np.ndarray

    def to_json(self) -> dict:
        """The summary plus the drift curves at the VO steps, as JSON-serialisable values."""
        k = self.vo_steps

        def curve(a: np.ndarray) -> list[float]:
            return [float(x) for x in a[k]]

        return {
            **self.config,
            "anees": self.anees,
            "anees_band": [float(self.anees_band[0]), float(self.anees_band[1])],
            "fraction_inside_band": self.fraction_inside_band,
            "final_position_error": {
                "mean": self.final_position_error[0],
                "std": self.final_position_error[1],
            },
            "seconds_per_run": self.seconds_per_run,
            "compile_seconds": self.compile_seconds,
            "status_counts": self.status_counts,
            "devices": len(jax.devices()),
            "processes": jax.process_count(),
            "machine": f"{platform.machine()} {platform.system()} {platform.python_version()}",
            "curves": {
                "time": curve(self.times),
                "distance": curve(self.distance),
                "position_error_mean": curve(self.position_error_mean),
                "position_error_std": curve(self.position_error_std),
                "heading_error_mean": curve(self.heading_error_mean),
                "heading_error_std": curve(self.heading_error_std),
                "anees": curve(self.anees_series),
            },
        }


def study(
    key: Array,
    *,
    num_runs: int,
    sequence: str = "traj1-none-empty",
    seconds: float = 30.0,
    imu_rate: float = 200.0,
    vo_rate: float = 10.0,
    mode: str = "relative",
    noise: imu.ImuNoise = imu.MTI_G_710,
    filter_params: eskf.NoiseParams | None = None,
    vo_sigma: tuple[float, float] = DEFAULT_VO_SIGMA,
    initial_sigma: tuple[float, ...] = DEFAULT_INITIAL_SIGMA,
    chunk_size: int = 256,
    progress: bool = True,
    devices: list | None = None,
    faults: fault_injection.FaultOptions | None = None,
) -> StudyResult | fault_injection.FaultStudyResult:
    """Drift statistics and pose ANEES of `num_runs` ESKF runs, vmapped and sharded by chunk.

    Args:
        key: PRNG key; run r uses `fold_in(key, r)` (as `simulate_runs`).
        num_runs, sequence, seconds, imu_rate, vo_rate, mode, noise, vo_sigma, initial_sigma:
            as `simulate_runs`.
        filter_params: the filter's noise parameters; default the simulator's (`noise`).
        chunk_size: runs per jitted call (rounded up to a multiple of the device count).
        progress: tqdm bar over the chunks.
        devices: devices to shard over; default `jax.devices()` (module docstring).
        faults: None, or a `msjax.studies.faults.FaultOptions`: the runs are split over its classes
            and a `FaultStudyResult` is returned (module docstring; relative mode only).

    Returns:
        `StudyResult`, or `FaultStudyResult` with `faults`.

    Raises:
        ValueError: as `simulate_runs`; `InputError` for fault options that do not fit.

    Bar-Shalom et al. 2001 §5.4 (ANEES and its chi-square band).
    """
    if not isinstance(num_runs, int) or num_runs < 1:
        raise ValueError(f"num_runs must be an int >= 1, got {num_runs!r}")
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
    config = make_config(
        sequence=sequence, seconds=seconds, imu_rate=imu_rate, vo_rate=vo_rate, mode=mode
    )
    scen, _ = make_scenario(config, noise, vo_sigma, initial_sigma)
    params = eskf.NoiseParams.from_imu_noise(noise) if filter_params is None else filter_params
    model = model_of(mode)
    devs = list(jax.devices() if devices is None else devices)
    ndev = len(devs)
    chunk = min(chunk_size, num_runs)
    chunk = -(-chunk // ndev) * ndev
    if faults is not None:
        return _fault_study(key, config, scen, params, faults, num_runs=num_runs,
                            chunk_size=chunk_size, progress=progress, devs=devs)  # fmt: skip
    fn = _chunk_fn(mode, model)
    index_example = jnp.arange(chunk, dtype=jnp.int32)
    sharded = _Sharded(fn, devs, 2)
    start = time.perf_counter()
    compiled = sharded.lower(key, index_example, scen, params)
    compile_seconds = time.perf_counter() - start
    starts = list(range(0, num_runs, chunk))
    parts: list[dict] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_runs, desc=f"montecarlo {mode}", unit="run")
    start = time.perf_counter()
    for s in starts:
        indices = jnp.arange(s, s + chunk, dtype=jnp.int32)
        out = sharded.run(compiled, key, indices, scen, params)
        keep = min(chunk, num_runs - s)
        parts.append({k: np.asarray(v)[:keep] for k, v in out.items()})
        if bar is not None:
            bar.update(keep)
    elapsed = time.perf_counter() - start
    if bar is not None:
        bar.close()
    res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _statistics(config, scen, res, elapsed / num_runs, compile_seconds, num_runs)


class _Sharded:
    """A chunk function `fn(key, run indices, *shared)` jitted with its run axis sharded over
    `devs` (one device: plain `jit`). `lower(...)` compiles it; `run(compiled, ...)` returns the
    per-run outputs as numpy arrays.

    Several processes (`jax.distributed`, `mesh.is_multi_process`): each process passes the
    same arguments; they become global arrays from this process's pieces
    (`jax.make_array_from_callback`: the run indices split over the devices, the shared
    arguments replicated, the key as its raw data), and every process gets all runs' outputs
    back (`multihost_utils.process_allgather`). So `study` returns the same result in every
    process, equal to the single-process one.
    """

    def __init__(self, fn, devs: list, num_shared: int):
        self.multi = False
        self.runs: Any = None  # the run axis's sharding (None: one device)
        if len(devs) == 1:
            self.jitted = jax.jit(fn)
            return
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.array(devs), ("runs",))
        self.runs = NamedSharding(mesh, PartitionSpec("runs"))
        self.replicated = NamedSharding(mesh, PartitionSpec())
        self.multi = bool(mesh.is_multi_process)
        self.impl: Any = None  # the key's implementation, set by `_args` (multi-process)
        self.jitted = jax.jit(
            self._keyed(fn) if self.multi else fn,  # the key arrives as its raw data
            in_shardings=(self.replicated, self.runs, *[self.replicated] * num_shared),
            out_shardings=self.runs,
        )

    def _keyed(self, fn):
        def keyed(data, indices, *shared):
            return fn(jax.random.wrap_key_data(data, impl=self.impl), indices, *shared)

        return keyed

    def _global(self, x, sharding):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    def _args(self, key, indices, shared):
        if self.runs is None:
            return (key, indices, *shared)
        if not self.multi:
            return (key, jax.device_put(indices, self.runs), *shared)
        self.impl = jax.random.key_impl(key)
        data = self._global(jax.random.key_data(key), self.replicated)
        share = functools.partial(self._global, sharding=self.replicated)
        return (data, self._global(indices, self.runs), *jax.tree.map(share, tuple(shared)))

    def lower(self, key, indices, *shared):
        """The compiled chunk function for these argument shapes."""
        return self.jitted.lower(*self._args(key, indices, shared)).compile()

    def run(self, compiled, key, indices, *shared) -> dict:
        """`compiled`'s per-run outputs on the runs `indices`, as numpy arrays."""
        out = compiled(*self._args(key, indices, shared))
        if self.multi:
            from jax.experimental import multihost_utils

            out = multihost_utils.process_allgather(out, tiled=True)
        return jax.device_get(out)


@functools.cache
def _fault_chunk_fn():
    """(key, run indices, fault class, scenario, params, guards) -> per-run fault summaries.

    One function object (cached), so every study and class reuses its compilation.
    """
    model = model_of("relative")

    def one(key, index, fault, scen, params, guards):
        inputs, initial, draw, delivered = fault_injection.simulate_run(
            jax.random.fold_in(key, index), fault, kinematics=scen.kinematics,
            vo_index=scen.vo_index, noise=scen.noise, vo_sigma=scen.vo_sigma,
            initial_sigma=scen.initial_sigma,
        )  # fmt: skip
        out = eskf.run(params, inputs, initial, model=model, gate=guards[0],
                       imu_limits=(guards[1], guards[2]), hold_skipped=True)  # fmt: skip
        kin = scen.kinematics
        e, _ = pose_and_heading_errors(out.states, kin.positions[1:], kin.quaternions[1:])
        return fault_injection.summarize_run(out, e, draw, delivered, inputs, scen.vo_index - 1)

    return jax.vmap(one, in_axes=(None, 0, None, None, None, None))


def _fault_study(key, config, scen, params, options, *, num_runs, chunk_size, progress, devs):
    """`study` with faults: the runs split evenly over `options.classes` (module docstring)."""
    if not isinstance(options, fault_injection.FaultOptions):
        raise InputError(f"faults must be a FaultOptions, got {type(options).__name__}")
    if config.mode != "relative":
        raise InputError(f"faults need mode 'relative' (cloning), got {config.mode!r}")
    if config.stride < 2:
        raise InputError("faults need imu_rate / vo_rate >= 2 (a duplicate takes the next step)")
    classes = options.classes
    if num_runs < len(classes):
        raise InputError(f"faults: {num_runs} runs for {len(classes)} fault classes")
    if "blackout" in classes or "all" in classes:
        if options.blackout_seconds >= config.seconds:
            raise InputError(f"faults: blackout_seconds {options.blackout_seconds:g} must be "
                             f"shorter than the run ({config.seconds:g} s)")  # fmt: skip
    per = [num_runs // len(classes) + (c < num_runs % len(classes)) for c in range(len(classes))]
    first = np.concatenate([[0], np.cumsum(per)[:-1]])
    ndev = len(devs)
    pieces = -(-max(per) // chunk_size)
    chunk = -(-max(per) // pieces)
    chunk = -(-chunk // ndev) * ndev
    dtype = scen.kinematics.positions.dtype
    table = options.table(dtype)
    guards = jnp.asarray([options.gate(), options.accel_limit, options.gyro_limit], dtype)
    sharded = _Sharded(_fault_chunk_fn(), devs, 4)

    def row(c):
        return jax.tree_util.tree_map(lambda a: a[c], table)

    index_example = jnp.arange(chunk, dtype=jnp.int32)
    start = time.perf_counter()
    compiled = sharded.lower(key, index_example, row(0), scen, params, guards)
    compile_seconds = time.perf_counter() - start
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_runs, desc="montecarlo faults", unit="run")
    parts: list[dict] = []
    wall: dict[str, float] = {}
    for c, name in enumerate(classes):
        start = time.perf_counter()
        for s in range(0, per[c], chunk):
            indices = jnp.arange(first[c] + s, first[c] + s + chunk, dtype=jnp.int32)
            out = sharded.run(compiled, key, indices, row(c), scen, params, guards)
            keep = min(chunk, per[c] - s)
            parts.append({k: np.asarray(v)[:keep] for k, v in out.items()})
            if bar is not None:
                bar.update(keep)
        wall[name] = time.perf_counter() - start
    if bar is not None:
        bar.close()
    res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    class_of_run = np.repeat(np.arange(len(classes)), per)
    cfg = {
        "runs": num_runs, "mode": config.mode, "sequence": config.sequence,
        "seconds": config.seconds, "imu_rate": config.imu_rate, "vo_rate": config.vo_rate,
        "faults": dataclasses.asdict(options) | {"classes": list(classes)},
        "divergence": f"|position error| > {fault_injection.DIVERGENCE_SIGMAS:g} sigma "
                      "on an axis at any step, or a non-finite state",
    }  # fmt: skip
    return fault_injection.FaultStudyResult(
        config=cfg,
        reports=fault_injection.class_reports(res, class_of_run, classes),
        wall_seconds=wall,
        total_seconds=float(sum(wall.values())),
        compile_seconds=float(compile_seconds),
    )


def _statistics(config, scen, res, seconds_per_run, compile_seconds, num_runs) -> StudyResult:
    t, _, _, _, dist = (np.asarray(a) for a in truth_arrays(scen.kinematics))
    pe, he = res["position_error"], res["heading_error"]
    series = np.asarray(metrics.anees(res["nees"], mask=res["nees_valid"]))
    lo, hi = (float(b) for b in metrics.chi2_band(POSE_DOF, num_runs))
    status = res["status"]
    counts = {
        "imu_skipped": int(np.sum((status & 1) != 0)),
        "gated": int(np.sum((status & 2) != 0)),
        "unusable": int(np.sum((status & 4) != 0)),
        "nees_invalid": int(np.sum(~res["nees_valid"])),
    }
    cfg = {
        "runs": num_runs,
        "mode": config.mode,
        "sequence": config.sequence,
        "seconds": config.seconds,
        "imu_rate": config.imu_rate,
        "vo_rate": config.vo_rate,
    }
    return StudyResult(
        config=cfg,
        times=t,
        distance=dist,
        position_error_mean=pe.mean(axis=0),
        position_error_std=pe.std(axis=0),
        heading_error_mean=he.mean(axis=0),
        heading_error_std=he.std(axis=0),
        anees_series=series,
        anees=float(series.mean()),
        anees_band=(lo, hi),
        fraction_inside_band=float(np.mean((series >= lo) & (series <= hi))),
        final_position_error=(float(pe[:, -1].mean()), float(pe[:, -1].std())),
        seconds_per_run=float(seconds_per_run),
        compile_seconds=float(compile_seconds),
        status_counts=counts,
        vo_steps=np.asarray(scen.vo_index) - 1,
    )

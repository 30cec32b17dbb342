"""`msjax study thesis`: grid sequences x camera configurations x methods, as the thesis compares.

A study is a `Plan` (sequences of the synthetic grid, configurations, learned methods, duration,
world seed, resolution) run sequence by sequence into one report folder:

    <out>/sequences/<name>/summary.json   the `msjax run` summary of that sequence, with the
                                          plan's `fingerprint` and its wall times
    <out>/sequences/<name>/*.tum          ground truth, INS and every configuration's estimates
    <out>/sequences/<name>/top_view.png   one panel per configuration: ground truth, INS, VO,
                                          EKF (and the learned rows in multispectral)
    <out>/sequences/<name>/errors.png     position error against time, per configuration
    <out>/methods/<name>.eqx              the learned methods' weights the study used
    <out>/results.json, <out>/report.md   every sequence's summary, the per-class tables
                                          (`msjax.studies.thesis_report`)

Each sequence runs where `study` sends it: in this process (`workers=1`), in `workers` spawned
processes on this machine, or as Ray tasks on a cluster (`ray="ADDRESS"`; the optional
`msjax[cluster]` extra; "local" starts a private local instance). Workers return their files'
bytes and this process writes them, so a cluster needs no shared disk. A sequence's folder is
written atomically once it finished, summary last, and the report is rewritten after each: an
interrupted study keeps every finished sequence, and the next `study` with the same plan reuses
each one whose fingerprint (the plan's settings for it, the weights' SHA-256, the msjax and
renderer versions) is unchanged, and runs the rest. A sequence whose run raised is reported as
failed (its folder is not written, so the next study retries it).
"""

import concurrent.futures
import hashlib
import json
import multiprocessing
import os
import pathlib
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, NamedTuple

from msjax import files
from msjax.data import synthetic
from msjax.version import __version__

COMMAND = "study"
"""The output-folder marker's command (`msjax.files`)."""
SUMMARY = "summary.json"
"""A finished sequence's summary (written last into its folder)."""


class Plan(NamedTuple):
    """What a study runs: `sequences` (grid names), `configs` (configuration names), `methods`
    (learned method names; classical always runs), `duration` (s), `seed` (world and RANSAC),
    `resolution` (visible W, H)."""

    sequences: tuple[str, ...]
    configs: tuple[str, ...]
    methods: tuple[str, ...] = ()
    duration: float = 4.0
    seed: int = 0
    resolution: tuple[int, int] = synthetic.DEFAULT_RESOLUTION

    def as_dict(self) -> dict[str, Any]:
        return {"sequences": list(self.sequences), "configs": list(self.configs),
                "methods": list(self.methods), "duration": self.duration, "seed": self.seed,
                "resolution": list(self.resolution)}  # fmt: skip


class Task(NamedTuple):
    """One sequence of a plan for a worker: `float32` the precision, `frontend_workers` the
    pipeline's front-end threads (None: its default), `compile_cache` JAX's persistent cache
    folder (None: off)."""

    name: str
    plan: Plan
    float32: bool = False
    frontend_workers: int | None = None
    compile_cache: str | None = None


def fingerprint(name: str, plan: Plan, weights: Mapping[str, str]) -> dict[str, Any]:
    """What a finished sequence's result depends on: a later study reuses it only when equal.
    `weights` maps each learned method to the SHA-256 of its weights file."""
    return {"sequence": name, "configs": sorted(plan.configs),
            "methods": {m: weights[m] for m in sorted(plan.methods)},
            "duration": float(plan.duration), "seed": int(plan.seed),
            "resolution": list(plan.resolution), "msjax": __version__,
            "renderer": synthetic.CODE_VERSION}  # fmt: skip


def sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def finished(out: str | os.PathLike, name: str, expected: Mapping[str, Any]) -> dict | None:
    """The summary of a sequence finished with the same fingerprint in `out`, else None."""
    path = pathlib.Path(out) / "sequences" / name / SUMMARY
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("fingerprint") != dict(expected):
        return None
    return data


# --------------------------------------------------------------------------- one sequence


def _png(plot: Callable[..., Any], *args, **kwargs) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "figure.png")
        plot(*args, path, **kwargs)
        return files.mark_png(pathlib.Path(path).read_bytes(), COMMAND)


def figures(result: Mapping[str, Any]) -> dict[str, bytes]:
    """`top_view.png` and `errors.png` of a `run_sequence` result (PNG bytes; `{}` without
    ground truth)."""
    from msjax.eval import plots
    from msjax.studies.report import kind

    gt = result["groundtruth"]
    trajs = result["trajectories"]
    if gt is None or not trajs:
        return {}
    panels = {}
    groups: dict[str, dict] = {"VO": {}, "EKF": {}}
    for config, by_method in trajs.items():
        panels[config] = dict(by_method)
        for method, traj in by_method.items():
            if method == "ins":
                continue
            label = config if method in ("vo", "ekf") else f"{config} {method.removesuffix('+ekf')}"
            groups[kind(method).upper()][label] = traj
    ins = next((t["ins"] for t in trajs.values() if "ins" in t), None)
    if ins is not None:
        for group in groups.values():
            group["INS"] = ins
    groups = {k: v for k, v in groups.items() if v}
    title = f"{result['sequence']} (seed {result['seed']})"
    out = {"top_view.png": _png(plots.plot_top_view_panels, panels, reference=gt, title=title)}
    if groups:
        out["errors.png"] = _png(plots.plot_error_against_time, gt, groups, title=title)
    return out


def run_task(task: Task, methods: Mapping[str, Any], weights: Mapping[str, str]) -> dict[str, Any]:
    """Run one sequence of a plan: `{"name", "summary", "files": {file name: bytes}}`.

    `methods` are the learned methods `{name: msjax.vio.learned.LearnedOdometry}` of the plan,
    `weights` their SHA-256 (for the fingerprint). Renders the sequence (into the frame cache,
    when on), runs `msjax.vio.pipeline.run_sequence`, and returns its summary (with the
    fingerprint and the wall times), TUM trajectories and figures.
    """
    from msjax.data import tum
    from msjax.studies import report
    from msjax.vio import pipeline

    plan = task.plan
    t0 = time.perf_counter()
    w, h = plan.resolution
    seq = synthetic.sequence(task.name, seed=plan.seed, duration=plan.duration,
                             resolution=(int(w), int(h)))  # fmt: skip
    if synthetic.cache_root() is not None:
        synthetic.render_all(seq, progress=False)
    t1 = time.perf_counter()
    result = pipeline.run_sequence(
        seq, plan.configs, seed=plan.seed, progress=False, workers=task.frontend_workers,
        learned={m: methods[m] for m in plan.methods} or None,
    )  # fmt: skip
    t2 = time.perf_counter()
    out: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        def tum_bytes(traj) -> bytes:
            path = os.path.join(tmp, "t.tum")
            tum.write_tum(path, traj.to_numpy())
            return pathlib.Path(path).read_bytes()

        if result["groundtruth"] is not None:
            out["groundtruth.tum"] = tum_bytes(result["groundtruth"])
        for config, by_method in result["trajectories"].items():
            for method, traj in by_method.items():
                if method == "ins":
                    out.setdefault("ins.tum", tum_bytes(traj))
                else:
                    out[f"{config}_{method}.tum"] = tum_bytes(traj)
    out.update(figures(result))
    summary = report.summary(result)
    summary["fingerprint"] = fingerprint(task.name, plan, weights)
    summary["wall_s"] = {"render": t1 - t0, "run": t2 - t1, "files": time.perf_counter() - t2}
    summary["timing"] = result.get("timing")
    return {"name": task.name, "summary": summary, "files": out}


_WORKER: dict[str, Any] = {}
"""A worker process's learned methods and their SHA-256 (`_init_worker`)."""


def _load_methods(blobs: Mapping[str, bytes]) -> dict[str, Any]:
    from msjax.vio import learned

    methods = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, blob in blobs.items():
            path = os.path.join(tmp, f"{name}.eqx")
            pathlib.Path(path).write_bytes(blob)
            methods[name] = learned.load(path)[0]
    return methods


def _init_worker(float32: bool, compile_cache: str | None, blobs: Mapping[str, bytes]) -> None:
    import jax

    jax.config.update("jax_enable_x64", not float32)
    if compile_cache:
        jax.config.update("jax_compilation_cache_dir", compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    _WORKER["methods"] = _load_methods(blobs)
    _WORKER["weights"] = {k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}


def _worker_task(task: Task) -> dict[str, Any]:
    return run_task(task, _WORKER["methods"], _WORKER["weights"])


def _ray_task(task: Task, blobs: Mapping[str, bytes]) -> dict[str, Any]:
    key = (task.float32, tuple(sorted((k, hashlib.sha256(v).hexdigest())
                                      for k, v in blobs.items())))  # fmt: skip
    if _WORKER.get("key") != key:  # a Ray worker process runs many tasks: load once
        _init_worker(task.float32, task.compile_cache, blobs)
        _WORKER["key"] = key
    return _worker_task(task)


def _failed(name: str, error: BaseException) -> dict[str, Any]:
    return {"name": name, "error": f"{type(error).__name__}: {' '.join(str(error).split())}"}


# --------------------------------------------------------------------------- executors


def _in_process(tasks, methods, weights) -> Iterator[dict[str, Any]]:
    for task in tasks:
        try:
            yield run_task(task, methods, weights)
        except Exception as e:  # recorded; the other sequences go on
            yield _failed(task.name, e)


def _processes(tasks, workers: int, blobs) -> Iterator[dict[str, Any]]:
    context = multiprocessing.get_context("spawn")  # JAX's threads do not survive a fork
    first = tasks[0]
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_init_worker,
        initargs=(first.float32, first.compile_cache, dict(blobs)),
    ) as pool:  # fmt: skip
        futures = {pool.submit(_worker_task, t): t.name for t in tasks}
        for future in concurrent.futures.as_completed(futures):
            try:
                yield future.result()
            except Exception as e:
                yield _failed(futures[future], e)


def ray_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def start_ray(address: str) -> None:
    """Connect to the Ray cluster at `address` ("local": start a private local instance).

    Call it before this process does any JAX work: Ray starts its processes by forking, which
    JAX (multithreaded once its backend is up) warns about. `study(..., ray=...)` connects by
    itself when no connection is up; `ray.shutdown()` ends it.
    """
    import ray

    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)  # fmt: skip


def _ray(tasks, address: str, blobs) -> Iterator[dict[str, Any]]:
    import ray

    started = not ray.is_initialized()
    start_ray(address)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        blobs_ref: Any = ray.put(dict(blobs))
        pending = {remote.remote(t, blobs_ref): t.name for t in tasks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                name = pending.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as e:
                    yield _failed(name, getattr(e, "cause", None) or e)
    finally:
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------- the study


def _write_sequence(out: pathlib.Path, done: Mapping[str, Any]) -> None:
    folder = out / "sequences" / done["name"]
    folder.parent.mkdir(parents=True, exist_ok=True)
    with files.atomic_dir(folder, command=COMMAND, overwrite=True) as tmp:
        for fname, blob in done["files"].items():
            (pathlib.Path(tmp) / fname).write_bytes(blob)
        text = json.dumps(files.mark_json(done["summary"], COMMAND), indent=2, allow_nan=False)
        (pathlib.Path(tmp) / SUMMARY).write_text(text + "\n")


def study(
    plan: Plan,
    out: str | os.PathLike,
    *,
    methods: Mapping[str, Any] | None = None,
    workers: int = 1,
    ray: str | None = None,
    float32: bool = False,
    compile_cache: str | None = None,
    say: Callable[[str], None] = print,
    progress: bool = False,
) -> dict[str, Any]:
    """Run `plan` into the report folder `out` (module docstring); returns `results.json`'s
    content. `out` must be prepared by the caller (`msjax.files.prepare_output_dir(...,
    keep=True)`, as `msjax study` does).

    Args:
        plan: what to run.
        out: the report folder.
        methods: the plan's learned methods `{name: LearnedOdometry}`; saved to
            `<out>/methods/<name>.eqx`, whose SHA-256 enters the fingerprint.
        workers: worker processes on this machine (1: this process).
        ray: a Ray address ("local", "auto", "HOST:PORT", "ray://HOST:PORT") to run the
            sequences as Ray tasks instead (`workers` is then unused; `start_ray`).
        float32: the workers' precision (default float64).
        compile_cache: the workers' persistent compilation cache folder (None: off).
        say: where progress lines go (one per finished sequence).
        progress: a tqdm bar over the sequences to run (the lines then print above it).
    """
    from msjax.studies import thesis_report
    from msjax.vio import learned

    out = pathlib.Path(out)
    methods = dict(methods or {})
    missing = [m for m in plan.methods if m not in methods]
    if missing:
        raise ValueError(f"study: no weights for the learned methods {missing}")
    weights, blobs = {}, {}
    for name in plan.methods:
        path = out / "methods" / f"{name}.eqx"
        path.parent.mkdir(parents=True, exist_ok=True)
        learned.save(path, methods[name])
        weights[name] = sha256(path)
        if workers > 1 or ray is not None:
            blobs[name] = path.read_bytes()
    summaries: dict[str, Any] = {}
    for name in plan.sequences:
        prior = finished(out, name, fingerprint(name, plan, weights))
        if prior is not None:
            summaries[name] = prior
    todo = [n for n in plan.sequences if n not in summaries]
    reused = sorted(summaries, key=plan.sequences.index)
    where = (f" on Ray ({ray})" if ray else f" in {min(workers, len(todo))} worker processes"
             if workers > 1 and len(todo) > 1 else "")  # fmt: skip
    say(f"{len(plan.sequences)} sequences: {len(reused)} finished earlier (reused), "
        f"{len(todo)} to run{where}")
    cores = os.cpu_count() or 1
    frontend = None if workers <= 1 else max(1, min(4, cores // workers))
    # A cluster's nodes keep no compile cache of this machine's path; a local instance does.
    cache = compile_cache if ray in (None, "local") else None
    tasks = [Task(n, plan, float32, frontend, cache) for n in todo]
    start = time.perf_counter()
    failed: dict[str, str] = {}

    def write_report() -> dict[str, Any]:
        ordered = {n: summaries[n] for n in plan.sequences if n in summaries}
        results = thesis_report.results(plan, ordered, failed, weights=weights, reused=reused,
                                        wall_s=time.perf_counter() - start)  # fmt: skip
        files.atomic_write(out / "results.json", json.dumps(
            files.mark_json(results, COMMAND), indent=2, allow_nan=False) + "\n")  # fmt: skip
        files.atomic_write(out / "report.md", thesis_report.markdown(results))
        return results

    if not tasks:
        return write_report()
    if ray is not None:
        stream: Iterable[dict[str, Any]] = _ray(tasks, ray, blobs)
    elif workers > 1 and len(tasks) > 1:
        stream = _processes(tasks, min(workers, len(tasks)), blobs)
    else:
        stream = _in_process(tasks, methods, weights)
    from tqdm import tqdm

    with tqdm(total=len(tasks), desc="study", unit="sequence", disable=not progress) as bar:
        line = bar.write if progress and say is print else say  # lines above the bar
        for k, done in enumerate(stream, start=1):
            name = done["name"]
            if "error" in done:
                failed[name] = done["error"]
                line(f"[{k}/{len(tasks)}] {name}: failed: {done['error']}")
            else:
                _write_sequence(out, done)
                summaries[name] = done["summary"]
                line(f"[{k}/{len(tasks)}] {name}: "
                     f"{thesis_report.sequence_line(done['summary'])}")  # fmt: skip
            write_report()
            bar.update(1)
    return write_report()


__all__ = ["COMMAND", "Plan", "Task", "figures", "fingerprint", "finished", "ray_available",
           "run_task", "sha256", "start_ray", "study"]  # fmt: skip

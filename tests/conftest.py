"""Strict test configuration (STYLE.md "Tests"): float64, rank and dtype promotion strict, fixed
keys; pyproject's `addopts` also checks msjax's annotations at runtime (jaxtyping + beartype)."""

import atexit
import os
import pathlib
import shutil
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# No implicit dtype promotion (float32 with float64, int with float): each cast is explicit.
jax.config.update("jax_numpy_dtype_promotion", "strict")


def _session_compile_cache() -> None:
    """One persistent XLA cache for the whole test session, shared by the xdist workers.

    Compilation is most of the suite's time, and the same program (estimate_motion, the ESKF
    run, ...) is compiled by many test files, by both workers, and by every in-process
    `msjax run`. The controller (or a run without xdist) makes a fresh folder, the workers
    inherit it through the environment, and the controller removes it at exit, so a session
    never reads another session's entries. A positive size limit turns on JAX's file lock
    (the `filelock` package), so one worker never reads an entry the other is still writing.
    """
    root = os.environ.get("MSJAX_TEST_COMPILE_CACHE")
    if not root:
        root = tempfile.mkdtemp(prefix="msjax-test-xla-")
        os.environ["MSJAX_TEST_COMPILE_CACHE"] = root
        atexit.register(shutil.rmtree, root, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", root)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_compilation_cache_max_size", 4 * 2**30)


_session_compile_cache()

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def unchecked():
    """A context manager that turns the test-time annotation checks off inside it.

    The run checks msjax's jaxtyping annotations with beartype (pyproject's `addopts`), so a
    call that breaks an annotation raises `jaxtyping.TypeCheckError` before the function runs.
    A test of the library's own bad-input errors (the one line a user sees, who runs without
    the checker) calls it inside `with unchecked():`.
    """
    import contextlib

    import jaxtyping

    @contextlib.contextmanager
    def off():
        jaxtyping.config.update("jaxtyping_disable", True)
        try:
            yield
        finally:
            jaxtyping.config.update("jaxtyping_disable", False)

    return off


@pytest.fixture
def key():
    """A fixed-seed PRNG key, so every test is reproducible."""
    return jax.random.key(0)


@pytest.fixture
def rng():
    """A fixed-seed numpy generator for reference computations."""
    return np.random.default_rng(0)


def data_dir() -> pathlib.Path | None:
    """The shared real-data folder: $MSJAX_DATA, else ../shared/data beside the project."""
    env = os.environ.get("MSJAX_DATA")
    candidates = [pathlib.Path(env)] if env else []
    candidates.append(pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data")
    for path in candidates:
        if path.is_dir():
            return path
    return None


REQUIRE_DATA = os.environ.get("MSJAX_REQUIRE_DATA", "") not in ("", "0")
"""Under `MSJAX_REQUIRE_DATA=1` (as `.ci/run` sets it) missing real data fails, not skips."""


def missing_data(what: str = "real data") -> None:
    """Skip the calling test for missing real data, or fail it under `MSJAX_REQUIRE_DATA=1`."""
    message = f"{what} not found: set $MSJAX_DATA or place it at ../shared/data"
    if REQUIRE_DATA:
        pytest.fail(f"{message} (MSJAX_REQUIRE_DATA=1: real-data tests must run)")
    pytest.skip(message)


def _max_map_count() -> int:
    try:
        return int(pathlib.Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return 0


MAPPING_BUDGET = _max_map_count() // 2
"""Half the kernel's limit of memory mappings per process (`vm.max_map_count`, 65530 by default;
0 where there is no /proc)."""


def _mappings() -> int:
    try:
        return pathlib.Path("/proc/self/maps").read_bytes().count(b"\n")
    except OSError:
        return 0


def pytest_runtest_teardown(item, nextitem):
    """Frees the compiled programs of earlier tests when the worker holds too many mappings.

    XLA:CPU keeps each compiled program's machine code in its own memory mappings (about 8 per
    program), and a compiled program lives as long as JAX's caches hold it. A test worker that
    compiled some 8000 programs reached the kernel's `vm.max_map_count` and LLVM aborted in
    the next compilation ("Unable to allocate section memory!", the slow pass's worker crash in
    `tests/vio/test_stereo_vo.py::test_vmap_equals_single`, with 65532 mappings in its core
    dump). Past half the limit, `jax.clear_caches()` drops the cached programs (a later test
    that needs one again reads it from the session's persistent compile cache); measured: 1500
    programs held 12498 mappings, 537 after the clear.
    """
    if MAPPING_BUDGET and _mappings() > MAPPING_BUDGET:
        import gc

        jax.clear_caches()
        gc.collect()


def pytest_sessionstart(session):
    if REQUIRE_DATA and data_dir() is None:
        raise pytest.UsageError(
            "MSJAX_REQUIRE_DATA=1 but no real data: set $MSJAX_DATA or place it at ../shared/data"
        )


@pytest.fixture
def shared_data() -> pathlib.Path:
    """Path of the real-data folder; skips the test with a reason when it is absent (fails
    under `MSJAX_REQUIRE_DATA=1`)."""
    path = data_dir()
    if path is None:
        missing_data()
    assert path is not None
    return path

"""A corrupt entry of the compiled-program cache is removed once and compiled anew (issue 13)."""

import subprocess
import sys
import textwrap

import pytest

from msjax import cli


@pytest.mark.slow  # moved from the default suite to keep it under 8 min on 2 cores
def test_corrupt_compiled_entry_is_dropped_so_the_next_run_writes_a_good_one(tmp_path):
    # JAX itself only warns on an unreadable entry and keeps it, so every later run would warn.
    # Three processes on one cache: fill it, corrupt every entry, then run twice more: the first
    # of those reads the corrupt entries (warns, drops them, writes good ones), the second warns
    # about nothing.
    script = textwrap.dedent(f"""
        import warnings
        import jax, jax.numpy as jnp
        from msjax import cli
        jax.config.update("jax_compilation_cache_dir", {str(tmp_path)!r})
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        dropped = []
        def show(message, *args, **kwargs):
            name = cli.drop_corrupt_compiled(message, {str(tmp_path)!r})
            if name is not None:
                dropped.append(name)
        warnings.showwarning = show
        print(float(jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.arange(3.0)).sum()))
        print("dropped", sorted(dropped))
    """)

    def run() -> str:
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                              timeout=120, check=True)  # fmt: skip
        return proc.stdout.strip().splitlines()[-1]

    assert run() == "dropped []"
    entries = [p for p in tmp_path.iterdir() if p.name.endswith("-cache")]
    assert entries
    for p in entries:
        p.write_bytes(b"\x00 not a compiled program")
    first = run()
    assert first.startswith("dropped [") and "jit__lambda" in first
    assert run() == "dropped []"


def test_other_warnings_are_left_alone(tmp_path):
    keep = tmp_path / "jit_f-0123-cache"
    keep.write_bytes(b"x")
    assert cli.drop_corrupt_compiled("some other warning about 'jit_f'", tmp_path) is None
    assert cli.drop_corrupt_compiled(
        "Error reading persistent compilation cache entry for 'jit_f': bad", None
    ) is None
    assert keep.exists()
    name = cli.drop_corrupt_compiled(
        "Error reading persistent compilation cache entry for 'jit_f': bad", tmp_path
    )
    assert name == "jit_f" and not keep.exists()

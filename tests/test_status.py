"""Tests of `msjax.status`, the one status vocabulary."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.status import Code, Flags, Status


class Outcome(Status):
    ok = Code(0, "")
    empty = Code(1, "nothing to do")
    broken = Code(2, "it broke")


class Events(Flags):
    skipped = Code(1, "skipped")
    gated = Code(2, "gated")
    bad = Code(4, "bad")


def test_codes_are_ints_with_names_and_messages():
    assert Outcome.names() == ("ok", "empty", "broken")
    assert Outcome.by_value() == {0: "ok", 1: "empty", 2: "broken"}
    assert Outcome.broken == 2 and Outcome.broken.name == "broken"
    assert Outcome.message(1) == "nothing to do" and Outcome.name(2) == "broken"
    with pytest.raises(ValueError, match="Outcome has no code 7"):
        Outcome.name(7)
    # Inside jit they are plain integers: selected with jnp.where, compared with ==.
    status = jax.jit(lambda x: jnp.where(x > 0, Outcome.ok, Outcome.broken))(jnp.array([1.0, -1]))
    assert np.asarray(status == Outcome.broken).tolist() == [False, True]
    assert Outcome.counts(np.array([0, 2, 2, 0, 0])) == {"ok": 3, "broken": 2}


def test_vocabularies_are_checked_when_defined():
    with pytest.raises(TypeError, match="0, 1, 2"):

        class Gap(Status):
            ok = Code(0)
            later = Code(2)

    with pytest.raises(TypeError, match="powers of two"):

        class NotBits(Flags):
            a = Code(1)
            b = Code(3)


def test_flags_combine_and_count_per_flag():
    s = np.array([0, Events.skipped | Events.gated, Events.gated, Events.bad])
    assert Events.names_of(int(s[1])) == ("skipped", "gated")
    assert Events.names_of(0) == ()
    assert Events.counts(s) == {"skipped": 1, "gated": 2, "bad": 1}


def test_check_raises_at_the_boundary_inside_and_outside_jit():
    x = jnp.arange(3.0)
    assert np.array_equal(Outcome.check(x, jnp.zeros(3, int)), x)
    with pytest.raises(eqx.EquinoxRuntimeError, match="solve: Outcome is not ok"):
        Outcome.check(x, jnp.array([0, 1, 0]), "solve")
    # Under `eqx.filter_jit` the error surfaces as itself (under `jax.jit`, wrapped by XLA).
    checked = eqx.filter_jit(lambda x, s: Events.check(x, s, "run", allowed=Events.gated))
    assert np.array_equal(checked(x, jnp.array([0, 2, 2])), x)
    with pytest.raises(eqx.EquinoxRuntimeError, match="run: Events flag set"):
        checked(x, jnp.array([0, 2, 3]))

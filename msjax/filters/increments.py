"""Strapdown increments and their prefix product: the parallel-in-time form of `filters.ins`.

With biases and gravity held, a strapdown step from a state `(p, v, R)` is that state
composed with an `Increment` `(ΔR, Δv, Δp, Δt)` of the IMU samples alone (the algebra of
preintegration; gravity and the initial velocity enter in closed form, `apply`). Increments
compose associatively (`compose`), so a trajectory is a prefix product (`states`). The prefix
runs on one 1-D array per component (structure of arrays), which XLA:CPU vectorises over the
samples. `filters.ins.integrate(scan="associative")` is the user-facing entry point.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from msjax.filters import prefix
from msjax.filters.state import NominalState
from msjax.geometry import quaternion


class Kinematic(NamedTuple):
    """The integrated part of the state: position, velocity, quaternion."""

    p: Array
    v: Array
    q: Array


class Increment(NamedTuple):
    """A body-frame strapdown increment over an interval, gravity and initial velocity left out.

    From a state `(p, v, R)` at the interval's start, the state at its end is
    `R' = R ΔR`, `v' = v + g Δt + R Δv`, `p' = p + v Δt + ½ g Δt² + R Δp` (`apply`), for any
    start: the increment depends on the IMU samples only (biases held), as in preintegration.

    Attributes:
        rotation: (..., 4) unit quaternion ΔR.
        velocity: (..., 3) Δv in the interval's start frame (m/s).
        position: (..., 3) Δp in the interval's start frame (m).
        duration: (...,) Δt (s).
    """

    rotation: Array
    velocity: Array
    position: Array
    duration: Array


def compose(a: Increment, b: Increment) -> Increment:
    """`a` then `b`: the increment over both intervals (associative; leading axes broadcast)."""
    return Increment(
        rotation=quaternion.multiply(a.rotation, b.rotation),
        velocity=a.velocity + quaternion.rotate(a.rotation, b.velocity),
        position=a.position + a.velocity * b.duration[..., None]
        + quaternion.rotate(a.rotation, b.position),
        duration=a.duration + b.duration,
    )  # fmt: skip


def apply(state0: NominalState, inc: Increment) -> NominalState:
    """The state after `inc` from `state0` (leading axes of `inc` broadcast; biases held)."""
    t = inc.duration[..., None]
    g = state0.gravity
    return state0._replace(
        position=state0.position + state0.velocity * t + 0.5 * g * t * t
        + quaternion.rotate(state0.quaternion, inc.position),
        velocity=state0.velocity + g * t + quaternion.rotate(state0.quaternion, inc.velocity),
        quaternion=quaternion.normalize(quaternion.multiply(state0.quaternion, inc.rotation)),
    )  # fmt: skip


def _q_mul(a: tuple, b: tuple) -> tuple:
    """Hamilton product on quaternions given as 4 component arrays (any common shape)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _q_rot(q: tuple, v: tuple) -> tuple:
    """`R(q) v` on component arrays, as `quaternion.rotate`."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz,
            vz + w * tz + x * ty - y * tx)  # fmt: skip


def _compose_components(a: tuple, b: tuple) -> tuple:
    """`compose` on `(q components, v components, p components, duration)` of 1-D arrays."""
    qa, va, pa, ta = a
    qb, vb, pb, tb = b
    rv, rp = _q_rot(qa, vb), _q_rot(qa, pb)
    v = tuple(x + y for x, y in zip(va, rv, strict=True))
    p = tuple(x + y * tb + z for x, y, z in zip(pa, va, rp, strict=True))
    return _q_mul(qa, qb), v, p, ta + tb


IDENTITY = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)


def states(x0: NominalState, raw: tuple, finite: Array, ok: Array) -> tuple[Kinematic, Array]:
    """`(p, v, q)` at `t_1 .. t_n` from the step increments by a prefix product, and skipped.

    Args:
        x0: the state at `t_0`.
        raw: the n steps' increments as component arrays `(q 4, v 3, p 3, dt)`, each (n,).
        finite: (n,) whether each increment is finite; `ok`: (n,) whether its step is taken.

    The prefix runs on one contiguous 1-D array per component (structure of arrays), by the
    blocked scan of `filters.prefix`. Returns the kinematic states (each (n, .)) and the (n,)
    mask of skipped steps (not taken, not finite, or a composed state held).
    """
    use = ok & finite
    inc = jax.tree.map(lambda x, e: jnp.where(use, x, e), raw, IDENTITY)
    q, v, p, t = prefix.scan(_compose_components, inc, IDENTITY)
    # apply: R0 ΔR, v0 + g t + R0 Δv, p0 + v0 t + ½ g t² + R0 Δp, on the components.
    q0, v0, p0, g = tuple(x0.quaternion), x0.velocity, x0.position, x0.gravity
    rv, rp = _q_rot(q0, v), _q_rot(q0, p)
    vel = [v0[i] + g[i] * t + rv[i] for i in range(3)]
    pos = [p0[i] + v0[i] * t + 0.5 * g[i] * t * t + rp[i] for i in range(3)]
    quat = list(_q_mul(q0, q))
    inv_norm = lax.rsqrt(functools.reduce(jnp.add, [c * c for c in quat]))
    quat = [c * inv_norm for c in quat]
    # A composed state that overflowed is replaced by the last finite one (`ins` module note).
    comps = pos + vel + quat
    ok_state = functools.reduce(jnp.logical_and, [jnp.isfinite(c) for c in comps])
    last = lax.cummax(jnp.where(ok_state, jnp.arange(ok.shape[0]), -1), axis=0)
    start = [*x0.position, *x0.velocity, *x0.quaternion]
    source = jnp.maximum(last, 0)
    held = [jnp.where(last >= 0, jnp.take(c, source), s0)
            for c, s0 in zip(comps, start, strict=True)]  # fmt: skip
    ys = Kinematic(jnp.stack(held[:3], -1), jnp.stack(held[3:6], -1), jnp.stack(held[6:], -1))
    return ys, ~use | ~ok_state

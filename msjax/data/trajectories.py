"""The four preset analytic trajectories of the synthetic data set (thesis 2.4.2, DESIGN.md §8).

A ground robot (Jackal-like) drives a closed planar curve inside the room of
`msjax.data.scene`: `traj1` an ellipse loop, `traj2` a figure-eight, `traj3` a rounded rectangle,
`traj4` an S-shaped back-and-forth (the 1:3 Lissajous curve `(a cos phi, b sin 3 phi)`).
The body (IMU) frame is x forward, y left, z up; its yaw follows the heading of the curve,
and small roll, pitch and height oscillations imitate the suspension on an uneven floor.
Everything is analytic in JAX: the curve phase advances uniformly,
`phi(t) = 2 pi laps t / duration`; velocities and accelerations are `jax.jacfwd` of the
position, and the body angular velocity is `vee(R_wbᵀ Ṙ_wb)` with `Ṙ_wb = jacfwd(R_wb)`. The
preset is a traced index (`lax.switch`) and samples go in padded chunks of 4096, so all four
presets and every length share one compilation.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.geometry import quaternion, so3
from msjax.kinematics import Kinematics

BODY_HEIGHT = 0.25  # IMU height above the floor, metres


class Preset(NamedTuple):
    """A preset trajectory: curve shape index, semi-axes (m), laps, default duration (s)."""

    shape: int
    a: float
    b: float
    laps: float
    duration: float


PRESETS: dict[str, Preset] = {
    "traj1": Preset(0, 2.8, 2.0, 2.0, 60.0),  # ellipse loop
    "traj2": Preset(1, 2.8, 1.8, 2.0, 90.0),  # figure-eight
    "traj3": Preset(2, 2.8, 2.0, 2.0, 75.0),  # rounded rectangle
    "traj4": Preset(3, 2.8, 1.2, 3.0, 120.0),  # S-curve back and forth
}


def _params(name: str) -> Float[Array, "4"]:
    if name not in PRESETS:
        raise ValueError(f"unknown trajectory preset {name!r}; valid: {sorted(PRESETS)}")
    p = PRESETS[name]
    return jnp.asarray(np.array([p.shape, p.a, p.b, 2.0 * np.pi * p.laps / p.duration]))


def _curve(params: Array, phi: Array) -> Array:
    a, b = params[1], params[2]
    k = 1.5  # rounded-rectangle sharpness

    def loop(phi):
        return jnp.stack([a * jnp.cos(phi), b * jnp.sin(phi)])

    def eight(phi):
        return jnp.stack([a * jnp.sin(phi), b * jnp.sin(2.0 * phi)])

    def rounded(phi):
        s = 1.0 / jnp.tanh(k)
        return jnp.stack([a * s * jnp.tanh(k * jnp.cos(phi)), b * s * jnp.tanh(k * jnp.sin(phi))])

    def scurve(phi):
        return jnp.stack([a * jnp.cos(phi), b * jnp.sin(3.0 * phi)])

    index = params[0].astype(jnp.int32)
    return jax.lax.switch(index, (loop, eight, rounded, scurve), phi)


def position(params: Float[ArrayLike, "4"], t: Float[ArrayLike, ""]) -> Float[Array, "3"]:
    """World position `p_wb(t)` (m) of the body at time t (s): the planar curve plus a bounce."""
    params = jnp.asarray(params)
    t = jnp.asarray(t, params.dtype)
    xy = _curve(params, params[3] * t)
    z = BODY_HEIGHT + 0.006 * jnp.sin(2.0 * np.pi * 0.41 * t + 0.7)
    return jnp.concatenate([xy, z[None]])


def _euler(params: Array, t: Array) -> Array:
    vxy = jax.jacfwd(lambda s: _curve(params, params[3] * s))(t)
    yaw = jnp.arctan2(vxy[1], vxy[0])
    roll = 0.02 * jnp.sin(2.0 * np.pi * 0.35 * t + 0.3)
    pitch = 0.015 * jnp.sin(2.0 * np.pi * 0.27 * t + 1.1)
    return jnp.stack([roll, pitch, yaw])


def rotation(params: Float[ArrayLike, "4"], t: Float[ArrayLike, ""]) -> Float[Array, "3 3"]:
    """`R_wb(t) = Rz(yaw) Ry(pitch) Rx(roll)`, yaw along the velocity of the curve."""
    params = jnp.asarray(params)
    t = jnp.asarray(t, params.dtype)
    roll, pitch, yaw = _euler(params, t)
    z = jnp.zeros_like(yaw)
    return (
        so3.exp(jnp.stack([z, z, yaw]))
        @ so3.exp(jnp.stack([z, pitch, z]))
        @ so3.exp(jnp.stack([roll, z, z]))
    )


def warp(t: Float[ArrayLike, ""], rest: Float[ArrayLike, ""]) -> Float[Array, ""]:
    """The trajectory's own time at time t after `rest` seconds at rest (`kinematics`'
    `static_start`): 0 until `rest`, then an ease-in over `RAMP` seconds whose rate rises
    from 0 to 1 with zero acceleration at both ends (`u³ - u⁴/2`), then `t - rest - RAMP/2`.
    The identity for `rest = 0`."""
    t = jnp.asarray(t)
    rest = jnp.asarray(rest, t.dtype)
    u = jnp.clip((t - rest) / RAMP, 0.0, 1.0)
    ramp = RAMP * (u**3 - 0.5 * u**4)
    warped = jnp.where(t - rest >= RAMP, t - rest - 0.5 * RAMP, ramp)
    return jnp.where(rest > 0, warped, t)


RAMP = 1.0
"""Seconds over which a static start speeds up to the trajectory's own pace."""


def _state(params: Array, t: Array, rest: Array):
    def pos(s):
        return position(params, warp(s, rest))

    def rot(s):
        return rotation(params, warp(s, rest))

    p = pos(t)
    v = jax.jacfwd(pos)(t)
    a = jax.jacfwd(jax.jacfwd(pos))(t)
    r = rot(t)
    r_dot = jax.jacfwd(rot)(t)
    w_body = so3.vee(r.T @ r_dot)
    return p, r, v, a, w_body


_CHUNK = 4096  # samples per call: one compilation serves every sequence length


@jax.jit
def _states_chunk(params: Array, t: Array, rest: Array):
    p, r, v, a, w = jax.vmap(_state, in_axes=(None, 0, None))(params, t, rest)
    return p, quaternion.from_matrix(r), v, a, w


def _states(params: Array, t: Array, rest: Array):
    n = t.shape[0]
    padded = jnp.pad(t, (0, (-n) % _CHUNK), mode="edge")
    parts = [
        _states_chunk(params, padded[i : i + _CHUNK], rest)
        for i in range(0, padded.shape[0], _CHUNK)
    ]
    return tuple(jnp.concatenate([part[j] for part in parts])[:n] for j in range(5))


def kinematics(
    name: str, timestamps: Float[ArrayLike, " n"], *, static_start: float = 0.0
) -> Kinematics:
    """Exact body kinematics of preset `name` ("traj1".."traj4") at `timestamps` (s, float64).

    `static_start` (s, >= 0): the body first stands still at the preset's start pose for that
    long, then eases into the preset's motion over `RAMP` seconds (`warp`; a test of starting
    at rest). The preset's trajectories themselves are unchanged (`static_start=0`).

    Returns:
        `msjax.kinematics.Kinematics`: quaternions `q_wb`, positions, world velocities and
        accelerations (gravity excluded), body angular velocities (rad/s), all float64 when
        x64 is enabled (evaluate in float64: the IMU simulation differentiates nothing further,
        but ground truth should be exact).
    """
    if not static_start >= 0.0:
        raise ValueError(f"static_start must be >= 0 seconds, got {static_start}")
    t = jnp.asarray(np.asarray(timestamps, np.float64))
    params = _params(name).astype(t.dtype)
    p, q, v, a, w = _states(params, t, jnp.asarray(static_start, t.dtype))
    return Kinematics(t, q, p, v, a, w)


def default_duration(name: str) -> float:
    """The preset's default duration in seconds."""
    _params(name)
    return PRESETS[name].duration

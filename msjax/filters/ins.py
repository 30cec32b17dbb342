"""Strapdown inertial navigation: propagate a `NominalState` through IMU samples.

Sample convention: measurement k is taken at time `t_k`; step k goes from `t_k` to
`t_{k+1} = t_k + dt_k`. So n samples with n intervals give n + 1 states, `states[0] = state0`
at `t_0` and `states[k]` at `t_k`. To get exactly one state per sample time from timestamps
`t` (n,), pass `dt = append(diff(t), 0)`: the last step is then a no-op, `states[:n]` lie at
`t_0 .. t_{n-1}`, and every sample still takes part in the interpolation below.

Methods (`method=`):
- `"euler"`: DESIGN.md §4, Solà 2017 §5.4.1 discrete nominal kinematics, measurement k held
  over step k (first order):
  `p <- p + v dt + ½ (R (a_m - a_b) + g) dt²`, `v <- v + (R (a_m - a_b) + g) dt`,
  `q <- q ⊗ Exp((w_m - w_b) dt)`.
- `"midpoint"` (second order) and `"rk4"` (classical Runge-Kutta, fourth order) integrate the
  continuous kinematics `ṗ = v`, `v̇ = R(q) (a_m(t) - a_b) + g`, `q̇ = ½ q ⊗ (w_m(t) - w_b)`
  with the measurements as functions of time, evaluated at `t_k`, `t_k + dt_k / 2` and
  `t_{k+1}` by cubic (4-point) Lagrange interpolation of the samples on the stencil
  `k-1 .. k+2`, shifted one-sided at the ends (the last step extrapolates from the last four
  samples). Interpolation is fourth-order accurate, so RK4 stays fourth order overall. The
  quaternion is renormalised after every step.

Biases and gravity are constant during propagation (DESIGN.md §16 corrects thesis eq. 34-36).

Parallel in time (`scan="associative"`, the default): with biases and gravity held, every
method's step from a state `(p, v, R)` is that state composed with the step from the identity
without gravity, an `Increment` `(ΔR, Δv, Δp, Δt)` of the samples alone (the algebra of
preintegration; gravity and the initial velocity enter in closed form; `filters.increments`).
Increments compose associatively, so the trajectory is a prefix product (`filters.prefix`, a
blocked scan: the same numbers as `lax.associative_scan`, faster on a CPU), each step
vectorised over samples. `scan="sequential"`
is the reference `lax.scan` of `step`; the two agree to rounding (tests: 1e-9 relative over
1e5 samples).

Options and bad input (DESIGN.md §15):
- `smooth=True` is the thesis's "derivative smoothing with a window size of three": each
  measurement is replaced by the centred 3-sample moving average (2 samples at the ends) before
  integration. It is a low-pass filter with an `O(dt²)` bias, so it caps every method at second
  order; off by default.
- A sample with any non-finite gyro or accel value is invalid: it is replaced by the last valid
  sample (the first valid one for leading invalid samples), i.e. zero-order hold over dropouts,
  and counted. If no sample is valid, every step is skipped.
- A step with `dt <= 0` or non-finite does nothing (state unchanged) and is counted; checking
  timestamps is the loaders' job. If a stencil's sample times are (nearly) coincident, that
  step uses sample k at all its stages instead of the interpolant.
- A step whose result is not finite (overflow) is rejected: the state stays, and it is counted.
  So the returned states are finite whenever `state0` is. In the associative form a step is
  rejected when its increment is not finite, and a composed state that is not finite is
  replaced by the last finite one (both counted).
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int

from msjax.filters import increments
from msjax.filters.state import NominalState
from msjax.geometry import quaternion
from msjax.geometry.arrays import as_float, small_angle_threshold

METHODS = ("euler", "midpoint", "rk4")
SCANS = ("associative", "sequential")

# A stencil whose nodes are closer than this fraction of its span is treated as degenerate.
_COINCIDENT = 1e-3


class InsInfo(NamedTuple):
    """Counts of what `integrate_with_info` could not use.

    Attributes:
        num_invalid_samples: () int, samples with a non-finite gyro or accel value (held).
        num_skipped_steps: () int, steps that left the state unchanged (`dt <= 0` or not finite,
            no valid sample at all, or a non-finite result).
    """

    num_invalid_samples: Int[Array, ""]
    num_skipped_steps: Int[Array, ""]


def _fill_invalid(samples: Array) -> tuple[Array, Array, Array]:
    """Hold the last valid row over invalid (non-finite) rows; leading ones take the first valid.

    Returns the filled (n, c) samples, the (n,) invalid mask, and whether any row is valid.
    """
    n = samples.shape[0]
    valid = jnp.all(jnp.isfinite(samples), axis=-1)
    index = jnp.arange(n)
    last_valid = lax.cummax(jnp.where(valid, index, -1), axis=0)
    first_valid = jnp.argmax(valid)
    source = jnp.where(last_valid < 0, first_valid, last_valid)
    filled = samples[source]
    any_valid = jnp.any(valid)
    filled = jnp.where(any_valid, filled, jnp.zeros_like(filled))
    return filled, ~valid, any_valid


def _smooth3(samples: Array) -> Array:
    """Centred 3-sample moving average over axis 0, over the 2 available samples at the ends."""
    n = samples.shape[0]
    if n < 2:
        return samples
    padded = jnp.concatenate([jnp.zeros_like(samples[:1]), samples, jnp.zeros_like(samples[:1])])
    total = padded[:-2] + padded[1:-1] + padded[2:]
    count = jnp.full((n,), 3.0, samples.dtype).at[0].set(2.0).at[-1].set(2.0)
    return total / count[:, None]


def _offset_table(dt: Array) -> Array:
    """(n, 7) times `t_{k+r} - t_k` for r = -3..3 from the step lengths (no global cumsum).

    Summing at most three local intervals keeps the offsets accurate in float32 on long runs.
    Entries with `k + r` outside 0..n-1 are never read.
    """
    n = dt.shape[0]
    z = jnp.zeros((3,), dt.dtype)
    p = jnp.concatenate([z, dt, z])  # p[k + 3 + r] = dt_{k + r}

    def shifted(r: int) -> Array:
        return p[3 + r : 3 + r + n]

    f1 = shifted(0)
    f2 = f1 + shifted(1)
    f3 = f2 + shifted(2)
    b1 = -shifted(-1)
    b2 = b1 - shifted(-2)
    b3 = b2 - shifted(-3)
    return jnp.stack([b3, b2, b1, jnp.zeros_like(f1), f1, f2, f3], axis=-1)


def interpolate(samples: Array, dt: Array, fractions: tuple[float, ...]) -> tuple[Array, Array]:
    """Samples interpolated at `t_k + f dt_k` for each f, by Lagrange on the stencil k-1..k+2.

    Args:
        samples: (n, c) values at the sample times.
        dt: (n,) step lengths (s), already sanitised to be finite.
        fractions: evaluation points as fractions of each step.

    Returns:
        (len(fractions), n, c) values, and an (n,) mask of steps whose stencil is well
        conditioned (elsewhere the caller falls back to sample k).
    """
    n = samples.shape[0]
    m = min(4, n)
    k = jnp.arange(n)
    start = jnp.clip(k - 1, 0, n - m)
    nodes = start[:, None] + jnp.arange(m)[None, :]  # (n, m) sample indices
    table = _offset_table(dt)
    x = jnp.take_along_axis(table, nodes - k[:, None] + 3, axis=1)  # (n, m) times rel. t_k
    values = samples[nodes]  # (n, m, c)
    span = jnp.max(jnp.abs(x), axis=1)
    ok = jnp.ones((n,), bool)
    for i in range(m):
        for j in range(i + 1, m):
            ok = ok & (jnp.abs(x[:, i] - x[:, j]) > _COINCIDENT * span)
    safe_x = jnp.where(ok[:, None], x, jnp.arange(m, dtype=x.dtype)[None, :])
    out = []
    for f in fractions:
        tau = f * dt
        weights = []
        for i in range(m):
            w = jnp.ones_like(tau)
            for j in range(m):
                if j != i:
                    w = w * (tau - safe_x[:, j]) / (safe_x[:, i] - safe_x[:, j])
            weights.append(w)
        weight = jnp.stack(weights, axis=-1)  # (n, m)
        out.append(jnp.einsum("nm,nmc->nc", weight, values))
    return jnp.stack(out), ok


class _Kinematic(NamedTuple):
    """The integrated part of the state: position, velocity, quaternion."""

    p: Array
    v: Array
    q: Array


def _derivative(y: _Kinematic, gyro: Array, accel: Array, state0: NominalState) -> _Kinematic:
    """`(ṗ, v̇, q̇) = (v, R(q/|q|)(a_m - a_b) + g, ½ q ⊗ [0, w_m - w_b])`.

    A Runge-Kutta stage's quaternion is off the unit sphere by O(dt²); rotating by its unit
    direction keeps the step equivariant, `R(q ⊗ m) = R(q) R(m)`, so a step from any state is
    that state composed with the step from the identity (what `increments` uses).
    """
    omega = gyro - state0.gyro_bias
    v_dot = quaternion.rotate(quaternion.normalize(y.q), accel - state0.accel_bias) + state0.gravity
    pure = jnp.concatenate([jnp.zeros_like(omega[:1]), omega])
    return _Kinematic(y.v, v_dot, 0.5 * quaternion.multiply(y.q, pure))


def _axpy(y: _Kinematic, h: Array, d: _Kinematic) -> _Kinematic:
    return _Kinematic(y.p + h * d.p, y.v + h * d.v, y.q + h * d.q)


def _euler_step(y, dt, meas, state0):
    gyro, accel = meas[0, :3], meas[0, 3:]
    a_w = quaternion.rotate(y.q, accel - state0.accel_bias) + state0.gravity
    return _Kinematic(
        y.p + y.v * dt + 0.5 * a_w * dt * dt,
        y.v + a_w * dt,
        quaternion.integrate(y.q, gyro - state0.gyro_bias, dt),
    )


def _midpoint_step(y, dt, meas, state0):
    k1 = _derivative(y, meas[0, :3], meas[0, 3:], state0)
    k2 = _derivative(_axpy(y, 0.5 * dt, k1), meas[1, :3], meas[1, 3:], state0)
    out = _axpy(y, dt, k2)
    return out._replace(q=quaternion.normalize(out.q))


def _rk4_step(y, dt, meas, state0):
    k1 = _derivative(y, meas[0, :3], meas[0, 3:], state0)
    k2 = _derivative(_axpy(y, 0.5 * dt, k1), meas[1, :3], meas[1, 3:], state0)
    k3 = _derivative(_axpy(y, 0.5 * dt, k2), meas[1, :3], meas[1, 3:], state0)
    k4 = _derivative(_axpy(y, dt, k3), meas[2, :3], meas[2, 3:], state0)
    total = _Kinematic(
        *(a + 2.0 * b + 2.0 * c + d for a, b, c, d in zip(k1, k2, k3, k4, strict=True))
    )
    out = _axpy(y, dt / 6.0, total)
    return out._replace(q=quaternion.normalize(out.q))


_STEPS = {"euler": _euler_step, "midpoint": _midpoint_step, "rk4": _rk4_step}
FRACTIONS = {"euler": (0.0,), "midpoint": (0.0, 0.5), "rk4": (0.0, 0.5, 1.0)}
"""Where in a step each method evaluates the measurements (fractions of `dt`)."""


def step(
    state0: NominalState, samples: Float[ArrayLike, "m 6"], dt: Float[ArrayLike, ""], *,
    method: str = "euler",
) -> NominalState:
    """One step of the nominal kinematics (module note), the step `integrate` takes.

    Args:
        state0: unbatched nominal state at the step's start (its biases and gravity are held).
        samples: (m, 6) `[w_m, a_m]` at the step's fractions `FRACTIONS[method]` (m = 1
            for "euler", 2 for "midpoint", 3 for "rk4").
        dt: step length (s).
        method: "euler", "midpoint" or "rk4".

    Returns:
        The state after `dt` (position, velocity, quaternion moved; the rest unchanged). No
        checks of `dt` or finiteness: `integrate` and the ESKF's predict do those.
    """
    if method not in _STEPS:
        raise ValueError(f"method must be one of {tuple(_STEPS)}, got {method!r}")
    meas = jnp.asarray(samples)
    if meas.shape != (len(FRACTIONS[method]), 6):
        raise ValueError(f"samples must have shape {(len(FRACTIONS[method]), 6)} for "
                         f"{method!r}, got {meas.shape}")  # fmt: skip
    x = state0
    y = _STEPS[method](_Kinematic(x.position, x.velocity, x.quaternion), dt, meas, x)
    return x._replace(position=y.p, velocity=y.v, quaternion=y.q)


def _step_increments(meas: Array, dt: Array, method: str, x0: NominalState) -> tuple:
    """Per-step increments as component arrays `(q 4, v 3, p 3, dt)`, each (n,), and finite.

    Euler is written out on the components (structure of arrays: XLA:CPU vectorises over the
    samples); midpoint and RK4 map `step` from the identity state without gravity.
    """
    if method == "euler":
        h = dt
        w = [(meas[0, :, i] - x0.gyro_bias[i]) * h for i in range(3)]
        a = [meas[0, :, 3 + i] - x0.accel_bias[i] for i in range(3)]
        t2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        small = t2 < small_angle_threshold(t2.dtype)
        theta = jnp.sqrt(jnp.where(small, 1.0, t2))
        sine = jnp.sin(0.5 * theta) / theta
        sinc_half = jnp.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, sine)
        cos_half = jnp.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, jnp.cos(0.5 * theta))
        q = (cos_half, sinc_half * w[0], sinc_half * w[1], sinc_half * w[2])
        # Finite iff this is (|q| = 1; |a h| and |a h²| are below its square root); checked
        # on the inputs, as a check of the 10 outputs makes XLA:CPU recompute them.
        size = t2 + (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) * h * h * (1.0 + h * h)
        inc = (q, tuple(x * h for x in a), tuple(0.5 * x * h * h for x in a), h)
        return inc, jnp.isfinite(size)
    origin = x0._replace(gravity=jnp.zeros_like(x0.gravity))
    zero = jnp.zeros_like(x0.position)
    unit = jnp.zeros_like(x0.quaternion).at[0].set(1.0)

    def one(h: Array, m: Array) -> _Kinematic:
        return _STEPS[method](_Kinematic(zero, zero, unit), h, m, origin)

    y = jax.vmap(one)(dt, jnp.swapaxes(meas, 0, 1))
    finite = jnp.all(jnp.isfinite(jnp.concatenate([y.q, y.v, y.p], axis=-1)), axis=-1)
    return (tuple(y.q.T), tuple(y.v.T), tuple(y.p.T), dt), finite


def _associative(x0: NominalState, meas: Array, dt: Array, ok: Array, method: str):
    raw, finite = _step_increments(meas, dt, method, x0)
    ys, skipped = increments.states(x0, raw, finite, ok)
    return _Kinematic(ys.p, ys.v, ys.q), skipped


def _checked_inputs(
    state0: NominalState, gyro: ArrayLike, accel: ArrayLike, dt: ArrayLike
) -> tuple[NominalState, Array, Array, Array]:
    fields = [as_float(f) for f in state0]
    for name, f, size in zip(NominalState._fields, fields, (3, 3, 4, 3, 3, 3), strict=True):
        if f.shape != (size,):
            raise ValueError(
                f"state0.{name} must have shape ({size},) (integrate one trajectory; vmap over "
                f"batches), got {tuple(f.shape)}"
            )
    gyro, accel, dt = as_float(gyro), as_float(accel), as_float(dt)
    if gyro.ndim != 2 or gyro.shape[1] != 3:
        raise ValueError(f"gyro must have shape (n, 3), got {tuple(gyro.shape)}")
    if accel.shape != gyro.shape:
        raise ValueError(f"accel must have the shape of gyro {gyro.shape}, got {accel.shape}")
    n = gyro.shape[0]
    if dt.shape not in ((), (n,)):
        raise ValueError(f"dt must be a scalar or have shape ({n},), got {tuple(dt.shape)}")
    dtype = jnp.result_type(*fields, gyro, accel, dt)
    x0 = NominalState(*(f.astype(dtype) for f in fields))
    return x0, gyro.astype(dtype), accel.astype(dtype), jnp.broadcast_to(dt, (n,)).astype(dtype)


def integrate_with_info(
    state0: NominalState,
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    dt: Float[ArrayLike, " n"] | float,
    *,
    method: str = "euler",
    smooth: bool = False,
    scan: str = "associative",
) -> tuple[NominalState, InsInfo]:
    """Strapdown INS over n IMU samples, with counts of skipped input (module docstring).

    Args:
        state0: unbatched initial `NominalState` at `t_0` (vmap this function for batches).
        gyro: (n, 3) measured body angular rate `w_m` (rad/s), sample k at `t_k`.
        accel: (n, 3) measured specific force `a_m`, body frame (m/s²).
        dt: (n,) or scalar step lengths `dt_k = t_{k+1} - t_k` (s).
        method: `"euler"` (DESIGN.md §4, Solà 2017 §5.4), `"midpoint"` or `"rk4"` (static).
        smooth: apply the thesis's 3-sample moving average to the measurements (static).
        scan: `"associative"` (a prefix product of the step increments, `filters.prefix`:
            about 64 log_64(n) sequential steps) or `"sequential"` (one `lax.scan` of `step`, the
            reference); the same numbers to rounding (static).

    Returns:
        `NominalState` with a leading axis of n + 1 (`states[0] == state0`, `states[k]` at
        `t_k`; biases and gravity repeated), and `InsInfo`.

    Jit-able, `vmap`-able over trajectories, differentiable in the inputs.
    """
    if method not in _STEPS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if scan not in SCANS:
        raise ValueError(f"scan must be one of {SCANS}, got {scan!r}")
    x0, gyro, accel, dt = _checked_inputs(state0, gyro, accel, dt)
    n = gyro.shape[0]
    samples, invalid, any_valid = _fill_invalid(jnp.concatenate([gyro, accel], axis=-1))
    if smooth:
        samples = _smooth3(samples)
    dt_ok = jnp.isfinite(dt) & (dt > 0) & any_valid
    safe_dt = jnp.where(dt_ok, dt, 0.0)
    if n == 0:
        meas = jnp.zeros((len(FRACTIONS[method]), 0, 6), samples.dtype)
    elif method == "euler":
        meas = samples[None]
    else:
        meas, well_posed = interpolate(samples, safe_dt, FRACTIONS[method])
        meas = jnp.where(well_posed[None, :, None], meas, samples[None])
    if scan == "associative" and n > 0:
        ys, skipped = _associative(x0, meas, safe_dt, dt_ok, method)
        return _states_and_info(x0, ys, invalid, skipped)
    advance = functools.partial(_STEPS[method], state0=x0)

    def body(y: _Kinematic, inputs):
        h, ok, m = inputs
        new = advance(y, h, m)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(f)) for f in new]))
        use = ok & finite
        kept = _Kinematic(*(jnp.where(use, a, b) for a, b in zip(new, y, strict=True)))
        return kept, (kept, ~use)

    y0 = _Kinematic(x0.position, x0.velocity, x0.quaternion)
    _, (ys, skipped) = lax.scan(body, y0, (safe_dt, dt_ok, jnp.swapaxes(meas, 0, 1)), length=n)
    return _states_and_info(x0, ys, invalid, skipped)


def _states_and_info(
    x0: NominalState, ys: _Kinematic, invalid: Array, skipped: Array
) -> tuple[NominalState, InsInfo]:
    n = skipped.shape[0]

    def with_first(first: Array, rest: Array) -> Array:
        return jnp.concatenate([first[None], rest], axis=0)

    def repeated(f: Array) -> Array:
        return jnp.broadcast_to(f, (n + 1, *f.shape))

    states = NominalState(
        position=with_first(x0.position, ys.p),
        velocity=with_first(x0.velocity, ys.v),
        quaternion=with_first(x0.quaternion, ys.q),
        accel_bias=repeated(x0.accel_bias),
        gyro_bias=repeated(x0.gyro_bias),
        gravity=repeated(x0.gravity),
    )
    info = InsInfo(
        num_invalid_samples=jnp.sum(invalid.astype(jnp.int32)),
        num_skipped_steps=jnp.sum(skipped.astype(jnp.int32)),
    )
    return states, info


def integrate(
    state0: NominalState,
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    dt: Float[ArrayLike, " n"] | float,
    *,
    method: str = "euler",
    smooth: bool = False,
    scan: str = "associative",
) -> NominalState:
    """Strapdown INS over n IMU samples: the n + 1 states of `integrate_with_info`.

    Args and conventions as `integrate_with_info` (`states[0] == state0`, `states[k]` at `t_k`).
    """
    states, _ = integrate_with_info(
        state0, gyro, accel, dt, method=method, smooth=smooth, scan=scan
    )
    return states

"""Error-state extended Kalman filter (ESKF) with one stochastic pose clone (DESIGN.md §5).

Nominal state: `NominalState` (19 numbers, `msjax.filters.state`) plus a cloned pose
`(p_c, q_c)`. Error state (24), right (local) rotation perturbations `q = q̂ ⊗ Exp(δθ)`:

    δx = [δp (P 0:3), δv (V 3:6), δθ (TH 6:9), δa_b (AB 9:12), δw_b (WB 12:15), δg (G 15:18),
          δp_c (CP 18:21), δθ_c (CTH 21:24)]

The first 18 are those of `state.boxplus`; the clone is the pose at the last `clone` call, kept
for relative-pose measurements (stochastic cloning, Roumeliotis & Burdick 2002).

- `predict`: nominal by the Euler kinematics of `ins` (Solà 2017 §5.4.1, DESIGN.md §4);
  `F_x = ∂/∂δx [f(x̂ ⊕ δx) ⊖ f(x̂)]` at `δx = 0` by `jax.jacfwd` (clone block identity);
  `P <- F_x P F_xᵀ + F_i Q_i F_iᵀ` with the impulses of thesis eq. 44-47 / Solà eq. 262,
  `V_i = σ_ãn² dt² I`, `Θ_i = σ_w̃n² dt² I`, `A_i = σ_aw² dt I`, `Ω_i = σ_ww² dt I`, where
  `σ_ãn = σ_an / sqrt(dt)` is the per-sample standard deviation of the white-noise *density*
  `σ_an` of `ImuNoise` (so `V_i = σ_an² dt I`, the discretisation of `imu.simulate_measurements`).
- `update`: `H = ∂ h(x̂ ⊕ δx) / ∂δx` by `jax.jacfwd` of the model's residual, `S = H P Hᵀ + R`,
  `K = P Hᵀ S⁻¹` by a Cholesky solve, Joseph form, inject `x <- x ⊕ δx̂`, reset
  `P <- G P Gᵀ` with `G = blockdiag(I, I, I - [δθ/2]x, I, I, I, I, I - [δθ_c/2]x)`
  (thesis eq. 51-53, Solà 2017 §6.2-6.3).
- `run`: one `lax.scan` over IMU samples with masked measurement slots; optionally s slots per
  step (e.g. two VO modalities measuring the same interval), applied one after the other.

Bad input (DESIGN.md §15): an IMU sample with a non-finite value, or a step with `dt <= 0` or
non-finite, or a step whose result is not finite, leaves the filter unchanged (status bit 1);
with `run(..., imu_limits=...)` so does a sample beyond the platform's limits (an IMU spike).
A measurement that is non-finite, whose covariance is not symmetric positive definite, whose
innovation covariance fails its Cholesky factorisation or whose update is not finite leaves the
filter unchanged (status bit 4); one whose NIS exceeds the gate likewise (status bit 2). So the
filter state stays finite whenever the initial state is.
"""

from typing import Any, NamedTuple, Protocol, runtime_checkable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.errors import InputError
from msjax.filters import ins
from msjax.filters.error_state import (
    AB,
    CP,
    CTH,
    DIM,
    TH,
    WB,
    FilterState,
    G,
    NoiseParams,
    P,
    V,
    analytic_reset_jacobian,
    analytic_transition_jacobian,
    clone,
    initial_state,
    inject,
    process_noise,
    propagate,
    reset,
    reset_jacobian,
    symmetrize,
    transition_jacobian,
)
from msjax.filters.inputs import (
    RunInputs,
    check_timestamps,
    make_inputs,
    scatter,
)
from msjax.filters.state import ERROR_DIM, NominalState
from msjax.status import Code, Flags

# The error state and its algebra live in `error_state`, the inputs in `inputs`; both are part
# of this module's API.
__all__ = [
    "AB", "CP", "CTH", "DIM", "G", "GATED", "IMU_SKIPPED", "P", "TH", "UNUSABLE", "V", "WB",
    "FilterState", "FilterStatus", "Model", "NoiseParams", "RunInputs", "RunOutputs",
    "SmootherTerms", "UpdateInfo",
    "analytic_reset_jacobian", "analytic_transition_jacobian", "check_timestamps", "clone",
    "initial_state", "inject", "make_inputs", "measurement_jacobian", "predict",
    "process_noise", "reset", "reset_jacobian", "run", "run_jit", "scatter",
    "transition_jacobian", "update",
]  # fmt: skip

class FilterStatus(Flags):
    """What happened in one `run` step (`RunOutputs.status`, the OR of these bits; 0: nothing)."""

    imu_skipped = Code(1, "The IMU sample or its dt was unusable; the prediction was skipped.")
    gated = Code(2, "The measurement's NIS exceeded the gate; the update was skipped.")
    unusable = Code(4, "The measurement (or R, S or the update) was non-finite or not PD.")


IMU_SKIPPED = FilterStatus.imu_skipped
GATED = FilterStatus.gated
UNUSABLE = FilterStatus.unusable


class UpdateInfo(NamedTuple):
    """What one `update` did.

    Attributes:
        nis: () normalised innovation squared `yᵀ S⁻¹ y` (0 when the measurement was unusable).
        accepted: () bool, whether the update changed the state.
        innovation: (dim,) `y = z ⊖ h(x̂)` (0 when unusable).
        log_det: () `log det S` of the innovation covariance (0 when unusable): with `nis`, the
            innovation's negative log-likelihood `0.5 (nis + log_det)` up to a constant.
    """

    nis: Float[Array, ""]
    accepted: Bool[Array, ""]
    innovation: Float[Array, " dim"]
    log_det: Float[Array, ""]


@runtime_checkable
class Model(Protocol):
    """What `update` needs of a measurement model (see `msjax.filters.measurements`)."""

    @property
    def dim(self) -> int: ...

    def predict(self, fs: FilterState) -> Array: ...

    def residual(self, z: Array, prediction: Array) -> Array: ...


class SmootherTerms(NamedTuple):
    """Per step of `run(..., smoother=True)`, what `smoother.smooth` needs.

    Attributes:
        predicted: `FilterState` (leading (n,) axis) after the step's prediction.
        updated: after its measurement updates, before its clone.
        transition: (n, 24, 24) the error-state transition `Φ` from the last knot (a step with
            a measurement or a clone, after its clone) to the step's prediction.
    """

    predicted: FilterState
    updated: FilterState
    transition: Float[Array, "n 24 24"]


class RunOutputs(NamedTuple):
    """Per-step results of `run`.

    Attributes:
        states: `NominalState` with a leading (n,) axis, the estimate after step k.
        covariance_diag: (n, 24) diagonal of P after step k.
        pose_covariance: (n, 6, 6) covariance of `[δp, δθ]` after step k.
        nis: (n,) NIS of step k's measurement (0 if none or unusable); (n, s) in the slotted
            form.
        accepted: (n,) bool, whether step k's measurement was used; (n, s) slotted.
        innovations: (n, m) innovation of step k (0 if none or unusable); (n, s, m) slotted.
        log_det: (n,) `log det S` of step k's innovation (0 if none or unusable); (n, s)
            slotted. `0.5 (nis + log_det)` summed over the accepted updates is the innovation
            negative log-likelihood (`filters.tuning`).
        status: (n,) int32 `FilterStatus` bit flags, `IMU_SKIPPED | GATED | UNUSABLE`
            (slotted: the OR over the step's slots; `nis` / `accepted` tell the slots apart);
            `FilterStatus.counts(status)` counts the steps per flag, `FilterStatus.check`
            raises on the flags a caller does not accept.
        final: the `FilterState` after the last step.
        smoother: None, or with `run(..., smoother=True)` the `SmootherTerms` per step.
    """

    states: NominalState
    covariance_diag: Float[Array, "n 24"]
    pose_covariance: Float[Array, "n 6 6"]
    nis: Float[Array, "n ..."]
    accepted: Bool[Array, "n ..."]
    innovations: Float[Array, "n ... m"]
    log_det: Float[Array, "n ..."]
    status: Int[Array, " n"]
    final: FilterState
    smoother: SmootherTerms | None = None


# --------------------------------------------------------------------------- helpers


def _all_finite(tree) -> Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _select(ok: Array, new, old):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


# --------------------------------------------------------------------------- construction


# --------------------------------------------------------------------------- predict


def _within(gyro: Array, accel: Array, limits: tuple[Any, Any] | None) -> Array:
    """Whether `|w| <= limits[1]` and `|a| <= limits[0]` (squared norms: no sqrt, NaN-safe)."""
    if limits is None:
        return jnp.asarray(True)
    a_max, w_max = limits
    return (jnp.sum(accel * accel, axis=-1) <= jnp.square(a_max)) & (
        jnp.sum(gyro * gyro, axis=-1) <= jnp.square(w_max)
    )


def _predict(
    fs: FilterState, gyro: Array, accel: Array, dt: Array, params: NoiseParams,
    later: Array | None = None, limits: tuple[Any, Any] | None = None,
):
    """`predict` and whether it was applied.

    `later` (2, 6): the [gyro, accel] samples interpolated at mid-step and step end; when given
    the nominal state is integrated by RK4 (`ins`'s scheme) instead of Euler, while the
    covariance still uses the Euler-step Jacobian at the step's start (its error is second order
    in the already small error state). `limits`: `(accel_max, gyro_max)`, see `run`.
    """
    dtype = fs.covariance.dtype
    gyro, accel, dt = (jnp.asarray(a, dtype) for a in (gyro, accel, dt))
    ok = jnp.all(jnp.isfinite(gyro)) & jnp.all(jnp.isfinite(accel)) & jnp.isfinite(dt) & (dt > 0)
    ok = ok & _within(gyro, accel, limits)
    if later is not None:
        within = _within(later[:, :3], later[:, 3:], limits)
        ok = ok & jnp.all(jnp.isfinite(later)) & jnp.all(within)
    # Sanitised inputs keep the unused branch finite (so gradients through `where` stay finite).
    gyro = jnp.where(ok, gyro, 0.0)
    accel = jnp.where(ok, accel, 0.0)
    dt = jnp.where(ok, dt, 0.0)
    if later is None:
        nominal = propagate(fs.nominal, gyro, accel, dt)
    else:
        x = fs.nominal
        meas = jnp.concatenate(
            [jnp.concatenate([gyro, accel])[None], jnp.where(ok, later.astype(dtype), 0.0)]
        )
        nominal = ins.step(x, meas, dt, method="rk4")
    fx = jnp.eye(DIM, dtype=dtype).at[:ERROR_DIM, :ERROR_DIM].set(
        transition_jacobian(fs.nominal, gyro, accel, dt)
    )
    cov = symmetrize(fx @ fs.covariance @ fx.T + process_noise(params, dt, dtype))
    new = FilterState(nominal, fs.clone_position, fs.clone_quaternion, cov)
    ok = ok & _all_finite(new)
    return _select(ok, new, fs), ok, fx


def predict(
    fs: FilterState, gyro: Float[ArrayLike, "3"], accel: Float[ArrayLike, "3"],
    dt: Float[ArrayLike, ""], params: NoiseParams,
) -> FilterState:
    """One ESKF prediction over one IMU sample (DESIGN.md §5, Solà 2017 §5.4-5.5).

    Args:
        fs: filter state at `t_k`.
        gyro: (3,) `w_m` (rad/s); accel: (3,) `a_m` (m/s²), body frame, held over the step.
        dt: step length (s).
        params: `NoiseParams` (log densities).

    Returns:
        The state at `t_k + dt`: Euler nominal, `P <- F_x P F_xᵀ + Q` (symmetrised), clone
        unchanged. Unchanged if `dt <= 0`, an input is not finite, or the result is not finite.
    """
    return _predict(fs, jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt), params)[0]


# --------------------------------------------------------------------------- update


def measurement_jacobian(model: Model, fs: FilterState, z: Float[ArrayLike, " m"]):
    """Innovation `y = z ⊖ h(x̂)` and `H = ∂h(x̂ ⊕ δx)/∂δx` (dim, 24) by `jax.jacfwd`.

    `H = -∂/∂δx [z ⊖ h(x̂ ⊕ δx)]` at δx = 0, so that `y ≈ H δx + noise` (DESIGN.md §5).
    """
    z = jnp.asarray(z, fs.covariance.dtype)

    def r(dx):
        return model.residual(z, model.predict(inject(fs, dx)))

    zero = jnp.zeros((DIM,), fs.covariance.dtype)
    return r(zero), -jax.jacfwd(r)(zero)


def _update(fs: FilterState, model: Model, z, noise_cov, gate, enabled):
    """`update`, plus the status bits (`GATED`, `UNUSABLE`) it would set."""
    dtype = fs.covariance.dtype
    m = model.dim
    z = jnp.asarray(z, dtype)
    r = jnp.asarray(noise_cov, dtype)
    if z.shape != (m,) or r.shape != (m, m):
        raise InputError(
            f"{type(model).__name__} needs z ({m},) and noise_cov ({m}, {m}), got "
            f"{tuple(z.shape)} and {tuple(r.shape)}"
        )
    eye_m = jnp.eye(m, dtype=dtype)
    z_ok = jnp.all(jnp.isfinite(z))
    r = symmetrize(jnp.where(jnp.isfinite(r), r, 0.0))
    r_chol = jnp.linalg.cholesky(r)
    r_ok = jnp.all(jnp.isfinite(noise_cov)) & jnp.all(jnp.isfinite(r_chol))
    z = jnp.where(z_ok, z, 0.0)
    r = jnp.where(r_ok, r, eye_m)
    p = fs.covariance
    y, h = measurement_jacobian(model, fs, z)
    s = symmetrize(h @ p @ h.T + r)
    chol = jnp.linalg.cholesky(s)
    s_ok = jnp.all(jnp.isfinite(chol)) & jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(h))
    chol = jnp.where(s_ok, chol, eye_m)
    y = jnp.where(s_ok, y, 0.0)
    h = jnp.where(s_ok, h, 0.0)
    white = jax.scipy.linalg.solve_triangular(chol, y, lower=True)
    nis = jnp.sum(white * white)
    # Kᵀ = S⁻¹ H P: a Cholesky solve, never an inverse (STYLE.md).
    k = jax.scipy.linalg.cho_solve((chol, True), h @ p).T
    dx = k @ y
    a = jnp.eye(DIM, dtype=dtype) - k @ h
    p_joseph = a @ p @ a.T + k @ r @ k.T
    new = inject(fs, dx)._replace(covariance=reset(p_joseph, dx))
    usable = enabled & z_ok & r_ok & s_ok & _all_finite(new) & jnp.isfinite(nis)
    gated = usable & (False if gate is None else nis > gate)
    accepted = usable & ~gated
    code = jnp.where(enabled & ~usable, UNUSABLE, 0) | jnp.where(gated, GATED, 0)
    info = UpdateInfo(
        nis=jnp.where(usable, nis, 0.0),
        accepted=accepted,
        innovation=jnp.where(usable, y, 0.0),
        log_det=jnp.where(usable, 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol))), 0.0),
    )
    return _select(accepted, new, fs), info, code.astype(jnp.int32)


def update(
    fs: FilterState, model: Model, z: Float[ArrayLike, " m"], noise_cov: Float[ArrayLike, "m m"],
    *, gate: float | Float[ArrayLike, ""] | None = None,
) -> tuple[FilterState, UpdateInfo]:
    """One ESKF measurement update with chi-square gating (thesis eq. 51-53, Solà 2017 §6).

    Args:
        fs: filter state.
        model: a measurement model (`msjax.filters.measurements`) with `dim` m.
        z: (m,) measurement, in the model's format.
        noise_cov: (m, m) its noise covariance R (in the tangent of `model.residual`).
        gate: chi-square threshold on the NIS (e.g. `chi2_ppf(0.999, m)`); None: no gating.

    Returns:
        The updated state (Joseph form, injection, reset, symmetrised) and `UpdateInfo`. The
        state is unchanged (`accepted` False) if the NIS exceeds `gate`, or z or R is not
        finite, R is not positive definite, S fails its Cholesky factorisation, or the result
        is not finite.
    """
    new, info, _ = _update(fs, model, z, noise_cov, gate, jnp.asarray(True))
    return new, info


# --------------------------------------------------------------------------- run


def run(
    params: NoiseParams, inputs: RunInputs, initial: FilterState, *, model: Model,
    gate: float | Float[ArrayLike, ""] | None = None, method: str = "euler",
    imu_limits: tuple[Float[ArrayLike, ""], Float[ArrayLike, ""]] | None = None,
    hold_skipped: bool = False, smoother: bool = False,
) -> RunOutputs:
    """The ESKF over n IMU samples as one `lax.scan` (DESIGN.md §5).

    Step k: `predict` with sample k over `dt[k]`; then, if `has_measurement[k]`, `update` with
    `z[k]`, `z_cov[k]` (and `gate`); then, if `clone_after[k]`, `clone`. In the slotted form
    (`has_measurement` (n, s)) the update is done for slots j = 0 .. s-1 in turn, each on the
    state left by the previous one and gated on its own, all before the clone; s updates with
    independent noise are the same as one stacked update (exactly so for a linear model).

    Args:
        params: `NoiseParams` (differentiable).
        inputs: `RunInputs` (n steps, measurement size m = `model.dim`, one or s slots per step).
        initial: `FilterState` before step 0.
        model: measurement model (a pytree; its static fields are static under jit).
        gate: chi-square NIS threshold or None.
        method: nominal integration, `"euler"` (DESIGN.md §4, default) or `"rk4"` (static):
            RK4 on IMU samples interpolated at mid-step and step end by `ins`'s 4-point
            Lagrange stencil; a non-finite sample then also skips the steps whose stencil
            touches it.
        imu_limits: `(accel_max (m/s²), gyro_max (rad/s))` or None: a sample with
            `|a_m| > accel_max` or `|w_m| > gyro_max` (an IMU spike, beyond what the platform
            can do) is skipped and counted like a non-finite one (status `IMU_SKIPPED`).
        hold_skipped: (static) a skipped sample (non-finite or beyond `imu_limits`) is replaced
            by the last usable one (zero-order hold; before the first, the first usable one)
            and the step is propagated, still flagged `IMU_SKIPPED`; without it the step is
            not propagated, so the estimate falls `dt` behind its timestamps (a lag of `v dt`
            per skipped sample). Euler only: with `"rk4"` a bad sample in the stencil skips.
        smoother: (static) also return per step what `msjax.filters.smoother.smooth` needs,
            `RunOutputs.smoother` (three (24, 24) matrices per step).

    Returns:
        `RunOutputs`. Pure, jit-able, `vmap`-able over params / inputs / initial, and
        differentiable w.r.t. `params` (and the inputs).
    """
    n = inputs.dt.shape[0]
    slotted = jnp.ndim(inputs.has_measurement) == 2
    s: tuple[int, ...] = (jnp.shape(inputs.has_measurement)[1],) if slotted else ()
    for name, arr, shape in (
        ("gyro", inputs.gyro, (n, 3)), ("accel", inputs.accel, (n, 3)),
        ("z", inputs.z, (n, *s, model.dim)),
        ("z_cov", inputs.z_cov, (n, *s, model.dim, model.dim)),
        ("has_measurement", inputs.has_measurement, (n, *s)),
        ("clone_after", inputs.clone_after, (n,)),
    ):
        if jnp.shape(arr) != shape:
            raise InputError(f"inputs.{name} must have shape {shape}, got {jnp.shape(arr)}")
    if method not in ("euler", "rk4"):
        raise InputError(f"method must be 'euler' or 'rk4', got {method!r}")
    pose_index = jnp.concatenate([jnp.arange(0, 3), jnp.arange(6, 9)])
    dtype = initial.covariance.dtype
    if method == "rk4":
        samples = jnp.concatenate([inputs.gyro, inputs.accel], axis=-1).astype(dtype)
        dt_in = jnp.asarray(inputs.dt, dtype)
        safe_dt = jnp.where(jnp.isfinite(dt_in) & (dt_in > 0), dt_in, 0.0)
        later, well_posed = ins.interpolate(samples, safe_dt, (0.5, 1.0))
        later = jnp.where(well_posed[None, :, None], later, samples[None])
        later = jnp.swapaxes(later, 0, 1)  # (n, 2, 6)
    else:
        later = jnp.zeros((n, 0), dtype)

    def usable(gyro, accel):
        finite = jnp.all(jnp.isfinite(gyro), -1) & jnp.all(jnp.isfinite(accel), -1)
        return finite & _within(gyro, accel, imu_limits)

    if hold_skipped:
        good = usable(inputs.gyro, inputs.accel)
        samples = jnp.concatenate([inputs.gyro, inputs.accel], axis=-1).astype(dtype)
        held0 = jnp.where(jnp.any(good), samples[jnp.argmax(good)], jnp.nan)
    else:
        held0 = jnp.zeros((0,), dtype)

    def body(carry, step):
        fs, held, phi = carry
        dt, gyro, accel, z, z_cov, has, do_clone, nxt = step
        sample_ok = jnp.asarray(True)
        if hold_skipped:
            sample_ok = usable(gyro, accel)
            held = jnp.where(sample_ok, jnp.concatenate([gyro, accel]).astype(dtype), held)
            gyro, accel = held[:3], held[3:]
        fs, imu_ok, fx = _predict(fs, gyro, accel, dt, params,
                                  nxt if method == "rk4" else None, imu_limits)
        if smoother:  # the transition since the last knot, identity over a skipped step
            phi = jnp.where(imu_ok, fx, jnp.eye(DIM, dtype=dtype)) @ phi
            predicted = fs
        imu_ok = imu_ok & sample_ok
        has = jnp.asarray(has, bool)

        def skip(fs):
            none = UpdateInfo(
                nis=jnp.zeros((), fs.covariance.dtype),
                accepted=jnp.zeros((), bool),
                innovation=jnp.zeros((model.dim,), fs.covariance.dtype),
                log_det=jnp.zeros((), fs.covariance.dtype),
            )
            return fs, none, jnp.zeros((), jnp.int32)

        def measure(fs, z, z_cov, has):
            # Most IMU steps carry no measurement: `cond` skips the update's work there (under
            # `vmap` with a batched predicate it becomes a select, as before).
            return lax.cond(has, lambda fs: _update(fs, model, z, z_cov, gate, has), skip, fs)

        if slotted:
            infos = []
            code = jnp.zeros((), jnp.int32)
            # Static loop: each slot is its own update on the state the previous one left.
            for j in range(s[0]):
                fs, info_j, code_j = measure(fs, z[j], z_cov[j], has[j])
                infos.append(info_j)
                code = code | code_j
            info = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *infos)
        else:
            fs, info, code = measure(fs, z, z_cov, has)
        terms: tuple[SmootherTerms, ...] = ()
        if smoother:
            terms = (SmootherTerms(predicted, fs, phi),)
            # A knot (a measurement or a clone) starts the next interval's transition.
            knot = jnp.any(has) | jnp.asarray(do_clone, bool)
            phi = jnp.where(knot, jnp.eye(DIM, dtype=dtype), phi)
        fs = lax.cond(jnp.asarray(do_clone, bool), clone, lambda fs: fs, fs)
        status = code | jnp.where(imu_ok, 0, IMU_SKIPPED).astype(jnp.int32)
        p = fs.covariance
        out = (fs.nominal, jnp.diagonal(p), p[pose_index][:, pose_index], info.nis,
               info.accepted, info.innovation, info.log_det, status, *terms)
        return (fs, held, phi), out

    phi0 = jnp.eye(DIM, dtype=dtype) if smoother else jnp.zeros((0,), dtype)
    (final, _, _), outs = lax.scan(body, (initial, held0, phi0), (*inputs, later), length=n)
    states, diag, pose_cov, nis, accepted, innovations, log_det, status = outs[:8]
    terms = outs[8] if smoother else None
    return RunOutputs(states, diag, pose_cov, nis, accepted, innovations, log_det, status, final,
                      terms)


run_jit = eqx.filter_jit(run)
"""`run` compiled: the one jitted entry point of the filter that the pipeline, the studies and
the benchmarks share (arrays traced, the model's static fields, `method`, `imu_limits`,
`hold_skipped` and a Python-float `gate` static; pass the gate as an array to share one
compilation across gates)."""

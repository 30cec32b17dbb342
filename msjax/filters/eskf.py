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

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.errors import InputError
from msjax.filters import ins
from msjax.filters.imu import ImuNoise
from msjax.filters.state import (
    ERROR_DIM,
    NominalState,
    boxminus,
    boxplus,
    check_nominal,
    is_traced,
)
from msjax.geometry import quaternion, so3

P = slice(0, 3)
V = slice(3, 6)
TH = slice(6, 9)
AB = slice(9, 12)
WB = slice(12, 15)
G = slice(15, 18)
CP = slice(18, 21)
CTH = slice(21, 24)
DIM = 24
"""Size of the ESKF error state: the 18 of `state.boxplus` plus the clone (δp_c, δθ_c)."""

IMU_SKIPPED = 1
"""Status bit: the IMU sample or its `dt` was unusable, the prediction was skipped."""
GATED = 2
"""Status bit: the measurement's NIS exceeded the gate, the update was skipped."""
UNUSABLE = 4
"""Status bit: the measurement (or its covariance, or the update) was non-finite / not PD."""


class NoiseParams(NamedTuple):
    """IMU noise densities as natural logs (differentiable filter parameters, DESIGN.md §12).

    Attributes:
        log_accel_noise: `ln σ_an` (σ_an in m/s²/√Hz).
        log_gyro_noise: `ln σ_wn` (rad/s/√Hz).
        log_accel_walk: `ln σ_aw` (m/s³/√Hz).
        log_gyro_walk: `ln σ_ww` (rad/s²/√Hz).
    """

    log_accel_noise: Float[ArrayLike, ""]
    log_gyro_noise: Float[ArrayLike, ""]
    log_accel_walk: Float[ArrayLike, ""]
    log_gyro_walk: Float[ArrayLike, ""]

    @classmethod
    def from_imu_noise(cls, noise: ImuNoise) -> "NoiseParams":
        """The logs of an `ImuNoise`'s four densities (a zero density gives `-inf`, exp -> 0)."""
        return cls(*(jnp.log(jnp.asarray(x, dtype=jnp.result_type(float))) for x in noise))

    def to_imu_noise(self) -> ImuNoise:
        """The densities `exp(log σ)` as an `ImuNoise` of arrays."""
        return ImuNoise(*(jnp.exp(jnp.asarray(x)) for x in self))


class FilterState(NamedTuple):
    """ESKF state: nominal navigation state, cloned pose, error covariance.

    Attributes:
        nominal: unbatched `NominalState`.
        clone_position: (3,) `p_c`, world frame (m).
        clone_quaternion: (4,) `q_c` = `q_wb` at the clone time.
        covariance: (24, 24) covariance of the error state (module docstring for the order).
    """

    nominal: NominalState
    clone_position: Float[Array, "3"]
    clone_quaternion: Float[Array, "4"]
    covariance: Float[Array, "24 24"]


class UpdateInfo(NamedTuple):
    """What one `update` did.

    Attributes:
        nis: () normalised innovation squared `yᵀ S⁻¹ y` (0 when the measurement was unusable).
        accepted: () bool, whether the update changed the state.
        innovation: (dim,) `y = z ⊖ h(x̂)` (0 when unusable).
    """

    nis: Float[Array, ""]
    accepted: Bool[Array, ""]
    innovation: Float[Array, " dim"]


class Model(Protocol):
    """What `update` needs of a measurement model (see `msjax.filters.measurements`)."""

    dim: int

    def predict(self, fs: FilterState) -> Array: ...

    def residual(self, z: Array, prediction: Array) -> Array: ...


class RunInputs(NamedTuple):
    """Per-IMU-sample inputs of `run` (n steps, measurement slots of size m).

    Two forms: one measurement slot per step (`z` (n, m), the default), or s slots per step
    (`z` (n, s, m), `z_cov` (n, s, m, m), `has_measurement` (n, s)), which `run` applies one
    after the other within the step (each with its own gate), before the clone.

    Attributes:
        dt: (n,) step lengths (s); step k propagates sample k over `dt[k]`.
        gyro: (n, 3) measured body rate `w_m` (rad/s).
        accel: (n, 3) measured specific force `a_m`, body frame (m/s²).
        z: (n, m) or (n, s, m) measurement(s) after step k's prediction (ignored where
            `has_measurement` is off).
        z_cov: (n, m, m) or (n, s, m, m) noise covariance R (units of z squared).
        has_measurement: (n,) or (n, s) bool, whether slot k (slot j of step k) holds a
            measurement.
        clone_after: (n,) bool, whether to clone the pose at the end of step k.
    """

    dt: Float[Array, " n"]
    gyro: Float[Array, "n 3"]
    accel: Float[Array, "n 3"]
    z: Float[Array, "n ... m"]
    z_cov: Float[Array, "n ... m m"]
    has_measurement: Bool[Array, "n ..."]
    clone_after: Bool[Array, " n"]


def make_inputs(
    timestamps: Float[ArrayLike, " n"],
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    *,
    measurement_dim: int,
    measurements: dict[int, Any] | None = None,
    clone_after: Bool[ArrayLike, " n"] | None = None,
    slots: int | None = None,
) -> RunInputs:
    """`RunInputs` from IMU timestamps, checked at the Python boundary (DESIGN.md §15).

    Step k integrates sample k over `[t_k, t_{k+1}]`, so n samples give n - 1 steps, and a
    measurement in slot k is applied at `t_{k+1}`.

    Args:
        timestamps: (n,) IMU sample times (s), finite and strictly increasing.
        gyro, accel: (n, 3) IMU samples (NaN / Inf samples are allowed: `run` skips and counts
            them).
        measurement_dim: m, the measurement model's `dim`.
        measurements: `{slot k: (z (m,), R (m, m))}` for the steps that carry a measurement;
            with `slots=s`, `{step k: [entry_0, ..., entry_{s-1}]}` where each entry is
            `(z (m,), R (m, m))` or None (that slot empty), at most s entries.
        clone_after: (n - 1,) bool, clone the pose after these steps (default: after each
            step with a measurement, as relative-pose measurements between slots need).
        slots: None for one slot per step (`RunInputs` of the (n, m) form), or s >= 1 for the
            slotted (n, s, m) form.

    Raises:
        ValueError: naming the offending index for non-finite, duplicated or decreasing
            timestamps, and for shapes or slots that do not fit.
    """
    import numpy as np

    t = np.asarray(timestamps, dtype=np.float64)
    g, a = np.asarray(gyro), np.asarray(accel)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"timestamps must have shape (n,) with n >= 2, got {t.shape}")
    n = t.shape[0]
    if g.shape != (n, 3) or a.shape != (n, 3):
        raise InputError(f"gyro and accel must have shape ({n}, 3), got {g.shape}, {a.shape}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise InputError(f"timestamps[{bad[0]}] is not finite ({t[bad[0]]})")
    steps = np.diff(t)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0])
        kind = "duplicated" if steps[i] == 0 else "decreasing"
        raise InputError(
            f"timestamps must be strictly increasing: {kind} at index {i + 1} "
            f"({t[i + 1]!r} after {t[i]!r})"
        )
    m = int(measurement_dim)
    if slots is not None and int(slots) < 1:
        raise InputError(f"slots must be None or >= 1, got {slots}")
    s = 1 if slots is None else int(slots)
    z = np.zeros((n - 1, s, m))
    z_cov = np.broadcast_to(np.eye(m), (n - 1, s, m, m)).copy()
    has = np.zeros((n - 1, s), bool)
    for k, value in (measurements or {}).items():
        if not 0 <= int(k) < n - 1:
            raise InputError(f"measurement slot {k} outside the {n - 1} steps")
        entries: list = [value] if slots is None else list(value)
        if len(entries) > s:
            raise InputError(f"measurement {k}: {len(entries)} entries for {s} slots")
        for j, entry in enumerate(entries):
            if entry is None:
                continue
            zk, rk = np.asarray(entry[0], np.float64), np.asarray(entry[1], np.float64)
            if zk.shape != (m,) or rk.shape != (m, m):
                raise InputError(f"measurement {k} slot {j}: z must be ({m},) and R ({m}, {m})")
            z[int(k), j], z_cov[int(k), j], has[int(k), j] = zk, rk, True
    if slots is None:
        z, z_cov, has = z[:, 0], z_cov[:, 0], has[:, 0]
    stepped = has if slots is None else has.any(axis=1)
    clone = stepped.copy() if clone_after is None else np.asarray(clone_after, bool)
    if clone.shape != (n - 1,):
        raise InputError(f"clone_after must have shape ({n - 1},), got {clone.shape}")
    return RunInputs(
        jnp.asarray(steps), jnp.asarray(g[:-1]), jnp.asarray(a[:-1]), jnp.asarray(z),
        jnp.asarray(z_cov), jnp.asarray(has), jnp.asarray(clone),
    )  # fmt: skip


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
        status: (n,) int32 bit flags `IMU_SKIPPED | GATED | UNUSABLE` (slotted: the OR over
            the step's slots; `nis` / `accepted` tell the slots apart).
        final: the `FilterState` after the last step.
    """

    states: NominalState
    covariance_diag: Float[Array, "n 24"]
    pose_covariance: Float[Array, "n 6 6"]
    nis: Float[Array, "n ..."]
    accepted: Bool[Array, "n ..."]
    innovations: Float[Array, "n ... m"]
    status: Int[Array, " n"]
    final: FilterState


# --------------------------------------------------------------------------- helpers


def _symmetrize(p: Array) -> Array:
    return 0.5 * (p + p.T)


def _all_finite(tree) -> Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _select(ok: Array, new, old):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def _clone_map(dtype) -> Array:
    """(24, 24) J with `δx' = J δx`: identity, except the clone rows copy (δp, δθ)."""
    j = jnp.eye(DIM, dtype=dtype)
    j = j.at[CP].set(jnp.eye(DIM, dtype=dtype)[P])
    return j.at[CTH].set(jnp.eye(DIM, dtype=dtype)[TH])


def inject(fs: FilterState, dx: Float[ArrayLike, "24"]) -> FilterState:
    """Retraction `fs ⊕ δx` on the nominal state and the clone (covariance unchanged).

    Args:
        fs: filter state.
        dx: (24,) error vector (module docstring), rotations as right perturbations.

    Returns:
        The perturbed state: `state.boxplus` on the first 18, `p_c + δp_c`,
        `q_c ⊗ Exp(δθ_c)` (renormalised). Solà 2017 §6.2 (eq. 282-283).
    """
    d = jnp.asarray(dx)
    if d.shape != (DIM,):
        raise InputError(f"dx must have shape ({DIM},), got {tuple(d.shape)}")
    qc = quaternion.normalize(quaternion.multiply(fs.clone_quaternion, quaternion.exp(d[CTH])))
    return FilterState(boxplus(fs.nominal, d[:ERROR_DIM]), fs.clone_position + d[CP], qc,
                       fs.covariance)


def analytic_reset_jacobian(dtheta: Float[ArrayLike, "3"]) -> Float[Array, "3 3"]:
    """Rotation block `I - [δθ/2]x` of the ESKF reset Jacobian G (Solà 2017 eq. 287).

    Args:
        dtheta: (3,) injected rotation error δθ̂ (rad).

    Returns:
        (3, 3) `∂δθ⁺/∂δθ`, the first-order form of the exact `J_r(δθ̂)` of the reset
        `δθ⁺ = Log(Exp(δθ̂)ᵀ Exp(δθ))` (they differ by O(|δθ̂|²)).
    """
    d = jnp.asarray(dtheta)
    return jnp.eye(3, dtype=d.dtype) - so3.hat(0.5 * d)


def reset_jacobian(dx: Float[ArrayLike, "24"]) -> Float[Array, "24 24"]:
    """The ESKF reset Jacobian `G = blockdiag(I, I, I - [δθ/2]x, I, I, I, I, I - [δθ_c/2]x)`.

    Args:
        dx: (24,) the injected error `δx̂` (only its δθ and δθ_c matter).

    Returns:
        (24, 24) G (Solà 2017 eq. 287, extended to the clone's rotation).
    """
    d = jnp.asarray(dx)
    g = jnp.eye(DIM, dtype=d.dtype)
    g = g.at[TH, TH].set(analytic_reset_jacobian(d[TH]))
    return g.at[CTH, CTH].set(analytic_reset_jacobian(d[CTH]))


def reset(covariance: Float[ArrayLike, "24 24"], dx: Float[ArrayLike, "24"]) -> Array:
    """ESKF reset `P <- G P Gᵀ` after injecting `δx̂` (Solà 2017 §6.3, eq. 285-287).

    Args:
        covariance: (24, 24) P after the Joseph update.
        dx: (24,) the injected error; its δθ and δθ_c give the two rotation blocks of G.

    Returns:
        (24, 24) the symmetrised reset covariance.
    """
    p = jnp.asarray(covariance)
    g = reset_jacobian(jnp.asarray(dx, p.dtype))
    return _symmetrize(g @ p @ g.T)


# --------------------------------------------------------------------------- construction


def initial_state(
    nominal: NominalState, sigmas: Float[ArrayLike, "18"]
) -> FilterState:
    """A `FilterState` at `nominal` with diagonal covariance, the clone at the current pose.

    Args:
        nominal: unbatched nominal state.
        sigmas: (18,) standard deviations of `[δp, δv, δθ, δa_b, δw_b, δg]` (SI units).

    Returns:
        The state; the clone equals the pose and its covariance rows/columns copy those of
        (δp, δθ) (fully correlated, as after `clone`).

    Raises:
        InputError: concrete inputs only: a non-finite field, a zero or non-unit quaternion
            (`state.check_nominal`), or a negative or non-finite sigma. Traced inputs cannot
            raise: a bad quaternion becomes NaN, and every `run` step is then skipped and
            flagged `IMU_SKIPPED` (the state is never run on a made-up attitude).
    """
    nominal = check_nominal(nominal, "initial_state: nominal")
    s = jnp.asarray(sigmas)
    if s.shape != (ERROR_DIM,):
        raise InputError(f"sigmas must have shape ({ERROR_DIM},), got {tuple(s.shape)}")
    # Checked with numpy on the caller's concrete values: under jit even an operation on
    # constants is staged out, and `bool` of its result would raise.
    if not is_traced(sigmas):
        concrete = np.asarray(sigmas, dtype=np.float64)
        if not np.all(np.isfinite(concrete) & (concrete >= 0)):
            raise InputError(
                f"initial_state: sigmas must be finite and >= 0, got {concrete.tolist()}"
            )
    dtype = jnp.result_type(nominal.position, s)
    nominal = NominalState(*(jnp.asarray(f, dtype) for f in nominal))
    p = jnp.zeros((DIM, DIM), dtype).at[:ERROR_DIM, :ERROR_DIM].set(jnp.diag(s.astype(dtype) ** 2))
    fs = FilterState(nominal, nominal.position, nominal.quaternion, p)
    return clone(fs)


def clone(fs: FilterState) -> FilterState:
    """Stochastic cloning: clone <- current pose, P's clone rows/cols <- those of (δp, δθ).

    `P <- J P Jᵀ` with J the identity whose clone rows select (δp, δθ) (Roumeliotis &
    Burdick 2002, eq. 12).
    """
    j = _clone_map(fs.covariance.dtype)
    return FilterState(fs.nominal, fs.nominal.position, fs.nominal.quaternion,
                       _symmetrize(j @ fs.covariance @ j.T))


# --------------------------------------------------------------------------- predict


def _propagate(x: NominalState, gyro: Array, accel: Array, dt: Array) -> NominalState:
    """Euler nominal kinematics: `ins.step` (DESIGN.md §4), the INS's own step."""
    return ins.step(x, jnp.concatenate([gyro, accel])[None], dt)


def transition_jacobian(
    nominal: NominalState, gyro: Float[ArrayLike, "3"], accel: Float[ArrayLike, "3"],
    dt: Float[ArrayLike, ""],
) -> Float[Array, "18 18"]:
    """`F_x = ∂/∂δx [f(x̂ ⊕ δx) ⊖ f(x̂)]` at δx = 0 by `jax.jacfwd` (DESIGN.md §5).

    Args:
        nominal: unbatched nominal state x̂.
        gyro: (3,) `w_m` (rad/s); accel: (3,) `a_m` (m/s²); dt: step (s).

    Returns:
        (18, 18) Jacobian of the Euler step in the error coordinates of `state.boxplus`.
    """
    gyro, accel, dt = jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt)
    x1 = _propagate(nominal, gyro, accel, dt)

    def f(dx):
        return boxminus(_propagate(boxplus(nominal, dx), gyro, accel, dt), x1)

    return jax.jacfwd(f)(jnp.zeros((ERROR_DIM,), nominal.position.dtype))


def analytic_transition_jacobian(
    nominal: NominalState, gyro: Float[ArrayLike, "3"], accel: Float[ArrayLike, "3"],
    dt: Float[ArrayLike, ""],
) -> Float[Array, "18 18"]:
    """Closed-form `F_x` of the Euler step (Solà 2017 eq. 269, θ-θ block as DESIGN.md §16).

    With `R = R(q̂)`, `a = a_m - a_b`, `w = w_m - w_b`:
    `δp' = δp + δv dt - ½ R[a]x δθ dt² - ½ R δa_b dt² + ½ δg dt²`,
    `δv' = δv - R[a]x δθ dt - R δa_b dt + δg dt`,
    `δθ' = R{w dt}ᵀ δθ - J_r(w dt) δw_b dt`, biases and gravity unchanged.
    The ½ dt² terms and `J_r` (Solà writes `I`) make this the exact Jacobian of the discrete
    nominal step of `ins` (position uses the ½ a dt² term), so it equals the autodiff one.
    """
    gyro, accel, dt = jnp.asarray(gyro), jnp.asarray(accel), jnp.asarray(dt)
    dtype = nominal.position.dtype
    r = quaternion.to_matrix(nominal.quaternion)
    a = accel - nominal.accel_bias
    w = (gyro - nominal.gyro_bias) * dt
    eye = jnp.eye(3, dtype=dtype)
    ra = r @ so3.hat(a)
    f = jnp.eye(ERROR_DIM, dtype=dtype)
    f = f.at[P, V].set(eye * dt)
    f = f.at[P, TH].set(-0.5 * ra * dt * dt)
    f = f.at[P, AB].set(-0.5 * r * dt * dt)
    f = f.at[P, G].set(0.5 * eye * dt * dt)
    f = f.at[V, TH].set(-ra * dt)
    f = f.at[V, AB].set(-r * dt)
    f = f.at[V, G].set(eye * dt)
    f = f.at[TH, TH].set(so3.exp(w).T)
    return f.at[TH, WB].set(-so3.right_jacobian(w) * dt)


def process_noise(params: NoiseParams, dt: Float[ArrayLike, ""], dtype) -> Float[Array, "24 24"]:
    """`F_i Q_i F_iᵀ` (24, 24) for one step (thesis eq. 44-47, Solà 2017 eq. 262; docstring).

    Blocks: δv `σ_an² dt`, δθ `σ_wn² dt`, δa_b `σ_aw² dt`, δw_b `σ_ww² dt` (σ densities).
    """
    dt = jnp.asarray(dt, dtype)
    var = [jnp.exp(2.0 * jnp.asarray(x, dtype)) * dt for x in params]
    diag = jnp.concatenate(
        [jnp.zeros((3,), dtype)]
        + [jnp.broadcast_to(v, (3,)) for v in var]
        + [jnp.zeros((9,), dtype)]
    )
    return jnp.diag(diag)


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
        nominal = _propagate(fs.nominal, gyro, accel, dt)
    else:
        x = fs.nominal
        meas = jnp.concatenate(
            [jnp.concatenate([gyro, accel])[None], jnp.where(ok, later.astype(dtype), 0.0)]
        )
        nominal = ins.step(x, meas, dt, method="rk4")
    fx = jnp.eye(DIM, dtype=dtype).at[:ERROR_DIM, :ERROR_DIM].set(
        transition_jacobian(fs.nominal, gyro, accel, dt)
    )
    cov = _symmetrize(fx @ fs.covariance @ fx.T + process_noise(params, dt, dtype))
    new = FilterState(nominal, fs.clone_position, fs.clone_quaternion, cov)
    ok = ok & _all_finite(new)
    return _select(ok, new, fs), ok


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
    r = _symmetrize(jnp.where(jnp.isfinite(r), r, 0.0))
    r_chol = jnp.linalg.cholesky(r)
    r_ok = jnp.all(jnp.isfinite(noise_cov)) & jnp.all(jnp.isfinite(r_chol))
    z = jnp.where(z_ok, z, 0.0)
    r = jnp.where(r_ok, r, eye_m)
    p = fs.covariance
    y, h = measurement_jacobian(model, fs, z)
    s = _symmetrize(h @ p @ h.T + r)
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
    imu_limits: tuple[float, float] | None = None, hold_skipped: bool = False,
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
        fs, held = carry
        dt, gyro, accel, z, z_cov, has, do_clone, nxt = step
        sample_ok = jnp.asarray(True)
        if hold_skipped:
            sample_ok = usable(gyro, accel)
            held = jnp.where(sample_ok, jnp.concatenate([gyro, accel]).astype(dtype), held)
            gyro, accel = held[:3], held[3:]
        fs, imu_ok = _predict(fs, gyro, accel, dt, params, nxt if method == "rk4" else None,
                              imu_limits)
        imu_ok = imu_ok & sample_ok
        has = jnp.asarray(has, bool)

        def skip(fs):
            none = UpdateInfo(
                nis=jnp.zeros((), fs.covariance.dtype),
                accepted=jnp.zeros((), bool),
                innovation=jnp.zeros((model.dim,), fs.covariance.dtype),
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
        fs = lax.cond(jnp.asarray(do_clone, bool), clone, lambda fs: fs, fs)
        status = code | jnp.where(imu_ok, 0, IMU_SKIPPED).astype(jnp.int32)
        p = fs.covariance
        out = (fs.nominal, jnp.diagonal(p), p[pose_index][:, pose_index], info.nis,
               info.accepted, info.innovation, status)
        return (fs, held), out

    (final, _), outs = lax.scan(body, (initial, held0), (*inputs, later), length=n)
    states, diag, pose_cov, nis, accepted, innovations, status = outs
    return RunOutputs(states, diag, pose_cov, nis, accepted, innovations, status, final)

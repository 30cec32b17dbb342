"""The ESKF's error state and its algebra: layout, retraction, reset, cloning, Jacobians, noise.

Error state (24), right (local) rotation perturbations `q = q̂ ⊗ Exp(δθ)`:

    δx = [δp (P 0:3), δv (V 3:6), δθ (TH 6:9), δa_b (AB 9:12), δw_b (WB 12:15), δg (G 15:18),
          δp_c (CP 18:21), δθ_c (CTH 21:24)]

The first 18 are those of `state.boxplus`; the clone is the pose at the last `clone` call
(stochastic cloning, Roumeliotis & Burdick 2002). `msjax.filters.eskf` predicts, updates and
runs the filter on these pieces and re-exports them.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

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


def symmetrize(p: Array) -> Array:
    """`(P + Pᵀ) / 2`."""
    return 0.5 * (p + p.T)


def clone_map(dtype) -> Array:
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
    return symmetrize(g @ p @ g.T)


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
    j = clone_map(fs.covariance.dtype)
    return FilterState(fs.nominal, fs.nominal.position, fs.nominal.quaternion,
                       symmetrize(j @ fs.covariance @ j.T))


def propagate(x: NominalState, gyro: Array, accel: Array, dt: Array) -> NominalState:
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
    x1 = propagate(nominal, gyro, accel, dt)

    def f(dx):
        return boxminus(propagate(boxplus(nominal, dx), gyro, accel, dt), x1)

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

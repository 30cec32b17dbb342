"""IMU preintegration between keyframes (Forster et al. 2017, "On-Manifold Preintegration for
Real-Time Visual-Inertial Odometry", IEEE T-RO 33(1)).

Over samples k = i .. j-1 (gyro `w_k`, accel `a_k`, interval `dt_k`) and a fixed linearisation
bias `(b_g, b_a)`, with `ŵ_k = w_k - b_g`, `â_k = a_k - b_a` (Forster eq. 35, one sample held
over its interval exactly like `ins.integrate(method="euler")`):

    ΔR_{k+1} = ΔR_k Exp(ŵ_k dt_k)
    Δv_{k+1} = Δv_k + ΔR_k â_k dt_k
    Δp_{k+1} = Δp_k + Δv_k dt_k + ½ ΔR_k â_k dt_k²

Noise propagation (Forster eq. 59-63, Appendix A) in the order **[δφ, δv, δp]** (rotation error
as a right perturbation `ΔR̃ = ΔR Exp(δφ)`, velocity and position errors additive in frame i).
GTSAM's `preintMeasCov()` is ordered [rot, pos, vel]: swap the last two blocks to compare.
With `E = Exp(ŵ dt)`, `J_r = J_r(ŵ dt)`, `R = ΔR_k`:

    A = [[Eᵀ, 0, 0], [-R [â]x dt, I, 0], [-½ R [â]x dt², I dt, I]]
    Σ <- A Σ Aᵀ + B_g (σ_wn² / dt) B_gᵀ + B_a (σ_an² / dt) B_aᵀ
    B_g = [J_r dt; 0; 0],  B_a = [0; R dt; ½ R dt²]

(`σ² / dt` is the discrete covariance of continuous white noise of density `σ`, as in GTSAM's
`aCov / dt`.) The bias random walks do not enter this 9x9 covariance (the bias is a separate
state in a factor graph), as in GTSAM's `PreintegratedImuMeasurements`.

Bias Jacobians (Forster Appendix B; exact derivatives of the discrete deltas above):

    ∂ΔR/∂b_g <- Eᵀ ∂ΔR/∂b_g - J_r dt                      (right perturbation)
    ∂Δv/∂b_a <- ∂Δv/∂b_a - R dt
    ∂Δv/∂b_g <- ∂Δv/∂b_g - R [â]x ∂ΔR/∂b_g dt
    ∂Δp/∂b_a <- ∂Δp/∂b_a + ∂Δv/∂b_a dt - ½ R dt²
    ∂Δp/∂b_g <- ∂Δp/∂b_g + ∂Δv/∂b_g dt - ½ R [â]x ∂ΔR/∂b_g dt²

(right-hand sides at step k). The rotation is carried as a unit quaternion (renormalised every
step), so ΔR stays orthonormal in float32 over long intervals.

Bad input (DESIGN.md §15): a sample with a non-finite gyro, accel or `dt`, or `dt <= 0`, is
skipped (it changes nothing, `delta_time` included) and counted in `num_skipped`; so is a sample
whose update overflows. The outputs are finite whenever the biases are.
"""

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float, Int

from msjax.filters.imu import ImuNoise
from msjax.filters.state import NominalState
from msjax.geometry import quaternion, so3
from msjax.geometry.arrays import as_float


class Preintegrated(NamedTuple):
    """Preintegrated IMU measurements between two keyframes i and j (Forster 2017 eq. 35).

    Attributes:
        delta_rotation: (3, 3) `ΔR_ij = R_iᵀ R_j`.
        delta_velocity: (3,) `Δv_ij`, frame i, gravity-free (m/s).
        delta_position: (3,) `Δp_ij`, frame i, gravity-free (m).
        delta_time: () `Δt_ij`, sum of the used intervals (s).
        covariance: (9, 9) covariance of `[δφ, δv, δp]` (zero when no noise was given).
        d_rotation_d_gyro_bias: (3, 3) `∂ΔR/∂b_g` (right perturbation), s.
        d_velocity_d_accel_bias: (3, 3) `∂Δv/∂b_a`, s.
        d_velocity_d_gyro_bias: (3, 3) `∂Δv/∂b_g`, m/rad.
        d_position_d_accel_bias: (3, 3) `∂Δp/∂b_a`, s².
        d_position_d_gyro_bias: (3, 3) `∂Δp/∂b_g`, m s/rad.
        gyro_bias: (3,) linearisation gyro bias `b̄_g` (rad/s).
        accel_bias: (3,) linearisation accel bias `b̄_a` (m/s²).
        num_skipped: () int32, samples skipped as invalid (module docstring).
    """

    delta_rotation: Float[Array, "3 3"]
    delta_velocity: Float[Array, "3"]
    delta_position: Float[Array, "3"]
    delta_time: Float[Array, ""]
    covariance: Float[Array, "9 9"]
    d_rotation_d_gyro_bias: Float[Array, "3 3"]
    d_velocity_d_accel_bias: Float[Array, "3 3"]
    d_velocity_d_gyro_bias: Float[Array, "3 3"]
    d_position_d_accel_bias: Float[Array, "3 3"]
    d_position_d_gyro_bias: Float[Array, "3 3"]
    gyro_bias: Float[Array, "3"]
    accel_bias: Float[Array, "3"]
    num_skipped: Int[Array, ""]


def _mm(a: Array, b: Array) -> Array:
    """`a @ b` for small matrices (or matrix-vector) as a fused multiply-sum.

    Inside a CPU `lax.scan` every `dot` is a separate library call; the elementwise form fuses
    with its neighbours, which makes the loop body several times faster.
    """
    if b.ndim == 1:
        return jnp.sum(a * b[None, :], axis=-1)
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


class _Carry(NamedTuple):
    q: Array
    dv: Array
    dp: Array
    t: Array
    cov: Array
    r_bg: Array
    v_ba: Array
    v_bg: Array
    p_ba: Array
    p_bg: Array


def _checked(gyro, accel, dt, gyro_bias, accel_bias) -> tuple[Array, Array, Array, Array, Array]:
    gyro, accel, dt = as_float(gyro), as_float(accel), as_float(dt)
    if gyro.ndim != 2 or gyro.shape[1] != 3:
        raise ValueError(f"gyro must have shape (n, 3) (vmap for batches), got {gyro.shape}")
    if accel.shape != gyro.shape:
        raise ValueError(f"accel must have the shape of gyro {gyro.shape}, got {accel.shape}")
    n = gyro.shape[0]
    if dt.shape not in ((), (n,)):
        raise ValueError(f"dt must be a scalar or have shape ({n},), got {tuple(dt.shape)}")
    bg, ba = as_float(gyro_bias), as_float(accel_bias)
    for name, b in (("gyro_bias", bg), ("accel_bias", ba)):
        if b.shape not in ((), (3,)):
            raise ValueError(f"{name} must be a scalar or have shape (3,), got {tuple(b.shape)}")
    dtype = jnp.result_type(gyro, accel, dt, bg, ba)
    return (
        gyro.astype(dtype),
        accel.astype(dtype),
        jnp.broadcast_to(dt, (n,)).astype(dtype),
        jnp.broadcast_to(bg, (3,)).astype(dtype),
        jnp.broadcast_to(ba, (3,)).astype(dtype),
    )


def preintegrate(
    gyro: Float[ArrayLike, "n 3"],
    accel: Float[ArrayLike, "n 3"],
    dt: Float[ArrayLike, " n"] | float,
    *,
    gyro_bias: Float[ArrayLike, "3"] = 0.0,
    accel_bias: Float[ArrayLike, "3"] = 0.0,
    noise: ImuNoise | None = None,
) -> Preintegrated:
    """ΔR, Δv, Δp, their 9x9 covariance and bias Jacobians over n IMU samples (Forster 2017).

    Args:
        gyro: (n, 3) measured angular rate `w_m`, body frame (rad/s).
        accel: (n, 3) measured specific force `a_m`, body frame (m/s²).
        dt: (n,) or scalar interval of each sample (s); sample k is held over `dt[k]`.
        gyro_bias: (3,) linearisation gyro bias `b̄_g` (rad/s).
        accel_bias: (3,) linearisation accel bias `b̄_a` (m/s²).
        noise: white-noise densities `σ_wn`, `σ_an` for the covariance (the random walks are
            not used); None gives a zero covariance and skips its propagation (static).

    Returns:
        `Preintegrated` (order [δφ, δv, δp]; module docstring for the equations).

    One `lax.scan`; jit-able, `vmap`-able over intervals, differentiable in all inputs.
    Forster et al. 2017 eq. 35 (deltas), 59-63 (covariance), Appendix B / eq. 44 (Jacobians).
    """
    w_in, a_in, dt_in, bg, ba = _checked(gyro, accel, dt, gyro_bias, accel_bias)
    dtype = w_in.dtype
    n = w_in.shape[0]
    eye = jnp.eye(3, dtype=dtype)
    zero33 = jnp.zeros((3, 3), dtype)
    if noise is not None:
        var_g = jnp.asarray(noise.gyro_noise_density, dtype) ** 2
        var_a = jnp.asarray(noise.accel_noise_density, dtype) ** 2

    def body(c: _Carry, sample):
        w_m, a_m, h = sample
        ok = jnp.all(jnp.isfinite(w_m)) & jnp.all(jnp.isfinite(a_m)) & jnp.isfinite(h) & (h > 0)
        h = jnp.where(ok, h, 0.0)
        w = jnp.where(ok, w_m, bg) - bg
        a = jnp.where(ok, a_m, ba) - ba
        rot = quaternion.to_matrix(c.q)
        theta = w * h
        e_t = so3.exp(theta).T
        jr = so3.right_jacobian(theta)
        ra = _mm(rot, so3.hat(a))  # R [â]x
        h2 = 0.5 * h * h
        new = _Carry(
            q=quaternion.integrate(c.q, w, h),
            dv=c.dv + _mm(rot, a) * h,
            dp=c.dp + c.dv * h + _mm(rot, a) * h2,
            t=c.t + h,
            cov=c.cov,
            r_bg=_mm(e_t, c.r_bg) - jr * h,
            v_ba=c.v_ba - rot * h,
            v_bg=c.v_bg - _mm(ra, c.r_bg) * h,
            p_ba=c.p_ba + c.v_ba * h - rot * h2,
            p_bg=c.p_bg + c.v_bg * h - _mm(ra, c.r_bg) * h2,
        )
        if noise is not None:
            a_mat = jnp.block(
                [[e_t, zero33, zero33], [-ra * h, eye, zero33], [-ra * h2, eye * h, eye]]
            )
            b_g = jnp.concatenate([jr * h, zero33, zero33], axis=0)
            b_a = jnp.concatenate([zero33, rot * h, rot * h2], axis=0)
            inv_h = jnp.where(ok, 1.0 / jnp.where(ok, h, 1.0), 0.0)
            cov = (
                _mm(_mm(a_mat, c.cov), a_mat.T)
                + (var_g * inv_h) * _mm(b_g, b_g.T)
                + (var_a * inv_h) * _mm(b_a, b_a.T)
            )
            new = new._replace(cov=0.5 * (cov + cov.T))
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(f)) for f in new]))
        use = ok & finite
        kept = _Carry(*(jnp.where(use, x, y) for x, y in zip(new, c, strict=True)))
        return kept, ~use

    c0 = _Carry(
        q=jnp.array([1.0, 0.0, 0.0, 0.0], dtype),
        dv=jnp.zeros((3,), dtype),
        dp=jnp.zeros((3,), dtype),
        t=jnp.zeros((), dtype),
        cov=jnp.zeros((9, 9), dtype),
        r_bg=zero33,
        v_ba=zero33,
        v_bg=zero33,
        p_ba=zero33,
        p_bg=zero33,
    )
    c, skipped = lax.scan(body, c0, (w_in, a_in, dt_in), length=n)
    return Preintegrated(
        delta_rotation=quaternion.to_matrix(c.q),
        delta_velocity=c.dv,
        delta_position=c.dp,
        delta_time=c.t,
        covariance=c.cov,
        d_rotation_d_gyro_bias=c.r_bg,
        d_velocity_d_accel_bias=c.v_ba,
        d_velocity_d_gyro_bias=c.v_bg,
        d_position_d_accel_bias=c.p_ba,
        d_position_d_gyro_bias=c.p_bg,
        gyro_bias=bg,
        accel_bias=ba,
        num_skipped=jnp.sum(skipped.astype(jnp.int32)),
    )


def bias_corrected(
    preintegrated: Preintegrated,
    new_gyro_bias: Float[ArrayLike, "3"],
    new_accel_bias: Float[ArrayLike, "3"],
) -> Preintegrated:
    """The deltas at a new bias by the first-order update of Forster 2017 eq. 44.

    `ΔR(b) = ΔR(b̄) Exp(∂ΔR/∂b_g δb_g)`, `Δv(b) = Δv(b̄) + ∂Δv/∂b_a δb_a + ∂Δv/∂b_g δb_g`,
    `Δp(b)` likewise, with `δb = b - b̄`. Error `O(|δb|²)`.

    Args:
        preintegrated: the result of `preintegrate` at `b̄`.
        new_gyro_bias: (3,) `b_g` (rad/s).
        new_accel_bias: (3,) `b_a` (m/s²).

    Returns:
        `Preintegrated` with corrected deltas and the new biases as its `gyro_bias` /
        `accel_bias`; covariance, Jacobians, `delta_time` and `num_skipped` are kept (they are
        evaluated at `b̄`, as in GTSAM).
    """
    pre = preintegrated
    dtype = pre.delta_velocity.dtype
    bg = jnp.broadcast_to(as_float(new_gyro_bias), (3,)).astype(dtype)
    ba = jnp.broadcast_to(as_float(new_accel_bias), (3,)).astype(dtype)
    dbg = bg - pre.gyro_bias
    dba = ba - pre.accel_bias
    rot = pre.delta_rotation @ so3.exp(pre.d_rotation_d_gyro_bias @ dbg)
    return pre._replace(
        delta_rotation=rot,
        delta_velocity=pre.delta_velocity
        + pre.d_velocity_d_accel_bias @ dba
        + pre.d_velocity_d_gyro_bias @ dbg,
        delta_position=pre.delta_position
        + pre.d_position_d_accel_bias @ dba
        + pre.d_position_d_gyro_bias @ dbg,
        gyro_bias=bg,
        accel_bias=ba,
    )


def predict(preintegrated: Preintegrated, nominal_i: NominalState) -> NominalState:
    """The state at keyframe j from the state at i and the preintegrated deltas.

    `R_j = R_i ΔR_ij`, `v_j = v_i + g Δt_ij + R_i Δv_ij`,
    `p_j = p_i + v_i Δt_ij + ½ g Δt_ij² + R_i Δp_ij` (Forster 2017 eq. 33 / 44 without noise),
    with gravity `g = nominal_i.gravity`. The deltas are used as given: call `bias_corrected`
    first to move them to `nominal_i`'s biases. For the same samples and biases this equals the
    endpoint of `ins.integrate(method="euler")` up to rounding: summing the Euler steps gives
    exactly these sums, since `Σ_k (g dt_k Σ_{l<k} dt_l + ½ g dt_k²) = ½ g Δt²`.

    Args:
        preintegrated: `Preintegrated` over [i, j].
        nominal_i: unbatched `NominalState` at i (`q_wb`, world frame; vmap for batches).

    Returns:
        `NominalState` at j; biases and gravity copied from `nominal_i`, quaternion normalised.
    """
    pre = preintegrated
    x = nominal_i
    q_j = quaternion.normalize(
        quaternion.multiply(x.quaternion, quaternion.from_matrix(pre.delta_rotation))
    )
    t = pre.delta_time
    rot_i = quaternion.to_matrix(x.quaternion)
    return x._replace(
        position=x.position + x.velocity * t + 0.5 * x.gravity * t * t + rot_i @ pre.delta_position,
        velocity=x.velocity + x.gravity * t + rot_i @ pre.delta_velocity,
        quaternion=q_j,
    )

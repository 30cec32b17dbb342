"""Rigid and similarity alignment of corresponding point sets (Umeyama 1991; Kabsch; Horn 1987).

Finds `dst ≈ scale R src + t` in the least-squares sense, `R` a proper rotation. This is the
thesis's "point cloud" registration and the alignment step of ATE (DESIGN.md §3, §10).

Method: the rotation maximising `tr(Rᵀ Σ)` over SO(3), with `Σ` the weighted cross-covariance,
is Umeyama's `U S Vᵀ` with the reflection fix `S = diag(1, 1, det U det V)`; we compute the same
maximiser by Horn's quaternion form, as the top eigenvector of a symmetric 4x4 matrix `N(Σ)`
whose top eigenvalue is `max tr(Rᵀ Σ) = tr(D S)`. The eigenvector's derivative is written out
(a custom JVP that needs only the gap below the top eigenvalue), so gradients are finite and
exact whenever the optimal rotation is unique, even for symmetric point sets where the SVD's or
`eigh`'s built-in derivatives divide by zero.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from msjax.geometry import quaternion
from msjax.geometry.arrays import as_float, check_last_dims, lead


class Similarity(NamedTuple):
    """A similarity transform `x ↦ scale R x + t`, batched over leading axes.

    Attributes:
        rotation: (..., 3, 3) proper rotation `R` (identity when invalid).
        translation: (..., 3) `t`, in the unit of `dst` (zeros when invalid).
        scale: (...,) `scale` (exactly 1 for rigid alignment and when invalid).
        valid: (...,) whether the alignment is well defined (see `umeyama`).
    """

    rotation: Float[Array, "*b 3 3"]
    translation: Float[Array, "*b 3"]
    scale: Float[Array, "*b"]
    valid: Bool[Array, "*b"]


@jax.custom_jvp
def _top_eigh(n: Array) -> tuple[Array, Array]:
    """Largest eigenvalue and a unit eigenvector of a symmetric 4x4 matrix."""
    w, v = jnp.linalg.eigh(n)
    return w[-1], v[:, -1]


@_top_eigh.defjvp
def _top_eigh_jvp(primals, tangents):
    (n,), (dn,) = primals, tangents
    lam, q = _top_eigh(n)
    dn = 0.5 * (dn + dn.T)
    dnq = dn @ q
    dlam = q @ dnq
    # (λ I - N + q qᵀ) dq = (I - q qᵀ) dN q with qᵀ dq = 0; the matrix is positive definite with
    # eigenvalues (λ - λ_j, 1), i.e. invertible exactly when the top eigenvalue is simple.
    a = lam * jnp.eye(4, dtype=n.dtype) - n + jnp.outer(q, q)
    dq = jnp.linalg.solve(a, dnq - dlam * q)
    return (lam, q), (dlam, dq)


def _horn_matrix(s: Array) -> Array:
    """Horn's symmetric N for `S = Σ_i w_i src_i dst_iᵀ` (Horn 1987 §4), quaternion [w, x, y, z]."""
    sxx, sxy, sxz = s[0, 0], s[0, 1], s[0, 2]
    syx, syy, syz = s[1, 0], s[1, 1], s[1, 2]
    szx, szy, szz = s[2, 0], s[2, 1], s[2, 2]
    rows = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ]
    return jnp.stack([jnp.stack(r) for r in rows])


def _umeyama_single(
    src: Array, dst: Array, mask: Array, with_scale: bool
) -> tuple[Array, Array, Array, Array]:
    dtype = src.dtype
    eps = jnp.finfo(dtype).eps
    mask = mask & jnp.isfinite(src).all(-1) & jnp.isfinite(dst).all(-1)
    src = jnp.where(mask[:, None], src, 0.0)
    dst = jnp.where(mask[:, None], dst, 0.0)
    count = jnp.sum(mask)
    w = mask.astype(dtype) / jnp.maximum(count, 1).astype(dtype)
    mu_s = jnp.sum(w[:, None] * src, axis=0)
    mu_d = jnp.sum(w[:, None] * dst, axis=0)
    a = src - mu_s[None]
    b = dst - mu_d[None]
    var_s = jnp.sum(w * jnp.sum(a * a, axis=-1))
    var_d = jnp.sum(w * jnp.sum(b * b, axis=-1))
    s = (w[:, None] * a).T @ b  # S_ij = Σ w a_i b_j
    n = _horn_matrix(s)
    # Unique optimum needs a gap below the top eigenvalue; |tr(Rᵀ Σ)| <= sqrt(var_s var_d)
    # sets the scale of the rounding error of the eigenvalues.
    evals = jnp.linalg.eigvalsh(jax.lax.stop_gradient(n))
    ref = jnp.sqrt(jax.lax.stop_gradient(var_s * var_d))
    gap_ok = (evals[-1] - evals[-2]) > 1e3 * eps * ref
    spread_ok = var_s > 1e3 * eps * jax.lax.stop_gradient(jnp.sum(w * jnp.sum(src * src, -1)))
    valid = (count >= 3) & spread_ok & gap_ok
    # Degenerate: a fixed matrix with a simple top eigenvalue instead, for finite gradients.
    n = jnp.where(valid, n, jnp.diag(jnp.array([1.0, 0.0, -1.0, -2.0], dtype)))
    lam, q = _top_eigh(n)
    rotation = quaternion.to_matrix(q)
    if with_scale:
        scale = lam / jnp.where(valid, var_s, 1.0)
    else:
        scale = jnp.ones((), dtype)
    translation = mu_d - scale * (rotation @ mu_s)
    rotation = jnp.where(valid, rotation, jnp.eye(3, dtype=dtype))
    translation = jnp.where(valid, translation, 0.0)
    scale = jnp.where(valid, scale, 1.0)
    return rotation, translation, scale, valid


def umeyama(
    src: Float[ArrayLike, "*b n 3"],
    dst: Float[ArrayLike, "*b n 3"],
    *,
    with_scale: bool,
    mask: Bool[ArrayLike, "*b n"] | None = None,
) -> Similarity:
    """Least-squares similarity (or rigid) transform `dst ≈ scale R src + t` (Umeyama 1991).

    Minimises `Σ_i m_i |dst_i - (scale R src_i + t)|²` over proper rotations `R` (the reflection
    fix of Umeyama's Lemma), `t`, and `scale > 0` if `with_scale` (Umeyama eq. 40-42:
    `scale = tr(D S) / σ²_src`, `t = μ_dst - scale R μ_src`); with `with_scale=False` it is the
    Kabsch rigid fit and `scale` is exactly 1. `evo`'s ATE alignment is the same estimator.

    Args:
        src, dst: (..., n, 3) corresponding points (frames: `src` in the source frame, `dst` in
            the target frame; any unit, `t` comes out in the unit of `dst`).
        with_scale: estimate the scale (Sim(3), e.g. monocular VO) or not (SE(3)). Static.
        mask: (..., n) which correspondences to use, equally weighted; default all. Points with
            non-finite coordinates are dropped.

    Returns:
        A `Similarity`. `valid` needs at least 3 used points, source points not all equal
        (spread `σ²_src > 1e3 eps` times their mean square norm), and a unique optimal rotation
        (gap between the two largest eigenvalues of Horn's matrix `> 1e3 eps σ_src σ_dst`:
        fails for collinear points or all `dst` equal). Invalid results are `(I, 0, 1)`.

    Differentiable in `src` and `dst` wherever the optimum is unique (see the module note).
    """
    a, b = (as_float(x) for x in (src, dst))
    dtype = jnp.result_type(a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    check_last_dims("src", a, (3,))
    check_last_dims("dst", b, (3,))
    if a.ndim < 2 or b.ndim < 2 or a.shape[-2] != b.shape[-2]:
        raise ValueError(
            f"src and dst must have shape (..., n, 3) with equal n: {a.shape}, {b.shape}"
        )
    m = jnp.ones(a.shape[:-1], bool) if mask is None else jnp.asarray(mask, bool)
    if m.ndim < 1 or m.shape[-1] != a.shape[-2]:
        raise ValueError(f"mask must have shape (..., {a.shape[-2]}), got {m.shape}")
    batch = max(a.ndim - 2, b.ndim - 2, m.ndim - 1)
    a, b, m = lead(a, batch + 2), lead(b, batch + 2), lead(m, batch + 1)

    def single(src, dst, mask):
        return _umeyama_single(src, dst, mask, with_scale)

    fn = jnp.vectorize(single, signature="(n,k),(n,k),(n)->(k,k),(k),(),()")
    return Similarity(*fn(a, b, m))


def yaw_alignment(
    src: Float[ArrayLike, "n 3"],
    dst: Float[ArrayLike, "n 3"],
    *,
    mask: Bool[ArrayLike, " n"] | None = None,
) -> Similarity:
    """Least-squares 4-DoF transform `dst ≈ R_z(ψ) src + t`: a yaw about z and a translation.

    The alignment visual-inertial estimates need (roll and pitch are observable from gravity,
    yaw and position are not; "posyaw" of Zhang & Scaramuzza 2018, evo issues #540 and #439).
    Closed form: with the masked centroids removed, `a_i = src_i - μ_src`, `b_i = dst_i - μ_dst`,
    `ψ = atan2(Σ (a_x b_y - a_y b_x), Σ (a_x b_x + a_y b_y))` maximises `Σ b_iᵀ R_z(ψ) a_i`,
    and `t = μ_dst - R_z(ψ) μ_src`.

    Args:
        src, dst: (n, 3) corresponding points (z is the gravity axis of both frames).
        mask: (n,) correspondences to use; default all. Non-finite points are dropped.

    Returns:
        A `Similarity` with scale exactly 1. `valid` needs at least 2 used points whose
        horizontal spread is not zero (the yaw is then defined); invalid results are `(I, 0, 1)`.
        Differentiable wherever `valid`.
    """
    a, b = (as_float(x) for x in (src, dst))
    dtype = jnp.result_type(a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    if a.ndim != 2 or a.shape[-1] != 3 or a.shape != b.shape:
        raise ValueError(f"src and dst must have the same shape (n, 3): {a.shape}, {b.shape}")
    m = jnp.ones(a.shape[:1], bool) if mask is None else jnp.asarray(mask, bool)
    if m.shape != a.shape[:1]:
        raise ValueError(f"mask must have shape ({a.shape[0]},), got {m.shape}")
    m = m & jnp.isfinite(a).all(-1) & jnp.isfinite(b).all(-1)
    a, b = jnp.where(m[:, None], a, 0.0), jnp.where(m[:, None], b, 0.0)
    count = jnp.sum(m)
    w = m.astype(dtype) / jnp.maximum(count, 1).astype(dtype)
    mu_a, mu_b = w @ a, w @ b
    ca, cb = a - mu_a[None], b - mu_b[None]
    sin_sum = jnp.sum(w * (ca[:, 0] * cb[:, 1] - ca[:, 1] * cb[:, 0]))
    cos_sum = jnp.sum(w * (ca[:, 0] * cb[:, 0] + ca[:, 1] * cb[:, 1]))
    spread = jnp.sum(w * (ca[:, 0] ** 2 + ca[:, 1] ** 2))
    scale_ref = jax.lax.stop_gradient(jnp.sum(w * (a[:, 0] ** 2 + a[:, 1] ** 2)))
    norm = jnp.hypot(sin_sum, cos_sum)
    valid = (count >= 2) & (spread > 1e3 * jnp.finfo(dtype).eps * scale_ref) & (norm > 0)
    c = jnp.where(valid, cos_sum / jnp.where(valid, norm, 1.0), 1.0)
    s = jnp.where(valid, sin_sum / jnp.where(valid, norm, 1.0), 0.0)
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    rotation = jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                          jnp.stack([zero, zero, one])])  # fmt: skip
    translation = jnp.where(valid, mu_b - rotation @ mu_a, 0.0)
    return Similarity(rotation, translation, one, valid)

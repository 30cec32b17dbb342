"""Two-view epipolar geometry: essential and fundamental matrices, 8-point, pose recovery.

Convention (thesis eq. 2-9, DESIGN.md §3): the relative pose maps camera-1 coordinates into
camera 2, `x_2 = R x_1 + t`, so that normalised homogeneous image points satisfy
`x_2ᵀ E x_1 = 0` with `E = [t]x R`, and pixels satisfy `p_2ᵀ F p_1 = 0` with
`F = K_2⁻ᵀ E K_1⁻¹` (thesis eq. 9). `t` is only defined up to scale by two views; functions
that recover it return it with unit norm. Variable-size point sets are padded and masked; every
function returns finite values and a validity flag instead of NaN.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.geometry import so3
from msjax.geometry.arrays import as_float, check_last_dims, lead
from msjax.geometry.camera import PinholeCamera
from msjax.geometry.triangulation import triangulate_dlt


def _floats(*xs: ArrayLike) -> list[Array]:
    arrays = [as_float(x) for x in xs]
    dtype = jnp.result_type(*arrays)
    return [a.astype(dtype) for a in arrays]


def _same_batch(*xs: Array, core: tuple[int, ...]) -> list[Array]:
    """Broadcast arrays with `core[i]` core axes to one batch shape (explicit, rank-safe)."""
    batch_ndim = max(x.ndim - c for x, c in zip(xs, core, strict=True))
    xs = tuple(lead(x, batch_ndim + c) for x, c in zip(xs, core, strict=True))
    batch = jnp.broadcast_shapes(*(x.shape[: x.ndim - c] for x, c in zip(xs, core, strict=True)))
    return [
        jnp.broadcast_to(x, batch + x.shape[x.ndim - c :]) for x, c in zip(xs, core, strict=True)
    ]


def _as_k(k: PinholeCamera | ArrayLike, name: str) -> Array:
    k = k.matrix if isinstance(k, PinholeCamera) else as_float(k)
    check_last_dims(name, k, (3, 3))
    return k


def essential_from_pose(
    rotation: Float[ArrayLike, "*#b 3 3"], translation: Float[ArrayLike, "*#b 3"]
) -> Float[Array, "*#b 3 3"]:
    """Essential matrix `E = [t]x R` of the relative pose `x_2 = R x_1 + t` (thesis eq. 2-5)."""
    r, t = _floats(rotation, translation)
    check_last_dims("rotation", r, (3, 3))
    check_last_dims("translation", t, (3,))
    r, t = _same_batch(r, t, core=(2, 1))
    return so3.hat(t) @ r


def fundamental_from_essential(
    essential: Float[ArrayLike, "*#b 3 3"],
    k1: PinholeCamera | Float[ArrayLike, "*#b 3 3"],
    k2: PinholeCamera | Float[ArrayLike, "*#b 3 3"],
) -> Float[Array, "*#b 3 3"]:
    """Fundamental matrix `F = K_2⁻ᵀ E K_1⁻¹` (thesis eq. 9), by two triangular solves.

    Args:
        essential: (..., 3, 3) essential matrix for normalised coordinates.
        k1, k2: (..., 3, 3) upper-triangular calibration matrices (or `PinholeCamera`s) of
            camera 1 and camera 2.

    Returns:
        (..., 3, 3) `F` with `p_2ᵀ F p_1 = 0` for homogeneous pixels (not rescaled).
    """
    e = as_float(essential)
    check_last_dims("essential", e, (3, 3))
    e, a, b = _floats(e, _as_k(k1, "k1"), _as_k(k2, "k2"))
    e, a, b = _same_batch(e, a, b, core=(2, 2, 2))
    solve = jax.scipy.linalg.solve_triangular
    y = solve(b, e, trans="T", lower=False)  # K_2ᵀ Y = E
    # F K_1 = Y  <=>  K_1ᵀ Fᵀ = Yᵀ
    return jnp.swapaxes(solve(a, jnp.swapaxes(y, -1, -2), trans="T", lower=False), -1, -2)


def essential_from_fundamental(
    fundamental: Float[ArrayLike, "*#b 3 3"],
    k1: PinholeCamera | Float[ArrayLike, "*#b 3 3"],
    k2: PinholeCamera | Float[ArrayLike, "*#b 3 3"],
) -> Float[Array, "*#b 3 3"]:
    """`E = K_2ᵀ F K_1`, the inverse of `fundamental_from_essential` (H&Z eq. 9.12)."""
    f = as_float(fundamental)
    check_last_dims("fundamental", f, (3, 3))
    f, a, b = _floats(f, _as_k(k1, "k1"), _as_k(k2, "k2"))
    f, a, b = _same_batch(f, a, b, core=(2, 2, 2))
    return jnp.swapaxes(b, -1, -2) @ f @ a


def project_to_essential(essential: Float[ArrayLike, "*b 3 3"]) -> Float[Array, "*b 3 3"]:
    """Closest essential matrix (Frobenius) up to scale: singular values set to `(1, 1, 0)`.

    H&Z Theorem 9.19. The result has Frobenius norm `sqrt(2)`; a zero input gives zero.
    """
    e = as_float(essential)
    check_last_dims("essential", e, (3, 3))
    u, s, vt = jnp.linalg.svd(e)
    d = jnp.where(s[..., :1] > 0, jnp.array([1.0, 1.0, 0.0], e.dtype), 0.0)
    return (u * d[..., None, :]) @ vt


def _hartley(x: Array, w: Array) -> Array:
    """Similarity `T` moving the weighted centroid to 0 and the mean distance to sqrt(2)."""
    c = jnp.sum(w[:, None] * x, axis=0)
    r2 = jnp.sum((x - c[None]) ** 2, axis=-1)
    pos = r2 > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)
    mean = jnp.sum(w * r)
    s = jnp.sqrt(2.0) / jnp.where(mean > 0, mean, 1.0)
    zero, one = jnp.zeros_like(s), jnp.ones_like(s)
    return jnp.stack(
        [
            jnp.stack([s, zero, -s * c[0]]),
            jnp.stack([zero, s, -s * c[1]]),
            jnp.stack([zero, zero, one]),
        ]
    )


def _canonical(m: Array) -> Array:
    """`m` scaled to unit Frobenius norm, sign chosen so its largest-magnitude entry is > 0."""
    flat = m.reshape(-1)
    big = flat[jnp.argmax(jnp.abs(flat))]
    n2 = jnp.sum(flat * flat)
    ok = n2 > 0
    return jnp.where(ok, m * jnp.sign(big) / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)


def _eight_point_single(x1: Array, x2: Array, mask: Array) -> tuple[Array, Array]:
    dtype = x1.dtype
    eps = jnp.finfo(dtype).eps
    n = x1.shape[0]
    mask = mask & jnp.isfinite(x1).all(-1) & jnp.isfinite(x2).all(-1)
    x1 = jnp.where(mask[:, None], x1, 0.0)
    x2 = jnp.where(mask[:, None], x2, 0.0)
    count = jnp.sum(mask)
    w = mask.astype(dtype) / jnp.maximum(count, 1).astype(dtype)
    t1, t2 = _hartley(x1, w), _hartley(x2, w)
    one = jnp.ones((n, 1), dtype)
    h1 = jnp.concatenate([x1, one], -1) @ t1.T
    h2 = jnp.concatenate([x2, one], -1) @ t2.T
    # Row i is kron(h2_i, h1_i), so that row . vec(F) = h2ᵀ F h1 (row-major vec).
    rows = (h2[:, :, None] * h1[:, None, :]).reshape(n, 9)
    rows = jnp.where(mask[:, None], rows, 0.0)
    if n < 9:  # static: keep the SVD's V 9x9
        rows = jnp.concatenate([rows, jnp.zeros((9 - n, 9), dtype)], axis=0)
    enough = count >= 8
    # Degenerate (too few points): a fixed well-conditioned system instead, so neither the SVD
    # nor its derivative sees a rank-deficient matrix.
    safe = jnp.zeros_like(rows).at[:9].set(jnp.diag(jnp.arange(9, 0, -1).astype(dtype)))
    a = jnp.where(enough, rows, safe)
    _, s, vt = jnp.linalg.svd(a, full_matrices=False)
    # A one-dimensional null space; fails for critical configurations (e.g. a planar scene
    # with at most 8 points, or pure rotation for E).
    unique = s[-2] > 1e3 * eps * s[0]
    f_norm = vt[-1].reshape(3, 3)
    u, sf, vft = jnp.linalg.svd(f_norm)
    f_norm = (u * sf.at[2].set(0.0)[None, :]) @ vft  # rank 2 (H&Z §11.1.1)
    f = _canonical(t2.T @ f_norm @ t1)
    valid = enough & unique & jnp.all(jnp.isfinite(f))
    return jnp.where(valid, f, 0.0), valid


_eight_point = jnp.vectorize(_eight_point_single, signature="(n,k),(n,k),(n)->(a,b),()")


def _points_and_mask(
    x1: ArrayLike, x2: ArrayLike, mask: ArrayLike | None
) -> tuple[Array, Array, Array]:
    a, b = _floats(x1, x2)
    check_last_dims("x1", a, (2,))
    check_last_dims("x2", b, (2,))
    if a.ndim < 2 or b.ndim < 2 or a.shape[-2] != b.shape[-2]:
        raise ValueError(
            f"x1 and x2 must have shape (..., n, 2) with equal n: {a.shape}, {b.shape}"
        )
    m = jnp.ones(a.shape[:-1], bool) if mask is None else jnp.asarray(mask, bool)
    if m.ndim < 1 or m.shape[-1] != a.shape[-2]:
        raise ValueError(f"mask must have shape (..., {a.shape[-2]}), got {m.shape}")
    return a, b, m


def eight_point(
    x1: Float[ArrayLike, "*#b n 2"],
    x2: Float[ArrayLike, "*#b n 2"],
    *,
    mask: Bool[ArrayLike, "*#b n"] | None = None,
) -> tuple[Float[Array, "*#b 3 3"], Bool[Array, "*#b"]]:
    """Normalised 8-point estimate of `M` with `x_2ᵀ M x_1 = 0` (Hartley 1997; H&Z Alg. 11.1).

    Each image's valid points are moved to zero mean and mean distance sqrt(2) from the origin,
    the (n, 9) system `kron(x_2, x_1) . vec(M) = 0` is solved by SVD, rank 2 is enforced by
    zeroing the smallest singular value, and the normalisation is undone.

    Args:
        x1, x2: (..., n, 2) corresponding points in image 1 and image 2: pixels (then `M` is
            the fundamental matrix `F`) or normalised image coordinates (then `M` is the
            essential matrix up to scale; follow with `project_to_essential`).
        mask: (..., n) which correspondences to use; default all. Non-finite points are dropped.

    Returns:
        `(M, valid)`: (..., 3, 3) `M` with unit Frobenius norm and the sign that makes its
        largest-magnitude entry positive; `valid` needs at least 8 used points and a
        one-dimensional null space (second smallest singular value `> 1e3 eps` times the
        largest). Invalid results are zero matrices.
    """
    a, b, m = _points_and_mask(x1, x2, mask)
    a, b, m = _same_batch(a, b, m, core=(2, 2, 1))
    return _eight_point(a, b, m)


def sampson_distance(
    matrix: Float[ArrayLike, "*#b 3 3"],
    x1: Float[ArrayLike, "*#b n 2"],
    x2: Float[ArrayLike, "*#b n 2"],
) -> Float[Array, "*#b n"]:
    """Squared Sampson distance of each correspondence to `x_2ᵀ M x_1 = 0` (H&Z eq. 11.9).

    `(x_2ᵀ M x_1)² / ((M x_1)_0² + (M x_1)_1² + (Mᵀ x_2)_0² + (Mᵀ x_2)_1²)`, in squared units of
    the coordinates (pixels² for `F`). A zero denominator (only for `M = 0` or points on both
    epipoles) gives 0.
    """
    mm, a, b = _floats(matrix, x1, x2)
    check_last_dims("matrix", mm, (3, 3))
    check_last_dims("x1", a, (2,))
    check_last_dims("x2", b, (2,))
    mm, a, b = _same_batch(mm, a, b, core=(2, 2, 2))
    h1 = jnp.concatenate([a, jnp.ones_like(a[..., :1])], -1)
    h2 = jnp.concatenate([b, jnp.ones_like(b[..., :1])], -1)
    l2 = jnp.einsum("...ij,...nj->...ni", mm, h1)  # epipolar lines in image 2
    l1 = jnp.einsum("...ji,...nj->...ni", mm, h2)  # epipolar lines in image 1
    num = jnp.sum(h2 * l2, axis=-1) ** 2
    den = l2[..., 0] ** 2 + l2[..., 1] ** 2 + l1[..., 0] ** 2 + l1[..., 1] ** 2
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _decompose_single(e: Array) -> tuple[Array, Array]:
    u, _, vt = jnp.linalg.svd(e)
    # The third singular value is (ideally) zero, so flipping the third singular vectors does
    # not change E; it makes U and V proper so that U W Vᵀ is a rotation.
    u = u.at[:, 2].multiply(jnp.sign(jnp.linalg.det(u)))
    vt = vt.at[2, :].multiply(jnp.sign(jnp.linalg.det(vt)))
    w = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], e.dtype)
    r1 = u @ w @ vt
    r2 = u @ w.T @ vt
    t = u[:, 2]
    return jnp.stack([r1, r1, r2, r2]), jnp.stack([t, -t, t, -t])


_decompose = jnp.vectorize(_decompose_single, signature="(a,b)->(c,a,b),(c,a)")


def decompose_essential(
    essential: Float[ArrayLike, "*b 3 3"],
) -> tuple[Float[Array, "*b 4 3 3"], Float[Array, "*b 4 3"]]:
    """The four relative poses `(R, t)` of an essential matrix (H&Z §9.6.2, Result 9.19).

    With `E = U diag(1, 1, 0) Vᵀ` (U, V made proper) and `W = [[0, -1, 0], [1, 0, 0],
    [0, 0, 1]]`, the candidates are, in this order, `(U W Vᵀ, u_3)`, `(U W Vᵀ, -u_3)`,
    `(U Wᵀ Vᵀ, u_3)`, `(U Wᵀ Vᵀ, -u_3)`: rotations are proper (det +1), translations have unit
    norm, and each satisfies `[t]x R ∝ E` (up to sign). Only one puts the points in front of both
    cameras (`recover_pose`). The input needs no particular scale; a non-essential input is
    treated as its closest essential matrix.

    Values only: the SVD of an essential matrix has two equal singular values, where JAX's SVD
    derivative is undefined, so gradients through this function are not supported.
    """
    e = as_float(essential)
    check_last_dims("essential", e, (3, 3))
    e = jnp.where(jnp.isfinite(e), e, 0.0)
    return _decompose(e)


class RecoveredPose(NamedTuple):
    """Relative pose `x_2 = R x_1 + t` recovered from an essential matrix.

    Attributes:
        rotation: (..., 3, 3) `R` (identity when invalid).
        translation: (..., 3) unit-norm direction of `t` (zeros when invalid).
        num_in_front: (...,) number of used correspondences triangulated in front of both
            cameras (and closer than `max_depth`) for the chosen candidate.
        valid: (...,) see `recover_pose`.
        in_front: (..., n) which correspondences passed that test for the chosen candidate.
    """

    rotation: Float[Array, "*b 3 3"]
    translation: Float[Array, "*b 3"]
    num_in_front: Int[Array, "*b"]
    valid: Bool[Array, "*b"]
    in_front: Bool[Array, "*b n"]


def _recover_single(
    e: Array, x1: Array, x2: Array, mask: Array, max_depth: float
) -> tuple[Array, Array, Array, Array, Array]:
    dtype = x1.dtype
    finite = jnp.all(jnp.isfinite(e))
    rotations, translations = _decompose_single(jnp.where(finite, e, 0.0))
    p1 = jnp.broadcast_to(jnp.eye(3, 4, dtype=dtype), (4, 3, 4))
    p2 = jnp.concatenate([rotations, translations[:, :, None]], axis=-1)
    projections = jnp.stack([p1, p2], axis=1)[:, None]  # (4, 1, 2, 3, 4)
    pixels = jnp.stack([x1, x2], axis=1)[None]  # (1, n, 2, 2)
    points, ok = triangulate_dlt(
        projections, pixels, mask=jnp.broadcast_to(mask[None, :, None], (1, mask.shape[0], 2))
    )
    # Points far away (in units of the unit baseline) barely distinguish the candidates.
    z2 = jnp.einsum("cij,cnj->cni", rotations, points)[..., 2] + translations[:, None, 2]
    ok = ok & mask[None] & (points[..., 2] < max_depth) & (z2 < max_depth)
    counts = jnp.sum(ok, axis=-1)
    best = jnp.argmax(counts)
    ranked = jnp.sort(counts)
    valid = finite & jnp.any(e != 0) & (ranked[-1] > 0) & (ranked[-1] > ranked[-2])
    rotation = jnp.where(valid, rotations[best], jnp.eye(3, dtype=dtype))
    translation = jnp.where(valid, translations[best], 0.0)
    return rotation, translation, counts[best], valid, ok[best] & valid


def recover_pose(
    essential: Float[ArrayLike, "*#b 3 3"],
    x1: Float[ArrayLike, "*#b n 2"],
    x2: Float[ArrayLike, "*#b n 2"],
    *,
    mask: Bool[ArrayLike, "*#b n"] | None = None,
    max_depth: float = 50.0,
) -> RecoveredPose:
    """Relative pose from `E` by the cheirality test (H&Z §9.6.3; OpenCV `recoverPose`).

    Each correspondence is triangulated (`triangulate_dlt`, cameras `[I | 0]` and `[R | t]`)
    for each of the four candidates of `decompose_essential`, and the candidate with the most
    points in front of both cameras wins.

    Args:
        essential: (..., 3, 3) essential matrix (any scale and sign), e.g. from `eight_point` on
            normalised coordinates.
        x1, x2: (..., n, 2) normalised image coordinates (`camera.normalize_pixels`) in view 1
            and view 2.
        mask: (..., n) which correspondences to use; default all.
        max_depth: points at depth `>= max_depth` in either camera, in units of the (unit)
            baseline, are not counted (OpenCV's `distanceThresh`, same default).

    Returns:
        A `RecoveredPose`. `valid` needs a finite non-zero `E`, at least one point in front and
        a unique winner (strictly more points than the runner-up); when invalid the pose is
        `(I, 0)` and `in_front` is all false. Values only (see `decompose_essential`).
    """
    e = as_float(essential)
    check_last_dims("essential", e, (3, 3))
    a, b, m = _points_and_mask(x1, x2, mask)
    e, a, b, m = _same_batch(*_floats(e, a, b), m, core=(2, 2, 2, 1))

    def single(e, x1, x2, mask):
        return _recover_single(e, x1, x2, mask, max_depth)

    fn = jnp.vectorize(single, signature="(a,b),(n,k),(n,k),(n)->(a,b),(a),(),(),(n)")
    return RecoveredPose(*fn(e, a, b, m))

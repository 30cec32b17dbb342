"""Rigid transforms SE(3) as a `Pose` pytree of a rotation matrix and a translation.

Representation: `Pose(rotation, translation)` with `rotation` of shape (..., 3, 3) and
`translation` of shape (..., 3). `T_ab = Pose(R_ab, t_ab)` maps points from frame b into frame a,
`x_a = R_ab x_b + t_ab` (so a world-to-camera pose is OpenCV's `x_c = R x_w + t`).
Composition is `T_ac = compose(T_ab, T_bc)`. The tangent vector is `xi = [rho, phi]` (6,):
translation part first, then the rotation vector, as in jaxlie; `T = exp(xi)` has rotation
`Exp(phi)` and translation `J_l(phi) rho`. Local (right) perturbations read
`T = T̂ · exp(δξ)`. 4x4 homogeneous matrices convert with `as_matrix` / `from_matrix`.
"""

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from msjax.errors import InputError
from msjax.geometry import quaternion, so3
from msjax.geometry.arrays import as_float, check_last_dims, matvec


class Pose(NamedTuple):
    """A rigid transform `x_a = rotation @ x_b + translation`, batched over leading axes.

    Attributes:
        rotation: (..., 3, 3) rotation matrix `R_ab`.
        translation: (..., 3) translation `t_ab` (the origin of b expressed in a).
    """

    rotation: Float[Array, "*b 3 3"]
    translation: Float[Array, "*b 3"]


def identity(batch_shape: tuple[int, ...] = (), dtype=None) -> Pose:
    """The identity pose, broadcast to `batch_shape`."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (*batch_shape, 3, 3))
    return Pose(eye, jnp.zeros((*batch_shape, 3), dtype=dtype))


def _checked(pose: Pose, name: str = "pose") -> Pose:
    r, t = as_float(pose.rotation), as_float(pose.translation)
    check_last_dims(f"{name}.rotation", r, (3, 3))
    check_last_dims(f"{name}.translation", t, (3,))
    if r.shape[:-2] != t.shape[:-1]:
        raise InputError(
            f"{name}: rotation batch shape {r.shape[:-2]} != translation batch shape {t.shape[:-1]}"
        )
    return Pose(r, t)


def compose(a: Pose, b: Pose) -> Pose:
    """`T_ac = T_ab · T_bc`: rotation `R_ab R_bc`, translation `R_ab t_bc + t_ab`."""
    a, b = _checked(a, "a"), _checked(b, "b")
    return Pose(a.rotation @ b.rotation, matvec(a.rotation, b.translation) + a.translation)


def inverse(pose: Pose) -> Pose:
    """`T_ba = T_ab⁻¹`: rotation `Rᵀ`, translation `-Rᵀ t`."""
    pose = _checked(pose)
    rt = jnp.swapaxes(pose.rotation, -1, -2)
    return Pose(rt, -matvec(rt, pose.translation))


def transform_points(pose: Pose, points: Float[ArrayLike, "*b n 3"]) -> Float[Array, "*b n 3"]:
    """`R x + t` for each point.

    `points` has the pose's batch shape followed by either `(3,)` (one point per pose) or
    `(n, 3)` (n points per pose).
    """
    pose = _checked(pose)
    x = as_float(points)
    check_last_dims("points", x, (3,))
    batch = pose.rotation.shape[:-2]
    if x.shape[:-1] == batch:
        return matvec(pose.rotation, x) + pose.translation
    if x.ndim == len(batch) + 2 and x.shape[:-2] == batch:
        r = pose.rotation[..., None, :, :]
        return jnp.einsum("...ij,...j->...i", r, x) + pose.translation[..., None, :]
    raise InputError(
        f"points must have shape {(*batch, 3)} or {(*batch, 'n', 3)} for a pose of batch shape "
        f"{batch}, got {x.shape}"
    )


def exp(xi: Float[ArrayLike, "*b 6"]) -> Pose:
    """`Exp([rho, phi]) = (Exp(phi), J_l(phi) rho)` (Barfoot 2017 eq. 7.83)."""
    xi = as_float(xi)
    check_last_dims("xi", xi, (6,))
    rho, phi = xi[..., :3], xi[..., 3:]
    return Pose(so3.exp(phi), matvec(so3.left_jacobian(phi), rho))


def log(pose: Pose) -> Float[Array, "*b 6"]:
    """`Log(T) = [J_l(phi)⁻¹ t, phi]` with `phi = Log(R)`, the inverse of `exp`."""
    pose = _checked(pose)
    phi = so3.log(pose.rotation)
    rho = matvec(so3.left_jacobian_inv(phi), pose.translation)
    return jnp.concatenate([rho, phi], axis=-1)


def relative(a: Pose, b: Pose) -> Pose:
    """`T_ab = T_wa⁻¹ · T_wb`: pose of frame b in frame a, given both in a common frame w."""
    return compose(inverse(a), b)


def boxminus(a: Pose, b: Pose) -> Float[Array, "*b 6"]:
    """`a ⊖ b = [t_a - t_b, Log(R_bᵀ R_a)]`: the error of pose a from pose b in the ESKF's
    convention (`msjax.filters.state`: translation in the common frame, rotation right).

    The inverse of `b ⊕ δ = Pose(R_b Exp(δ_θ), t_b + δ_t)`; e.g. a filter's error from the truth
    is `boxminus(truth, estimate)`.
    """
    a, b = _checked(a, "a"), _checked(b, "b")
    rel = jnp.swapaxes(b.rotation, -1, -2) @ a.rotation
    return jnp.concatenate([a.translation - b.translation, so3.log(rel)], axis=-1)


def vector_boxplus(
    z: Float[ArrayLike, "*#b 6"], d: Float[ArrayLike, "*#b 6"]
) -> Float[Array, "*#b 6"]:
    """`z ⊕ d = [t + d_t, Log(Exp(r) Exp(d_θ))]` for a pose vector `z = [t, r = Log R]`.

    Pose vectors are the measurement space of `msjax.filters.measurements` (`AbsolutePose`,
    `RelativePose`) and of the VO; the rotation is composed through quaternions (angle in
    [0, pi]).
    """
    z, d = as_float(z), as_float(d)
    check_last_dims("z", z, (6,))
    check_last_dims("d", d, (6,))
    q = quaternion.multiply(quaternion.exp(z[..., 3:]), quaternion.exp(d[..., 3:]))
    return jnp.concatenate([z[..., :3] + d[..., :3], quaternion.log(q)], axis=-1)


def vector_boxminus(
    a: Float[ArrayLike, "*#b 6"], b: Float[ArrayLike, "*#b 6"]
) -> Float[Array, "*#b 6"]:
    """`a ⊖ b = [t_a - t_b, Log(Exp(r_b)ᵀ Exp(r_a))]` for pose vectors, so `b ⊕ (a ⊖ b) = a`.

    The innovation of the pose measurement models (`z ⊖ h(x̂)`).
    """
    a, b = as_float(a), as_float(b)
    check_last_dims("a", a, (6,))
    check_last_dims("b", b, (6,))
    q_b, q_a = quaternion.exp(b[..., 3:]), quaternion.exp(a[..., 3:])
    rot = quaternion.log(quaternion.multiply(quaternion.conjugate(q_b), q_a))
    return jnp.concatenate([a[..., :3] - b[..., :3], rot], axis=-1)


def adjoint(pose: Pose) -> Float[Array, "*b 6 6"]:
    """`Ad_T = [[R, [t]x R], [0, R]]` on `[rho, phi]`: `T Exp(ξ) T⁻¹ = Exp(Ad_T ξ)`."""
    pose = _checked(pose)
    r, t = pose.rotation, pose.translation
    zero = jnp.zeros_like(r)
    return jnp.concatenate(
        [jnp.concatenate([r, so3.hat(t) @ r], axis=-1), jnp.concatenate([zero, r], axis=-1)],
        axis=-2,
    )


def compose_covariance(
    cov_a: Float[ArrayLike, "*#b 6 6"],
    rotation_a: Float[ArrayLike, "*#b 3 3"],
    motion_translation: Float[ArrayLike, "*#b 3"],
    motion_rotation: Float[ArrayLike, "*#b 3 3"],
    cov_motion: Float[ArrayLike, "*#b 6 6"],
) -> Float[Array, "*#b 6 6"]:
    """First-order covariance of `T_a · ΔT` from those of `T_a` and of `ΔT` (independent).

    Errors are in the ESKF's convention (`msjax.filters.state`): a pose's error is
    `[δp (world), δθ (right)]`, `p = p̂ + δp`, `R = R̂ Exp(δθ)`; the motion's is
    `[δt (in frame a), δφ (right)]`. With `p_b = p_a + R_a t`, `R_b = R_a ΔR`, the Jacobians are
    closed-form: `J_a = [[I, -R_a [t]×], [0, ΔRᵀ]]`, `J_Δ = [[R_a, 0], [0, I]]`, and the result
    `J_a Σ_a J_aᵀ + J_Δ Σ_Δ J_Δᵀ` is symmetrised.
    """
    cov_a, r = as_float(cov_a), as_float(rotation_a)
    t, dr, cov_m = as_float(motion_translation), as_float(motion_rotation), as_float(cov_motion)
    check_last_dims("cov_a", cov_a, (6, 6))
    check_last_dims("cov_motion", cov_m, (6, 6))
    batch = jnp.broadcast_shapes(cov_a.shape[:-2], r.shape[:-2], t.shape[:-1], dr.shape[:-2],
                                 cov_m.shape[:-2])  # fmt: skip
    eye = jnp.broadcast_to(jnp.eye(3, dtype=cov_a.dtype), (*batch, 3, 3))
    zero = jnp.zeros_like(eye)
    r, dr = jnp.broadcast_to(r, eye.shape), jnp.broadcast_to(dr, eye.shape)
    ja = jnp.concatenate([jnp.concatenate([eye, -r @ so3.hat(t)], axis=-1),
                          jnp.concatenate([zero, jnp.swapaxes(dr, -1, -2)], axis=-1)],
                         axis=-2)  # fmt: skip
    jm = jnp.concatenate([jnp.concatenate([r, zero], axis=-1),
                          jnp.concatenate([zero, eye], axis=-1)], axis=-2)  # fmt: skip
    out = ja @ cov_a @ jnp.swapaxes(ja, -1, -2) + jm @ cov_m @ jnp.swapaxes(jm, -1, -2)
    return 0.5 * (out + jnp.swapaxes(out, -1, -2))


def as_matrix(pose: Pose) -> Float[Array, "*b 4 4"]:
    """4x4 homogeneous matrix `[[R, t], [0, 1]]`."""
    pose = _checked(pose)
    top = jnp.concatenate([pose.rotation, pose.translation[..., None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), (*top.shape[:-2], 1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def from_matrix(matrix: Float[ArrayLike, "*b 4 4"]) -> Pose:
    """`Pose` from a 4x4 homogeneous matrix (the last row is not checked)."""
    m = as_float(matrix)
    check_last_dims("matrix", m, (4, 4))
    return Pose(m[..., :3, :3], m[..., :3, 3])

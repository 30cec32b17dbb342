"""Ray casting in the synthetic room: closest hits of rays with its boxes and walls (`Hit`).

Ray casting is analytic (slab test for boxes, exit point of the room box) and batched over rays;
with camera rays of z-component 1 in the camera frame the hit parameter `t` is the depth `Z`.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from msjax.data.scene_layout import Scene


class Hit(NamedTuple):
    """Closest ray hits (batched over rays).

    Attributes:
        t: (N,) ray parameter of the hit (the depth Z for camera rays with z-component 1).
        surface: (N,) int32 surface id; point: (N, 3) world hit point; normal: (N, 3) unit world
            normal facing the ray origin; uv: (N, 2) surface coordinates, metres.
    """

    t: Float[Array, " N"]
    surface: Int[Array, " N"]
    point: Float[Array, "N 3"]
    normal: Float[Array, "N 3"]
    uv: Float[Array, "N 2"]


def _safe_inverse(d: Array) -> Array:
    # Components that are exactly zero become a huge finite slope (never inf * 0 = NaN).
    tiny = jnp.asarray(1e-20, d.dtype)
    return 1.0 / jnp.where(jnp.abs(d) < tiny, tiny, d)


def intersect(
    scene: Scene,
    origins: Float[ArrayLike, "N 3"],
    directions: Float[ArrayLike, "N 3"],
    *,
    box_mask: Bool[ArrayLike, " B"] | None = None,
) -> Hit:
    """Closest hit of rays `origins + t directions` (t > 0) with the boxes and the room.

    Args:
        scene: the scene.
        origins: (N, 3) world ray origins (inside the room).
        directions: (N, 3) world directions (any non-zero length; `t` is in their units).
        box_mask: (B,) boxes to test (default `scene.box_mask`); a caller that knows no ray can
            reach a box (frustum culling) skips it.

    Returns:
        `Hit`; every ray from inside the closed room hits something. Slab method (Kay & Kajiya
        1986) for the yaw-rotated boxes, exit point of the room box for its walls.
    """
    o = jnp.asarray(origins)
    d = jnp.asarray(directions, o.dtype)
    ox, oy, oz = o[:, 0], o[:, 1], o[:, 2]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    lo, hi = scene.room_lo.astype(o.dtype), scene.room_hi.astype(o.dtype)
    # Room: the ray leaves the room box through the wall of the smallest exit parameter.
    tw = [jnp.where(di > 0, (hi[i] - oi), (lo[i] - oi)) * _safe_inverse(di)
          for i, (oi, di) in enumerate(((ox, dx), (oy, dy), (oz, dz)))]  # fmt: skip
    axis = jnp.where((tw[0] <= tw[1]) & (tw[0] <= tw[2]), 0, jnp.where(tw[1] <= tw[2], 1, 2))
    best_t = jnp.minimum(jnp.minimum(tw[0], tw[1]), tw[2])
    d_axis = jnp.where(axis == 0, dx, jnp.where(axis == 1, dy, dz))
    best_s = (axis * 2 + (d_axis > 0).astype(axis.dtype)).astype(jnp.int32)
    px, py, pz = ox + best_t * dx, oy + best_t * dy, oz + best_t * dz
    best_u = jnp.where(axis == 0, py - lo[1], px - lo[0])
    best_v = jnp.where(axis == 2, py - lo[1], pz - lo[2])
    # Room normals point inward: + on the low wall of an axis, - on the high one.
    best_nl = jnp.where(d_axis > 0, -1.0, 1.0).astype(o.dtype)
    best_ax = axis
    best_cos, best_sin = jnp.ones_like(dx), jnp.zeros_like(dx)
    eps = jnp.asarray(1e-6, o.dtype)
    box_c = scene.box_center.astype(o.dtype)
    box_h = scene.box_half.astype(o.dtype)
    cos_b, sin_b = jnp.cos(scene.box_yaw).astype(o.dtype), jnp.sin(scene.box_yaw).astype(o.dtype)
    def local(c, h, cy, sy):
        """Ray origin and direction in a box's frame (rotated by -yaw about z), and slabs."""
        rx, ry, rz = ox - c[..., 0], oy - c[..., 1], oz - c[..., 2]
        olx, oly = cy * rx + sy * ry, -sy * rx + cy * ry
        dlx, dly = cy * dx + sy * dy, -sy * dx + cy * dy
        ix, iy, iz = _safe_inverse(dlx), _safe_inverse(dly), _safe_inverse(dz)
        ax1, ax2 = (-h[..., 0] - olx) * ix, (h[..., 0] - olx) * ix
        ay1, ay2 = (-h[..., 1] - oly) * iy, (h[..., 1] - oly) * iy
        az1, az2 = (-h[..., 2] - rz) * iz, (h[..., 2] - rz) * iz
        mins = (jnp.minimum(ax1, ax2), jnp.minimum(ay1, ay2), jnp.minimum(az1, az2))
        maxs = (jnp.maximum(ax1, ax2), jnp.maximum(ay1, ay2), jnp.maximum(az1, az2))
        return (olx, oly, rz), (dlx, dly), mins, maxs

    def step(carry, box):
        # Only the nearest parameter and the box index travel through the scan: the surface
        # attributes of the winning box are recomputed once afterwards, which keeps the
        # per-box memory traffic to two arrays.
        b, c, h, cy, sy, present = box

        def test(carry):
            b_t, b_i = carry
            _, _, (xmin, ymin, zmin), (xmax, ymax, zmax) = local(c, h, cy, sy)
            t_near = jnp.maximum(jnp.maximum(xmin, ymin), zmin)
            t_far = jnp.minimum(jnp.minimum(xmax, ymax), zmax)
            hit = (t_near <= t_far) & (t_near > eps) & (t_near < b_t)
            return jnp.where(hit, t_near, b_t), jnp.where(hit, b, b_i)

        # Absent (padding) or culled boxes cost nothing.
        return jax.lax.cond(present, test, lambda carry: carry, carry), None

    boxes = (
        jnp.arange(box_c.shape[0], dtype=jnp.int32), box_c, box_h, cos_b, sin_b,
        scene.box_mask if box_mask is None else jnp.asarray(box_mask),
    )
    (box_t, box_i), _ = jax.lax.scan(step, (best_t, jnp.full_like(best_s, -1)), boxes)
    on_box = box_i >= 0
    k = jnp.maximum(box_i, 0)
    c, h, cy, sy = box_c[k], box_h[k], cos_b[k], sin_b[k]
    (olx, oly, rz), (dlx, dly), (xmin, ymin, zmin), _ = local(c, h, cy, sy)
    ax = jnp.where((xmin >= ymin) & (xmin >= zmin), 0, jnp.where(ymin >= zmin, 1, 2))
    d_ax = jnp.where(ax == 0, dlx, jnp.where(ax == 1, dly, dz))
    lx = olx + box_t * dlx + h[:, 0]
    ly = oly + box_t * dly + h[:, 1]
    lz = rz + box_t * dz + h[:, 2]
    best_t = jnp.where(on_box, box_t, best_t)
    best_s = jnp.where(
        on_box, (6 + 6 * k + ax * 2 + (d_ax < 0).astype(k.dtype)).astype(jnp.int32), best_s
    )
    best_u = jnp.where(on_box, jnp.where(ax == 0, ly, lx), best_u)
    best_v = jnp.where(on_box, jnp.where(ax == 2, ly, lz), best_v)
    best_nl = jnp.where(on_box, jnp.where(d_ax < 0, 1.0, -1.0).astype(o.dtype), best_nl)
    best_ax = jnp.where(on_box, ax, best_ax).astype(jnp.int32)
    best_cos = jnp.where(on_box, cy, best_cos)
    best_sin = jnp.where(on_box, sy, best_sin)
    nlx = jnp.where(best_ax == 0, best_nl, 0.0)
    nly = jnp.where(best_ax == 1, best_nl, 0.0)
    nlz = jnp.where(best_ax == 2, best_nl, 0.0)
    normal = jnp.stack(
        [best_cos * nlx - best_sin * nly, best_sin * nlx + best_cos * nly, nlz], axis=-1
    )
    point = o + best_t[:, None] * d
    # Keep XLA from re-fusing (and so recomputing) the cast into every consumer of the hits.
    return jax.lax.optimization_barrier(
        Hit(best_t, best_s, point, normal, jnp.stack([best_u, best_v], axis=-1))
    )


def intersect_sphere(
    center: Float[ArrayLike, "3"],
    radius: Float[ArrayLike, ""],
    origins: Float[ArrayLike, "N 3"],
    directions: Float[ArrayLike, "N 3"],
) -> Float[Array, " N"]:
    """Ray parameter of the first hit of each ray with a sphere, `inf` where it misses."""
    o = jnp.asarray(origins)
    d = jnp.asarray(directions, o.dtype)
    oc = o - jnp.asarray(center, o.dtype)[None, :]
    a = jnp.sum(d * d, -1)
    half_b = jnp.sum(oc * d, -1)
    cc = jnp.sum(oc * oc, -1) - jnp.asarray(radius, o.dtype) ** 2
    disc = half_b * half_b - a * cc
    ok = disc > 0
    t = (-half_b - jnp.sqrt(jnp.where(ok, disc, 0.0))) / a
    return jnp.where(ok & (t > 0), t, jnp.inf)

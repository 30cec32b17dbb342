"""The synthetic indoor room: geometry, ray casting, visible albedo and thermal fields.

World frame z-up (DESIGN.md §2). The room is the axis-aligned box `ROOM_LO..ROOM_HI` (floor,
ceiling, four walls) seen from inside; objects are boxes rotated about z by a yaw angle, padded
to `MAX_BOXES` with a mask so that every scene has the same array shapes (one compile for both
rounds). Surfaces are numbered `0..5` for the room (`axis * 2 + side`, side 0 at the low
coordinate) and `6 + 6 b + axis * 2 + side` for box b; each surface has 2D coordinates `(u, v)`
in metres from its low corner (the two axes other than its normal axis, in the box's own frame).

Textures are procedural and deterministic: hashed grid cells and value noise evaluated in JAX
from `(surface, u, v)`. The visible albedo carries posters (checker, text-like blocks, blobs) and
fine noise that do not exist in the thermal field; the thermal field (temperature x emissivity)
carries radiators, pipes, lamps and warm people-like boxes that do not exist in visible; object
edges appear in both with different contrast (the modality-specific artefacts of thesis 4.2.2).

Ray casting is analytic (slab test for boxes, exit point of the room box) and batched over rays;
with camera rays of z-component 1 in the camera frame the hit parameter `t` is the depth `Z`.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

ROOM_LO = (-5.0, -4.0, 0.0)
ROOM_HI = (5.0, 4.0, 3.0)
MAX_BOXES = 16
SLOTS = 3  # posters / warm items per surface
N_SURFACES = 6 + 6 * MAX_BOXES
AMBIENT_C = 21.0  # room air temperature, degrees Celsius
# Dark paint and ink absorb more of the room light and run warmer than light paint: a surface
# of albedo a is ABSORPTION_K (0.5 - a) kelvin above its base temperature, so printed and
# painted texture shows in LWIR too, with inverted contrast (a few NETD per albedo step).
ABSORPTION_K = 1.0

# Poster kinds (visible only) and warm-item kinds (thermal only).
POSTER_NONE, POSTER_CHECKER, POSTER_TEXT, POSTER_BLOBS = 0, 1, 2, 3
WARM_NONE, WARM_RADIATOR, WARM_PIPE, WARM_LAMP = 0, 1, 2, 3


class Scene(NamedTuple):
    """Room, boxes, per-surface texture and thermal parameters, lights (arrays; a pytree).

    Attributes:
        room_lo, room_hi: (3,) room corners, metres.
        box_center: (B, 3) box centres; box_half: (B, 3) half sizes in the box frame;
        box_yaw: (B,) rotation about world z, radians; box_mask: (B,) which boxes exist.
        albedo: (S,) mean visible albedo in [0, 1]; noise_amp, noise_freq: (S,) value-noise
            amplitude and frequency (cycles per metre); seed: (S,) int32 hash seed.
        poster_rect: (S, K, 4) `[u0, v0, u1, v1]` metres; poster_kind: (S, K) int32.
        temperature: (S,) degrees Celsius; emissivity: (S,); thermal_noise: (S,) kelvin amplitude
            of a smooth low-frequency temperature variation.
        warm_rect: (S, K, 4); warm_kind: (S, K) int32; warm_delta: (S, K) kelvin above the surface.
        light_pos: (L, 3) point lights, metres; light_power: (L,); ambient: () ambient shading.
    """

    room_lo: Float[Array, "3"]
    room_hi: Float[Array, "3"]
    box_center: Float[Array, "B 3"]
    box_half: Float[Array, "B 3"]
    box_yaw: Float[Array, " B"]
    box_mask: Bool[Array, " B"]
    albedo: Float[Array, " S"]
    noise_amp: Float[Array, " S"]
    noise_freq: Float[Array, " S"]
    seed: Int[Array, " S"]
    poster_rect: Float[Array, "S K 4"]
    poster_kind: Int[Array, "S K"]
    temperature: Float[Array, " S"]
    emissivity: Float[Array, " S"]
    thermal_noise: Float[Array, " S"]
    warm_rect: Float[Array, "S K 4"]
    warm_kind: Int[Array, "S K"]
    warm_delta: Float[Array, "S K"]
    light_pos: Float[Array, "L 3"]
    light_power: Float[Array, " L"]
    ambient: Float[Array, ""]

    def astype(self, dtype) -> "Scene":
        """The scene with its floating-point arrays cast to `dtype` (e.g. float32 to render)."""
        return Scene(
            *(
                jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
                else jnp.asarray(x)
                for x in self
            )
        )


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


# ----------------------------------------------------------------------------- scene building


def _wall_size(axis: int) -> tuple[float, float]:
    size = np.subtract(ROOM_HI, ROOM_LO)
    other = [a for a in range(3) if a != axis]
    return float(size[other[0]]), float(size[other[1]])


def build_scene(seed: int, *, objects: bool) -> Scene:
    """The room of round `empty` (`objects=False`) or `objects` (adds tables and chairs).

    Deterministic from `seed`: the layout of the room's fixed furniture, posters, radiators,
    pipes and lamps, and every texture hash seed. Both rounds share the same room and base
    objects; `objects=True` adds three tables and three chairs (two boxes each). All objects
    stand in a band along the walls, outside |x| < 3.4, |y| < 2.6 where the preset trajectories
    run (see `msjax.data.trajectories`).
    """
    rng = np.random.default_rng([int(seed), 7])
    lo, hi = np.array(ROOM_LO), np.array(ROOM_HI)
    centers, halves, yaws = [], [], []
    kinds: list[str] = []

    def add(c, h, yaw, kind):
        centers.append(c)
        halves.append(h)
        yaws.append(yaw)
        kinds.append(kind)

    # Base furniture (both rounds): two cabinets, a pillar-like column and a warm "person".
    add([4.3, rng.uniform(-2.5, 2.5), 0.9], [0.3, 0.5, 0.9], 0.0, "cabinet")
    add([rng.uniform(-3.0, 3.0), -3.55, 0.7], [0.6, 0.25, 0.7], 0.0, "cabinet")
    add([-4.4, rng.uniform(-2.0, 2.0), 1.5], [0.2, 0.2, 1.5], 0.3, "column")
    add([rng.uniform(-2.5, 2.5), 3.4, 0.85], [0.18, 0.25, 0.85], rng.uniform(-0.5, 0.5), "person")
    if objects:
        rng_o = np.random.default_rng([int(seed), 11])
        spots = [(-2.2, 3.3, 0.0), (2.4, -3.3, 0.0), (-4.2, -2.6, np.pi / 2)]
        for x, y, yaw in spots:
            yaw = yaw + rng_o.uniform(-0.2, 0.2)
            add([x, y, 0.73], [0.6, 0.3, 0.03], yaw, "table")  # table top
            add([x, y, 0.35], [0.5, 0.02, 0.35], yaw, "table_leg")  # folding leg panel
        for x, y in [(-1.2, 3.2), (3.9, -2.9), (-3.9, 1.6)]:
            yaw = rng_o.uniform(-np.pi, np.pi)
            add([x, y, 0.23], [0.22, 0.22, 0.23], yaw, "chair")  # seat block
            c, s = np.cos(yaw), np.sin(yaw)
            add([x - 0.2 * c, y - 0.2 * s, 0.7], [0.02, 0.22, 0.25], yaw, "chair")  # backrest
    nb = len(centers)
    box_center = np.zeros((MAX_BOXES, 3))
    box_half = np.zeros((MAX_BOXES, 3))
    box_yaw = np.zeros(MAX_BOXES)
    box_center[:nb], box_half[:nb], box_yaw[:nb] = centers, halves, yaws
    mask = np.arange(MAX_BOXES) < nb

    s_count, k = N_SURFACES, SLOTS
    albedo = np.full(s_count, 0.6)
    noise_amp = np.full(s_count, 0.15)
    noise_freq = np.full(s_count, 6.0)
    poster_rect = np.zeros((s_count, k, 4))
    poster_kind = np.zeros((s_count, k), np.int32)
    temperature = np.full(s_count, AMBIENT_C)
    emissivity = np.full(s_count, 0.93)
    thermal_noise = np.full(s_count, 0.25)
    warm_rect = np.zeros((s_count, k, 4))
    warm_kind = np.zeros((s_count, k), np.int32)
    warm_delta = np.zeros((s_count, k))
    hseed = rng.integers(1, 2**30, size=s_count).astype(np.int32)

    # Room: walls light with posters and radiators/pipes, floor darker, ceiling plain with lamps.
    for axis in range(3):
        for side in range(2):
            s = axis * 2 + side
            w, h = _wall_size(axis)
            if axis == 2:  # floor (side 0) / ceiling (side 1)
                albedo[s] = 0.35 if side == 0 else 0.8
                noise_amp[s], noise_freq[s] = (0.25, 9.0) if side == 0 else (0.05, 2.0)
                temperature[s] = AMBIENT_C - 0.8 if side == 0 else AMBIENT_C + 0.6
                thermal_noise[s] = 0.3
                if side == 1:
                    for j in range(k):
                        cu, cv = rng.uniform(1.5, w - 1.5), rng.uniform(1.5, h - 1.5)
                        warm_rect[s, j] = [cu - 0.25, cv - 0.25, cu + 0.25, cv + 0.25]
                        warm_kind[s, j], warm_delta[s, j] = WARM_LAMP, rng.uniform(10.0, 20.0)
                else:  # a rug-like print on the floor: visible only
                    cu, cv = rng.uniform(2.0, w - 2.0), rng.uniform(2.0, h - 2.0)
                    poster_rect[s, 0] = [cu - 0.8, cv - 0.6, cu + 0.8, cv + 0.6]
                    poster_kind[s, 0] = POSTER_BLOBS
                continue
            albedo[s] = rng.uniform(0.55, 0.75)
            noise_amp[s], noise_freq[s] = 0.12, rng.uniform(4.0, 8.0)
            temperature[s] = AMBIENT_C + rng.uniform(-0.4, 0.4)
            for j in range(k):  # posters spread along the wall, at eye height
                pw, ph = rng.uniform(0.6, 1.3), rng.uniform(0.5, 1.0)
                u0 = (j + rng.uniform(0.1, 0.9 - pw / (w / k))) * (w / k)
                v0 = rng.uniform(0.6, 2.5 - ph)
                poster_rect[s, j] = [u0, v0, u0 + pw, v0 + ph]
                poster_kind[s, j] = 1 + (j + s) % 3
            # Thermal-only: a radiator low on the wall, a pipe along it, sometimes a wall lamp.
            u0 = rng.uniform(0.5, w - 1.8)
            warm_rect[s, 0] = [u0, 0.15, u0 + rng.uniform(0.8, 1.3), 0.75]
            warm_kind[s, 0], warm_delta[s, 0] = WARM_RADIATOR, rng.uniform(12.0, 22.0)
            vp = rng.uniform(0.3, 2.6)
            warm_rect[s, 1] = [0.0, vp, w, vp + 0.06]
            warm_kind[s, 1], warm_delta[s, 1] = WARM_PIPE, rng.uniform(8.0, 15.0)
            if rng.uniform() < 0.6:
                cu = rng.uniform(0.8, w - 0.8)
                warm_rect[s, 2] = [cu - 0.15, 2.2, cu + 0.15, 2.5]
                warm_kind[s, 2], warm_delta[s, 2] = WARM_LAMP, rng.uniform(15.0, 25.0)

    look = {
        "cabinet": (0.45, 0.10, 3.0, 0.0, 0.95),
        "column": (0.85, 0.04, 2.0, 0.3, 0.92),
        "person": (0.5, 0.03, 1.0, 11.0, 0.98),  # warm, plain in visible
        "table": (0.7, 0.25, 14.0, -0.6, 0.9),  # wood grain
        "table_leg": (0.25, 0.05, 3.0, -0.3, 0.85),
        "chair": (0.2, 0.15, 10.0, 1.5, 0.95),
    }
    for b, kind in enumerate(kinds):
        base_a, amp, freq, dtemp, eps = look[kind]
        for f in range(6):
            s = 6 + 6 * b + f
            # Faces of one object differ slightly in paint/shade; edges show in both bands.
            albedo[s] = np.clip(base_a + rng.uniform(-0.08, 0.08), 0.05, 0.95)
            noise_amp[s], noise_freq[s] = amp, freq
            temperature[s] = AMBIENT_C + dtemp + rng.uniform(-0.2, 0.2)
            emissivity[s] = eps
            thermal_noise[s] = 0.15
        if kind == "cabinet":  # a print on the cabinet's side faces (visible only)
            for f in (0, 1, 2, 3):
                s = 6 + 6 * b + f
                axis = f // 2
                w_, h_ = [2 * halves[b][a] for a in range(3) if a != axis]
                poster_rect[s, 0] = [0.1 * w_, 0.3 * h_, 0.9 * w_, 0.8 * h_]
                poster_kind[s, 0] = 1 + (b + f) % 3

    light_pos = np.array([[-2.5, -1.5, 2.8], [2.5, -1.5, 2.8], [-2.5, 1.5, 2.8], [2.5, 1.5, 2.8]])
    light_power = rng.uniform(4.0, 6.0, size=4)
    return Scene(
        jnp.asarray(lo), jnp.asarray(hi),
        jnp.asarray(box_center), jnp.asarray(box_half), jnp.asarray(box_yaw), jnp.asarray(mask),
        jnp.asarray(albedo), jnp.asarray(noise_amp), jnp.asarray(noise_freq), jnp.asarray(hseed),
        jnp.asarray(poster_rect), jnp.asarray(poster_kind),
        jnp.asarray(temperature), jnp.asarray(emissivity), jnp.asarray(thermal_noise),
        jnp.asarray(warm_rect), jnp.asarray(warm_kind), jnp.asarray(warm_delta),
        jnp.asarray(light_pos), jnp.asarray(light_power), jnp.asarray(0.35),
    )  # fmt: skip


def box_footprints(scene: Scene) -> np.ndarray:
    """(B, 4, 2) world xy corners of the existing boxes' footprints (numpy; for clearance)."""
    c = np.asarray(scene.box_center)[np.asarray(scene.box_mask)]
    h = np.asarray(scene.box_half)[np.asarray(scene.box_mask)]
    yaw = np.asarray(scene.box_yaw)[np.asarray(scene.box_mask)]
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    local = signs[None] * h[:, None, :2]
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = cos * local[..., 0] - sin * local[..., 1] + c[:, None, 0]
    y = sin * local[..., 0] + cos * local[..., 1] + c[:, None, 1]
    return np.stack([x, y], axis=-1)


# ----------------------------------------------------------------------------- ray casting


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
        on_box, (6 + 6 * k + ax * 2 + (d_ax < 0).astype(ax.dtype)).astype(jnp.int32), best_s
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


# ----------------------------------------------------------------------------- textures


def _hash(ix: Array, iy: Array, seed: Array) -> Array:
    """Uniform [0, 1) from integer cell coordinates (an integer mix of the PCG/xxhash kind)."""
    h = ix.astype(jnp.uint32) * jnp.uint32(0x8DA6B343)
    h = h ^ (iy.astype(jnp.uint32) * jnp.uint32(0xD8163841))
    h = h ^ (seed.astype(jnp.uint32) * jnp.uint32(0xCB1AB31F))
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x2C1B3C6D)
    h = h ^ (h >> 12)
    h = h * jnp.uint32(0x297A2D39)
    h = h ^ (h >> 15)
    return (h >> 8).astype(jnp.int32).astype(jnp.float32) * (1.0 / (1 << 24))


def value_noise(u: Array, v: Array, seed: Array) -> Array:
    """Smooth value noise in [0, 1]: hashed lattice values, smoothstep-interpolated."""
    fu, fv = jnp.floor(u), jnp.floor(v)
    iu, iv = fu.astype(jnp.int32), fv.astype(jnp.int32)
    a, b = u - fu, v - fv
    a = a * a * (3.0 - 2.0 * a)
    b = b * b * (3.0 - 2.0 * b)
    h00 = _hash(iu, iv, seed).astype(u.dtype)
    h10 = _hash(iu + 1, iv, seed).astype(u.dtype)
    h01 = _hash(iu, iv + 1, seed).astype(u.dtype)
    h11 = _hash(iu + 1, iv + 1, seed).astype(u.dtype)
    return (h00 * (1 - a) + h10 * a) * (1 - b) + (h01 * (1 - a) + h11 * a) * b


def _slot(rects: Array, kinds: Array, u: Array, v: Array) -> tuple[Array, ...]:
    """The first slot whose rectangle contains (u, v): kind (0 if none), local coords, rect, j."""
    inside = (
        (u[:, None] >= rects[..., 0]) & (u[:, None] <= rects[..., 2])
        & (v[:, None] >= rects[..., 1]) & (v[:, None] <= rects[..., 3])
        & (kinds > 0)
    )  # fmt: skip
    j = jnp.argmax(inside, axis=-1)
    any_in = jnp.any(inside, axis=-1)
    rect = jnp.take_along_axis(rects, j[:, None, None], axis=1)[:, 0]
    kind = jnp.where(any_in, jnp.take_along_axis(kinds, j[:, None], axis=1)[:, 0], 0)
    return kind, u - rect[:, 0], v - rect[:, 1], rect, j


def albedo(scene: Scene, hit: Hit) -> Float[Array, " N"]:
    """Visible albedo in [0, 1] at the hits: base paint, two-octave value noise and posters."""
    s, uv = hit.surface, hit.uv
    u, v = uv[:, 0], uv[:, 1]
    dt = u.dtype
    seed = scene.seed[s]
    f = scene.noise_freq[s].astype(dt)
    n = 0.65 * value_noise(u * f, v * f, seed) + 0.35 * value_noise(
        u * f * 2.7, v * f * 2.7, seed + 17
    )
    a = scene.albedo[s].astype(dt) + scene.noise_amp[s].astype(dt) * (n - 0.5) * 2.0
    kind, pu, pv, rect, _ = _slot(scene.poster_rect[s].astype(dt), scene.poster_kind[s], u, v)
    checker = ((jnp.floor(pu / 0.1) + jnp.floor(pv / 0.1)) % 2).astype(dt)
    line = jnp.floor(pv / 0.05)
    in_line = (pv - line * 0.05) < 0.032
    word = _hash(jnp.floor(pu / 0.035).astype(jnp.int32), line.astype(jnp.int32), seed + 3) < 0.55
    text = 1.0 - (in_line & word).astype(dt)
    blobs = (value_noise(pu * 9.0, pv * 9.0, seed + 5) > 0.5).astype(dt)
    pattern = jnp.where(
        kind == POSTER_CHECKER, checker, jnp.where(kind == POSTER_TEXT, text, blobs)
    )
    border = (
        (pu < 0.03) | (pv < 0.03) | (pu > rect[:, 2] - rect[:, 0] - 0.03)
        | (pv > rect[:, 3] - rect[:, 1] - 0.03)
    )  # fmt: skip
    poster = jnp.where(border, 0.05, 0.08 + 0.82 * pattern)
    return jnp.clip(jnp.where(kind > 0, poster, a), 0.02, 0.98)


def temperature(scene: Scene, hit: Hit) -> Float[Array, " N"]:
    """Surface temperature (degrees Celsius) at the hits.

    Base temperature, smooth variation, warm items (radiators, pipes, lamps) and the
    absorption term `ABSORPTION_K (0.5 - albedo)` that ties visible texture to LWIR.
    """
    s, uv = hit.surface, hit.uv
    u, v = uv[:, 0], uv[:, 1]
    dt = u.dtype
    seed = scene.seed[s]
    smooth = value_noise(u * 0.8, v * 0.8, seed + 101) - 0.5
    temp = scene.temperature[s].astype(dt) + 2.0 * scene.thermal_noise[s].astype(dt) * smooth
    kind, pu, pv, rect, j = _slot(scene.warm_rect[s].astype(dt), scene.warm_kind[s], u, v)
    j_delta = jnp.take_along_axis(scene.warm_delta[s].astype(dt), j[:, None], axis=1)[:, 0]
    w, h = rect[:, 2] - rect[:, 0], rect[:, 3] - rect[:, 1]
    fins = 0.65 + 0.35 * jnp.cos(2.0 * jnp.pi * pu / 0.06)  # radiator fins
    pipe = 1.0 - jnp.abs(2.0 * pv / jnp.maximum(h, 1e-3) - 1.0) ** 2
    r2 = ((pu - 0.5 * w) ** 2 + (pv - 0.5 * h) ** 2) / jnp.maximum(0.25 * w * w, 1e-4)
    lamp = jnp.exp(-3.0 * r2)
    shape = jnp.where(
        kind == WARM_RADIATOR, fins, jnp.where(kind == WARM_PIPE, pipe, lamp)
    )
    absorbed = ABSORPTION_K * (0.5 - albedo(scene, hit))
    return temp + absorbed + jnp.where(kind > 0, j_delta * shape, 0.0)


def shading(scene: Scene, hit: Hit) -> Float[Array, " N"]:
    """Lambertian shading: ambient plus point lights with a soft inverse-square falloff."""
    p, n = hit.point, hit.normal
    dt = p.dtype
    total = jnp.broadcast_to(scene.ambient.astype(dt), p.shape[:1])
    for i in range(scene.light_pos.shape[0]):
        to_light = scene.light_pos[i].astype(dt)[None, :] - p
        d2 = jnp.sum(to_light * to_light, -1)
        cos = jnp.sum(to_light * n, -1) * jax.lax.rsqrt(d2 + 1e-12)
        total = total + scene.light_power[i].astype(dt) * jnp.maximum(cos, 0.0) / (d2 + 4.0)
    return total

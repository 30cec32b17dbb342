"""The synthetic indoor room's layout: the `Scene` arrays and `build_scene`, which fills them.

World frame z-up (DESIGN.md §2). The room is the axis-aligned box `ROOM_LO..ROOM_HI` (floor,
ceiling, four walls) seen from inside; objects are boxes rotated about z by a yaw angle, padded
to `MAX_BOXES` with a mask so that every scene has the same array shapes (one compile for both
rounds). Surfaces are numbered `0..5` for the room (`axis * 2 + side`, side 0 at the low
coordinate) and `6 + 6 b + axis * 2 + side` for box b; each surface has 2D coordinates `(u, v)`
in metres from its low corner (the two axes other than its normal axis, in the box's own frame).
Each surface also carries its texture and thermal parameters (`msjax.data.scene_texture`
evaluates them).
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

ROOM_LO = (-5.0, -4.0, 0.0)
ROOM_HI = (5.0, 4.0, 3.0)
MAX_BOXES = 16
SLOTS = 3  # posters / warm items per surface
N_SURFACES = 6 + 6 * MAX_BOXES
AMBIENT_C = 21.0  # room air temperature, degrees Celsius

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

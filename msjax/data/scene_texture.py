"""Surface appearance in the synthetic room: visible albedo, temperature and shading at ray hits.

Textures are procedural and deterministic: hashed grid cells and value noise evaluated in JAX
from `(surface, u, v)`. The visible albedo carries posters (checker, text-like blocks, blobs) and
fine noise that do not exist in the thermal field; the thermal field (temperature x emissivity)
carries radiators, pipes, lamps and warm people-like boxes that do not exist in visible; object
edges appear in both with different contrast (the modality-specific artefacts of thesis 4.2.2).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from msjax.data.scene_layout import (
    POSTER_CHECKER,
    POSTER_TEXT,
    WARM_PIPE,
    WARM_RADIATOR,
    Scene,
)
from msjax.data.scene_raycast import Hit

# Dark paint and ink absorb more of the room light and run warmer than light paint: a surface
# of albedo a is ABSORPTION_K (0.5 - a) kelvin above its base temperature, so printed and
# painted texture shows in LWIR too, with inverted contrast (a few NETD per albedo step).
ABSORPTION_K = 1.0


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

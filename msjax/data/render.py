"""JAX ray caster and image formation for the visible and thermal cameras of the synthetic world.

Cameras follow `msjax.geometry.camera` (x right, y down, z forward; pixel centres at integer
coordinates). A pixel's ray is `d_c = ((u - cx) / fx, (v - cy) / fy, 1)` in the camera frame, so
the hit parameter of `msjax.data.scene.intersect` is the depth `Z` directly.

Image formation (one jitted call renders every camera of a frame, `render_frame`):
- visible (grey, uint8): `I = 255 exposure flicker (albedo shading + glare)`, shot noise
  `sqrt(k I)` and read noise (Gaussian), clipped to [0, 255] (saturation) and rounded;
- thermal (uint16 counts, 14-bit): radiance `L = eps T + (1 - eps) T_ambient` (linear in
  Celsius, a first-order Planck approximation over the scene's range), counts
  `8192 + 100 (L - 21)` (100 counts/K), a Gaussian optical PSF (sigma 0.7 px), NETD noise of
  50 mK (5 counts), fixed-pattern noise (per-column and per-pixel offsets, drawn from the
  sequence's FPN key), clipped to [0, 16383].
Interference (thesis Table 1, DESIGN.md §8), per frame through `FrameParams`: the light generator
adds glare (a saturating core and a veiling halo around its direction, when it is in front of the
camera and not occluded) and flicker (a gain); the external heat source is a hot sphere seen in
LWIR plus blooming (the saturated excess spread by a wide Gaussian).
Motion blur, off by default, averages the radiance of several sub-frame poses (shutter open).
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from msjax.data import scene as scn
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

COUNTS_AT_AMBIENT = 8192.0
COUNTS_PER_KELVIN = 100.0
COUNTS_MAX = 16383.0  # 14-bit
NETD_K = 0.05
VISIBLE_EXPOSURE = 0.6
HOT_SOURCE_C = 250.0
HOT_SOURCE_RADIUS = 0.2


class CameraConfig(NamedTuple):
    """Static description of one camera for `render_frame`: (width, height, is_thermal)."""

    width: int
    height: int
    thermal: bool


class FrameParams(NamedTuple):
    """Per-frame scalars and source positions (arrays; traced, so no recompilation).

    Attributes:
        noise: () 1 for the noisy sensor images, 0 for the clean (label) render.
        flicker: () visible gain of the light generator's flicker (1 when off).
        glare: () strength of the light generator's glare (0 when off).
        glare_pos: (3,) world position of the light generator, metres.
        heat: () 1 while the external heat source is on, else 0.
        heat_pos: (3,) world position of the heat source, metres.
    """

    noise: Float[Array, ""]
    flicker: Float[Array, ""]
    glare: Float[Array, ""]
    glare_pos: Float[Array, "3"]
    heat: Float[Array, ""]
    heat_pos: Float[Array, "3"]


def clean_params(dtype=jnp.float32) -> FrameParams:
    """Frame parameters of a noise-free, interference-free render."""
    z = jnp.zeros((), dtype)
    return FrameParams(z, jnp.ones((), dtype), z, jnp.zeros(3, dtype), z, jnp.zeros(3, dtype))


def pixel_grid(width: int, height: int, dtype=jnp.float32) -> Float[Array, "n 2"]:
    """(H W, 2) pixel centres `(u, v)`, row-major (v slow, u fast)."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype),
                        indexing="ij")  # fmt: skip
    return jnp.stack([u.ravel(), v.ravel()], axis=-1)


def camera_rays(
    camera: PinholeCamera, world_from_camera: se3.Pose, pixels: Float[ArrayLike, "n 2"]
) -> tuple[Float[Array, "n 3"], Float[Array, "n 3"]]:
    """World origins and directions of pixel rays; the direction has camera-frame z = 1.

    So `origin + Z direction` is the point at depth Z (not range) along the pixel's ray.
    """
    p = jnp.asarray(pixels)
    fx, fy, cx, cy = (jnp.asarray(c, p.dtype) for c in camera)
    d_c = jnp.stack([(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy, jnp.ones_like(p[:, 0])], -1)
    r = jnp.asarray(world_from_camera.rotation, p.dtype)
    t = jnp.asarray(world_from_camera.translation, p.dtype)
    d_w = d_c @ r.T
    return jnp.broadcast_to(t[None, :], d_w.shape), d_w


def raycast(
    scene: scn.Scene,
    camera: PinholeCamera,
    world_from_camera: se3.Pose,
    pixels: Float[ArrayLike, "n 2"],
) -> scn.Hit:
    """Closest scene hits of the rays of `pixels`; `Hit.t` is the depth Z in the camera frame."""
    o, d = camera_rays(camera, world_from_camera, pixels)
    visible_boxes = _frustum_cull(scene, camera, world_from_camera, pixels)
    return scn.intersect(scene, o, d, box_mask=visible_boxes)


def _frustum_cull(scene, camera, world_from_camera, pixels):
    """Boxes whose bounding sphere meets the cone of the camera's rays (conservative).

    Every ray of the camera starts at its centre and lies inside the cone around the optical
    axis through the farthest pixel, so a box outside that cone cannot be hit.
    """
    p = jnp.asarray(pixels)
    fx, fy, cx, cy = (jnp.asarray(c, p.dtype) for c in camera)
    n = jnp.stack([(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy], -1)
    half_angle = jnp.arctan(jnp.sqrt(jnp.max(jnp.sum(n * n, -1))))
    r = jnp.asarray(world_from_camera.rotation, p.dtype)
    t = jnp.asarray(world_from_camera.translation, p.dtype)
    centre = (scene.box_center.astype(p.dtype) - t[None, :]) @ r  # camera-frame centres
    radius = jnp.sqrt(jnp.sum(scene.box_half.astype(p.dtype) ** 2, -1))
    dist = jnp.sqrt(jnp.sum(centre * centre, -1))
    safe = jnp.maximum(dist, 1e-6)
    off_axis = jnp.arccos(jnp.clip(centre[:, 2] / safe, -1.0, 1.0))
    spread = jnp.arcsin(jnp.clip(radius / safe, 0.0, 1.0))
    return scene.box_mask & ((dist <= radius) | (off_axis - spread < half_angle))


def _gaussian_blur(img: Array, sigma: float) -> Array:
    """Separable Gaussian blur with edge replication (static sigma in pixels)."""
    r = max(1, int(np.ceil(3.0 * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k_np = np.exp(-0.5 * (x / sigma) ** 2)
    k = jnp.asarray(k_np / k_np.sum(), img.dtype)
    pad = jnp.pad(img, r, mode="edge")
    rows = sum(k[i] * pad[r:-r, i : i + img.shape[1]] for i in range(2 * r + 1))
    pad2 = jnp.pad(rows, ((r, r), (0, 0)), mode="edge")
    out = jnp.zeros_like(img)
    for i in range(2 * r + 1):
        out = out + k[i] * pad2[i : i + img.shape[0], :]
    return out


def _wide_blur(img: Array, sigma: float, factor: int = 4) -> Array:
    """A wide Gaussian blur computed at 1/`factor` resolution (for smooth halos like blooming).

    Blurring at full resolution costs O(sigma) per pixel; the halo has no fine detail, so it is
    blurred on a downsampled copy and resized back (linear), about 20x cheaper at sigma ~ 25 px.
    """
    h, w = img.shape
    small_shape = (max(1, h // factor), max(1, w // factor))
    small = jax.image.resize(img, small_shape, "linear")
    small = _gaussian_blur(small, max(0.5, sigma / factor))
    return jax.image.resize(small, (h, w), "linear")


def _source_visibility(scene, origin, source):
    """1 where the straight segment from `origin` to `source` is free of scene surfaces."""
    d = (source - origin)[None, :]
    hit = scn.intersect(scene, origin[None, :], d)
    return (hit.t[0] > 0.999).astype(origin.dtype)


def _angle2(d_w: Array, origin: Array, source: Array) -> Array:
    """Squared angle (small-angle form `2 (1 - cos)`) between rays and the source direction."""
    s = source - origin
    s = s / jnp.sqrt(jnp.sum(s * s) + 1e-12)
    dn = d_w * jax.lax.rsqrt(jnp.sum(d_w * d_w, -1, keepdims=True))
    return 2.0 * (1.0 - dn @ s)


def _visible_radiance(scene, camera, pose, params, pixels):
    hit = raycast(scene, camera, pose, pixels)
    rad = scn.albedo(scene, hit) * scn.shading(scene, hit)
    o, d_w = pose.translation, camera_rays(camera, pose, pixels)[1]
    # Light generator: glare only when the source is in front of the camera and unoccluded.
    ahead = jnp.maximum(jnp.dot(params.glare_pos - o, pose.rotation[:, 2]), 0.0) > 0
    seen = _source_visibility(scene, o, params.glare_pos) * ahead.astype(rad.dtype)
    a2 = _angle2(d_w, o, params.glare_pos)
    glare = 40.0 * jnp.exp(-a2 / 0.002) + 6.0 / (1.0 + a2 / 0.04)
    return rad + params.glare * seen * glare


def _thermal_counts(scene, camera, pose, params, pixels):
    hit = raycast(scene, camera, pose, pixels)
    temp = scn.temperature(scene, hit)
    eps = scene.emissivity[hit.surface].astype(temp.dtype)
    o, d_w = camera_rays(camera, pose, pixels)
    t_src = scn.intersect_sphere(params.heat_pos, HOT_SOURCE_RADIUS, o, d_w)
    on_source = (params.heat > 0) & (t_src < hit.t)
    temp = jnp.where(on_source, HOT_SOURCE_C, temp)
    eps = jnp.where(on_source, 0.95, eps)
    radiance = eps * temp + (1.0 - eps) * scn.AMBIENT_C
    return COUNTS_AT_AMBIENT + COUNTS_PER_KELVIN * (radiance - scn.AMBIENT_C)


def _form_visible(rad: Array, key: Array, params: FrameParams) -> Array:
    i = 255.0 * VISIBLE_EXPOSURE * params.flicker * rad
    k1, k2 = jax.random.split(key)
    shot = jnp.sqrt(jnp.maximum(i, 0.0) * 0.4) * jax.random.normal(k1, i.shape, i.dtype)
    read = 1.5 * jax.random.normal(k2, i.shape, i.dtype)
    i = i + params.noise * (shot + read)
    return jnp.round(jnp.clip(i, 0.0, 255.0)).astype(jnp.uint8)


def _form_thermal(counts: Array, key: Array, fpn_key: Array, params: FrameParams) -> Array:
    h, w = counts.shape
    counts = _gaussian_blur(counts, 0.7)  # optics / detector PSF
    # Blooming: the saturated excess of the hot source spreads over neighbouring pixels.
    excess = jnp.maximum(counts - COUNTS_MAX, 0.0)
    counts = counts + 2.0 * _wide_blur(excess, max(1.0, 0.08 * w))
    k_col, k_pix = jax.random.split(fpn_key)
    fpn = 6.0 * jax.random.normal(k_col, (1, w), counts.dtype) + 4.0 * jax.random.normal(
        k_pix, (h, w), counts.dtype
    )
    netd = COUNTS_PER_KELVIN * NETD_K * jax.random.normal(key, (h, w), counts.dtype)
    counts = counts + params.noise * (fpn + netd)
    return jnp.round(jnp.clip(counts, 0.0, COUNTS_MAX)).astype(jnp.uint16)


@partial(jax.jit, static_argnames=("configs",))
def render_frame(
    scene: scn.Scene,
    cameras: PinholeCamera,
    world_from_cameras: se3.Pose,
    params: FrameParams,
    key: Array,
    fpn_key: Array,
    *,
    configs: tuple[CameraConfig, ...],
) -> tuple[Array, ...]:
    """Render every camera of one frame (the whole frame in one compiled call).

    Args:
        scene: the world (its floats are used at the dtype of `cameras`; float32 is the fast
            and expected choice).
        cameras: intrinsics with fields of shape (C,), one entry per camera.
        world_from_cameras: `T_wc` poses with rotation (C, S, 3, 3) and translation (C, S, 3),
            S >= 1 sub-frame poses over the exposure (S = 1: no motion blur).
        params: per-frame `FrameParams`.
        key: noise key of this frame; fpn_key: the sequence's fixed-pattern-noise key (one per
            thermal camera is derived by folding in the camera index).
        configs: static (width, height, thermal) per camera.

    Returns:
        One image per camera: (H, W) uint8 (visible) or uint16 (thermal, 14-bit counts).
    """
    dtype = jnp.asarray(cameras.fx).dtype
    scene = scene.astype(dtype)
    params = FrameParams(*(jnp.asarray(x, dtype) for x in params))
    images = []
    for c, cfg in enumerate(configs):
        cam = PinholeCamera(*(jnp.asarray(f)[c] for f in cameras))
        pixels = pixel_grid(cfg.width, cfg.height, dtype)
        n_sub = world_from_cameras.rotation.shape[1]
        acc = jnp.zeros(pixels.shape[0], dtype)
        for s in range(n_sub):
            pose = se3.Pose(
                jnp.asarray(world_from_cameras.rotation[c, s], dtype),
                jnp.asarray(world_from_cameras.translation[c, s], dtype),
            )
            if cfg.thermal:
                acc = acc + _thermal_counts(scene, cam, pose, params, pixels)
            else:
                acc = acc + _visible_radiance(scene, cam, pose, params, pixels)
        img = (acc / n_sub).reshape(cfg.height, cfg.width)
        k = jax.random.fold_in(key, c)
        if cfg.thermal:
            images.append(_form_thermal(img, k, jax.random.fold_in(fpn_key, c), params))
        else:
            images.append(_form_visible(img, k, params))
    return tuple(images)

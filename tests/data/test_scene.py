"""The synthetic room of msjax.data.scene: ray casting, procedural albedo/temperature, layout.

Ray/box and ray/sphere hits are checked against hits computed by hand (plane equations in the
room's and the boxes' frames); the textures against their documented closed forms on surfaces
whose noise and items are switched off or placed by the test. Every ray batch has `N_RAYS` rays
and every scene the padded `MAX_BOXES` shapes, so each jitted function compiles once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.data import scene

N_RAYS = 8
EXACT = 1e-12  # float64 arithmetic on O(10) m coordinates: a few ulps
TILT = 1e-9
"""Replaces the exactly-zero components of the test directions (see the xfail test below: an
exactly zero component breaks the room's exit); it moves the hit points by < 10 TILT."""
NEAR = 1e-8  # tolerance of quantities that the TILT moves (points, uv; t on rotated faces)

_intersect = jax.jit(scene.intersect)
_intersect_sphere = jax.jit(scene.intersect_sphere)
_albedo = jax.jit(scene.albedo)
_temperature = jax.jit(scene.temperature)
_shading = jax.jit(scene.shading)
_value_noise = jax.jit(scene.value_noise)


@pytest.fixture(scope="module")
def base():
    return scene.build_scene(0, objects=False)


def _with_boxes(base, boxes):
    """`base` with only `boxes`, a list of (center, half, yaw), in slots 0.. (rest padding)."""
    c = np.zeros((scene.MAX_BOXES, 3))
    h = np.zeros((scene.MAX_BOXES, 3))
    yaw = np.zeros(scene.MAX_BOXES)
    for i, (ci, hi, yi) in enumerate(boxes):
        c[i], h[i], yaw[i] = ci, hi, yi
    mask = np.arange(scene.MAX_BOXES) < len(boxes)
    return base._replace(box_center=jnp.asarray(c), box_half=jnp.asarray(h),
                         box_yaw=jnp.asarray(yaw), box_mask=jnp.asarray(mask))  # fmt: skip


def _cast(scn, origins, directions, **kwargs):
    """`intersect` of N_RAYS rays, as numpy arrays (exactly-zero components tilted)."""
    o = np.broadcast_to(np.asarray(origins, float), (N_RAYS, 3))
    d = np.asarray(directions, float)
    assert d.shape == (N_RAYS, 3)
    d = np.where(d == 0.0, TILT, d)
    # Always an explicit mask (the scene's by default): one compiled signature for all calls.
    hit = _intersect(scn, o, d, box_mask=kwargs.get("box_mask", scn.box_mask))
    return tuple(np.asarray(x) for x in hit)


def test_empty_room_rays_exit_through_the_walls_they_point_at(base):
    empty = _with_boxes(base, [])
    o = np.array([0.0, 0.0, 1.0])
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, -2, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1],
                  [1, 1, 0], [3, 0, 4]], float)  # fmt: skip
    t, surface, point, normal, uv = _cast(empty, o, d)
    # Room (-5, -4, 0)..(5, 4, 3) from (0, 0, 1): the exit parameter along each axis is
    # (wall - o) / d; the diagonal leaves through y = 4 (t 4 < 5), the (3, 0, 4) ray through
    # the ceiling (t 2/4 < 5/3). `t` is in units of the direction (|d| = 2 gives t = 2 at 4 m).
    np.testing.assert_allclose(t, [5, 5, 2, 4, 1, 2, 4, 0.5], atol=EXACT)
    # Surfaces axis * 2 + side, side 1 at the high coordinate.
    np.testing.assert_array_equal(surface, [1, 0, 2, 3, 4, 5, 3, 5])
    np.testing.assert_allclose(point, o + t[:, None] * d, atol=NEAR)
    np.testing.assert_allclose(point[6], [4, 4, 1], atol=NEAR)
    np.testing.assert_allclose(point[7], [1.5, 0, 3], atol=NEAR)
    # Normals point into the room (towards the origin of the rays).
    want_n = [[-1, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
              [0, -1, 0], [0, 0, -1]]  # fmt: skip
    np.testing.assert_allclose(normal, want_n, atol=EXACT)
    # (u, v): metres from the wall's low corner along the two other axes (x walls: y, z;
    # y walls: x, z; floor/ceiling: x, y).
    want_uv = [[4, 1], [4, 1], [5, 1], [5, 1], [5, 4], [5, 4], [9, 1], [6.5, 4]]
    np.testing.assert_allclose(uv, want_uv, atol=NEAR)


def test_axis_aligned_boxes_nearest_hit_wins_whatever_the_box_order(base):
    half = [0.5, 0.5, 0.5]
    scn = _with_boxes(base, [
        ([3.5, 0, 1], half, 0.0),   # 0: behind box 1 along +x
        ([2.0, 0, 1], half, 0.0),   # 1: the nearer one along +x (found later in the scan)
        ([-2.0, 0, 1], half, 0.0),  # 2: the nearer one along -x (found first)
        ([-3.5, 0, 1], half, 0.0),  # 3: behind box 2
        ([0, 2.5, 1], half, 0.0),   # 4: along +y
        ([0, 0, 2.5], [0.5, 0.5, 0.2], 0.0),  # 5: above the origin
    ])  # fmt: skip
    o = np.array([0.0, 0.0, 1.0])
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, 1], [0, -1, 0], [1, 1, 0],
                  [0.2, 0, 1], [0, 0, -1]], float)  # fmt: skip
    t, surface, point, normal, uv = _cast(scn, o, d)
    # +x: box 1's low-x face at x = 1.5; -x: box 2's high-x face at x = -1.5; +y: box 4's face
    # at y = 2; +z: box 5's bottom at z = 2.3; -y: no box, the wall; (1, 1, 0) passes between
    # the boxes to y = 4; (0.2, 0, 1) enters box 5's bottom at x = 0.26 (inside |x| < 0.5).
    np.testing.assert_allclose(t, [1.5, 1.5, 2.0, 1.3, 4.0, 4.0, 1.3, 1.0], atol=EXACT)
    # Box b's surfaces 6 + 6 b + axis * 2 + side (side 0 = the low face in the box frame).
    np.testing.assert_array_equal(surface, [6 + 6, 6 + 12 + 1, 6 + 24 + 2, 6 + 30 + 4, 2, 3,
                                            6 + 30 + 4, 4])  # fmt: skip
    want_n = [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 0, -1], [0, 1, 0], [0, -1, 0],
              [0, 0, -1], [0, 0, 1]]  # fmt: skip
    np.testing.assert_allclose(normal, want_n, atol=EXACT)
    # Box uv from the box's low corner: x faces (y, z), y faces (x, z), z faces (x, y).
    np.testing.assert_allclose(uv[:4], [[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]],
                               atol=EXACT)  # fmt: skip
    np.testing.assert_allclose(uv[6], [0.26 + 0.5, 0.5], atol=NEAR)
    np.testing.assert_allclose(point[6], [0.26, 0, 2.3], atol=NEAR)


def test_boxes_behind_beside_or_masked_out_are_not_hit(base):
    half = [0.5, 0.5, 0.5]
    scn = _with_boxes(base, [([2.0, 0, 1], half, 0.0), ([2.0, 2.0, 1], half, 0.0)])
    o = np.array([0.0, 0.0, 1.0])
    # -x: box 0 is behind the origin; (1, 0, 0.35) is at z = 1.525 over box 0's near edge
    # (top at 1.5) and leaves through x = 5 (z = 2.75); (1, 0.9, 0) enters box 1 through its
    # low-y face y = 1.5 at t = 1.5 / 0.9 (x = 1.67, inside 1.5..2.5).
    d = np.array([[-1, 0, 0], [1, 0, 0.35], [1, 0.9, 0], [1, 0, 0]] * 2, float)
    t, surface, *_ = _cast(scn, o, d)
    np.testing.assert_allclose(t[:4], [5.0, 5.0, 1.5 / 0.9, 1.5], atol=EXACT)
    np.testing.assert_array_equal(surface[:4], [0, 1, 6 + 6 + 2, 6])
    # An explicit mask overrides the scene's: without box 0, the +x ray reaches the far wall.
    mask = np.zeros(scene.MAX_BOXES, bool)
    mask[1] = True
    t_m, surface_m, *_ = _cast(scn, o, d, box_mask=mask)
    assert t_m[3] == pytest.approx(5.0, abs=EXACT) and surface_m[3] == 1
    assert surface_m[2] == surface[2]


@pytest.mark.xfail(strict=True, reason="intersect: a direction component that is exactly 0 "
                   "picks the low wall of that axis but _safe_inverse turns the 0 into +1e-20, "
                   "so the room's exit parameter is -1e20 and no wall or box is hit")
def test_axis_aligned_rays_exactly(base):
    o = np.broadcast_to([0.0, 0.0, 1.0], (N_RAYS, 3))
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, -2, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1],
                  [1, 1, 0], [3, 0, 4]], float)  # fmt: skip
    empty = _with_boxes(base, [])
    t = np.asarray(_intersect(empty, o, d, box_mask=empty.box_mask).t)
    np.testing.assert_allclose(t, [5, 5, 2, 4, 1, 2, 4, 0.5], atol=EXACT)


def test_yaw_rotated_box_hit_on_its_rotated_face(base):
    yaw = np.deg2rad(30.0)
    c, h = np.array([0.0, 2.0, 1.0]), np.array([0.5, 0.5, 0.5])
    scn = _with_boxes(base, [(c, h, yaw)])
    o = np.array([0.0, 0.0, 1.0])
    d = np.tile([0.0, 1.0, 0.0], (N_RAYS, 1))
    d[1] = [0.1, 1.0, 0.0]
    t, surface, point, normal, uv = _cast(scn, o, d)
    # The face of local normal -y, rotated by yaw: n = (sin yaw, -cos yaw, 0); its plane is
    # n . (p - c) = 0.5. Along +y from the origin: -(t - 2) cos yaw = 0.5.
    n = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    np.testing.assert_allclose(t[0], 2.0 - 0.5 / np.cos(yaw), atol=NEAR)
    t1 = (0.5 + n @ (c - o)) / (n @ d[1])
    np.testing.assert_allclose(t[1], t1, atol=NEAR)
    np.testing.assert_array_equal(surface[:2], [6 + 2, 6 + 2])
    np.testing.assert_allclose(normal[:2], [n, n], atol=EXACT)
    # uv: the hit point in the box frame (rotate by -yaw about c), from the low corner (x, z).
    cy, sy = np.cos(yaw), np.sin(yaw)
    rel = point[:2] - c
    local = np.stack([cy * rel[:, 0] + sy * rel[:, 1], -sy * rel[:, 0] + cy * rel[:, 1],
                      rel[:, 2]], axis=-1) + h  # fmt: skip
    np.testing.assert_allclose(local[:, 1], 0.0, atol=NEAR)  # on the low-y face
    np.testing.assert_allclose(uv[:2], local[:, [0, 2]], atol=NEAR)


def test_sphere_first_hit_in_direction_units_and_misses_are_inf():
    center, radius = np.array([0.0, 0.0, 5.0]), 1.0
    o = np.zeros((N_RAYS, 3))
    o[2:4, 0] = [0.6, 1.0]
    d = np.array([[0, 0, 1], [0, 0, 2], [0, 0, 1], [0, 0, 1], [0, 0, -1], [1, 0, 0],
                  [0, 3, 4], [0, 0.2, 1]], float)  # fmt: skip
    t = np.asarray(_intersect_sphere(center, radius, o, d))
    # Near side of the sphere (z = 4, not the far z = 6), in units of d; an off-axis ray at
    # x = 0.6 meets it at z = 5 - sqrt(1 - 0.36) = 4.2; the tangent ray at x = 1, the ray away
    # from it, the one beside it and the (0, 3, 4) ray (closest distance 3 > 1) miss.
    np.testing.assert_allclose(t[:3], [4.0, 2.0, 4.2], atol=EXACT)
    assert np.all(np.isinf(t[3:7]))
    # (0, 0.2, 1) from the origin: |o + t d - c|^2 = 1 solved by the quadratic formula.
    dd = d[7]
    a, b, cc = dd @ dd, -2 * dd @ center, center @ center - radius**2
    np.testing.assert_allclose(t[7], (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a), atol=EXACT)


def test_build_scene_reproducible_per_seed_and_rounds_share_the_room():
    a0, a1 = scene.build_scene(3, objects=False), scene.build_scene(3, objects=False)
    for name, x, y in zip(scene.Scene._fields, a0, a1, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    other = scene.build_scene(4, objects=False)
    for name in ("box_center", "seed", "albedo", "poster_rect", "warm_delta", "light_power"):
        assert not np.array_equal(np.asarray(getattr(a0, name)), np.asarray(getattr(other, name)))
    full = scene.build_scene(3, objects=True)
    # 4 base boxes; the objects round adds 3 tables and 3 chairs of two boxes each.
    assert int(np.sum(a0.box_mask)) == 4 and int(np.sum(full.box_mask)) == 16
    assert a0.box_center.shape == (scene.MAX_BOXES, 3) and a0.albedo.shape == (scene.N_SURFACES,)
    # The same room (walls, floor, ceiling: surfaces 0..5) and the same four base boxes
    # (surfaces 6..29) in both rounds.
    base_surfaces = slice(0, 6 + 6 * 4)
    for name in ("albedo", "noise_amp", "noise_freq", "seed", "poster_rect", "poster_kind",
                 "temperature", "emissivity", "thermal_noise", "warm_rect", "warm_kind",
                 "warm_delta"):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(getattr(a0, name))[base_surfaces],
                                      np.asarray(getattr(full, name))[base_surfaces],
                                      err_msg=name)  # fmt: skip
    for name in ("box_center", "box_half", "box_yaw"):
        np.testing.assert_array_equal(np.asarray(getattr(a0, name))[:4],
                                      np.asarray(getattr(full, name))[:4])  # fmt: skip
    # Physical ranges of the parameters.
    assert np.all((np.asarray(full.albedo) >= 0.05) & (np.asarray(full.albedo) <= 0.95))
    assert np.all((np.asarray(full.emissivity) > 0.8) & (np.asarray(full.emissivity) <= 1.0))


@pytest.mark.xfail(strict=True, reason="build_scene draws light_power from the layout rng after "
                   "the per-box looks, so adding objects changes the room's light powers")
def test_rounds_light_the_room_the_same():
    a, b = scene.build_scene(0, objects=False), scene.build_scene(0, objects=True)
    np.testing.assert_array_equal(np.asarray(a.light_pos), np.asarray(b.light_pos))
    np.testing.assert_array_equal(np.asarray(a.light_power), np.asarray(b.light_power))


def test_box_footprints_are_the_rotated_rectangles():
    base = scene.build_scene(0, objects=False)
    scn = _with_boxes(base, [([1.0, 2.0, 0.5], [1.0, 0.5, 0.5], np.pi / 2),
                             ([-1.0, 0.0, 0.5], [0.2, 0.3, 0.5], 0.0)])  # fmt: skip
    fp = scene.box_footprints(scn)
    assert fp.shape == (2, 4, 2)  # only the existing boxes
    # A quarter turn maps the local (+-1, +-0.5) corners to (-+0.5, +-1) about (1, 2).
    want0 = [[1.5, 1.0], [1.5, 3.0], [0.5, 3.0], [0.5, 1.0]]
    np.testing.assert_allclose(fp[0], want0, atol=EXACT)
    want1 = [[-1.2, -0.3], [-0.8, -0.3], [-0.8, 0.3], [-1.2, 0.3]]
    np.testing.assert_allclose(fp[1], want1, atol=EXACT)


def _hit(surface, uv, point=None, normal=None):
    surface = np.asarray(surface, np.int32)
    n = surface.shape[0]
    assert n == N_RAYS
    point = np.zeros((n, 3)) if point is None else np.asarray(point, float)
    normal = np.tile([0.0, 0.0, 1.0], (n, 1)) if normal is None else np.asarray(normal, float)
    return scene.Hit(jnp.ones(n), jnp.asarray(surface), jnp.asarray(point), jnp.asarray(normal),
                     jnp.asarray(uv, float))  # fmt: skip


def _plain(base, s):
    """`base` with surface s plain: no noise, no posters, no warm items, no thermal variation."""
    return base._replace(
        noise_amp=base.noise_amp.at[s].set(0.0),
        poster_kind=base.poster_kind.at[s].set(0),
        warm_kind=base.warm_kind.at[s].set(0),
        thermal_noise=base.thermal_noise.at[s].set(0.0),
    )


def test_albedo_plain_surface_and_checker_poster(base):
    s = 7
    scn = _plain(base, s)
    scn = scn._replace(
        poster_rect=scn.poster_rect.at[s, 1].set(jnp.array([1.0, 1.0, 2.0, 2.0])),
        poster_kind=scn.poster_kind.at[s, 1].set(scene.POSTER_CHECKER),
    )
    uv = np.array([[0.3, 0.4], [2.5, 0.2], [1.15, 1.05], [1.15, 1.15], [1.01, 1.5],
                   [1.5, 1.99], [1.05, 1.35], [1.25, 1.25]])  # fmt: skip
    a = np.asarray(_albedo(scn, _hit([s] * N_RAYS, uv)))
    base_a = float(scn.albedo[s])
    # Outside the poster: the surface's base albedo (no noise). Checker cells of 0.1 m from
    # the poster corner: (1 + 0), (0 + 3) odd -> 0.08 + 0.82 = 0.90, (1 + 1), (2 + 2) even -> 0.08;
    # within 3 cm
    # of the poster's edge: the 0.05 border.
    np.testing.assert_allclose(a, [base_a, base_a, 0.90, 0.08, 0.05, 0.05, 0.90, 0.08],
                               atol=EXACT)  # fmt: skip


def test_temperature_base_absorption_and_warm_items(base):
    s = 8
    scn = _plain(base, s)
    rect = jnp.array([[0.0, 0.0, 0.6, 0.6], [0.0, 1.0, 2.0, 1.06], [1.0, 0.0, 1.5, 0.5]])
    kinds = jnp.array([scene.WARM_RADIATOR, scene.WARM_PIPE, scene.WARM_LAMP], jnp.int32)
    delta = jnp.array([10.0, 8.0, 20.0])
    scn = scn._replace(warm_rect=scn.warm_rect.at[s].set(rect),
                       warm_kind=scn.warm_kind.at[s].set(kinds),
                       warm_delta=scn.warm_delta.at[s].set(delta))  # fmt: skip
    uv = np.array([[3.0, 3.0], [0.0, 0.3], [0.03, 0.3], [0.5, 1.03], [0.5, 1.0],
                   [1.25, 0.25], [1.0, 0.25], [2.5, 2.5]])  # fmt: skip
    hit = _hit([s] * N_RAYS, uv)
    temp = np.asarray(_temperature(scn, hit))
    albedo = np.asarray(_albedo(scn, hit))
    np.testing.assert_allclose(albedo, float(scn.albedo[s]), atol=EXACT)  # plain paint
    plain = float(scn.temperature[s]) + scene.ABSORPTION_K * (0.5 - float(scn.albedo[s]))
    # Radiator fins 0.65 + 0.35 cos(2 pi u / 6 cm): 1 at u = 0, 0.3 at u = 3 cm; the pipe's
    # parabolic profile: 1 at its centre line, 0 at its edge; the lamp: exp(-3 r^2 / (w/2)^2),
    # 1 at its centre, exp(-3) at (w/2) from it.
    warm = [0.0, 10.0, 3.0, 8.0, 0.0, 20.0, 20.0 * np.exp(-3.0), 0.0]
    np.testing.assert_allclose(temp, plain + np.array(warm), atol=1e-9)


def test_absorption_ties_lwir_to_visible_albedo(base):
    s = 9
    scn = _plain(base, s)
    hit = _hit([s] * N_RAYS, np.full((N_RAYS, 2), 0.5))
    t1 = np.asarray(_temperature(scn, hit))
    darker = scn._replace(albedo=scn.albedo.at[s].set(scn.albedo[s] - 0.2))
    t2 = np.asarray(_temperature(darker, hit))
    # 0.2 darker paint runs ABSORPTION_K * 0.2 kelvin warmer.
    np.testing.assert_allclose(t2 - t1, scene.ABSORPTION_K * 0.2, atol=1e-9)


def test_textures_on_the_built_room_are_deterministic_and_in_range(rng):
    full = scene.build_scene(0, objects=True)
    n_used = 6 + 6 * int(np.sum(full.box_mask))
    for _ in range(4):
        surface = rng.integers(0, n_used, N_RAYS)
        uv = rng.uniform(0.0, 3.0, (N_RAYS, 2))
        hit = _hit(surface, uv)
        a = np.asarray(_albedo(full, hit))
        t = np.asarray(_temperature(full, hit))
        np.testing.assert_array_equal(a, np.asarray(_albedo(full, hit)))
        np.testing.assert_array_equal(t, np.asarray(_temperature(full, hit)))
        assert np.all((a >= 0.02) & (a <= 0.98))
        # Base 21 - 0.8 .. 21 + 11.2 C, +-0.3 K variation, +-0.48 K absorption, <= 25 K items.
        assert np.all((t > scene.AMBIENT_C - 1.6) & (t < scene.AMBIENT_C + 11.2 + 0.8 + 25.0))


def test_value_noise_range_lattice_continuity_and_seed():
    # At lattice points the noise is the hashed corner value; approaching the next cell from
    # below gives that cell's corner (continuity); smoothstep makes the slope vanish there.
    u = jnp.array([2.0, 3.0 - 1e-9, 3.0, 3.0 + 1e-5, -1.25, 0.5, 7.75, 100.3])
    v = jnp.array([5.0, 5.0, 5.0, 5.0, 2.5, 0.5, -3.25, 0.0])
    seed = jnp.full((N_RAYS,), 12345, jnp.int32)
    n = np.asarray(_value_noise(u, v, seed))
    assert np.all((n >= 0.0) & (n <= 1.0))
    np.testing.assert_allclose(n[1], n[2], atol=1e-8)  # slope 0 at the lattice: O(1e-18)
    np.testing.assert_allclose(n[3], n[2], atol=1e-8)  # smoothstep: O((1e-5)^2) change
    other = np.asarray(_value_noise(u, v, seed + 1))
    assert np.all((other >= 0.0) & (other <= 1.0))
    assert np.count_nonzero(other != n) >= N_RAYS - 1
    np.testing.assert_array_equal(n, np.asarray(_value_noise(u, v, seed)))


def test_shading_ambient_plus_lambert_with_soft_falloff(base):
    scn = base._replace(light_pos=jnp.array([[0.0, 0.0, 2.0]]), light_power=jnp.array([2.0]),
                        ambient=jnp.asarray(0.3))  # fmt: skip
    point = np.zeros((N_RAYS, 3))
    point[1] = [2.0, 0.0, 0.0]
    normal = np.tile([0.0, 0.0, 1.0], (N_RAYS, 1))
    normal[2] = [0.0, 0.0, -1.0]  # facing away from the light
    normal[3] = [1.0, 0.0, 0.0]  # grazing: cos = 0
    out = np.asarray(_shading(scn, _hit([4] * N_RAYS, np.zeros((N_RAYS, 2)), point, normal)))
    # ambient + P max(cos, 0) / (d^2 + 4): below the light d^2 = 4, cos = 1; at (2, 0, 0)
    # d^2 = 8, cos = 2 / sqrt(8).
    want = np.full(N_RAYS, 0.3 + 2.0 / 8.0)
    want[1] = 0.3 + 2.0 * (2.0 / np.sqrt(8.0)) / 12.0
    want[2] = want[3] = 0.3
    np.testing.assert_allclose(out, want, atol=1e-9)

"""Geometric and photometric consistency of msjax.data.render / scene (stereo, flow, modalities)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.data import render, synthetic
from msjax.data import scene as scene_module
from msjax.geometry import se3
from msjax.geometry.camera import PinholeCamera

RES = (192, 144)  # large enough for GFTT statistics, small enough for the time budget


@pytest.fixture(scope="module")
def seq():
    return synthetic.sequence("traj1-none-objects", duration=20.0, resolution=RES, cache=False)


@jax.jit
def _recast_error(scene, cam_a, pose_a, cam_b, pose_b, depth, pixels):
    """Left pixel -> depth -> point X -> pixel in b -> b's own ray cast -> back into a (px)."""
    o, d = render.camera_rays(cam_a, pose_a, pixels)
    x = o + depth[:, None] * d
    xb = (x - pose_b.translation[None, :]) @ pose_b.rotation
    fx, fy, cx, cy = cam_b
    zb = jnp.where(xb[:, 2] > 1e-6, xb[:, 2], 1e-6)
    ub = jnp.stack([fx * xb[:, 0] / zb + cx, fy * xb[:, 1] / zb + cy], -1)
    hit = render.raycast(scene, cam_b, pose_b, ub)
    xa = (hit.point - pose_a.translation[None, :]) @ pose_a.rotation
    fx, fy, cx, cy = cam_a
    ua = jnp.stack([fx * xa[:, 0] / xa[:, 2] + cx, fy * xa[:, 1] / xa[:, 2] + cy], -1)
    return jnp.linalg.norm(ua - pixels, axis=-1), ub


def _cam(world, name):
    return PinholeCamera(*(jnp.asarray(v, jnp.float64) for v in world.rig[name][1]))


@pytest.mark.parametrize("pair", ["visible", "thermal", "multispectral"])
def test_stereo_reprojection_with_gt_depth(seq, pair):
    world = seq.metadata["world"]
    left, right = seq.stereo_pairs[pair]
    lab = synthetic.frame_labels(seq, left, 50)
    w, h = world.rig[left][2]
    wr, hr = world.rig[right][2]
    poses = world.camera_poses(50)
    err, ub = _recast_error(world.scene, _cam(world, left), poses[left], _cam(world, right),
                            poses[right], jnp.asarray(lab.depth.ravel(), jnp.float64),
                            render.pixel_grid(w, h, jnp.float64))  # fmt: skip
    err, ub = np.asarray(err), np.asarray(ub)
    inside = (ub[:, 0] > 0) & (ub[:, 0] < wr - 1) & (ub[:, 1] > 0) & (ub[:, 1] < hr - 1)
    assert inside.mean() > 0.3
    # The right camera sees the same surface point where the GT depth reprojects it: all but
    # occluded pixels (a few % near object edges) agree to 0.5 px; a wrong depth convention
    # (range for Z), extrinsic or intrinsic breaks this for most pixels.
    assert np.mean(err[inside] < 0.5) > 0.95
    assert np.median(err[inside]) < 1e-6  # float64 ray casting: exact up to rounding


def test_flow_matches_reprojection_and_next_frame(seq):
    world = seq.metadata["world"]
    cam_name, k = "visible_left", 40
    lab = synthetic.frame_labels(seq, cam_name, k)
    w, h = world.rig[cam_name][2]
    cam = world.rig[cam_name][1]
    p0, p1 = world.camera_poses(k)[cam_name], world.camera_poses(k + 1)[cam_name]
    # Independent reprojection with the geometry layer: X_c1 = T_c1w T_wc0 unproject(x, Z).
    from msjax.geometry import camera as gcam

    pix = np.asarray(render.pixel_grid(w, h, jnp.float64))
    x0 = gcam.unproject(cam, pix, lab.depth.ravel().astype(np.float64))
    rel = se3.relative(p1, p0)
    x1 = se3.transform_points(rel, x0)
    flow = np.asarray(gcam.project(cam, x1)) - pix
    valid = lab.flow_valid.ravel()
    assert valid.mean() > 0.9  # 20 Hz, < 1 m/s: almost everything stays in view
    # float32 label storage: 1e-3 px.
    np.testing.assert_allclose(lab.flow.reshape(-1, 2)[valid], flow[valid], atol=1e-3)
    err, _ = _recast_error(world.scene, _cam(world, cam_name), p0, _cam(world, cam_name), p1,
                           jnp.asarray(lab.depth.ravel(), jnp.float64), jnp.asarray(pix))
    assert np.mean(np.asarray(err)[valid] < 0.5) > 0.99
    # Photometric check against the next frame's render (Lambertian: view independent): the
    # clean image sampled at x + flow matches the clean image at x.
    import cv2

    nxt = synthetic.frame_labels(seq, cam_name, k + 1).image.astype(np.float32)
    mx = (pix[:, 0] + lab.flow.reshape(-1, 2)[:, 0]).reshape(h, w).astype(np.float32)
    my = (pix[:, 1] + lab.flow.reshape(-1, 2)[:, 1]).reshape(h, w).astype(np.float32)
    warped = cv2.remap(nxt, mx, my, cv2.INTER_LINEAR)
    diff = np.abs(warped - lab.image.astype(np.float32)).ravel()[valid]
    # Bilinear resampling of textured content: median well under 3 grey levels; a flow off by
    # a pixel gives a median of ~10 on this texture.
    assert np.median(diff) < 3.0


def _shared(pts_a, depth_a, world, cam_a, cam_b, pose_a, pose_b, pts_b, tol=2.0):
    """Fraction of a's corners with a corner of b within tol px after depth registration."""
    ij = np.clip(np.round(pts_a).astype(int), 0, [depth_a.shape[1] - 1, depth_a.shape[0] - 1])
    z = depth_a[ij[:, 1], ij[:, 0]].astype(np.float64)
    from msjax.geometry import camera as gcam

    x = gcam.unproject(world.rig[cam_a][1], pts_a.astype(np.float64), z)
    xb = se3.transform_points(se3.relative(pose_b, pose_a), x)
    ub = np.asarray(gcam.project(world.rig[cam_b][1], xb))
    wb, hb = world.rig[cam_b][2]
    inside = (ub[:, 0] > 3) & (ub[:, 0] < wb - 3) & (ub[:, 1] > 3) & (ub[:, 1] < hb - 3)
    d = np.linalg.norm(ub[inside, None, :] - pts_b[None], axis=-1).min(axis=1)
    return float(np.mean(d < tol)), int(inside.sum())


def test_visible_and_thermal_content_differ(seq):
    world = seq.metadata["world"]
    vv, vt, n = [], [], 0
    for k in (10, 100, 250):
        poses = world.camera_poses(k)
        imgs = world.frame(k)
        depth = synthetic.frame_labels(seq, "visible_left", k).depth
        pl = synthetic.gftt(imgs["visible_left"])
        s, m = _shared(pl, depth, world, "visible_left", "visible_right", poses["visible_left"],
                       poses["visible_right"], synthetic.gftt(imgs["visible_right"]))  # fmt: skip
        vv.append(s)
        s, m = _shared(pl, depth, world, "visible_left", "thermal_left", poses["visible_left"],
                       poses["thermal_left"], synthetic.gftt(imgs["thermal_left"]))  # fmt: skip
        vt.append(s)
        n += m
    assert n > 60
    # Registered through the true geometry, most visible corners recur in the other visible
    # image, few in thermal (posters/noise are visible-only, radiators/pipes thermal-only).
    assert np.mean(vv) > 0.5
    assert np.mean(vt) < 0.5 * np.mean(vv)


def _surviving(img, ref):
    """Fraction of the clean image's GFTT corners that the image still has (within 2 px)."""
    a, b = synthetic.gftt(img, max_corners=2000), synthetic.gftt(ref, max_corners=2000)
    if len(a) == 0:
        return 0.0
    return float(np.mean(np.linalg.norm(b[:, None] - a[None], axis=-1).min(axis=1) < 2.0))


def test_interference_removes_features_in_its_modality_only():
    kw = dict(duration=60.0, resolution=RES, cache=False)
    clean = synthetic.sequence("traj1-none-objects", **kw)
    for cls in ("visible", "thermal"):
        seq = synthetic.sequence(f"traj1-{cls}-objects", **kw)
        a, b = seq.metadata["interference_frames"][cls]
        frames = np.linspace(a + 2, b - 2, 4).astype(int)
        for mod in ("visible", "thermal"):
            cam = f"{mod}_left"
            # Same poses and noise keys as the clean sequence: corners of the clean frame that
            # survive measure the scene features the interference destroyed (glare and blooming
            # also create spurious corners in noise, so a raw count would not).
            kept = np.mean([_surviving(seq.cameras[cam].images[i], clean.cameras[cam].images[i])
                            for i in frames])  # fmt: skip
            if mod == cls:
                assert kept < 0.6, (cls, kept)
            else:  # the other modality is bit-identical
                i = frames[0]
                np.testing.assert_array_equal(seq.cameras[cam].images[i],
                                              clean.cameras[cam].images[i])  # fmt: skip
    # The glare saturates: clipped pixels during the window only.
    vis = synthetic.sequence("traj1-visible-objects", **kw)
    a, b = vis.metadata["interference_frames"]["visible"]
    assert np.mean(vis.cameras["visible_left"].images[(a + b) // 2] == 255) > 0.03
    assert np.mean(clean.cameras["visible_left"].images[(a + b) // 2] == 255) < 0.001


# Slow: compiles the renderer twice more (sub-frame blur and float32), ~45 s on 2 cores.
@pytest.mark.slow
def test_motion_blur_and_float32_render():
    seq = synthetic.sequence("traj3-none-empty", duration=1.0, resolution=(64, 48), cache=False,
                             motion_blur=3)  # fmt: skip
    img = seq.cameras["visible_left"].images[5]
    sharp = synthetic.sequence("traj3-none-empty", duration=1.0, resolution=(64, 48),
                               cache=False).cameras["visible_left"].images[5]  # fmt: skip
    assert img.shape == sharp.shape and img.dtype == np.uint8
    assert not np.array_equal(img, sharp)
    # Blur lowers the high-frequency energy of the image.
    lap = lambda x: np.abs(np.diff(x.astype(float), axis=1)).mean()  # noqa: E731
    assert lap(img) < lap(sharp)


def test_frustum_culling_is_exact(seq):
    """Culled ray casting gives the same hits as testing every box, and does cull boxes."""
    world = seq.metadata["world"]
    cam = _cam(world, "visible_left")
    w, h = world.rig["visible_left"][2]
    pixels = render.pixel_grid(w, h, jnp.float64)
    culled = 0
    for frame in (0, 120, 250):
        pose = world.camera_poses(frame)["visible_left"]
        fast = render.raycast(world.scene, cam, pose, pixels)
        o, d = render.camera_rays(cam, pose, pixels)
        full = scene_module.intersect(world.scene, o, d)
        np.testing.assert_array_equal(np.asarray(fast.surface), np.asarray(full.surface))
        np.testing.assert_array_equal(np.asarray(fast.t), np.asarray(full.t))
        mask = render._frustum_cull(world.scene, cam, pose, pixels)
        culled += int(np.sum(np.asarray(world.scene.box_mask) & ~np.asarray(mask)))
    assert culled > 0  # otherwise the equality above would not test the culling

"""Tests for msjax.geometry.triangulation (stereo depth, rectified triangulation, DLT)."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from msjax.geometry import so3
from msjax.geometry.camera import PinholeCamera, StereoRig, project, project_stereo
from msjax.geometry.triangulation import stereo_depth, triangulate_dlt, triangulate_stereo

CAM = PinholeCamera(520.0, 515.0, 320.5, 241.0)
RIG = StereoRig.rectified(CAM, 0.12)

stereo = jax.jit(triangulate_stereo, static_argnames=("min_disparity", "max_row_error"))
dlt = jax.jit(triangulate_dlt)
depth_fn = jax.jit(stereo_depth, static_argnames=("min_disparity",))


def _points(rng, shape, zmin=1.0, zmax=20.0):
    xy = rng.uniform(-0.4, 0.4, (*shape, 2))
    z = rng.uniform(zmin, zmax, (*shape, 1))
    return np.concatenate([xy * z, z], axis=-1)


def _projection(camera, rotation, translation):
    return np.asarray(camera.matrix) @ np.concatenate(
        [np.asarray(rotation), np.asarray(translation)[:, None]], axis=1
    )


def _rectified_projections(rig):
    b = float(rig.baseline)
    return np.stack(
        [
            _projection(rig.left, np.eye(3), np.zeros(3)),
            _projection(rig.right, np.eye(3), [-b, 0, 0]),
        ]
    )


def test_stereo_depth_is_eq1_and_flags_bad_disparity(rng):
    xl = rng.uniform(0, 640, 50)
    d = rng.uniform(0.5, 100, 50)
    depth, valid = depth_fn(xl, xl - d, 520.0, 0.12)
    assert valid.all()
    # float64 division: a few ulps.
    np.testing.assert_allclose(depth, 520.0 * 0.12 / d, rtol=1e-14)

    xl = jnp.array([100.0, 100.0, 100.0, jnp.nan, 100.0])
    xr = jnp.array([100.0, 101.0, 99.5, 90.0, 100.0 - 1e-7])
    depth, valid = depth_fn(xl, xr, 520.0, 0.12)
    np.testing.assert_array_equal(valid, [False, False, True, False, False])
    np.testing.assert_array_equal(depth, [0.0, 0.0, 520.0 * 0.12 / 0.5, 0.0, 0.0])
    # Zero / negative disparity: gradients finite, and zero where invalid.
    g = jax.jit(jax.grad(lambda a: stereo_depth(a, xr, 520.0, 0.12)[0].sum()))(xl)
    assert np.isfinite(g).all()
    np.testing.assert_array_equal(np.asarray(g)[[0, 1, 3, 4]], 0.0)
    # Non-positive f B is rejected even with positive disparity.
    assert not stereo_depth(10.0, 5.0, 520.0, -0.12)[1]
    # float32 stays float32.
    z32, _ = stereo_depth(jnp.float32(10.0), jnp.float32(5.0), jnp.float32(520.0), jnp.float32(0.1))
    assert z32.dtype == jnp.float32


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_triangulate_stereo_inverts_projection(rng, shape):
    x = _points(rng, shape)
    pl, pr = project_stereo(RIG, x)
    points, valid = stereo(RIG, pl, pr)
    assert points.shape == (*shape, 3) and valid.shape == shape
    assert np.all(valid)
    # float64 round trip through projection and eq. 1: relative error ~1e-15 on depths <= 20 m.
    np.testing.assert_allclose(points, x, rtol=0, atol=1e-11)


def test_triangulate_stereo_different_cx_and_bad_matches(rng):
    right = PinholeCamera(520.0, 515.0, 300.0, 241.0)  # rectified, right cx shifted
    rig = StereoRig(CAM, right, RIG.right_from_left)
    x = _points(rng, (6,))
    pl, pr = project_stereo(rig, x)
    points, valid = stereo(rig, pl, pr)
    assert np.all(valid)
    np.testing.assert_allclose(points, x, atol=1e-11)  # as above

    pr = np.asarray(pr).copy()
    pr[1, 1] += 2.0  # off the epipolar line by 2 px
    pr[2, 0] = pl[2, 0] - (CAM.cx - right.cx)  # zero disparity
    pr[3, 0] = np.nan
    pr[4, 0] = pl[4, 0] + 5.0  # negative disparity
    points, valid = stereo(rig, pl, pr, max_row_error=1.5)
    np.testing.assert_array_equal(valid, [True, False, False, False, False, True])
    np.testing.assert_array_equal(np.asarray(points)[~np.asarray(valid)], 0.0)
    _, valid = stereo(rig, pl, pr)  # no row test: only row 1 comes back
    np.testing.assert_array_equal(valid, [True, True, False, False, False, True])


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-9), (np.float32, 2e-3)])
def test_dlt_agrees_with_rectified_stereo(rng, dtype, tol):
    x = _points(rng, (40,))
    pl, pr = project_stereo(RIG, x)
    ref, ref_valid = stereo(RIG, pl, pr)
    pix = jnp.stack([pl, pr], axis=-2).astype(dtype)
    proj = jnp.asarray(_rectified_projections(RIG), dtype)
    points, valid = dlt(proj, pix)
    assert points.dtype == dtype
    assert np.all(valid) and np.all(ref_valid)
    # float64: the spec's 1e-9 m. float32: pixel rounding ~3e-5 px over a 0.12 m baseline at up
    # to 20 m depth gives ~1e-3 m depth error (dZ = Z^2 / (f B) dd).
    np.testing.assert_allclose(points, ref, rtol=0, atol=tol)
    # Depths from eq. 1 directly.
    z, _ = stereo_depth(pl[..., 0], pr[..., 0], CAM.fx, RIG.baseline)
    np.testing.assert_allclose(points[..., 2], z, rtol=0, atol=tol)


def _two_general_views(rng, n):
    r2 = np.asarray(so3.exp(jnp.array([0.1, -0.25, 0.05])))
    t2 = np.array([-0.5, 0.1, 0.2])
    k2 = PinholeCamera(600.0, 590.0, 300.0, 260.0)
    x = _points(rng, (n,), zmin=2.0, zmax=10.0)
    proj = np.stack([_projection(CAM, np.eye(3), np.zeros(3)), _projection(k2, r2, t2)])
    pix = np.stack([np.asarray(project(CAM, x)), np.asarray(project(k2, x @ r2.T + t2))], axis=-2)
    return x, proj, pix


def test_dlt_agrees_with_opencv_on_general_views(rng):
    x, proj, pix = _two_general_views(rng, 30)
    points, valid = dlt(proj, pix)
    assert np.all(valid)
    h = cv2.triangulatePoints(proj[0], proj[1], pix[:, 0].T.copy(), pix[:, 1].T.copy())
    ref = (h[:3] / h[3]).T
    # Noiseless float64: both are exact up to the conditioning of the 4x4 system (~1e-12 m).
    np.testing.assert_allclose(points, ref, atol=1e-9)
    np.testing.assert_allclose(points, x, atol=1e-9)


def test_dlt_many_views_mask_scale_and_batching(rng):
    n_views = 4
    rots = np.asarray(so3.exp(jnp.asarray(rng.normal(0, 0.1, (n_views, 3)))))
    trans = rng.normal(0, 0.5, (n_views, 3))
    proj = np.stack([_projection(CAM, r, t) for r, t in zip(rots, trans, strict=True)])
    x = _points(rng, (3, 2), zmin=4.0, zmax=10.0)
    cam_pts = np.einsum("vij,abj->abvi", rots, x) + trans
    pix = np.asarray(project(CAM, cam_pts))  # (3, 2, V, 2)
    points, valid = dlt(proj, pix)  # shared projections, batched points
    assert points.shape == (3, 2, 3) and np.all(valid)
    np.testing.assert_allclose(points, x, atol=1e-9)  # noiseless float64, as above

    # Noisy pixels: masked views carry garbage (inf and wild values) and must not matter.
    noisy = pix + rng.normal(0, 0.5, pix.shape)
    mask = np.ones((3, 2, n_views), bool)
    mask[..., 1] = False
    garbage = noisy.copy()
    garbage[..., 1, :] = 1e6
    garbage[0, 0, 1, 0] = np.inf
    p_mask, v_mask = dlt(proj, garbage, mask=mask)
    keep = [0, 2, 3]
    p_sub, v_sub = dlt(proj[keep], noisy[..., keep, :])
    assert np.all(v_mask) and np.all(v_sub)
    # Same 6x4 system up to zero rows: equal to rounding (1e-12 m).
    np.testing.assert_allclose(p_mask, p_sub, atol=1e-12)

    # Invariant to the scale and sign of each projection matrix (per-view |P|_F normalisation,
    # sign(det M) in the cheirality test).
    scaled = proj * np.array([-3.0, 0.01, 7.0, -1.0])[:, None, None]
    p_scaled, v_scaled = dlt(scaled, noisy)
    p_ref, _ = dlt(proj, noisy)
    assert np.all(v_scaled)
    np.testing.assert_allclose(p_scaled, p_ref, atol=1e-12)


def test_dlt_degenerate_inputs_are_invalid_and_finite(rng):
    x, proj, pix = _two_general_views(rng, 1)
    proj_b = np.broadcast_to(proj, (6, 2, 3, 4)).copy()
    pix_b = np.broadcast_to(pix[0], (6, 2, 2)).copy()
    mask = np.ones((6, 2), bool)
    mask[1, 1] = False  # a single view
    mask[2] = False  # no view
    # A point behind both cameras, imaged through the homogeneous projections: the DLT recovers
    # it exactly, and only the cheirality test rejects it.
    behind = np.append(x[0] * np.array([1.0, 1.0, -1.0]), 1.0)
    h = proj @ behind
    pix_b[3] = h[:, :2] / h[:, 2:]
    proj_b[4, 1] = _projection(CAM, np.asarray(so3.exp(jnp.array([0.0, 0.2, 0.0]))), np.zeros(3))
    pix_b[4, 1] = np.asarray(project(CAM, x[0] @ np.asarray(so3.exp(jnp.array([0.0, 0.2, 0.0]))).T))
    # Row 5: both views at the same centre with the same rotation, identical pixels: the rays are
    # parallel and meet at infinity.
    proj_b[5, 1] = proj_b[5, 0]
    pix_b[5, 1] = pix_b[5, 0]
    points, valid = dlt(proj_b, pix_b, mask=mask)
    np.testing.assert_array_equal(valid, [True, False, False, False, False, False])
    assert np.all(np.asarray(points)[1:] == 0.0)
    np.testing.assert_allclose(points[0], x[0], atol=1e-9)

    g = jax.grad(lambda p: dlt(proj_b, p, mask=mask)[0].sum())(jnp.asarray(pix_b))
    assert np.all(np.isfinite(g))


def test_dlt_gradients_match_finite_differences(rng):
    _, proj, pix = _two_general_views(rng, 3)
    pix = pix + rng.normal(0, 0.3, pix.shape)  # a generic (noisy) problem
    # check_grads compares JVP/VJP with central differences (eps 1e-6 scaled); its float64
    # default tolerances (1e-5) hold for this well-conditioned problem.
    check_grads(
        lambda p, q: dlt(p, q)[0],
        (jnp.asarray(proj), jnp.asarray(pix)),
        order=1,
        modes=("rev",),
        eps=1e-6,
    )


def test_structural_errors_name_the_argument(unchecked):
    with unchecked(), pytest.raises(ValueError, match="pixels"):
        triangulate_dlt(np.zeros((2, 3, 4)), np.zeros((3, 2)))
    with unchecked(), pytest.raises(ValueError, match="projections"):
        triangulate_dlt(np.zeros((2, 3, 3)), np.zeros((2, 2)))
    with unchecked(), pytest.raises(ValueError, match="mask"):
        triangulate_dlt(np.zeros((2, 3, 4)), np.zeros((2, 2)), mask=np.ones(3, bool))
    with unchecked(), pytest.raises(ValueError, match="pixels_right"):
        triangulate_stereo(RIG, np.zeros((4, 2)), np.zeros((4, 3)))

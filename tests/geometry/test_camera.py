"""camera: projection round trips, calibration matrix, stereo disparity, points behind."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from msjax.geometry import camera, se3, so3

CAM = camera.PinholeCamera(fx=458.0, fy=457.0, cx=367.0, cy=248.0)


def test_project_unproject_round_trip(rng):
    pix = rng.uniform([0, 0], [752, 480], size=(100, 2))
    depth = rng.uniform(0.5, 20.0, size=100)
    pts = camera.unproject(CAM, pix, depth)
    np.testing.assert_allclose(np.asarray(pts[:, 2]), depth, atol=1e-15)
    np.testing.assert_allclose(np.asarray(camera.project(CAM, pts)), pix, atol=1e-10)


def test_project_matches_opencv(rng):
    pts = rng.uniform([-3, -2, 1], [3, 2, 10], size=(50, 3))
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.asarray(CAM.matrix), None)
    np.testing.assert_allclose(np.asarray(camera.project(CAM, pts)), ref[:, 0], atol=1e-9)


def test_matrix_round_trip():
    k = CAM.matrix
    np.testing.assert_array_equal(np.asarray(k), [[458, 0, 367], [0, 457, 248], [0, 0, 1]])
    back = camera.PinholeCamera.from_matrix(k)
    assert [float(v) for v in back] == [458.0, 457.0, 367.0, 248.0]


def test_bearings_are_unit_rays(rng):
    pix = rng.uniform([0, 0], [752, 480], size=(20, 2))
    b = np.asarray(camera.bearings(CAM, pix))
    np.testing.assert_allclose(np.linalg.norm(b, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(camera.project(CAM, b)), pix, atol=1e-10)


def test_points_behind_camera_are_finite():
    pts = jnp.array([[1.0, 2.0, 0.0], [1.0, 2.0, -3.0], [0.0, 0.0, 1.0]])
    pix = camera.project(CAM, pts)
    assert np.all(np.isfinite(np.asarray(pix)))
    np.testing.assert_array_equal(np.asarray(camera.in_front(pts)), [False, False, True])
    g = jax.grad(lambda p: jnp.sum(camera.project(CAM, p)))(pts)
    assert np.all(np.isfinite(np.asarray(g)))


def test_rectified_stereo_disparity(rng):
    rig = camera.StereoRig.rectified(CAM, 0.11)
    pts = rng.uniform([-3, -2, 1], [3, 2, 10], size=(30, 3))
    left, right = camera.project_stereo(rig, pts)
    disparity = np.asarray(left[:, 0] - right[:, 0])
    # Rectified: same row, disparity f B / Z.
    np.testing.assert_allclose(np.asarray(left[:, 1]), np.asarray(right[:, 1]), atol=1e-12)
    np.testing.assert_allclose(disparity, 458.0 * 0.11 / pts[:, 2], atol=1e-10)
    np.testing.assert_allclose(float(rig.baseline), 0.11)


def test_general_stereo_rig(rng):
    t_rl = se3.Pose(so3.exp(jnp.array([0.01, -0.02, 0.005])), jnp.array([-0.1, 0.002, 0.001]))
    rig = camera.StereoRig(CAM, CAM._replace(fx=460.0), t_rl)
    pts = rng.uniform([-3, -2, 1], [3, 2, 10], size=(10, 3))
    _, right = camera.project_stereo(rig, pts)
    ref = camera.project(rig.right, se3.transform_points(t_rl, pts))
    np.testing.assert_allclose(np.asarray(right), np.asarray(ref), atol=1e-12)

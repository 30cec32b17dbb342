"""Tests of msjax.vio.stereo_vo: motion recovery, exact covariance transform, priors, statuses.

All default tests share one compiled program: `estimate_motion` vmapped over a batch of B
stereo problems with per-problem motion priors (bad cases sit in the same batch).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msjax.ba import robust
from msjax.geometry import se3, so3
from msjax.geometry.camera import PinholeCamera
from msjax.vio import stereo_vo as vo

CAM = PinholeCamera(450.0, 450.0, 320.0, 240.0)
BASELINE, DT, NOISE = 0.4, 0.1, 0.5  # metres, seconds, pixels
N, B = 60, 6
FAST = 1e3  # m/s, rad/s: a prior that never rejects
MOTIONS = [
    se3.Pose(so3.exp(jnp.array([0.01, 0.035, -0.005])), jnp.array([0.05, -0.02, 0.8])),
    se3.Pose(so3.exp(jnp.array([-0.02, -0.05, 0.01])), jnp.array([-0.1, 0.03, 0.6])),
]


def _problem(motion, seed, outliers=0):
    """Points at k (camera k), their noisy left pixels and right columns at k+1."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20.0, 20.0], [620.0, 460.0], (N, 2))
    z = rng.uniform(4.0, 20.0, N)
    xk = np.stack([(uv[:, 0] - 320.0) / 450.0 * z, (uv[:, 1] - 240.0) / 450.0 * z, z], -1)
    r, t = np.asarray(motion.rotation), np.asarray(motion.translation)
    x1 = (xk - t) @ r  # x_{k+1} = Rᵀ (x_k - t), since x_k = R x_{k+1} + t
    left = 450.0 * x1[:, :2] / x1[:, 2:] + np.array([320.0, 240.0])
    right = np.stack([left[:, 0] - 450.0 * BASELINE / x1[:, 2], left[:, 1]], -1)
    left = left + NOISE * rng.normal(size=left.shape)
    right = right + NOISE * rng.normal(size=right.shape)
    if outliers:
        left[:outliers] = rng.uniform([0.0, 0.0], [640.0, 480.0], (outliers, 2))
    return xk, left, right


def _batch():
    """B problems: clean, 10% outliers, too fast for its prior, all outliers, 3 points, clean."""
    probs = [
        _problem(MOTIONS[0], 1),
        _problem(MOTIONS[1], 2, outliers=N // 10),
        _problem(MOTIONS[0], 3),
        _problem(MOTIONS[1], 4, outliers=N),
        _problem(MOTIONS[0], 5),
        _problem(MOTIONS[1], 6),
    ]
    points, left, right = (np.stack(a) for a in zip(*probs, strict=True))
    mask = np.ones((B, N), bool)
    mask[4, 3:] = False
    # Problem 2 moves 0.8 m in 0.1 s = 8 m/s; its prior allows 5 m/s.
    max_speed = np.array([FAST, FAST, 5.0, FAST, FAST, FAST])
    return points, left, right, mask, max_speed


_estimate = jax.vmap(
    lambda key, p, px, r, m, speed: vo.estimate_motion(
        key, p, px, m, CAM, pixels_right_k1=r, baseline=BASELINE, num_hypotheses=64,
        max_speed=speed, max_rate=FAST, dt=DT,
    )
)  # fmt: skip


@pytest.fixture(scope="module")
def batch():
    points, left, right, mask, speed = _batch()
    keys = jax.random.split(jax.random.key(0), B)
    return (keys, points, left, right, mask, speed), _estimate(
        keys, points, left, right, mask, speed
    )


def _item(tree, k):
    return jax.tree.map(lambda a: a[k : k + 1], tree)


def _one(tree, k):
    return jax.tree.map(lambda a: a[k], tree)


def test_recovers_motion_within_its_covariance(batch):
    _, est = batch
    for k, truth in ((0, MOTIONS[0]), (1, MOTIONS[1]), (5, MOTIONS[1])):
        one = _one(est, k)
        assert one.status == vo.VOStatus.ok, k
        err = np.asarray(se3.log(se3.relative(one.motion, truth)))  # truth = est · Exp(err)
        d2 = err @ np.linalg.solve(np.asarray(one.covariance), err)
        # Mahalanobis² of a 6-d Gaussian error: 30 is its 1 - 4e-5 quantile.
        assert d2 < 30.0, (k, d2)
        # And the error is small in absolute terms (0.5 px noise, 60 points at 4-20 m).
        assert np.linalg.norm(err[:3]) < 0.05 and np.linalg.norm(err[3:]) < np.radians(0.3)
    assert int(_one(est, 1).num_inliers) <= N - N // 10 + 1  # the 6 outliers are left out


def test_covariance_is_the_adjoint_transform_of_the_ba_covariance(batch):
    (_, points, left, right, _, _), est = batch
    one = _one(est, 0)
    pose_hat = se3.inverse(one.motion)  # BA's T_{k+1,k}
    obs = np.stack([left[0, :, 0], right[0, :, 0], left[0, :, 1]], -1)

    # BA's covariance from its definition: Huber (1 px) Gauss-Newton (JᵀWJ)⁻¹ at the optimum,
    # δ on the right, every point (no outliers in problem 0: all are RANSAC inliers); and the
    # inversion map δ -> ε with motion_hat · Exp(ε) = (pose_hat · Exp(δ))⁻¹, by autodiff.
    # One jit: op-by-op autodiff would compile every primitive separately.
    @jax.jit
    def reference(pose_hat, motion, pts, obs):
        def residuals(eps):
            xc = se3.transform_points(se3.compose(pose_hat, se3.exp(eps)), pts)
            u = CAM.fx * xc[:, 0] / xc[:, 2] + CAM.cx
            v = CAM.fy * xc[:, 1] / xc[:, 2] + CAM.cy
            return jnp.stack([u, u - CAM.fx * BASELINE / xc[:, 2], v], -1) - obs

        def inversion(delta):
            moved = se3.inverse(se3.compose(pose_hat, se3.exp(delta)))
            return se3.log(se3.relative(motion, moved))

        zero = jnp.zeros(6)
        e = residuals(zero)
        w = robust.huber(jnp.sum(e * e, axis=-1)).weight
        jac = jax.jacfwd(lambda eps: residuals(eps).reshape(-1))(zero)
        info = (jac * jnp.repeat(w, 3)[:, None]).T @ jac
        return info, jax.jacfwd(inversion)(zero), se3.adjoint(pose_hat)

    info, j, ad = (np.asarray(a) for a in reference(pose_hat, one.motion, points[0], obs))
    cov_ba = np.linalg.inv(info)
    # 1e-6 relative: the same quantities, Cholesky vs LU inverse, float64.
    np.testing.assert_allclose(one.covariance, ad @ cov_ba @ ad.T, rtol=1e-6, atol=1e-14)
    # J = -Ad (exact, first order); 1e-9: float64 autodiff through exp/log at 0.
    np.testing.assert_allclose(j, -ad, atol=1e-9)
    np.testing.assert_allclose(one.covariance, j @ cov_ba @ j.T, rtol=1e-6, atol=1e-14)


def test_bad_problems_give_status_identity_and_finite_covariance(batch):
    _, est = batch
    want = {
        2: (vo.VOStatus.rejected_by_prior,),
        3: (vo.VOStatus.ransac_failed, vo.VOStatus.ba_failed),
        4: (vo.VOStatus.too_few_points,),
    }
    for k, statuses in want.items():
        one = _one(est, k)
        assert any(one.status == s for s in statuses), (k, one.status)
        np.testing.assert_array_equal(one.motion.rotation, np.eye(3))
        np.testing.assert_array_equal(one.motion.translation, np.zeros(3))
        cov = np.asarray(one.covariance)
        assert np.all(np.isfinite(cov)) and np.all(np.diag(cov) >= 1e5)
    # The same problem as 2 with a permissive prior (problem 0's scene, other noise) is ok.
    assert _one(est, 0).status == vo.VOStatus.ok


def test_batch_results_do_not_depend_on_the_batch(batch):
    (keys, points, left, right, mask, speed), est = batch
    # Reversed order: each problem's result is the same wherever it sits in the batch (the
    # vmapped while loops run until all problems finish; finished ones must not move).
    order = np.arange(B)[::-1]
    rev = _estimate(keys[order], points[order], left[order], right[order], mask[order],
                    speed[order])  # fmt: skip
    for k in range(B):
        a, b = _one(est, k), _one(rev, B - 1 - k)
        assert a.status == b.status
        # 1e-9: float64, identical per-problem arithmetic.
        np.testing.assert_allclose(a.motion.translation, b.motion.translation, atol=1e-9)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6, atol=1e-12)


@pytest.mark.slow  # compiles the unbatched estimate_motion
def test_vmap_equals_single(batch):
    (keys, points, left, right, mask, speed), est = batch
    for k in (0, 1):
        one = vo.estimate_motion(
            keys[k], points[k], left[k], mask[k], CAM, pixels_right_k1=right[k],
            baseline=BASELINE, num_hypotheses=64, max_speed=speed[k], max_rate=FAST, dt=DT,
        )  # fmt: skip
        b = _one(est, k)
        assert one.status == b.status
        # 1e-9: the same computation per problem in float64.
        np.testing.assert_allclose(one.motion.translation, b.motion.translation, atol=1e-9)
        np.testing.assert_allclose(one.covariance, b.covariance, rtol=1e-6, atol=1e-12)


def test_bad_arguments():
    points, left, right, mask, _ = _batch()
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="dt"):
        vo.estimate_motion(key, points[0], left[0], mask[0], CAM, max_speed=1.0)
    with pytest.raises(ValueError, match="baseline"):
        vo.estimate_motion(key, points[0], left[0], mask[0], CAM, pixels_right_k1=right[0])


def test_vo_options_are_validated_and_hashable():
    opts = vo.VoOptions.of({"threshold_px": 1.5, "disparity_sigma": 0.5})
    assert opts == vo.VoOptions(threshold_px=1.5, disparity_sigma=0.5)
    assert hash(opts) == hash(vo.VoOptions(threshold_px=1.5, disparity_sigma=0.5))
    assert vo.VoOptions.of(None) == vo.VoOptions() and vo.VoOptions.of(opts) is opts
    assert opts.replace(dt=0.1).dt == 0.1 and opts.dt is None
    for bad, match in (
        ({"threshold_px": 0.0}, "threshold_px must be a finite number > 0"),
        ({"threshold_px": float("nan")}, "threshold_px"),
        ({"max_speed": -1.0}, "max_speed"),
        ({"disparity_sigma": -0.1}, "disparity_sigma must be a finite number >= 0"),
        ({"num_hypotheses": 0}, "num_hypotheses must be an int >= 1"),
        ({"robust": "tukey"}, "robust must be 'huber', 'cauchy' or None"),
        ({"threshold": 2.0}, "unknown VO option"),
    ):
        with pytest.raises(ValueError, match=match):
            vo.VoOptions.of(bad)

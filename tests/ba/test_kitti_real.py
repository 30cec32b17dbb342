"""Real data: frame-to-frame stereo motion-only BA on 77 frames of KITTI 00 (issue 5 acceptance).

For each consecutive pair (k, k+1): landmarks triangulated at k (the XYZ stored with their
observation at k, depth < 60 m) and observed at k+1 (`uL, uR, v`) form one stereo BA problem
(Huber, 1 px scale, started at the identity); the 76 problems are solved by one vmapped call
(padded to a common n), and the motions are chained. References (issue 5): an independent
scipy implementation of exactly this reaches 3.29% end-point drift, the VO poses shipped in
the folder 3.34%.
"""

import jax
import numpy as np
import pytest

from msjax.ba import motion_only as mo
from msjax.geometry import se3, so3
from msjax.geometry.camera import PinholeCamera

FRAMES = 77
MAX_DEPTH = 60.0  # metres (the problem definition)


def _problems(folder):
    """Padded (76, n, 3) points at k, (76, n, 3) [uL, uR, v] at k+1, (76, n) mask."""
    factors = np.loadtxt(folder / "VO_stereo_factors00s.txt")
    problems = []
    for k in range(FRAMES - 1):
        at_k = factors[factors[:, 0] == k]
        at_k1 = factors[factors[:, 0] == k + 1]
        at_k = at_k[at_k[:, 7] < MAX_DEPTH]
        _, ia, ib = np.intersect1d(at_k[:, 1], at_k1[:, 1], return_indices=True)
        problems.append((at_k[ia, 5:8], at_k1[ib, 2:5]))
    n = max(len(p) for p, _ in problems)
    points = np.zeros((FRAMES - 1, n, 3))
    obs = np.zeros((FRAMES - 1, n, 3))
    mask = np.zeros((FRAMES - 1, n), bool)
    for i, (p, o) in enumerate(problems):
        points[i, : len(p)], obs[i, : len(p)], mask[i, : len(p)] = p, o, True
    return points, obs, mask


@pytest.mark.slow  # one compile of the 76 x 579 batched solver: ~15-25 s on 2 cores
def test_kitti00_stereo_ba_drift_matches_references(shared_data):
    folder = shared_data / "kitti00_stereo_vo"
    fx, fy, _skew, cx, cy, baseline = np.loadtxt(folder / "VO_calibration00s.txt")
    camera = PinholeCamera(fx, fy, cx, cy)
    gt = np.loadtxt(shared_data / "kitti00_imu_gps" / "KITTI_00_gt.txt")[:FRAMES].reshape(-1, 3, 4)
    points, obs, mask = _problems(folder)

    solve = jax.vmap(
        lambda p0, x, o, m: mo.solve(
            p0, x, o, m, camera, stereo=True, baseline=baseline, robust="huber", scale=1.0
        )
    )
    res = solve(se3.identity((FRAMES - 1,)), points, obs, mask)
    assert np.all(res.status == mo.BAStatus.ok)

    # BA gives T_{k+1,k} (points at k into camera k+1); the camera motion is its inverse.
    motion = se3.inverse(res.pose)
    rot, trans = np.asarray(motion.rotation), np.asarray(motion.translation)
    r_w, p_w = np.eye(3), np.zeros(3)
    for i in range(FRAMES - 1):
        p_w = p_w + r_w @ trans[i]
        r_w = r_w @ rot[i]
    gt_p = gt[:, :, 3]
    length = np.linalg.norm(np.diff(gt_p, axis=0), axis=1).sum()
    drift = 100.0 * np.linalg.norm(p_w - gt_p[-1]) / length

    # Per-frame relative-pose errors T_ref_rel⁻¹ · T_est against ground truth and against the
    # shipped VO poses (row-major 4x4 camera-to-world after the pose id).
    vo = np.loadtxt(folder / "VO_camera_poses00s.txt")[:FRAMES, 1:].reshape(-1, 4, 4)
    errors = {}
    for name, (r, t) in {
        "gt": (gt[:, :, :3], gt[:, :, 3]),
        "vo": (vo[:, :3, :3], vo[:, :3, 3]),
    }.items():
        pose = se3.Pose(r, t)
        rel = se3.relative(
            jax.tree.map(lambda a: a[:-1], pose), jax.tree.map(lambda a: a[1:], pose)
        )
        err = se3.relative(rel, motion)
        errors[name] = (
            np.linalg.norm(np.asarray(err.translation), axis=-1),
            np.degrees(np.linalg.norm(np.asarray(so3.log(err.rotation)), axis=-1)),
        )
        e_t, e_r = errors[name]
        print(
            f"relative-pose error vs {name}: translation median {np.median(e_t):.4f} m, max "
            f"{e_t.max():.4f} m; rotation median {np.median(e_r):.4f} deg, max {e_r.max():.4f} deg"
        )
    print(f"KITTI 00, {FRAMES} frames, {length:.1f} m: end-point drift {drift:.3f}% (scipy 3.29%, "
          "shipped VO 3.34%)")  # fmt: skip
    # The acceptance: within 0.3 percentage points of both references.
    assert abs(drift - 3.29) <= 0.3
    assert abs(drift - 3.34) <= 0.3
    # Sanity bounds, ~1.5-2x above what was measured. Against ground truth: median 0.015 m /
    # 0.037 deg, max 0.19 m / 0.28 deg, the max in the first frames, where the ground truth
    # moves 0.86 m per frame and the shipped VO (like msjax) 0.68-0.79 m: a property of the
    # data, not of the solver. Against the shipped VO, frame by frame, the two estimators of
    # the same measurements agree far closer (median 0.0019 m / 0.0051 deg, max 0.0098 m /
    # 0.017 deg; the shipped VO is a different estimator, so not to rounding).
    e_t, e_r = errors["gt"]
    assert np.median(e_t) < 0.03 and e_t.max() < 0.3
    assert np.median(e_r) < 0.06 and e_r.max() < 0.45
    e_t, e_r = errors["vo"]
    assert np.median(e_t) < 0.004 and e_t.max() < 0.02
    assert np.median(e_r) < 0.01 and e_r.max() < 0.035

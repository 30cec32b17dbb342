"""msjax.eval.metrics / association against evo (on its fixtures and on synthetic data), the KITTI
devkit (numpy re-implementation), scipy's chi-square quantiles, and finite differences."""

import copy
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from msjax.data.sequence import Trajectory
from msjax.eval import association, metrics

# Acceptance tolerance against evo (the brief's 1e-6). Observed differences are <= 1e-9: both
# are float64; Horn's eigenvector (msjax) and the SVD (evo) give the same Umeyama optimum up to
# rounding, and atan2 (msjax) vs scipy's rotvec (evo) angles agree to ~1e-12 rad.
EVO_TOL = 1e-6

FIXTURES = {
    "V102": ("V102_groundtruth.csv", "V102.txt"),
    "fr1_xyz": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
}


@functools.cache
def _load(folder: str, name: str):
    """(evo ref, evo est, msjax ref, msjax est) read from the raw files, all rows kept."""
    gt_file, est_file = FIXTURES[name]
    d = f"{folder}/evo_fixtures/"
    if gt_file.endswith(".csv"):
        ref_evo = file_interface.read_euroc_csv_trajectory(d + gt_file)
        a = np.loadtxt(d + gt_file, delimiter=",", comments="#")
        ref = Trajectory(a[:, 0] / 1e9, a[:, 1:4], a[:, 4:8])
    else:
        ref_evo = file_interface.read_tum_trajectory_file(d + gt_file)
        a = np.loadtxt(d + gt_file)
        ref = Trajectory(a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]])
    est_evo = file_interface.read_tum_trajectory_file(d + est_file)
    b = np.loadtxt(d + est_file)
    # Built from the raw rows, so that V102.txt's 4 duplicate-stamp rows stay, as in evo.
    est = Trajectory(b[:, 0], b[:, 1:4], b[:, [7, 4, 5, 6]])
    return ref_evo, est_evo, ref, est


@functools.cache
def _associated(folder: str, name: str):
    ref_evo, est_evo, ref, est = _load(folder, name)
    r_evo, e_evo = sync.associate_trajectories(ref_evo, est_evo)
    ri, ei = association.associate(ref, est)
    take = lambda t, i: Trajectory(*(np.asarray(x)[i] for x in t))  # noqa: E731
    return r_evo, e_evo, take(ref, ri), take(est, ei), ri, ei


def _evo_stats(metric, ref_evo, est_evo):
    metric.process_data((ref_evo, est_evo))
    return metric.get_all_statistics()


def _assert_stats(ours, theirs, tol):
    assert set(theirs) == set(metrics.STATISTICS)
    for k in metrics.STATISTICS:
        assert abs(float(ours[k]) - theirs[k]) <= tol, (k, float(ours[k]), theirs[k])


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_associate_matches_evo(shared_data, name):
    r_evo, e_evo, ref, est, ri, ei = _associated(str(shared_data), name)
    assert len(ri) == r_evo.num_poses
    # Same poses chosen: identical stamps (exact, they are copies of the same file values).
    np.testing.assert_array_equal(np.asarray(ref.timestamps), r_evo.timestamps)
    np.testing.assert_array_equal(np.asarray(est.timestamps), e_evo.timestamps)


RELATIONS = {
    "translation": evo_metrics.PoseRelation.translation_part,
    "rotation_angle_deg": evo_metrics.PoseRelation.rotation_angle_deg,
}
ALIGNS = ("se3", "sim3", "origin", "none")


@functools.partial(jax.jit, static_argnames=("segments",))
def _all_metrics(ref, est, pairs, segments):
    """Every APE variant and the RPE of each pair segment, in one compiled call (test speed)."""
    out = {}
    for align in ALIGNS:
        for rel in RELATIONS:
            res = metrics.ate(ref, est, align=align, relation=rel)
            out[f"ape-{align}-{rel}"] = res.stats
            out[f"alignment-{align}"] = res.alignment
    for k, (a, b) in enumerate(segments):
        for rel in RELATIONS:
            out[f"rpe{k}-{rel}"] = metrics.rpe(ref, est, pairs=pairs[a:b], relation=rel).stats
    return out


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_ape_and_rpe_match_evo(shared_data, name):
    r_evo, e_evo, ref, est, _, _ = _associated(str(shared_data), name)
    cases = [(1, "frames", False), (1, "frames", True), (0.5, "m", False), (0.5, "m", True)]
    if name == "V102":  # fr1_xyz is ~7 m of path in total: no 10 m pair exists (evo raises too)
        cases += [(10.0, "m", False), (10.0, "m", True)]
    evo_rpe, all_pairs, segments = [], [], []
    for delta, unit, every in cases:
        evo_unit = Unit.frames if unit == "frames" else Unit.meters
        theirs = {}
        for rel, evo_rel in RELATIONS.items():
            metric = evo_metrics.RPE(evo_rel, delta, evo_unit, all_pairs=every)
            theirs[rel] = _evo_stats(metric, r_evo, e_evo)
        pairs = metrics.rpe_pairs(est, delta=delta, unit=unit, all_pairs=every)
        # Same pairs as evo (it stores the second index of each pair).
        np.testing.assert_array_equal(pairs[:, 1], metric.delta_ids)
        start = sum(len(p) for p in all_pairs)
        segments.append((start, start + len(pairs)))
        all_pairs.append(pairs)
        evo_rpe.append(theirs)
    ours = _all_metrics(ref, est, np.concatenate(all_pairs), tuple(segments))
    for k in range(len(cases)):
        for rel in RELATIONS:
            _assert_stats(ours[f"rpe{k}-{rel}"], evo_rpe[k][rel], EVO_TOL)
    for align in ALIGNS:
        aligned = copy.deepcopy(e_evo)
        if align == "origin":
            aligned.align_origin(r_evo)
        elif align != "none":
            rot, trans, scale = aligned.align(r_evo, correct_scale=align == "sim3")
            mine = ours[f"alignment-{align}"]
            # The same optimum: rotation/translation to 1e-9 (well-conditioned fits, float64).
            np.testing.assert_allclose(mine.rotation, rot, atol=1e-9)
            np.testing.assert_allclose(mine.translation, trans, atol=1e-9)
            np.testing.assert_allclose(mine.scale, scale, atol=1e-9)
        for rel, evo_rel in RELATIONS.items():
            theirs = _evo_stats(evo_metrics.APE(evo_rel), r_evo, aligned)
            _assert_stats(ours[f"ape-{align}-{rel}"], theirs, EVO_TOL)


def test_rpe_without_pairs_raises(shared_data):
    *_, ref, est, _, _ = _associated(str(shared_data), "fr1_xyz")
    with pytest.raises(association.AssociationError, match="no pose pair"):
        metrics.rpe(ref, est, delta=10.0, unit="m")


def _synthetic(rng, n=60):
    """A smooth random trajectory (ref) and a noisy Sim(3)-transformed copy (est)."""
    t = np.arange(n) * 0.1
    p = np.cumsum(rng.normal(size=(n, 3)) * 0.3, axis=0)
    rv = np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0)
    q = Rotation.from_rotvec(rv).as_quat(scalar_first=True)
    ref = Trajectory(t, p, q)
    s_rot = Rotation.from_rotvec([0.3, -0.5, 1.1])
    scale, shift = 1.7, np.array([3.0, -2.0, 0.5])
    p_est = scale * s_rot.apply(p) + shift + rng.normal(size=(n, 3)) * 0.02
    q_est = (s_rot * Rotation.from_quat(q, scalar_first=True)).as_quat(scalar_first=True)
    est = Trajectory(t + 0.001, p_est, q_est)
    return ref, est, (s_rot, scale, shift)


def _evo_traj(traj):
    q = np.asarray(traj.quaternions)
    return PoseTrajectory3D(np.asarray(traj.positions), q, np.asarray(traj.timestamps))


def test_synthetic_matches_evo(rng):
    ref, est, _ = _synthetic(rng)
    r_evo, e_evo = sync.associate_trajectories(_evo_traj(ref), _evo_traj(est), max_diff=0.01)
    ri, ei = association.associate(ref, est, max_diff=0.01)
    assert len(ri) == r_evo.num_poses == ref.num_poses
    pairs = metrics.rpe_pairs(est, delta=3, all_pairs=True)
    ours = _all_metrics(ref, est, pairs, ((0, len(pairs)),))
    for align in ("se3", "sim3"):
        aligned = copy.deepcopy(e_evo)
        aligned.align(r_evo, correct_scale=align == "sim3")
        theirs = _evo_stats(evo_metrics.APE(), r_evo, aligned)
        _assert_stats(ours[f"ape-{align}-translation"], theirs, EVO_TOL)
    theirs = _evo_stats(evo_metrics.RPE(delta=3, all_pairs=True), r_evo, e_evo)
    _assert_stats(ours["rpe0-translation"], theirs, EVO_TOL)


def test_associate_offset_unsorted_and_no_overlap(rng):
    ref, est, _ = _synthetic(rng, n=30)
    shifted = est._replace(timestamps=np.asarray(est.timestamps) - 0.25)
    for offset in (0.25, 0.245):
        r_evo, e_evo = sync.associate_trajectories(
            _evo_traj(ref), _evo_traj(shifted), max_diff=0.01, offset_2=offset
        )
        ri, ei = association.associate(ref, shifted, max_diff=0.01, offset=offset)
        np.testing.assert_array_equal(np.asarray(ref.timestamps)[ri], r_evo.timestamps)
        np.testing.assert_array_equal(np.asarray(shifted.timestamps)[ei], e_evo.timestamps)
    # Unsorted reference stamps exercise evo's linear-search fallback; longer ref than est.
    perm = rng.permutation(ref.num_poses)
    messy = Trajectory(*(np.asarray(x)[perm] for x in ref))
    short = Trajectory(*(np.asarray(x)[:20] for x in est))
    r_evo, e_evo = sync.associate_trajectories(_evo_traj(messy), _evo_traj(short))
    ri, ei = association.associate(messy, short)
    np.testing.assert_array_equal(np.asarray(messy.timestamps)[ri], r_evo.timestamps)
    with pytest.raises(association.AssociationError, match="no matching timestamps"):
        association.associate(ref, est, offset=100.0)


def test_sim3_recovers_transform_and_float32(rng):
    ref, est, (s_rot, scale, shift) = _synthetic(rng)
    pairs = metrics.rpe_pairs(est, delta=3, all_pairs=True)  # the same compiled call as above
    out = _all_metrics(ref, est, pairs, ((0, len(pairs)),))
    res = metrics.AteResult(None, out["ape-sim3-translation"], out["alignment-sim3"], None)
    # est = s R ref + shift + 2 cm noise, so the alignment est -> ref is its inverse; 60 points
    # with 2 cm noise over a ~10 m extent pin the rotation to ~1e-3 rad and scale to ~1e-3.
    np.testing.assert_allclose(res.alignment.rotation, s_rot.inv().as_matrix(), atol=5e-3)
    np.testing.assert_allclose(res.alignment.scale, 1 / scale, rtol=5e-3)
    # Residual: 2 cm per axis noise scaled by 1/1.7 into ref units, sqrt(3) axes -> ~0.0204 m.
    assert 0.015 < float(res.stats["rmse"]) < 0.026
    ref32 = Trajectory(*(jnp.asarray(x, jnp.float32) for x in ref))
    est32 = Trajectory(*(jnp.asarray(x, jnp.float32) for x in est))
    res32 = metrics.ate(ref32, est32, align="sim3")
    assert res32.errors.dtype == jnp.float32
    # float32 (eps 1.2e-7) on ~10 m coordinates: ~1e-6 m absolute rounding, 1e-4 relative margin.
    np.testing.assert_allclose(res32.stats["rmse"], res.stats["rmse"], rtol=1e-4)


def test_ate_degenerate_is_flagged_not_nan():
    n = 10
    line = np.stack([np.arange(n), np.zeros(n), np.zeros(n)], axis=-1).astype(float)
    res = metrics.ate(line, line + 1.0, align="se3")
    assert not bool(res.alignment.valid)
    assert all(np.isfinite(float(v)) for v in res.stats.values())
    with pytest.raises(ValueError, match="same number of poses"):
        metrics.ate(line, line[:5])
    with pytest.raises(ValueError, match="rotation metric"):
        metrics.ate(line, line, relation="rotation_angle_deg")


def test_ate_rmse_gradient_matches_finite_differences(rng):
    ref, est, _ = _synthetic(rng, n=12)
    p_ref = jnp.asarray(ref.positions)

    @jax.jit
    def loss(p_est):
        return metrics.ate(p_ref, p_est, align="sim3").stats["rmse"]

    p0 = jnp.asarray(est.positions)
    g = jax.grad(loss)(p0)
    assert np.all(np.isfinite(g))
    direction = jnp.asarray(rng.normal(size=p0.shape))
    h = 1e-6
    fd = (loss(p0 + h * direction) - loss(p0 - h * direction)) / (2 * h)
    # Central differences in float64: truncation ~h² |f'''| and rounding ~eps/h ≈ 1e-10; 1e-7
    # relative leaves margin for the curvature of the Sim(3) fit.
    np.testing.assert_allclose(jnp.sum(g * direction), fd, rtol=1e-7)
    # At a perfect estimate every error is 0: the gradient must still be finite (safe norm).
    g0 = jax.grad(loss)(p_ref)
    assert np.all(np.isfinite(g0))


def test_statistics_match_numpy(rng):
    for n in (7, 8):
        e = rng.random(n)
        s = metrics.statistics(e)
        ref = {"rmse": np.sqrt(np.mean(e**2)), "mean": e.mean(), "median": np.median(e),
               "std": np.std(e), "min": e.min(), "max": e.max(), "sse": np.sum(e**2)}
        for k, v in ref.items():
            np.testing.assert_allclose(s[k], v, rtol=1e-12)  # float64 reductions of <= 8 terms
        mask = np.arange(n) % 3 != 0
        sm = metrics.statistics(e, mask=mask)
        np.testing.assert_allclose(sm["median"], np.median(e[mask]), rtol=1e-12)
        np.testing.assert_allclose(sm["std"], np.std(e[mask]), rtol=1e-12)
    empty = metrics.statistics(np.zeros(3), mask=np.zeros(3, bool))
    assert all(float(v) == 0.0 for v in empty.values())


def _devkit_numpy(gt, res, lengths, step=10):
    """Straight transcription of KITTI devkit evaluate_odometry.cpp (calcSequenceErrors)."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dist.append(dist[-1] + np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3]))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), step):
        for length in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            d_gt = np.linalg.inv(gt[first]) @ gt[last]
            d_res = np.linalg.inv(res[first]) @ res[last]
            err = np.linalg.inv(d_res) @ d_gt
            d = 0.5 * (np.trace(err[:3, :3]) - 1)
            r_errs.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(err[:3, 3]) / length)
    return 100 * np.mean(t_errs), np.rad2deg(np.mean(r_errs)), len(t_errs)


def test_kitti_drift_matches_devkit(shared_data, rng):
    rows = np.loadtxt(shared_data / "kitti00_imu_gps" / "KITTI_00_gt.txt")[:800]
    gt = np.tile(np.eye(4), (len(rows), 1, 1))
    gt[:, :3, :] = rows.reshape(-1, 3, 4)
    # KITTI prints 7 digits, so R is orthonormal to ~1e-7 only and the devkit's inv(T) differs
    # from msjax's [Rᵀ, -Rᵀt] at that level; project R onto SO(3) so both see the same poses.
    u, _, vt = np.linalg.svd(gt[:, :3, :3])
    gt[:, :3, :3] = u @ vt
    # Perturb by a random walk of small relative motions: a drifting odometry estimate.
    noise = np.eye(4)[None].repeat(len(gt), 0)
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(len(gt), 3)) * 2e-4).as_matrix()
    noise[:, :3, 3] = rng.normal(size=(len(gt), 3)) * 0.01
    est = [gt[0]]
    for i in range(1, len(gt)):
        est.append(est[-1] @ np.linalg.inv(gt[i - 1]) @ gt[i] @ noise[i])
    est = np.stack(est)
    lengths = (100.0, 200.0, 300.0)
    t_ref, r_ref, count = _devkit_numpy(gt, est, lengths)
    res = metrics.kitti_drift(gt, est, lengths=lengths)
    assert bool(res.valid) and int(np.sum(res.counts)) == count
    # atan2 vs the devkit's arccos: arccos loses digits near 0 (error ~eps/angle ~1e-13 rad at
    # these ~1e-3 rad segment errors); 1e-9 relative is far above that and far below any bug.
    np.testing.assert_allclose(res.translation_percent, t_ref, rtol=1e-9)
    np.testing.assert_allclose(res.rotation_deg_per_m, r_ref, rtol=1e-7)
    perfect = metrics.kitti_drift(gt, gt, lengths=lengths)
    assert float(perfect.translation_percent) == 0.0 and float(perfect.rotation_deg_per_m) == 0.0
    # A 150-pose piece (~100 m) holds no 400 m segment: that length has count 0, no NaN.
    piece = metrics.kitti_drift(gt[:150], est[:150], lengths=(400.0,))
    assert not bool(piece.valid) and float(piece.translation_percent) == 0.0
    short = metrics.kitti_drift(gt[:150], est[:150], lengths="short")
    assert bool(short.valid) and np.all(np.asarray(short.counts) > 0)


def test_nees_values_and_degenerate(rng):
    a = rng.normal(size=(5, 3, 3))
    p = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(3)
    e = rng.normal(size=(5, 3))
    ref = np.einsum("ni,nij,nj->n", e, np.linalg.inv(p), e)
    res = metrics.nees(e, p)
    # Cholesky solve vs explicit inverse on condition numbers <~1e3: 1e-10 relative.
    np.testing.assert_allclose(res.values, ref, rtol=1e-10)
    assert bool(np.all(res.valid))
    bad = p.copy()
    bad[1] = -np.eye(3)  # not positive definite
    bad[2] = np.ones((3, 3))  # singular (rank 1)
    res_bad = metrics.nees(e, bad)
    np.testing.assert_array_equal(res_bad.valid, [True, False, False, True, True])
    assert np.all(np.isfinite(res_bad.values)) and float(res_bad.values[1]) == 0.0
    g = jax.grad(lambda x: jnp.sum(metrics.nees(e, x).values))(jnp.asarray(bad))
    assert np.all(np.isfinite(g))


def test_anees_monte_carlo_inside_band(key):
    runs, steps, d = 40, 200, 3
    k1, k2 = jax.random.split(key)
    a = jax.random.normal(k1, (steps, d, d))
    cov = a @ jnp.swapaxes(a, -1, -2) + 0.5 * jnp.eye(d)[None]
    z = jax.random.normal(k2, (runs, steps, d))
    errors = jnp.einsum("tij,rtj->rti", jnp.linalg.cholesky(cov), z)  # e ~ N(0, P_t)
    covs = jnp.broadcast_to(cov, (runs, steps, d, d))
    lo, hi = metrics.chi2_band(d, runs)
    consistent = metrics.anees(metrics.nees(errors, covs).values)
    inside = float(jnp.mean((consistent >= lo) & (consistent <= hi)))
    # 95% band: the inside fraction over 200 steps is Binomial(200, 0.95)/200, std 1.5%; 0.89 is
    # 4 std below. An overconfident filter (errors twice the claimed sigma) lies outside.
    assert inside >= 0.89
    overconfident = metrics.anees(metrics.nees(2.0 * errors, covs).values)
    assert float(jnp.mean((overconfident >= lo) & (overconfident <= hi))) < 0.05


def test_chi2_quantiles_match_scipy():
    p = np.array([0.001, 0.025, 0.5, 0.975, 0.999])
    dof = np.array([1.0, 3.0, 6.0, 15.0, 120.0, 3000.0])
    pp, dd = np.meshgrid(p, dof)
    ours = jax.jit(metrics.chi2_ppf)(pp, dd)
    # Bisection to the last bit of x; F's own rounding (~1e-15) moves x by ~1e-15/f(x): 1e-10.
    np.testing.assert_allclose(ours, scipy.stats.chi2.ppf(pp, dd), rtol=1e-10)
    lo, hi = metrics.chi2_band(3, 50, confidence=0.95)
    np.testing.assert_allclose(
        [lo, hi], scipy.stats.chi2.ppf([0.025, 0.975], 150) / 50, rtol=1e-10
    )
    ours32 = metrics.chi2_ppf(pp.astype(np.float32), dd.astype(np.float32))
    assert ours32.dtype == jnp.float32
    # float32 gammainc is accurate to ~1e-6 relative; quantiles follow to ~1e-5 (tails: ~1e-4).
    np.testing.assert_allclose(ours32, scipy.stats.chi2.ppf(pp, dd), rtol=2e-4)

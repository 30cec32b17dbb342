"""Motion-only BA benchmark: msjax P3P-RANSAC + BA against OpenCV and scipy on identical problems.

Run as `python benchmarks/ba.py [--quick]`. Problems: 200 points at 3-15 m, 1 px noise, 10%
outliers (uniform pixels), random true poses (~6 deg, ~0.5 m). Timed (best of repeats, wall):
1. msjax `pnp_ransac` + `ba.motion_only.solve` (Huber, 1 px), jitted as one function: one
   problem per call, and `vmap`ped over a batch of 64 problems;
2. `cv2.solvePnPRansac` (P3P, 2 px, p = 0.9999) + `cv2.solvePnPRefineLM` on its inliers;
3. `scipy.optimize.least_squares(method="trf", loss="huber", f_scale=1)` on all points from
   the cv2 RANSAC pose;
4. the refinement alone: msjax BA vs cv2 RefineLM, both from the same RANSAC pose.
Reports time per problem, compile time, rotation (deg) / translation (m) errors against the
truth and the ratios, prints a table and writes `benchmarks/results/ba.json`.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import cv2  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from _common import best_time, machine, write_results  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from msjax.ba import motion_only  # noqa: E402
from msjax.geometry import se3  # noqa: E402
from msjax.geometry.camera import PinholeCamera  # noqa: E402
from msjax.geometry.ransac import pnp_ransac  # noqa: E402

CAM = PinholeCamera(500.0, 500.0, 320.0, 240.0)
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
N_POINTS, OUTLIERS, BATCH, THRESHOLD_PX, HYPOTHESES = 200, 20, 64, 2.0, 128


def problems(count, seed=0):
    """(count, N, 3) world points, (count, N, 2) pixels, true rotations and translations."""
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec(rng.normal(scale=0.06, size=(count, 3))).as_matrix()
    trans = rng.normal(scale=0.3, size=(count, 3))
    uv = rng.uniform([0.0, 0.0], [640.0, 480.0], (count, N_POINTS, 2))
    z = rng.uniform(3.0, 15.0, (count, N_POINTS))
    xc = np.stack([(uv[..., 0] - 320.0) / 500.0 * z, (uv[..., 1] - 240.0) / 500.0 * z, z], -1)
    pw = np.einsum("kij,kni->knj", rot, xc - trans[:, None, :])  # x_w = Rᵀ (x_c - t)
    px = uv + rng.normal(size=uv.shape)
    px[:, :OUTLIERS] = rng.uniform([0.0, 0.0], [640.0, 480.0], (count, OUTLIERS, 2))
    return pw, px, rot, trans


def errors(rot, trans, rot_true, trans_true):
    """Rotation error (deg) and translation error (m) per problem."""
    r_err = np.einsum("kji,kjl->kil", rot_true, rot)
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(r_err).as_rotvec(), axis=-1))
    return ang, np.linalg.norm(trans - trans_true, axis=-1)


def _msjax_one(key, pw, px):
    mask = jnp.ones(pw.shape[0], bool)
    rs = pnp_ransac(key, pw, px, CAM, mask, num_hypotheses=HYPOTHESES, threshold_px=THRESHOLD_PX)
    ba = motion_only.solve(rs.pose, pw, px, rs.inliers, CAM, robust="huber", scale=1.0)
    return ba.pose, ba.status, rs.pose, rs.inliers


def _ba_only(pose, pw, px, inliers):
    return motion_only.solve(pose, pw, px, inliers, CAM, robust="huber", scale=1.0).pose


def _cv2_one(pw, px):
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        pw, px, K, None, iterationsCount=1000, reprojectionError=THRESHOLD_PX,
        confidence=0.9999, flags=cv2.SOLVEPNP_P3P,
    )  # fmt: skip
    idx = inl[:, 0] if inl is not None else np.arange(len(pw))
    rvec, tvec = cv2.solvePnPRefineLM(pw[idx], px[idx], K, None, rvec, tvec)
    return rvec, tvec, idx


def _scipy_one(pw, px, rvec0, tvec0):
    def residual(x):
        xc = Rotation.from_rotvec(x[:3]).apply(pw) + x[3:]
        return (500.0 * xc[:, :2] / xc[:, 2:] + np.array([320.0, 240.0]) - px).ravel()

    x0 = np.concatenate([rvec0.ravel(), tvec0.ravel()])
    return least_squares(residual, x0, method="trf", loss="huber", f_scale=1.0).x


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer problems, under a minute")
    opts = parser.parse_args()
    count = BATCH if opts.quick else 4 * BATCH
    repeats = 3 if opts.quick else 7
    pw, px, rot_t, trans_t = problems(count)
    keys = jax.random.split(jax.random.key(0), count)

    single = jax.jit(_msjax_one)
    batched = jax.jit(jax.vmap(_msjax_one))
    ba_only = jax.jit(_ba_only)
    t0 = time.perf_counter()
    jax.block_until_ready(single(keys[0], pw[0], px[0]))
    compile_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(batched(keys[:BATCH], pw[:BATCH], px[:BATCH]))
    compile_batched = time.perf_counter() - t0

    # Accuracy over all problems (batched calls; identical per problem to single ones).
    ms_pose, ms_status, rs_pose, rs_inl = [], [], [], []
    for s in range(0, count, BATCH):
        out = batched(keys[s : s + BATCH], pw[s : s + BATCH], px[s : s + BATCH])
        ms_pose.append(out[0])
        ms_status.append(np.asarray(out[1]))
        rs_pose.append(out[2])
        rs_inl.append(np.asarray(out[3]))
    ms_rot = np.concatenate([np.asarray(p.rotation) for p in ms_pose])
    ms_trans = np.concatenate([np.asarray(p.translation) for p in ms_pose])
    rs_rot = np.concatenate([np.asarray(p.rotation) for p in rs_pose])
    rs_trans = np.concatenate([np.asarray(p.translation) for p in rs_pose])
    rs_inl = np.concatenate(rs_inl)
    ms_ok = np.mean(np.concatenate(ms_status) == 0)
    t0 = time.perf_counter()
    jax.block_until_ready(ba_only(se3.Pose(rs_rot[0], rs_trans[0]), pw[0], px[0], rs_inl[0]))
    compile_ba = time.perf_counter() - t0

    cv_rot, cv_trans, sp_rot, sp_trans, cv_ransac = [], [], [], [], []
    for k in range(count):
        rvec, tvec, idx = _cv2_one(pw[k], px[k])
        cv_rot.append(Rotation.from_rotvec(rvec.ravel()).as_matrix())
        cv_trans.append(tvec.ravel())
        ok, r0, t0_, inl = cv2.solvePnPRansac(
            pw[k], px[k], K, None, iterationsCount=1000, reprojectionError=THRESHOLD_PX,
            confidence=0.9999, flags=cv2.SOLVEPNP_P3P,
        )  # fmt: skip
        cv_ransac.append((r0, t0_, inl[:, 0]))
        x = _scipy_one(pw[k], px[k], r0, t0_)
        sp_rot.append(Rotation.from_rotvec(x[:3]).as_matrix())
        sp_trans.append(x[3:])

    rows = []

    def row(name, sec, rot, trans, compile_s=None, ok=None):
        ang, terr = errors(np.asarray(rot), np.asarray(trans), rot_t, trans_t)
        rows.append({
            "impl": name, "sec_per_problem": sec, "compile_s": compile_s,
            "rot_err_deg_median": float(np.median(ang)), "rot_err_deg_max": float(ang.max()),
            "trans_err_m_median": float(np.median(terr)), "trans_err_m_max": float(terr.max()),
            "ok_rate": ok,
        })  # fmt: skip

    n_time = min(count, 16)
    t_single = (
        best_time(
            lambda: [jax.block_until_ready(single(keys[k], pw[k], px[k])) for k in range(n_time)],
            repeats=repeats,
        )
        / n_time
    )
    t_batched = (
        best_time(
            lambda: jax.block_until_ready(batched(keys[:BATCH], pw[:BATCH], px[:BATCH])),
            repeats=repeats,
        )
        / BATCH
    )
    t_cv2 = best_time(lambda: [_cv2_one(pw[k], px[k]) for k in range(n_time)],
                      repeats=repeats) / n_time  # fmt: skip
    t_scipy = (
        best_time(
            lambda: [_scipy_one(pw[k], px[k], *cv_ransac[k][:2]) for k in range(n_time)],
            repeats=repeats,
        )
        / n_time
    )
    poses0 = [se3.Pose(jnp.asarray(rs_rot[k]), jnp.asarray(rs_trans[k])) for k in range(n_time)]
    t_ba = best_time(
        lambda: [jax.block_until_ready(ba_only(poses0[k], pw[k], px[k], rs_inl[k]))
                 for k in range(n_time)],
        repeats=repeats,
    ) / n_time  # fmt: skip

    def refine_cv(k):
        r0, t0_, inl = cv_ransac[k]
        return cv2.solvePnPRefineLM(pw[k][inl], px[k][inl], K, None, r0.copy(), t0_.copy())

    t_refine = best_time(lambda: [refine_cv(k) for k in range(n_time)], repeats=repeats) / n_time

    row("msjax pnp_ransac + BA (1 problem/call)", t_single, ms_rot, ms_trans, compile_single,
        float(ms_ok))  # fmt: skip
    row(f"msjax pnp_ransac + BA (vmap {BATCH})", t_batched, ms_rot, ms_trans, compile_batched,
        float(ms_ok))  # fmt: skip
    row("cv2 solvePnPRansac + solvePnPRefineLM", t_cv2, cv_rot, cv_trans)
    row("cv2 RANSAC pose -> scipy trf huber", t_scipy, sp_rot, sp_trans)
    row("msjax RANSAC pose (no BA)", float("nan"), rs_rot, rs_trans)
    refine = {"msjax_ba_only_s": t_ba, "cv2_refine_lm_only_s": t_refine,
              "msjax_ba_compile_s": compile_ba}  # fmt: skip

    print(
        f"\nMotion-only BA, {count} problems x {N_POINTS} points, 1 px noise, "
        f"{100 * OUTLIERS // N_POINTS}% outliers, threshold {THRESHOLD_PX} px"
    )
    print(f"{'implementation':<42} {'ms/problem':>10} {'compile s':>9} {'rot med':>8} "
          f"{'rot max':>8} {'t med m':>8} {'t max m':>8}")  # fmt: skip
    for r in rows:
        c = "" if r["compile_s"] is None else f"{r['compile_s']:.2f}"
        print(
            f"{r['impl']:<42} {1e3 * r['sec_per_problem']:>10.3f} {c:>9} "
            f"{r['rot_err_deg_median']:>8.4f} {r['rot_err_deg_max']:>8.4f} "
            f"{r['trans_err_m_median']:>8.4f} {r['trans_err_m_max']:>8.4f}"
        )
    ratios = {
        "single_vs_cv2": t_single / t_cv2,
        "batched_throughput_vs_cv2": t_cv2 / t_batched,
        "ba_only_vs_cv2_refine": t_ba / t_refine,
    }
    print(f"refinement alone: msjax BA {1e3 * t_ba:.3f} ms, cv2 RefineLM {1e3 * t_refine:.3f} ms")
    print("ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()))
    print(f"msjax BA status ok: {100 * ms_ok:.1f}%")
    out = write_results(
        "ba",
        {
            "machine": machine(
                cv2=cv2.__version__, cv2_threads=cv2.getNumThreads(), scipy=scipy.__version__
            ),  # fmt: skip
            "quick": opts.quick,
            "problems": count,
            "points": N_POINTS,
            "outliers": OUTLIERS,
            "batch": BATCH,
            "rows": rows,
            "refinement_only": refine,
            "ratios": ratios,
        },
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""How far the images of the KITTI clip agree with its ground-truth rotation: a diagnostic.

On `../shared/data/kitti_odometry_clip` every stereo VO tried here (msjax with the KITTI preset,
both OpenCV references) ends about 1 degree off in rotation, 4 degrees having been turned in
all. This script asks whether that error is the stereo VO's or is already in the images: it
estimates each frame pair's rotation with no stereo at all, from one camera's images only
(GFTT + pyramidal LK, `cv2.findEssentialMat` 5-point RANSAC at 0.5 px, `cv2.recoverPose`), for
the left and for the right camera separately, and prints, beside msjax's VO, the total rotation
each chain accumulates over the clip and the mean per-pair rotation error against the ground
truth, as rotation vectors in the camera axes (x right, y down, z forward; degrees and
millidegrees). A monocular 5-point rotation does not depend on the rig's baseline,
rectification or disparities, only on the shared intrinsics; where it agrees with the stereo
VO and not with the ground truth, no stereo matcher or BA setting can close the gap.

    python benchmarks/kitti_rotation.py [--data DIR]

Results: `benchmarks/results/kitti_rotation.json`.
"""

import argparse
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.data import kitti  # noqa: E402
from msjax.geometry import quaternion, so3  # noqa: E402
from msjax.vio import pipeline, visual  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _rotvec_deg(r: np.ndarray) -> np.ndarray:
    return np.degrees(np.asarray(so3.log(np.asarray(r, np.float64))))


def _essential_rotations(paths: list[pathlib.Path], k: np.ndarray) -> np.ndarray:
    """(n-1, 3, 3) rotations `R_{k,k+1}` (camera k+1 in camera k) from one camera's images."""
    out = []
    for a_path, b_path in zip(paths[:-1], paths[1:], strict=True):
        a, b = (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (a_path, b_path))
        p = cv2.goodFeaturesToTrack(a, 2000, 0.01, 7)
        q, status, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, winSize=(21, 21), maxLevel=4)
        ok = status.ravel() == 1
        e, inl = cv2.findEssentialMat(p[ok], q[ok], k, cv2.RANSAC, 0.999, 0.5)
        _, r, _, _ = cv2.recoverPose(e, p[ok], q[ok], k, mask=inl)
        out.append(r.T)  # recoverPose gives x_{k+1} = R x_k
    return np.asarray(out)


def _chain(name: str, rel: np.ndarray, gt_rel: np.ndarray) -> dict:
    total = np.eye(3)
    for r in rel:
        total = total @ r
    err = np.asarray([_rotvec_deg(g.T @ r) for r, g in zip(rel, gt_rel, strict=True)])
    return {"chain": name, "total_rotvec_deg": _rotvec_deg(total).tolist(),
            "mean_pair_error_mdeg": (1000 * err.mean(axis=0)).tolist(),
            "std_pair_error_mdeg": (1000 * err.std(axis=0)).tolist()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=pathlib.Path,
                    default=ROOT.parent / "shared" / "data" / "kitti_odometry_clip")  # fmt: skip
    args = ap.parse_args()
    seq = kitti.read_odometry(args.data)
    gt = seq.groundtruth.trajectory
    r_gt = np.asarray(quaternion.to_matrix(np.asarray(gt.quaternions)))
    gt_rel = np.einsum("kji,kjl->kil", r_gt[:-1], r_gt[1:])  # R_k^T R_{k+1}
    n = len(r_gt)
    vm = visual.visual_measurements(seq, "visible", n, progress=False,
                                    frontend_options=pipeline.FRONTEND_OPTIONS["kitti"],
                                    vo_options=pipeline.VO_OPTIONS["kitti"])  # fmt: skip
    vo_rel = np.asarray(so3.exp(vm.z[:, 3:]))  # body = left camera for KITTI
    cam = seq.cameras[seq.stereo_pairs["visible"][0]].camera
    k = np.array([[float(cam.fx), 0, float(cam.cx)], [0, float(cam.fy), float(cam.cy)], [0, 0, 1]])
    total = _rotvec_deg(r_gt[0].T @ r_gt[-1]).tolist()
    truth = {"chain": "ground truth", "total_rotvec_deg": total,
             "mean_pair_error_mdeg": [0.0] * 3, "std_pair_error_mdeg": [0.0] * 3}  # fmt: skip
    vo_name = f"msjax stereo VO (KITTI preset, {int(vm.ok.sum())}/{n - 1} pairs)"
    rows = [truth, _chain(vo_name, vo_rel, gt_rel)]
    for side, other in (("image_l", "image_0"), ("image_r", "image_1")):
        folder = args.data / side if (args.data / side).is_dir() else args.data / other
        rotations = _essential_rotations(sorted(folder.glob("*.png")), k)
        rows.append(_chain(f"5-point essential matrix, {folder.name} only", rotations, gt_rel))
    head = f"{'total rotation vector (deg)':>30s}   {'mean error per pair (mdeg)':>28s}"
    print(f"{'chain':52s} {head}")
    for r in rows:
        t, m = r["total_rotvec_deg"], r["mean_pair_error_mdeg"]
        print(
            f"{r['chain']:52s} [{t[0]:+7.3f} {t[1]:+7.3f} {t[2]:+7.3f}]   "
            f"[{m[0]:+6.1f} {m[1]:+6.1f} {m[2]:+6.1f}]"
        )
    payload = {"machine": machine(), "data": str(args.data), "rows": rows}
    path = write_results("kitti_rotation", payload)
    print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()

"""The front-end's triangulated depths against the renderer's ground truth, per configuration.

On a synthetic sequence this runs `vision.Frontend(seq.rig, config)` for the visible, thermal and
multispectral (visible-left + thermal-left) pairs, takes the points each one triangulates on
every `--stride`-th frame, looks up the rendered ground-truth depth where each point projects
in its (unrectified) left camera, and prints the median depth ratio (estimate / truth), the
share of points whose disparity is off by more than 1 px, and the median disparity error in
bands of disparity. It measures the stereo matchers on rendered images, where the truth is
exact; no VO or filter runs.

    python benchmarks/stereo_depth.py [--sequence NAME] [--seeds 0 1 2] [--duration S]

Results: `benchmarks/results/stereo_depth.json`.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax import vision  # noqa: E402
from msjax.data import synthetic  # noqa: E402

BANDS = ((0, 10), (10, 20), (20, 40), (40, 1000))


def _config_row(seq, config: str, stride: int) -> dict:
    world = seq.metadata["world"]
    pair = vision.Frontend(seq.rig, config)._main
    rect, left = pair.rect, pair.left_name
    fx, fy, cx, cy = (float(np.asarray(v)) for v in world.rig[left][1])
    fb = float(rect.camera.fx) * rect.baseline
    ratio, error, disparity = [], [], []
    for k in range(0, len(seq.cameras[left].timestamps) - 1, stride):
        f = pair.frame(seq.frame(k, (left, pair.right_name)), features=True)
        x = f["points"][f["points_mask"]] @ rect.rect_from_left  # rectified -> raw left camera
        if len(x) == 0:
            continue
        u, v = fx * x[:, 0] / x[:, 2] + cx, fy * x[:, 1] / x[:, 2] + cy
        depth = synthetic.frame_labels(seq, left, k).depth
        h, w = depth.shape
        inside = (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
        truth = depth[np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)]
        r = x[inside, 2] / truth
        d = fb / x[inside, 2]
        ratio.append(r)
        disparity.append(d)
        error.append(d - d * r)  # d_est - d_true, with d_true = fb / (Z_est / r)
    r, e, d = (np.concatenate(a) if a else np.zeros(0) for a in (ratio, error, disparity))
    bands = []
    for lo, hi in BANDS:
        s = (d >= lo) & (d < hi)
        bands.append({"disparity_px": [lo, hi], "points": int(s.sum()),
                      "median_error_px": float(np.median(e[s])) if s.any() else None,
                      "median_ratio": float(np.median(r[s])) if s.any() else None})  # fmt: skip
    return {"config": config, "points": int(len(r)),
            "median_ratio": float(np.median(r)) if len(r) else None,
            "over_1px": float(np.mean(np.abs(e) > 1.0)) if len(r) else None,
            "bands": bands}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="traj3-none-empty")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--stride", type=int, default=8)
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        seq = synthetic.sequence(args.sequence, seed=seed, duration=args.duration)
        for config in ("visible", "thermal", "multispectral"):
            row = {"seed": seed, **_config_row(seq, config, args.stride)}
            rows.append(row)
            worst = row["bands"][-1]
            far = worst["median_error_px"] if worst["points"] else float("nan")
            print(f"seed {seed} {config:13s} points {row['points']:4d}  depth est/truth "
                  f"{row['median_ratio']:.4f}  disparity off > 1 px {100 * row['over_1px']:4.1f} %"
                  f"  above 40 px: {worst['points']} points, median {far:+.1f} px")  # fmt: skip
    payload = {"machine": machine(), "sequence": args.sequence, "duration": args.duration,
               "stride": args.stride, "rows": rows}  # fmt: skip
    print(f"wrote {write_results('stereo_depth', payload)}")


if __name__ == "__main__":
    main()

"""Stereo VO on real KITTI images: msjax beside two plain OpenCV pipelines, one clip, one process.

On `../shared/data/kitti_odometry_clip` (51 real stereo pairs, 1226x370, a car driving 60 m; read
its README.txt) this runs, in one process and on the same images:

- msjax `pipeline.run_sequence` with the KITTI front-end preset (`pipeline.FRONTEND_OPTIONS`,
  `pipeline.VO_OPTIONS`: 1500 corners, row-correlation stereo, 4 pyramid levels, 2 px
  forward-backward check, points to 80 m, RANSAC at 1.5 px, BA with depth uncertainty), and
  with the front-end's defaults (tuned on the synthetic world: 300 corners, descriptor stereo);
- the OpenCV references of `../shared/tools/opencv_stereo_vo_reference.py` (disparity by
  pyramidal LK and by StereoSGBM), run in this process with `runpy` (a peer, not msjax code);

and prints pairs measured, median BA inliers, end-point drift (% of distance), SE(3)-aligned ATE,
end rotation error, and frame pairs per second (front-end + back-end, after the back-end's
compilation), with the ratios to the SGBM reference; then the per-stage counts and timings of the
preset's front-end on every pair (detect, stereo, track left, track right), and its track lengths
(a frame-to-frame VO re-detects every frame, so every track spans one pair).

    python benchmarks/real_vo.py [--data DIR] [--quick]

`--quick` runs the preset only (no defaults row). Results: `benchmarks/results/real_vo.json`.
"""

import argparse
import contextlib
import dataclasses
import io
import pathlib
import re
import runpy
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax import vision  # noqa: E402
from msjax.data import kitti  # noqa: E402
from msjax.vio import pipeline, visual  # noqa: E402
from msjax.vision import features, stereo, tracking  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
REFERENCE = ROOT.parent / "shared" / "tools" / "opencv_stereo_vo_reference.py"


def _msjax_row(seq, name: str, frontend: dict, vo: dict) -> dict:
    t0 = time.perf_counter()
    res = pipeline.run_sequence(seq, ["visible"], progress=False, frontend_options=frontend,
                                vo_options=vo)  # fmt: skip
    wall = time.perf_counter() - t0
    # The back-end again, warm (its first call compiled): the steady-state frame rate.
    n = res["frames"]
    t1 = time.perf_counter()
    vm = visual.visual_measurements(seq, "visible", n, progress=False, frontend_options=frontend,
                                    vo_options=vo)  # fmt: skip
    warm = time.perf_counter() - t1
    entry = res["results"]["visible"]["vo"]
    slot = entry["counts"]["slots"][0]
    return {
        "pipeline": name,
        "measured": f"{slot['measured']}/{slot['pairs']}",
        "median_inliers": slot["median_inliers"],
        "drift_percent": entry["drift_percent"],
        "ate_m": entry["ate"]["rmse"],
        "end_rotation_deg": entry["final_rotation_error_deg"],
        "pairs_per_s": (n - 1) / warm,
        "frontend_s": vm.timing["frontend_s"],
        "backend_s": vm.timing["backend_s"],
        "first_run_s": wall,
    }


def _reference_row(data: pathlib.Path, disparity: str) -> dict | None:
    if not REFERENCE.is_file():
        return None
    out = io.StringIO()
    argv = sys.argv
    sys.argv = [str(REFERENCE), str(data), "--disparity", disparity]
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(str(REFERENCE), run_name="__main__")
    finally:
        sys.argv = argv
    wall = time.perf_counter() - t0
    text = out.getvalue()
    num = r"([0-9.]+)"
    m = re.search(rf"end drift {num} %, ATE {num} m, end rotation {num} deg", text)
    if m is None:
        raise RuntimeError(f"unexpected reference output: {text!r}")
    pairs = len(list((data / "image_l").glob("*.png"))) - 1
    return {
        "pipeline": f"OpenCV reference, disparity by {disparity}",
        "measured": f"{pairs}/{pairs}", "median_inliers": None,
        "drift_percent": float(m.group(1)), "ate_m": float(m.group(2)),
        "end_rotation_deg": float(m.group(3)), "pairs_per_s": pairs / wall,
    }  # fmt: skip


def _stages(seq, options: vision.FrontendOptions) -> dict:
    """Per-stage counts (median over pairs) and seconds per pair of the preset's front-end."""
    left, right = (seq.cameras[c] for c in seq.stereo_pairs["visible"])
    fe = vision.Frontend(seq.rig, "visible", options)
    counts, second = [], seq.frame(0, fe.cameras)
    for k in range(len(left.images) - 1):
        first, second = second, seq.frame(k + 1, fe.cameras)
        counts.append(fe.process(first, second).counts)
    o = dataclasses.asdict(options)
    fx, b = float(fe.camera.fx), fe.baseline
    times = {"detect": [], "stereo": [], "track_left": [], "track_right": []}
    for k in range(0, len(left.images) - 1, 5):
        il, ir, il1, ir1 = left.images[k], right.images[k], left.images[k + 1], right.images[k + 1]
        t0 = time.perf_counter()
        pts, mask = features.detect(il, capacity=o["capacity"], grid=o["grid"])
        t1 = time.perf_counter()
        m, _ = stereo.match_ncc(il, ir, pts, mask, window=7, min_disparity=fx * b / 80.0,
                                max_disparity=fx * b / 0.1)  # fmt: skip
        t2 = time.perf_counter()
        kw = dict(window=o["window"], levels=o["levels"], fb_threshold=o["fb_threshold"])
        _, ok = tracking.track(il, il1, m.left, m.mask, **kw)
        t3 = time.perf_counter()
        tracking.track(ir, ir1, m.right, ok, **kw)
        t4 = time.perf_counter()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            times[key].append(dt)
    return {
        "counts_median": {key: float(np.median([c[key] for c in counts])) for key in counts[0]},
        "seconds_per_pair": {key: float(np.median(v)) for key, v in times.items()},
        "track_length_pairs": 1,
    }


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=pathlib.Path,
                    default=ROOT.parent / "shared" / "data" / "kitti_odometry_clip")  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="the preset only, no defaults row")
    args = ap.parse_args()
    seq = kitti.read_odometry(args.data)
    preset_fe, preset_vo = pipeline.FRONTEND_OPTIONS["kitti"], pipeline.VO_OPTIONS["kitti"]
    rows = [_msjax_row(seq, "msjax, KITTI preset", preset_fe, preset_vo)]
    if not args.quick:
        rows.append(_msjax_row(seq, "msjax, synthetic-world defaults", {}, {}))
    for disparity in ("lk", "sgbm"):
        row = _reference_row(args.data, disparity)
        if row is not None:
            rows.append(row)
    sgbm = next((r for r in rows if r["pipeline"].endswith("sgbm")), None)
    print(f"{seq.name}: {len(seq.cameras['cam0'].images)} frames, 1226x370, on "
          f"{machine()['cpu_count']} cores")  # fmt: skip
    print("| pipeline | pairs measured | median BA inliers | drift % | ATE (m) "
          "| end rotation (deg) | pairs/s | drift / SGBM | ATE / SGBM |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        ratio_d = r["drift_percent"] / sgbm["drift_percent"] if sgbm else None
        ratio_a = r["ate_m"] / sgbm["ate_m"] if sgbm else None
        print(f"| {r['pipeline']} | {r['measured']} | {_fmt(r['median_inliers'], '.0f')} | "
              f"{r['drift_percent']:.2f} | {r['ate_m']:.3f} | {r['end_rotation_deg']:.2f} | "
              f"{r['pairs_per_s']:.1f} | {_fmt(ratio_d, '.2f')} | "
              f"{_fmt(ratio_a, '.2f')} |")  # fmt: skip
    stages = _stages(seq, preset_fe)
    print("preset front-end, median per pair:", stages["counts_median"])
    print("preset front-end, seconds per pair:",
          {k: round(v, 4) for k, v in stages["seconds_per_pair"].items()})  # fmt: skip
    print("track length: 1 pair (frame-to-frame VO: corners are detected again at every frame)")
    path = write_results("real_vo", {"machine": machine(), "quick": args.quick,
                                     "data": str(args.data), "rows": rows,
                                     "stages": stages})  # fmt: skip
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

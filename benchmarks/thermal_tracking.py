"""KLT tracking on real LWIR frames: the thermal front-end's detect + track on the TNO pan.

Run as `python benchmarks/thermal_tracking.py [--data DIR] [--json PATH]`. It prints a table per
consecutive frame pair (k, k+1) and in total; `--json PATH` writes the numbers.
`tests/vision/test_thermal_real.py` imports the functions below, so the test and this script
measure the same thing.

Data: `tno_vis_lwir` of the shared data folder (TNO Image Fusion Dataset, FEL
"Nato_camp_sequence": 32 registered visible + LWIR frames, 360x270 uint8, night, a slow pan),
read with `msjax.data.tno.read_pairs`.

The images go through the path of the front-end (`msjax.vision.frontend._Pair._image` and
`_stereo`, `Frontend` defaults): a thermal image (or any non-uint8 one) is destriped
(`thermal.destripe`; the front-end does so for every thermal image, uint8 included, with its
default `destripe=True`) and normalised (`thermal.normalize(method="agc")`); a visible uint8
image is used as read. Corners: `features.detect` (capacity 300, grid (8, 6), min_distance 8,
quality 0.02 for thermal = `Frontend`'s `thermal_quality`, 0.01 for visible = its `quality`).
Tracking: `tracking.track` (window 21, levels 3, fb_threshold 1.0) from frame k to k+1.

Per pair and in total it reports: corners detected; tracks surviving the forward-backward check
(count and fraction of the corners); the median and 95th percentile forward-backward error of the
surviving tracks, computed here (track forward, then back from the forward result, distance to
the start: the quantity `tracking.track` thresholds); the median FB error of every forward track
before the check; and the median flow magnitude |p(k+1) - p(k)| of the surviving tracks. Totals
pool the points of all pairs (fraction = surviving / detected over all pairs).

Peer baseline, on the same (normalised) images: OpenCV's own `cv2.goodFeaturesToTrack`
(maxCorners 300, the same quality level, minDistance 8) and `cv2.calcOpticalFlowPyrLK`
(window 21, maxLevel 3, OpenCV's default criteria, 30 iterations / 0.01 px, as msjax uses), with
the same 1 px forward-backward check, and the same numbers.
"""

import argparse
import json
import os
import pathlib
import time

import cv2
import numpy as np

from msjax.data.tno import read_pairs
from msjax.vision import features, thermal, tracking

FOLDER = "tno_vis_lwir"

# The Frontend's defaults (msjax/vision/multispectral.py `Frontend.__init__`).
CAPACITY = 300
GRID = (8, 6)
QUALITY = {"thermal": 0.02, "visible": 0.01}  # thermal_quality, quality
MIN_DISTANCE = 8.0
WINDOW = 21
LEVELS = 3
FB_THRESHOLD = 1.0

_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)


def default_root() -> pathlib.Path:
    """`$MSJAX_DATA`, else `../shared/data` beside the project."""
    env = os.environ.get("MSJAX_DATA")
    if env:
        return pathlib.Path(env)
    return pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


def prepare(image: np.ndarray, modality: str) -> np.ndarray:
    """The front-end's 8-bit image (`_Pair._image` before rectification, which is the identity
    here: the TNO pairs have no stereo partner)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if modality == "thermal" or img.dtype != np.uint8:
        img = thermal.destripe(img)
        img = thermal.normalize(img, method="agc")
    return img


def load(root: pathlib.Path, modality: str) -> list[np.ndarray]:
    """All frames of one camera of `root/tno_vis_lwir`, prepared as the front-end does."""
    seq = read_pairs(root / FOLDER)
    images = seq.cameras[modality].images
    return [prepare(images[k], modality) for k in range(len(images))]


def _stats(p0, p1, detected, alive, fb_all) -> dict:
    """Numbers of one pair (or of pooled pairs): `alive` (n,) bool over the `detected` corners,
    `fb_all` (n,) FB error of every forward track (inf where lost)."""
    flow = np.linalg.norm(p1[alive] - p0[alive], axis=1)
    fb = fb_all[alive]
    finite = fb_all[np.isfinite(fb_all)]
    n = int(detected)
    s = int(np.count_nonzero(alive))

    def q(x, pct):
        return float(np.percentile(x, pct)) if len(x) else float("nan")

    return {
        "detected": n,
        "survived": s,
        "fraction": s / n if n else float("nan"),
        "fb_median": q(fb, 50),
        "fb_p95": q(fb, 95),
        "fb_all_median": q(finite, 50),
        "flow_median": q(flow, 50),
    }


def msjax_pair(a: np.ndarray, b: np.ndarray, quality: float) -> dict:
    """Front-end detect + track from `a` to `b`; also the per-point arrays (keys `_p0`, ...)."""
    pts, mask = features.detect(
        a, capacity=CAPACITY, grid=GRID, quality=quality, min_distance=MIN_DISTANCE
    )
    kw = dict(window=WINDOW, levels=LEVELS, fb_threshold=FB_THRESHOLD)
    p1, alive = tracking.track(a, b, pts, mask, **kw)
    # FB error, computed here: forward, then back from the forward result, distance to the start.
    fwd, ok_f = tracking.track(a, b, pts, mask, backward=False, **kw)
    back, ok_b = tracking.track(b, a, fwd, ok_f, backward=False, **kw)
    fb = np.where(ok_f & ok_b, np.linalg.norm(back - pts, axis=1), np.inf)
    sel = mask
    out = _stats(pts[sel], p1[sel], np.count_nonzero(mask), alive[sel], fb[sel])
    out.update(_p0=pts[sel], _p1=p1[sel], _alive=alive[sel], _fb=fb[sel])
    return out


def opencv_pair(a: np.ndarray, b: np.ndarray, quality: float) -> dict:
    """OpenCV's GFTT + pyramidal LK with the same options and a 1 px FB check."""
    c = cv2.goodFeaturesToTrack(a, CAPACITY, quality, MIN_DISTANCE)
    if c is None:
        z = np.zeros((0, 2))
        out = _stats(z, z, 0, np.zeros(0, bool), np.zeros(0))
        out.update(_p0=z, _p1=z, _alive=np.zeros(0, bool), _fb=np.zeros(0))
        return out
    p0 = c.astype(np.float32).reshape(-1, 1, 2)
    kw = dict(winSize=(WINDOW, WINDOW), maxLevel=LEVELS, criteria=_CRITERIA)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, **kw)
    pb, stb, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, **kw)
    q0, q1, qb = (x.reshape(-1, 2).astype(np.float64) for x in (p0, p1, pb))
    h, w = a.shape
    inside = (q1[:, 0] >= 0) & (q1[:, 0] <= w - 1) & (q1[:, 1] >= 0) & (q1[:, 1] <= h - 1)
    ok = st.reshape(-1).astype(bool) & stb.reshape(-1).astype(bool) & inside
    fb = np.where(ok, np.linalg.norm(qb - q0, axis=1), np.inf)
    alive = ok & (fb < FB_THRESHOLD)
    out = _stats(q0, q1, len(q0), alive, fb)
    out.update(_p0=q0, _p1=q1, _alive=alive, _fb=fb)
    return out


def pooled(rows: list[dict]) -> dict:
    """Totals over pairs: the points of all pairs pooled."""
    cat = {k: np.concatenate([r[k] for r in rows]) for k in ("_p0", "_p1", "_alive", "_fb")}
    return _stats(cat["_p0"], cat["_p1"], len(cat["_p0"]), cat["_alive"], cat["_fb"])


def public(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("_")}


def sequence(frames: list[np.ndarray], quality: float) -> dict:
    """msjax and OpenCV on every consecutive pair of `frames`: per-pair rows and totals."""
    out = {}
    for name, fn in (("msjax", msjax_pair), ("opencv", opencv_pair)):
        rows = [fn(frames[k], frames[k + 1], quality) for k in range(len(frames) - 1)]
        out[name] = {"pairs": [public(r) for r in rows], "total": pooled(rows)}
    return out


def _fmt(r: dict) -> str:
    return (
        f"{r['detected']:4d} {r['survived']:4d} {r['fraction']:5.3f} {r['fb_median']:6.3f} "
        f"{r['fb_p95']:6.3f} {r['fb_all_median']:6.3f} {r['flow_median']:6.2f}"
    )


_HEAD = " det surv  frac  fbmed  fbp95  fbAll  flow"


def print_table(results: dict) -> None:
    for modality, res in results.items():
        n = len(res["msjax"]["pairs"])
        print(f"\n== {modality}: {n} consecutive pairs, quality {QUALITY[modality]}")
        print(f"{'':>7} | {'msjax detect + track':<{len(_HEAD)}} | OpenCV GFTT + LK")
        print(f"{'pair':>7} |{_HEAD} |{_HEAD}")
        for k in range(n):
            a, b = res["msjax"]["pairs"][k], res["opencv"]["pairs"][k]
            print(f"{k:>3}-{k + 1:<3} | {_fmt(a)} | {_fmt(b)}")
        print(f"{'total':>7} | {_fmt(res['msjax']['total'])} | {_fmt(res['opencv']['total'])}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=pathlib.Path, default=None, help="shared data folder")
    parser.add_argument("--json", type=pathlib.Path, default=None, help="write the numbers here")
    args = parser.parse_args()
    root = args.data or default_root()
    if not (root / FOLDER).is_dir():
        raise SystemExit(f"no {FOLDER} under {root}: pass --data or set $MSJAX_DATA")
    t0 = time.perf_counter()
    results = {m: sequence(load(root, m), QUALITY[m]) for m in ("thermal", "visible")}
    seconds = time.perf_counter() - t0
    print(
        "KLT on the real TNO LWIR/visible pan (det: corners, surv: FB-checked tracks, frac: "
        "surv/det,\nfbmed/fbp95: FB error of survivors (px), fbAll: median FB error of all "
        "forward tracks,\nflow: median flow of survivors (px))"
    )
    print_table(results)
    print(f"\n{seconds:.2f} s (opencv {cv2.__version__})")
    if args.json:
        payload = {
            "data": str((root / FOLDER).resolve()),
            "options": {
                "capacity": CAPACITY,
                "grid": list(GRID),
                "quality": QUALITY,
                "min_distance": MIN_DISTANCE,
                "window": WINDOW,
                "levels": LEVELS,
                "fb_threshold": FB_THRESHOLD,
                "normalize": "destripe + agc (thermal)",
            },
            "opencv": cv2.__version__,
            "seconds": seconds,
            "results": results,
        }
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

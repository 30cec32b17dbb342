"""The learned methods under the generalisation protocol, beside honest baselines (issue 17).

Trains (or takes from the cache) each learned method on trajectories 1-3 of every class
(`msjax.studies.learned`), then on trajectory 4 of all 8 classes, world seeds 0 and 1, runs
`msjax.vio.pipeline.run_sequence` with the classical multispectral pipeline and the learned
methods, and reports on the same frame pairs:

- per pair (mean ‖t̂ - t‖ in m, mean ‖r̂ - r‖ in rad of body k+1 in body k): the network, the
  same network with its images zeroed (its IMU branch alone), zero motion, the mean motion of
  the training set (every pair of trajectories 1-3), and the classical multispectral stereo VO;
- per sequence, ATE RMSE (m, SE(3)-aligned): INS, classical VO and EKF, the learned chained
  motions `M` and the EKF fed with them `M+ekf`;
- the learned covariances' consistency: the fraction of the EKF's learned measurements whose
  NIS lies inside the 95% chi-square bound (6 dof).

    python benchmarks/learned.py [--duration 4] [--weights FILE] [--quick]

Writes `benchmarks/results/learned.json` (`--quick`: `learned.quick.json`, two sequences).
"""

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.data import synthetic  # noqa: E402
from msjax.geometry import se3, so3  # noqa: E402
from msjax.nets import data as net_data  # noqa: E402
from msjax.studies import learned as learned_study  # noqa: E402
from msjax.vio import learned, pipeline  # noqa: E402


def _relative(traj) -> np.ndarray:
    """(N-1, 6) `[t, so3.log]` of body k+1 in body k of a trajectory."""
    p = traj.poses()
    a = se3.Pose(p.rotation[:-1], p.translation[:-1])
    b = se3.Pose(p.rotation[1:], p.translation[1:])
    rel = se3.compose(se3.inverse(a), b)
    return np.concatenate([np.asarray(rel.translation), np.asarray(so3.log(rel.rotation))], -1)


def _errors(pred: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    et = np.linalg.norm(pred[:, :3] - target[:, :3], axis=-1)
    er = np.linalg.norm(pred[:, 3:] - target[:, 3:], axis=-1)
    return float(np.mean(et)), float(np.mean(er))


def _ate(entry: dict) -> float | None:
    return None if not entry.get("ate") else float(entry["ate"]["rmse"])


def one_sequence(name: str, seed: int, duration: float, methods: dict, mean_motion) -> dict:
    seq = synthetic.sequence(name, seed=seed, duration=duration)
    t0 = time.perf_counter()
    res = pipeline.run_sequence(seq, [pipeline.LEARNED_CONFIG], seed=seed, progress=False,
                                learned=methods)  # fmt: skip
    wall = time.perf_counter() - t0
    fr = pipeline.prepare(seq, "visible_left")
    target = _relative(fr.groundtruth)
    block = res["results"][pipeline.LEARNED_CONFIG]
    trajs = res["trajectories"][pipeline.LEARNED_CONFIG]
    pairs = {
        "zero_motion": _errors(np.zeros_like(target), target),
        "mean_motion": _errors(np.broadcast_to(mean_motion, target.shape), target),
        "classical_vo": _errors(_relative(trajs["vo"]), target),
    }
    for mname, method in methods.items():
        inputs = learned.network_inputs(seq, fr, method.resolution)
        pred, _ = learned.predict(method, inputs)
        blind = inputs._replace(visible=np.zeros_like(inputs.visible),
                                thermal=np.zeros_like(inputs.thermal))  # fmt: skip
        pairs[mname] = _errors(pred, target)
        pairs[f"{mname}_imu_only"] = _errors(learned.predict(method, blind)[0], target)
    ate = {m: _ate(e) for m, e in block.items()}
    consistency = {}
    for mname in methods:
        c = block[f"{mname}+ekf"].get("counts") or {}
        if c.get("given"):
            consistency[mname] = c["within_95"][0] / max(c["given"][0], 1)
    return {"sequence": name, "seed": seed, "pairs": int(target.shape[0]), "wall_s": wall,
            "per_pair": pairs, "ate": ate, "within_95": consistency}  # fmt: skip


def _gmean(xs: list[float]) -> float:
    return float(np.exp(np.mean(np.log(np.maximum(xs, 1e-12)))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=4.0, help="seconds per test sequence")
    ap.add_argument("--weights", default=None, help="deepvio weights instead of the cache")
    ap.add_argument("--quick", action="store_true", help="two sequences, results beside")
    args = ap.parse_args(argv)
    method, source = learned_study.load_or_train("deepvio", weights=args.weights)
    methods = {"deepvio": method}
    recipe = learned_study.RECIPES[("deepvio", "small")]
    train_pairs = net_data.pairs(list(learned_study.TRAIN_SEQUENCES), duration=recipe.duration,
                                 resolution=recipe.resolution)  # fmt: skip
    mean_motion = np.mean(np.asarray(train_pairs.pose, np.float64), 0)
    tests = [(n, s) for s in (0, 1) for n in learned_study.TEST_SEQUENCES]
    if args.quick:
        tests = [tests[0], tests[len(tests) // 2]]
    rows = []
    for name, seed in tests:
        r = one_sequence(name, seed, args.duration, methods, mean_motion)
        rows.append(r)
        pp, ate = r["per_pair"], r["ate"]
        print(f"{name} seed {seed}: per pair t/r deepvio {pp['deepvio'][0]:.4f}/"
              f"{pp['deepvio'][1]:.4f}, mean motion {pp['mean_motion'][0]:.4f}/"
              f"{pp['mean_motion'][1]:.4f}, classical VO {pp['classical_vo'][0]:.4f}/"
              f"{pp['classical_vo'][1]:.4f}; ATE ins {ate['ins']:.3f}, ekf {ate['ekf']:.3f}, "
              f"deepvio {ate['deepvio']:.3f}, deepvio+ekf {ate['deepvio+ekf']:.3f}; "
              f"within 95% {r['within_95'].get('deepvio', float('nan')):.2f}", flush=True)
    keys = list(rows[0]["per_pair"])
    per_pair = {k: [float(np.mean([r["per_pair"][k][i] for r in rows])) for i in (0, 1)]
                for k in keys}  # fmt: skip
    methods_ate = [m for m in rows[0]["ate"] if rows[0]["ate"][m] is not None]
    ate_gmean = {m: _gmean([r["ate"][m] for r in rows]) for m in methods_ate}
    beats_ins = all(r["ate"]["deepvio+ekf"] < r["ate"]["ins"] for r in rows)
    within = [r["within_95"]["deepvio"] for r in rows if "deepvio" in r["within_95"]]
    summary = {
        "per_pair_mean_t_r": per_pair,
        "ate_geometric_mean": ate_gmean,
        "deepvio_beats_mean_motion": bool(per_pair["deepvio"][0] < per_pair["mean_motion"][0]
                                          and per_pair["deepvio"][1] < per_pair["mean_motion"][1]),
        "deepvio_ekf_beats_ins_everywhere": beats_ins,
        "within_95_mean": float(np.mean(within)) if within else None,
    }  # fmt: skip
    print("\nmean over the test sequences, per pair t (m) / r (rad):")
    for k, (t, r) in per_pair.items():
        print(f"  {k:22s} {t:.5f} / {r:.5f}")
    print("ATE RMSE, geometric mean over the sequences (m):")
    for k, v in ate_gmean.items():
        print(f"  {k:22s} {v:.4f}")
    print(json.dumps({k: v for k, v in summary.items() if not isinstance(v, dict)}))
    out = {
        "machine": machine(), "quick": args.quick, "weights": source,
        "duration_s": args.duration, "summary": summary, "sequences": rows,
        "command": "python benchmarks/learned.py" + (" --quick" if args.quick else ""),
    }  # fmt: skip
    print(f"wrote {write_results('learned', out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

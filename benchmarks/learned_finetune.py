"""Fine-tuning a learned method's heads through the EKF, against its per-pair training (issue 17
item 4).

Takes the cached (or `--weights`) DeepVIO of `msjax run --method deepvio`, fine-tunes its motion
and covariance heads by the EKF's trajectory error (`msjax.studies.learned.fine_tune`: Adam on
the mean log ATE of the EKF fed with the heads' motions, through `graph.fuse`) on trajectory 3
of every class (its calibration trajectory, which the network did not train on), and compares
the EKF ATE of the per-pair-trained and the fine-tuned heads with the same filter on the
held-out trajectory 4, all 8 classes, world seeds 0 and 1 (geometric mean). Sequences are
rendered at the network's resolution (96x72; the IMU and the filter are the same as at 640x480).

    python benchmarks/learned_finetune.py [--steps 40] [--lr 1e-3] [--weights FILE]

Writes `benchmarks/results/learned_finetune.json`.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import machine, write_results  # noqa: E402

from msjax.studies import learned as learned_study  # noqa: E402
from msjax.vio import learned  # noqa: E402


def _gmean(x) -> float:
    return float(np.exp(np.mean(np.log(np.asarray(x)))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weights", default=None)
    args = ap.parse_args(argv)
    method, source = learned_study.load_or_train("deepvio", weights=args.weights)
    params = learned_study._params()
    scale = float(method.model.output_scale)
    t0 = time.perf_counter()
    train = learned_study.filter_runs(method, learned_study.CALIBRATION_SEQUENCES)
    tuned, history = learned_study.fine_tune(method, train, steps=args.steps,
                                             learning_rate=args.lr)  # fmt: skip
    seconds = time.perf_counter() - t0

    def heads(m):
        return learned.Heads(*(jnp.asarray(x, jnp.float64) for x in learned.heads(m)))

    out = {"training": {"sequences": list(train.names), "steps": args.steps, "lr": args.lr,
                        "log_ate_first": history[0], "log_ate_best": min(history),
                        "seconds": seconds, "history": history}}  # fmt: skip
    per_pair, fine = [], []
    for seed in (0, 1):
        runs = learned_study.filter_runs(method, learned_study.TEST_SEQUENCES, seed=seed)
        a = np.asarray(learned_study.filter_ate(heads(method), runs, scale, params))
        b = np.asarray(learned_study.filter_ate(heads(tuned), runs, scale, params))
        per_pair += a.tolist()
        fine += b.tolist()
        out[f"seed{seed}"] = {"sequences": list(runs.names), "per_pair_ate": a.tolist(),
                              "fine_tuned_ate": b.tolist()}  # fmt: skip
        print(f"seed {seed}: EKF ATE geometric mean, per-pair heads {_gmean(a):.4f} m, "
              f"fine-tuned {_gmean(b):.4f} m", flush=True)
    out["held_out_gmean"] = {"per_pair": _gmean(per_pair), "fine_tuned": _gmean(fine)}
    out["fine_tuning_lowers_held_out_ate"] = bool(_gmean(fine) < _gmean(per_pair))
    print(f"training (trajectory 3): ATE geometric mean {np.exp(history[0]):.4f} -> "
          f"{np.exp(min(history)):.4f} m in {seconds:.0f} s")
    print(f"held out (trajectory 4, seeds 0 and 1): {_gmean(per_pair):.4f} -> {_gmean(fine):.4f} m")
    out["machine"] = machine()
    out["weights"] = source
    print(f"wrote {write_results('learned_finetune', out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

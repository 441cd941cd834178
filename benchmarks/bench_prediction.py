"""A plan's predicted covariance against the covariance calibrate reports, over many seeds (issue 9's
Must-show "to 1 %").

    python benchmarks/bench_prediction.py [--seeds 400] [--poses 24]

ReelAx8 (data/reelax8.toml), one plan per method (24 poses, 1,000 candidates, plan seed 4), then per
seed s data measured at the plan's poses on the robot with the sensors' noise and calibrate from
offsets ±5 cm off (design_study.reported_covariances, default_rng(s)). Per method: the per-seed gap
max_j |σ_j reported / σ_j predicted − 1| (median and largest over seeds), the gap of the mean over
seeds of the reported σ and of the reported variance (max over parameters, with the largest standard
error of that mean), ‖mean C − C_pred‖_F / ‖C_pred‖_F, and how often the mean over a disjoint block of
5, 10, 20 and 40 seeds is within 1 % for every parameter.

Self-calibration linearises at its estimate, 1–5 cm from the plan's robot, so one seed's σ is off by
a first-order term in the estimate's error; if that term has zero mean, the mean over seeds
converges to the prediction. Baseline in the same run: ODR and WLS with tracker poses, where one
seed already matches (the estimate lands within a fraction of a millimetre of the truth).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from factorgraph_cal.paper.design_study import reported_covariances
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.design.plan import make_plan

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "data" / "reelax8.toml"
CASES = (("odr", False, "ODR (tracker)"), ("wls", False, "WLS (tracker poses)"), ("wls", True, "WLS self-calibration"),
         ("chi2", True, "χ² self-calibration"))
BLOCKS = (5, 10, 20, 40)


def summarise(plan, C: np.ndarray) -> dict:
    """The figures of one method from its per-seed reported covariances C (n, p, p)."""
    free = np.diag(plan.covariance) > 0
    pred_var = np.diag(plan.covariance)[free]
    var = np.einsum("kii->ki", C)[:, free]
    ratio = np.sqrt(var / pred_var)  # σ reported / σ predicted, per seed and parameter
    n = len(C)
    mean = ratio.mean(axis=0)
    se = ratio.std(axis=0, ddof=1) / np.sqrt(n)
    worst = int(np.argmax(np.abs(mean - 1)))
    names = [name for name, f in zip(plan.names, free) if f]
    blocks = {b: float(np.mean([np.abs(ratio[i:i + b].mean(axis=0) - 1).max() < 0.01 for i in range(0, n - b + 1, b)]))
              for b in BLOCKS if b <= n}
    return {"seed_gap_median": float(np.median(np.abs(ratio - 1).max(axis=1))), "seed_gap_max": float(np.abs(ratio - 1).max()),
            "mean_sigma_gap": float(np.abs(mean - 1).max()), "mean_sigma_worst": names[worst], "mean_sigma_signed": float(mean[worst] - 1),
            "mean_sigma_se": float(se.max()), "mean_sigma_average": float(mean.mean() - 1),
            "mean_sigma_average_se": float(ratio.mean(axis=1).std(ddof=1) / np.sqrt(n)),
            "mean_var_gap": float(np.abs(var.mean(axis=0) / pred_var - 1).max()),
            "frobenius": float(np.linalg.norm(C.mean(axis=0) - plan.covariance) / np.linalg.norm(plan.covariance)), "blocks": blocks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=400)
    ap.add_argument("--poses", type=int, default=24)
    args = ap.parse_args()
    truth = load_robot(ROBOT)
    rows = []
    for method, self_calibration, label in CASES:
        t0 = time.perf_counter()
        plan = make_plan(truth, args.poses, method, self_calibration, candidates=1000, seed=4, draws=0)
        C = reported_covariances(truth, plan, range(args.seeds))
        s = summarise(plan, C)
        rows.append((label, s, time.perf_counter() - t0))
        print(label, s, f"{rows[-1][2]:.0f} s", flush=True)
    lines = ["| method | per-seed gap: median | largest | mean σ over seeds: gap (parameter, signed) | its s.e. | mean of all σ ratios − 1 (s.e.) "
             "| mean variance: gap | ‖mean C − C_pred‖/‖C_pred‖ | " + " | ".join(f"blocks of {b} within 1 %" for b in BLOCKS) + " |",
             "|" + "---|" * (8 + len(BLOCKS))]
    for label, s, _ in rows:
        lines.append(f"| {label} | {s['seed_gap_median']:.2%} | {s['seed_gap_max']:.2%} | {s['mean_sigma_gap']:.2%} ({s['mean_sigma_worst']}, "
                     f"{s['mean_sigma_signed']:+.2%}) | {s['mean_sigma_se']:.2%} | {s['mean_sigma_average']:+.3%} ({s['mean_sigma_average_se']:.3%}) | {s['mean_var_gap']:.2%} | "
                     f"{s['frobenius']:.2%} | " + " | ".join(f"{s['blocks'].get(b, float('nan')):.0%}" for b in BLOCKS) + " |")
    body = (f"ReelAx8, one plan of {args.poses} poses per method (1,000 candidates, plan seed 4); {args.seeds} seeds of data at its poses "
            "(sensor noise, offsets ±5 cm off, calibrate --robust none). Gaps are max over the free parameters of |reported / predicted − 1|; "
            "s.e.: the largest standard error of a parameter's mean σ ratio. Rows 1–2 are the baseline where one seed matches.\n\n"
            + "\n".join(lines))
    reading = ["", "Reading: one seed's gap is a first-order term in the estimate's error; over the seeds it averages out."]
    for label, s, _ in rows:
        reading.append(f"- {label}: the mean over {args.seeds} seeds is the prediction to {s['mean_sigma_gap']:.2%} for every parameter "
                       f"(largest s.e. {s['mean_sigma_se']:.2%}); the mean of all ratios is {s['mean_sigma_average']:+.3%} ± "
                       f"{s['mean_sigma_average_se']:.3%}, against a second-order term of order (median per-seed gap)² = "
                       f"{s['seed_gap_median'] ** 2:.3%}.")
    body += "\n" + "\n".join(reading)
    write_section("Plan prediction against calibrate over seeds (bench_prediction)", body)
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""calibrate's nonlinearity measure (nonlinearity.py) against certify's Monte Carlo coverage.

Datasets simulated from data/reelax8.toml like `make data` (--validation 10 --outliers 4), at 44 and
120 configurations, over several seeds; each calibrated by WLS and χ² self-calibration and ODR, then
certified. Per run: the figure (expected whitened second-order error² in the worst direction), the
predicted coverage of the worst group's 95 % ellipsoid, certify's coverage of every group, and
whether the measure's flag agrees with certify's coverage verdict.

    python bench_nonlinearity.py [--trials 50] [--seeds 1 2 3] [--configs 44 120]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from factorgraph_cal.report.certify import certify  # noqa: E402
from factorgraph_cal.files.io import load_robot  # noqa: E402
from factorgraph_cal.calibration.results import write_results  # noqa: E402
from factorgraph_cal.files.simulate import simulate  # noqa: E402
from factorgraph_cal.calibration.solve import calibrate  # noqa: E402

METHODS = (("wls", True), ("chi2", True), ("odr", False))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--configs", type=int, nargs="+", default=[44, 120])
    ap.add_argument("--methods", nargs="+", default=[f"{m}{'-self' if s else ''}" for m, s in METHODS])
    args = ap.parse_args()
    truth = load_robot(Path(__file__).resolve().parents[1] / "data" / "reelax8.toml")
    print(f"{'configs':>7s} {'seed':>4s} {'method':>9s} {'figure':>9s} {'group':>8s} {'predicted':>9s} "
          f"{'certify coverage (per group)':>34s}  flag  certify")
    rows = []
    for configs in args.configs:
        for seed in args.seeds:
            data = simulate(truth, configs=configs, validation=10, outliers=4, seed=seed)
            for label in args.methods:
                method, self_cal = label.removesuffix("-self"), label.endswith("-self")
                result = calibrate(data.nominal_robot, data.measurements, method=method, self_calibration=self_cal)
                n = result.nonlinearity
                with tempfile.TemporaryDirectory() as d:
                    write_results(result, d, data.measurements)
                    cert = certify(d, trials=args.trials, progress=False, seed=seed)
                cover = {g: v["coverage"] for g, v in cert.nees.items()}
                failed = any(not c.passed for c in cert.checks if c.name.startswith("95 % ellipsoid"))
                rows.append((configs, seed, label, n.figure, n.group, n.worst_group.coverage, cover, n.flagged, failed))
                print(f"{configs:7d} {seed:4d} {label:>9s} {n.figure:9.3g} {n.group:>8s} {100 * n.worst_group.coverage:8.1f}% "
                      f"{', '.join(f'{g} {100 * c:.0f}%' for g, c in cover.items()):>34s}  {'yes' if n.flagged else 'no ':3s}   "
                      f"{'FAIL' if failed else 'pass'}", flush=True)
    agree = sum(r[7] == r[8] for r in rows)
    print(f"\nflag agrees with certify's coverage verdict in {agree} of {len(rows)} runs ({args.trials} trials each)")
    for flag in (True, False):  # certify's coverage of the worst group, pooled over the runs flagged (not flagged)
        runs = [r for r in rows if r[7] is flag]
        if runs:
            pooled = np.mean([r[6][r[4]] for r in runs])
            print(f"{'flagged' if flag else 'not flagged'}: {len(runs)} runs, figures {min(r[3] for r in runs):.3g}–"
                  f"{max(r[3] for r in runs):.3g}, certify's pooled coverage {100 * pooled:.1f} % of {len(runs) * args.trials} trials")
    predicted = np.array([r[5] for r in rows])
    measured = np.array([r[6][r[4]] for r in rows])
    print(f"predicted − certify coverage of the worst group: mean {100 * np.mean(predicted - measured):+.1f} points, "
          f"rms {100 * np.sqrt(np.mean((predicted - measured) ** 2)):.1f} (binomial σ at 95 %: "
          f"{100 * np.sqrt(0.0475 / args.trials):.1f})")


if __name__ == "__main__":
    main()

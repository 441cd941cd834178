"""Monte Carlo on Dask: certify's trials in process and on a local cluster of 1 and 2 workers, and
the cluster's overhead per trial against in-process calls.

    python benchmarks/bench_trials.py [--trials 200]
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path

from factorgraph_cal.report.certify import certify
from factorgraph_cal.calibration.trials import run_trials

from results import median_time, write_section

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "reelax8"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--light", type=int, default=2000, help="trivial trials for the per-trial overhead")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([sys.executable, "-m", "factorgraph_cal.cli", "calibrate", str(DATA / "robot.toml"),
                        str(DATA / "measurements.csv"), "--no-report", "--out", d], check=True, capture_output=True)
        t_in = median_time(lambda: certify(d, trials=args.trials, jobs=1, progress=False))[0]
        t_1 = median_time(lambda: run_cluster(d, args.trials, 1))[0]
        t_2 = median_time(lambda: run_cluster(d, args.trials, 2))[0]
    items = list(range(args.light))
    light_in = median_time(lambda: run_trials(math.factorial, items), 3)[0]
    light_2 = median_time(lambda: run_trials(math.factorial, items, jobs=2), 3)[0]
    empty_2 = median_time(lambda: run_trials(math.factorial, [1], jobs=2), 3)[0]
    per_trial = max(light_2 - empty_2, 0.0) / args.light - light_in / args.light
    body = f"""
`certify` of the bundled ODR calibration (44 identification configurations, 8 cables) with
{args.trials} Monte Carlo trials, each a simulation and a recalibration; the local cluster's start
included (one run each: the trials themselves are the repeats).

| where the trials run | wall time | speed-up against in process |
|---|---|---|
| in process (`--jobs 1`) | {t_in:.1f} s | 1.00× |
| local Dask cluster, 1 worker | {t_1:.1f} s | {t_in / t_1:.2f}× |
| local Dask cluster, 2 workers (`--jobs 2`) | {t_2:.1f} s | {t_in / t_2:.2f}× |

Cluster overhead: starting a local cluster of 2 workers and running one trivial task takes
{empty_2:.2f} s (median of 3); beyond that, each trivial trial costs {per_trial * 1e3:.2f} ms more on the
cluster than in process ({args.light} trials of `math.factorial`), against
{t_in / args.trials * 1e3:.0f} ms for one recalibration trial.
"""
    write_section("Monte Carlo on Dask (certify)", body)
    print(body)


def run_cluster(d, trials, jobs):
    """certify on a local cluster of exactly ``jobs`` workers (its start included), reached by its
    scheduler address as an existing cluster would be."""
    import logging

    from distributed import LocalCluster

    with LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1",
                      silence_logs=logging.ERROR) as cluster:
        return certify(d, trials=trials, progress=False, scheduler=cluster.scheduler_address)


if __name__ == "__main__":
    main()

"""Certification (`certify`): calibrate's nonlinearity flag against certify's Monte Carlo coverage, and
the trials in process against a local Dask cluster of 1 and 2 workers.

    python benchmarks/bench_certify.py [--trials 50] [--seeds 1 2 3] [--cluster-trials 100] [--smoke]

Agreement: datasets simulated like `make data` (44 configurations, 10 validation, 4 gross errors) over
seeds, calibrated by WLS and χ² self-calibration and ODR, then certified; per method, how often the flag
of `result.nonlinearity` (uncertainty/nonlinearity.py) says what certify's 95 % ellipsoid coverage checks
say, and the predicted coverage of the worst group against certify's. Dask: certify of the bundled ODR
calibration, the trials in process (the baseline) and on a fresh local cluster (its start included).
"""

from __future__ import annotations

import logging
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from factorgraph_cal.calibration.results import write_results
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.report.certify import certify
from results import median_time, section, smoke_parser, table

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "reelax8"
METHODS = {
    "WLS self-calibration": ("wls", True),
    "χ² self-calibration": ("chi2", True),
    "ODR": ("odr", False),
}


def agreement(seeds, trials, methods) -> str:
    truth = load_robot(ROOT / "data" / "reelax8.toml")
    runs = {label: [] for label in methods}
    for seed in seeds:
        data = simulate(truth, configs=44, validation=10, outliers=4, seed=seed)
        for label in methods:
            method, self_calibration = METHODS[label]
            result = calibrate(
                data.nominal_robot, data.measurements, method=method, self_calibration=self_calibration
            )
            n = result.nonlinearity
            with tempfile.TemporaryDirectory() as d:
                write_results(result, d, data.measurements)
                cert = certify(d, trials=trials, progress=False, seed=seed)
            failed = any(not c.passed for c in cert.checks if c.name.startswith("95 % ellipsoid"))
            runs[label].append(
                (
                    n.flagged == failed,
                    n.figure,
                    n.worst_group.coverage - cert.nees[n.group]["coverage"],
                    n.flagged,
                )
            )
            print(label, seed, runs[label][-1], file=sys.stderr, flush=True)
    rows = [
        [
            label,
            f"{sum(r[0] for r in v)}/{len(v)}",
            f"{sum(r[3] for r in v)}",
            f"{min(r[1] for r in v):.3g}–{max(r[1] for r in v):.3g}",
            f"{100 * np.mean([r[2] for r in v]):+.1f} points",
        ]
        for label, v in runs.items()
    ]
    return table(
        [
            "method",
            "flag agrees with certify",
            "runs flagged",
            "figure",
            "predicted − certify coverage, worst group",
        ],
        rows,
    )


def on_cluster(folder, trials, workers):
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        host="127.0.0.1",
        silence_logs=logging.ERROR,
    ) as cluster:
        return certify(folder, trials=trials, progress=False, scheduler=cluster.scheduler_address)


def cluster(trials, workers) -> str:
    with tempfile.TemporaryDirectory() as d:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "factorgraph_cal.cli",
                "calibrate",
                str(DATA / "robot.toml"),
                str(DATA / "measurements.csv"),
                "--no-report",
                "--out",
                d,
            ],
            check=True,
            capture_output=True,
        )
        t_in, cert = median_time(lambda: certify(d, trials=trials, jobs=1, progress=False))
        rows = [["in process (`--jobs 1`, baseline)", f"{t_in:.1f} s", "1.00×", ""]]
        for w in workers:
            t, c = median_time(lambda: on_cluster(d, trials, w))
            same = all(np.array_equal(cert.nees[g]["values"], c.nees[g]["values"]) for g in cert.nees)
            rows.append(
                [
                    f"local Dask cluster, {w} worker{'s' * (w > 1)}",
                    f"{t:.1f} s",
                    f"{t_in / t:.2f}×",
                    "yes" if same else "NO",
                ]
            )
    return table(["where the trials run", "wall time", "speed-up", "same NEES as in process"], rows)


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument(
        "--trials", type=int, default=50, help="certify's trials per calibration in the agreement table"
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--cluster-trials", type=int, default=100)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args(argv)
    methods = list(METHODS)
    if args.smoke:
        args.trials, args.seeds, args.cluster_trials, args.workers, methods = 3, [1], 3, [1], ["ODR"]
    body = f"""
Nonlinearity flag against certify, {len(args.seeds)} seeds ({", ".join(map(str, args.seeds))}), {args.trials} trials per certify
(binomial σ of a 95 % coverage: {100 * np.sqrt(0.0475 / args.trials):.1f} points):

{agreement(args.seeds, args.trials, methods)}

certify of the bundled ODR calibration, {args.cluster_trials} trials (one run each; the trials are the repeats):

{cluster(args.cluster_trials, args.workers)}
"""
    return section(
        "Certification: nonlinearity flag and Monte Carlo on Dask",
        __file__,
        argv if argv is not None else sys.argv[1:],
        body,
    )


if __name__ == "__main__":
    print(main())

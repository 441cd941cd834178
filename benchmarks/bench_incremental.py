"""Incremental calibration: iSAM2 update latency, and a stream against batch after every configuration.

    python benchmarks/bench_incremental.py [--sizes 100 1000 5000] [--compare 500]
    python benchmarks/bench_incremental.py --models [--sizes 100 1000]
    python benchmarks/bench_incremental.py --estimate [--sizes 100 500 2000] [--baseline-tree DIR] [--rounds 3]

--models: the update latency of sessions whose cable factors are CustomFactors inside GTSAM's C++
iSAM2 (pulleys of 3 cm; elastic steel cables EA 9·10⁴ N under a 10 kg platform with tau columns)
beside the ideal model's built-in factors, in the same run on the same poses.

--estimate: the CPU time of `IncrementalCalibration.estimate()` (what `stream` prints after every row, and
the service's GET /estimate) after each of the last 30 updates at each size, in a child process per
tree and size; with --baseline-tree, an earlier checkout (`git archive REV | tar -x -C DIR`) timed the
same way, the two alternating for --rounds rounds.

Latency: the wall time of `IncrementalCalibration.add` for one configuration (innovation test,
iSAM2 update, marginal σ of every parameter), median and p95 over the 50 updates that end at each
size. Stream against batch: the whole stream of N configurations against re-running batch
`calibrate` after every configuration on the same data; batch is timed at every 10th size and the
sum over all sizes is interpolated (trapezoid), as stated in the table.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.model.blas import one_blas_thread
from factorgraph_cal.session.incremental import IncrementalCalibration
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate

from results import write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"
WINDOW = 50


def dataset(n, seed=3):
    robot = replace(load_robot(ROBOT), platform_mass=None)
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=seed)
    return data.nominal_robot, data.measurements


def stream_times(robot, meas):
    session = IncrementalCalibration(robot, method="odr")
    times = []
    for k in range(len(meas)):
        t0 = time.perf_counter()
        session.add(meas.subset([k]))
        times.append(time.perf_counter() - t0)
    return np.array(times), session


def model_robots():
    """(name, robot) of the cable models compared by --models: ReelAx8 ideal, with pulleys, elastic."""
    base = load_robot(ROBOT)
    m = base.m
    ideal = replace(base, platform_mass=None)
    pulleys = replace(ideal, pulley_radius=np.full(m, 0.03), pulley_axis=np.tile([0.0, 0.0, 1.0], (m, 1)))
    elastic = replace(base, stiffness=np.full(m, 9e4), platform_mass=10.0,
                      uncertainty=replace(base.uncertainty, tension=1.0, stiffness=0.05))
    return [("ideal (eq 1, built-in factors)", ideal), ("pulleys, r = 3 cm", pulleys), ("elastic, EA 9·10⁴ N, 10 kg", elastic)]


def models(sizes):
    rows = []
    for name, truth in model_robots():
        data = simulate(truth, configs=max(sizes), validation=0, outliers=0, seed=3)
        times, _ = stream_times(data.nominal_robot, data.measurements)
        for n in sizes:
            w = times[n - WINDOW : n] * 1e3
            rows.append(f"| {name} | {n} | {np.median(w):.1f} ms | {np.percentile(w, 95):.1f} ms |")
            print(rows[-1], flush=True)
    body = f"""
ODR sessions, one configuration per update, default robust screening, the same simulated poses for
each model (seed 3); latency of `IncrementalCalibration.add` over the {WINDOW} updates that end at
each size. The pulley and elastic cable factors are one CustomFactor per configuration, run inside
GTSAM's C++ iSAM2 (each callback receives a copy of the Values: docs/gtsam.md); iSAM2
relinearises only the factors whose variables moved beyond the threshold, so this is what a session
pays.

| model | configurations | update latency, median | p95 |
|---|---|---|---|
{chr(10).join(rows)}
"""
    write_section("Incremental: update latency by cable model", body)
    print(body)


ESTIMATE_CHILD = r"""
import json, sys, time
from dataclasses import replace
import numpy as np
from factorgraph_cal.model.blas import one_blas_thread
from factorgraph_cal.session.incremental import IncrementalCalibration
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
n, tail = int(sys.argv[1]), int(sys.argv[2])
robot = replace(load_robot(sys.argv[3]), platform_mass=None)
data = simulate(robot, configs=n, validation=0, outliers=0, seed=3)
meas = data.measurements
session = IncrementalCalibration(data.nominal_robot, method="odr")
session.add(meas.subset(np.arange(n - tail)))
times = []
for k in range(n - tail, n):
    session.add(meas.subset([k]))
    t0 = time.process_time()
    session.estimate()
    times.append(time.process_time() - t0)
print(json.dumps(float(np.median(times))))
"""


def estimate_latency(sizes, baseline: Path | None, rounds: int, tail: int = 30):
    """Median CPU time of estimate() after each of the last ``tail`` updates, this tree and ``baseline``."""
    here = Path(__file__).resolve().parents[1]
    trees = [("this tree", here)] + ([("baseline", baseline.resolve())] if baseline else [])
    times = {(label, n): [] for label, _ in trees for n in sizes}
    for _ in range(rounds):
        for n in sizes:
            for label, tree in trees:
                env = dict(os.environ, PYTHONPATH=str(tree))
                out = subprocess.run([sys.executable, "-c", ESTIMATE_CHILD, str(n), str(tail), str(ROBOT)], env=env, cwd=tree,
                                     capture_output=True, text=True, check=True)
                times[(label, n)].append(json.loads(out.stdout.strip().splitlines()[-1]) * 1e3)
    rows = []
    for n in sizes:
        ours = times[("this tree", n)]
        cells = [f"{n}", ", ".join(f"{t:.2f}" for t in ours) + " ms"]
        if baseline:
            base = times[("baseline", n)]
            cells += [", ".join(f"{t:.2f}" for t in base) + " ms", f"{np.median(ours) / np.median(base):.2f}×"]
        rows.append("| " + " | ".join(cells) + " |")
        print(rows[-1], flush=True)
    head = "| configurations | this tree, per round | baseline, per round | ratio of medians |\n|---|---|---|---|" if baseline else \
        "| configurations | this tree, per round |\n|---|---|"
    command = "python benchmarks/bench_incremental.py --estimate --sizes " + " ".join(map(str, sizes)) + \
        (f" --baseline-tree {baseline} --rounds {rounds}" if baseline else f" --rounds {rounds}")
    body = f"""
Made by `{command}`.

ODR sessions on simulated ReelAx8 data (seed 3, no outliers), default robust screening: the CPU time of
`IncrementalCalibration.estimate()` after each of the last {tail} updates at each size, median per round
(a child process per tree, size and round; the trees alternate). The estimate holds the marginal σ of
every parameter, the prior warnings and, since the seventh session, the check that the data still
determine every parameter at the estimate (session_estimate.undetermined: the rank of the inverted joint
covariance, confirmed on the information only when that finds a direction unobserved).

{head}
{chr(10).join(rows)}
"""
    write_section("Incremental: the estimate's latency after an update", body)
    print(body)


def main():
    one_blas_thread()  # for the process, as `stream` and the service do
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=None)
    ap.add_argument("--compare", type=int, default=500)
    ap.add_argument("--models", action="store_true", help="latency of pulley and elastic sessions beside the ideal model")
    ap.add_argument("--estimate", action="store_true", help="only the latency of estimate() after an update (see the module docstring)")
    ap.add_argument("--baseline-tree", type=Path, help="with --estimate: an earlier checkout timed beside this one")
    ap.add_argument("--rounds", type=int, default=3, help="with --estimate: alternations of the trees")
    args = ap.parse_args()
    if args.estimate:
        return estimate_latency(args.sizes or [100, 500, 2000], args.baseline_tree, args.rounds)
    if args.models:
        return models(args.sizes or [100, 1000])
    args.sizes = args.sizes or [100, 1000, 5000]
    robot, meas = dataset(max(args.sizes))
    times, session = stream_times(robot, meas)
    rows = []
    for n in args.sizes:
        w = times[n - WINDOW : n] * 1e3
        rows.append(f"| {n} | {np.median(w):.1f} ms | {np.percentile(w, 95):.1f} ms |")
        print(rows[-1], flush=True)
    robot_c, meas_c = dataset(args.compare, seed=4)
    t0 = time.perf_counter()
    stream_c, _ = stream_times(robot_c, meas_c)
    stream_total = time.perf_counter() - t0
    sizes = list(range(10, args.compare + 1, 10))
    batch = []
    for n in sizes:
        t0 = time.perf_counter()
        calibrate(robot_c, meas_c.subset(np.arange(n)), method="odr")
        batch.append(time.perf_counter() - t0)
    every = np.arange(1, args.compare + 1)
    batch_total = float(np.interp(every, sizes, batch, left=batch[0]).sum())
    body = f"""
ODR sessions on simulated ReelAx8 data (no outliers), one configuration per update, default robust
screening; streaming iSAM2 with relinearisation threshold 1e-3 and skip 1 (the exact estimate, equal
to batch to 1e-6 m, comes from `refine()` at the end of a stream or on GET /estimate).

| configurations | update latency, median | p95 |
|---|---|---|
{chr(10).join(rows)}

Stream of {args.compare} configurations: {stream_total:.2f} s. Batch `calibrate` after every configuration on
the same data: {batch_total:.1f} s (timed at every 10th size, {len(sizes)} solves, summed over all {args.compare}
sizes by linear interpolation). Ratio: {batch_total / stream_total:.0f}× (target: at least 20×; p95 at 1000
configurations under 50 ms).
"""
    write_section("Incremental: iSAM2 update latency and stream against batch", body)
    print(body)


if __name__ == "__main__":
    main()

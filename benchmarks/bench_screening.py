"""The default robust path with and without its least-squares check (pipeline.least_squares_first):
the same answers, and how much faster (issue 13 §1, default path).

    python benchmarks/bench_screening.py [--seeds 20] [--only TEXT]

Per case and seed, `calibrate(...)` with its defaults (Welsch screening) twice on the same data:
as it is, and with least_squares_first switched off (the baseline: the screening as it was, every
fit runs the Huber warm-up and the Welsch solve). Counted: seeds whose outliers are the same
configurations in both, seeds whose outliers are exactly the planted gross errors, the largest
difference between the two estimates in units of their σ, and the median CPU-time ratio.
"""
from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import factorgraph_cal.calibration.pipeline as pipeline
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
CASES = [  # (label, robot file, calibrate keywords, simulate keywords)
    ("ReelAx8 ODR, 44 configurations, no gross error", "reelax8.toml", dict(method="odr"), dict(outliers=0)),
    ("ReelAx8 ODR, 44 configurations, 4 gross errors", "reelax8.toml", dict(method="odr"), dict(outliers=4)),
    ("ReelAx8 WLS (tracker poses held), 44, 4 gross errors", "reelax8.toml", dict(method="wls"), dict(outliers=4)),
    ("ReelAx8 WLS self-calibration, 44, no gross error", "reelax8.toml", dict(method="wls", self_calibration=True), dict(outliers=0)),
    ("ReelAx8 χ² self-calibration, 44, 4 gross errors", "reelax8.toml", dict(method="chi2", self_calibration=True), dict(outliers=4)),
    ("ReelAx8 ODR, 500 configurations, no gross error", "reelax8.toml", dict(method="odr"), dict(configs=500, validation=0, outliers=0)),
    ("ReelAx8 ODR, 500 configurations, 4 gross errors", "reelax8.toml", dict(method="odr"), dict(configs=500, validation=0, outliers=4)),
    # cable models whose configuration is one m-dimensional factor (the shifted Welsch, and the Huber
    # warm-up tuned by t(m)/t(1)): the screening must find the same planted errors
    ("ReelAx8 with 3 cm pulleys, ODR, 44, 4 gross errors", "reelax8.toml+pulleys", dict(method="odr"), dict(outliers=4)),
    ("ReelAx8 with 3 cm pulleys, χ² self-calibration, 44, 4 gross errors", "reelax8.toml+pulleys",
     dict(method="chi2", self_calibration=True), dict(outliers=4)),
    ("ReelAx8 elastic (EA 9·10⁴ N, 10 kg), WLS, 44, 4 gross errors", "reelax8.toml+elastic", dict(method="wls"), dict(outliers=4)),
]


def case_robot(name: str):
    """The case's robot: a bundled file, with '+pulleys' 3 cm swivelling pulleys on every cable
    (axis +z), with '+elastic' steel cables EA 9·10⁴ N under a 10 kg platform, tensions measured
    with σ 1 N; otherwise the platform mass is dropped."""
    file, _, model = name.partition("+")
    robot = load_robot(ROOT / "data" / file)
    m = robot.m
    if model == "elastic":
        return replace(robot, stiffness=np.full(m, 9e4), platform_mass=10.0, uncertainty=replace(robot.uncertainty, tension=1.0))
    robot = replace(robot, platform_mass=None)
    if model == "pulleys":
        return replace(robot, pulley_radius=np.full(m, 0.03), pulley_axis=np.tile([0.0, 0.0, 1.0], (m, 1)))
    return robot


def run(robot, data, keywords, check: bool):
    original = pipeline.least_squares_first
    if not check:
        pipeline.least_squares_first = lambda *args, **kwargs: None  # the screening as it was: always screen
    try:
        t = time.process_time()
        result = calibrate(data.nominal_robot, data.measurements, **keywords)
        return result, time.process_time() - t
    finally:
        pipeline.least_squares_first = original


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--only", default=None, help="run only the cases whose label contains this text")
    args = ap.parse_args()
    rows = []
    for label, name, keywords, sim in CASES:
        if args.only and args.only not in label:
            continue
        robot = case_robot(name)
        same, planted_new, planted_old, worst, ratios, skipped = 0, 0, 0, 0.0, [], 0
        for seed in range(args.seeds):
            data = simulate(robot, seed=seed, **sim)
            new, t_new = run(robot, data, keywords, True)
            old, t_old = run(robot, data, keywords, False)
            flags_new = {o.config for o in new.diagnostics.outliers}
            flags_old = {o.config for o in old.diagnostics.outliers}
            planted = {o["config"] for o in data.outliers}
            same += flags_new == flags_old
            planted_new += flags_new == planted
            planted_old += flags_old == planted
            skipped += not any(s.name.startswith("robust") for s in new.diagnostics.stages)
            x_new = np.concatenate([new.robot.anchors.ravel(), new.robot.offsets])
            x_old = np.concatenate([old.robot.anchors.ravel(), old.robot.offsets])
            sig = np.where(new.sigmas > 0, new.sigmas, np.inf)
            worst = max(worst, float(np.max(np.abs(x_new - x_old) / sig)))
            ratios.append(t_new / t_old)
        n = args.seeds
        rows.append(f"| {label} | {same}/{n} | {planted_new}/{n} | {planted_old}/{n} | {worst:.1e} | {skipped}/{n} | "
                    f"{statistics.median(ratios):.2f}× |")
        print(rows[-1], flush=True)
    body = f"""
`calibrate(...)` with its default robust screening, as it is and with pipeline.least_squares_first
switched off (the baseline, same run, same data: every fit screened by the Huber warm-up and the
Welsch solve), seeds 0…{args.seeds - 1} of `simulate` (ReelAx8, platform mass dropped, other
settings as listed; the pulley and elastic robots as case_robot builds them). *Same outliers*: seeds whose kept-out configurations are the same in both;
*planted*: seeds whose kept-out configurations are exactly the planted gross errors; *largest
difference*: max over seeds and parameters of |new − baseline| / σ; *screening skipped*: seeds where
least squares on all the data passed the check and no robust solve ran; CPU time ratio new /
baseline (median over seeds, whole `calibrate`).

| case | same outliers | planted (new) | planted (baseline) | largest difference (σ) | screening skipped | CPU time, new / baseline |
|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
    title = "Robust screening: least-squares check first (issue 13 §1)"
    write_section(title + (f", cases with “{args.only}”" if args.only else ""), body)
    print(body)


if __name__ == "__main__":
    main()

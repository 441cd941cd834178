"""Elastic cables: calibration with the elastic model against the ideal model, same run.

    python benchmarks/bench_elastic.py [--sizes 60 500] [--stiffness 9e4] [--mass 10] [--repeats 3]

The ReelAx8-like robot of data/reelax8.toml with a platform of --mass kg (tension_max raised to
3000 N), simulated once with inextensible cables (ideal model: eq 1, GTSAM's built-in C++ factor
inside its C++ LM) and once with cables of axial stiffness EA = --stiffness N (elastic model: one
cable-model CustomFactor per configuration with the measured tensions, σ per cable from the
tension noise; Python drives LM and evaluates those factors in one vectorised batch, see
graph/lm.py and factors/pulley.py). Both on the same poses, tensions from the tension distribution
measured with σ_τ = 1 N (tau columns). Each is calibrated with `calibrate`'s defaults (ODR, Welsch
screening, Marginals covariance, validation): the path a user takes. A third column: the elastic
model with its factors evaluated through their callbacks (Python LM, no batch), for one LM run from
nominal, to show what the batch buys.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.measurements import IDENTIFICATION
from factorgraph_cal.graph.lm import levenberg_marquardt, pulley_batch
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate

from results import median_time, write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[60, 500])
    ap.add_argument("--stiffness", type=float, default=9e4)
    ap.add_argument("--mass", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    base = load_robot(ROBOT)
    ideal = replace(base, platform_mass=args.mass, tension_max=3000.0, uncertainty=replace(base.uncertainty, tension=1.0))
    elastic = replace(ideal, stiffness=np.full(ideal.m, args.stiffness))
    rows = []
    for n in args.sizes:
        data = {name: simulate(robot, configs=n + 10, validation=10, outliers=0, seed=11) for name, robot in (("ideal", ideal), ("elastic", elastic))}
        nominal = {"ideal": data["ideal"].nominal_robot, "elastic": data["elastic"].nominal_robot.with_parameters(stiffness=elastic.stiffness)}
        t, chi2 = {}, {}
        for name, d in data.items():
            t[name], res = median_time(lambda: calibrate(nominal[name], d.measurements), args.repeats)
            t[name + "_stages"] = "+".join(str(s.iterations) for s in res.diagnostics.stages)
            chi2[name] = f"{res.diagnostics.chi2:.0f}/{res.diagnostics.dof}"
            assert not res.warnings, res.warnings
        d = data["elastic"]
        problem = Problem(nominal["elastic"], d.measurements.of_set(IDENTIFICATION), "odr")
        ident = problem.measurements
        values = initial_values(problem, (ident.tracker_positions, ident.tracker_rotations))
        cg = build_graph(problem, values)
        batch = pulley_batch(problem, cg)
        t_py, s_py = median_time(lambda: levenberg_marquardt(cg.graph, values, 200, backend="python"), 1)
        t_batch, s_batch = median_time(lambda: levenberg_marquardt(cg.graph, values, 200, backend="python", batch=batch), 1)
        rows.append(f"| {n} | {t['ideal']:.2f} s ({t['ideal_stages']}; χ² {chi2['ideal']}) | {t['elastic']:.2f} s ({t['elastic_stages']}; "
                    f"χ² {chi2['elastic']}) | **{t['elastic'] / t['ideal']:.2f}×** | {t_py:.2f} s ({s_py.iterations} it.) | "
                    f"{t_batch:.2f} s ({s_batch.iterations} it.) |")
        print(rows[-1], flush=True)
    body = f"""
ReelAx8-like robot, {args.mass:g} kg platform, ODR calibration with `calibrate`'s defaults (Welsch screening,
final least squares, Marginals, 10 validation configurations), no outliers, seed 11. Ideal: inextensible
cables, eq 1 in GTSAM's built-in factor and C++ LM. Elastic: EA = {args.stiffness:g} N on every cable,
measured tensions (σ_τ = 1 N), the cable-model factor per configuration, Python-driven LM with the
batch. Median of {args.repeats} runs; LM iterations per stage and the final χ²/dof in brackets. Last two
columns: one least-squares LM run on the elastic graph from nominal, the Python-driven LM calling the
callbacks and with the vectorised batch (what `calibrate` uses).

| configurations | ideal model | elastic model | ratio (target ≤ 3×) | elastic, Python LM, callbacks | elastic, Python LM, batched |
|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
    write_section("Elastic cables: calibration against the ideal model", body)
    print(body)


if __name__ == "__main__":
    main()

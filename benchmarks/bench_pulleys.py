"""Swivelling pulleys: calibration and FK with the pulley model against the ideal model, same run.

    python benchmarks/bench_pulleys.py [--sizes 60 500] [--radius 0.05] [--repeats 3] [--poses 10000]

The ReelAx8-like robot of data/reelax8.toml, once as it is (ideal model: eq 1, the built-in C++
factor inside GTSAM's LM) and once with a swivelling pulley of radius --radius on every cable
(pulley model: one CustomFactor per configuration; Python drives LM and evaluates those factors
in one vectorised batch, see graph/lm.py and factors/pulley.py).
Each is simulated on the same poses and calibrated with `calibrate`'s defaults (ODR, Welsch
screening, Marginals covariance, validation): the path a user takes. The C++ LM on the pulley graph
(what the O(N²) CustomFactor cost would give) is timed beside it, for one LM run from nominal.
FK: --poses exact cable lengths solved together, with and without pulleys.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.graph.lm import pulley_batch
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.kinematics import forward_kinematics
from factorgraph_cal.model.measurements import IDENTIFICATION
from factorgraph_cal.model.robot import unwound_lengths
from factorgraph_cal.files.simulate import random_poses, simulate
from factorgraph_cal.graph.lm import levenberg_marquardt
from factorgraph_cal.calibration.solve import calibrate

from results import median_time, write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"


def with_pulleys(robot, radius):
    """A pulley on every cable: upper cables enter running up their post, lower ones running down."""
    axes = np.where(robot.anchors[:, 2:] > robot.anchors[:, 2].mean(), [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])
    return replace(robot, pulley_radius=np.full(robot.m, radius), pulley_axis=axes)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[60, 500])
    ap.add_argument("--radius", type=float, default=0.05)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--poses", type=int, default=10_000)
    args = ap.parse_args()
    ideal = replace(load_robot(ROBOT), platform_mass=None)  # skip the feasibility LP in simulate: it is not what is timed
    pulley = with_pulleys(ideal, args.radius)
    rows = []
    for n in args.sizes:
        data = {name: simulate(robot, configs=n + 10, validation=10, outliers=0, seed=11) for name, robot in (("ideal", ideal), ("pulley", pulley))}
        t = {}
        for name, d in data.items():
            t[name], res = median_time(lambda: calibrate(d.nominal_robot, d.measurements), args.repeats)
            t[name + "_stages"] = "+".join(str(s.iterations) for s in res.diagnostics.stages)
        d = data["pulley"]
        problem = Problem(d.nominal_robot, d.measurements.of_set(IDENTIFICATION), "odr")
        ident = problem.measurements
        values = initial_values(problem, (ident.tracker_positions, ident.tracker_rotations))
        cg = build_graph(problem, values)
        graph, batch = cg.graph, pulley_batch(problem, cg)
        t_cpp, s_cpp = median_time(lambda: levenberg_marquardt(graph, values, 200), 1)
        t_py, s_py = median_time(lambda: levenberg_marquardt(graph, values, 200, backend="python"), 1)
        t_batch, s_batch = median_time(lambda: levenberg_marquardt(graph, values, 200, backend="python", batch=batch), 1)
        rows.append(f"| {n} | {t['ideal']:.2f} s ({t['ideal_stages']}) | {t['pulley']:.2f} s ({t['pulley_stages']}) | "
                    f"**{t['pulley'] / t['ideal']:.2f}×** | {t_cpp:.2f} s ({s_cpp.iterations} it.) | {t_py:.2f} s ({s_py.iterations} it.) | "
                    f"{t_batch:.2f} s ({s_batch.iterations} it.) |")
        print(rows[-1], flush=True)
    fk_rows = []
    for name, robot in (("ideal", ideal), ("pulley", pulley)):
        P, R = random_poses(robot, args.poses, np.random.default_rng(1))
        rho = unwound_lengths(robot, P, R)
        wall, fk = median_time(lambda: forward_kinematics(robot, rho), args.repeats)
        fk_rows.append(f"| {name} | {wall:.2f} s | {np.abs(fk.positions - P).max():.1e} m | {int(fk.converged.sum())}/{args.poses} |")
        print(fk_rows[-1], flush=True)
    body = f"""
ReelAx8-like robot, ODR calibration with `calibrate`'s defaults (Welsch screening, final least
squares, Marginals, 10 validation configurations), no outliers, seed 11; pulleys of radius
{args.radius * 100:g} cm on every cable. Median of {args.repeats} runs; LM iterations per stage in brackets (a fourth stage:
the screening flagged a configuration that the innovation test then put back, and the least squares ran again).
Last three columns: one least-squares LM run on the pulley graph from nominal: GTSAM's C++ LM
(each CustomFactor callback gets a copy of the whole Values: O(N²)), the Python-driven LM calling
the callbacks, and the Python-driven LM with the pulley factors evaluated in one vectorised batch
(what `calibrate` uses; same tolerances).

| configurations | ideal model | pulley model | ratio (target ≤ 3×) | pulley graph, C++ LM | Python LM, callbacks | Python LM, batched |
|---|---|---|---|---|---|---|
{chr(10).join(rows)}

FK of {args.poses} exact poses solved together (±0.30 m, ±5°), median of {args.repeats} runs (target with pulleys: under 5 s):

| model | wall time | largest position error | converged |
|---|---|---|---|
{chr(10).join(fk_rows)}
"""
    write_section("Pulleys: calibration and FK against the ideal model", body)
    print(body)


if __name__ == "__main__":
    main()

"""Laser-tracker target points: calibrate's time with points against pose columns, same run.

    python benchmarks/bench_targets.py [--sizes 44 200 500] [--repeats 3]

ReelAx8 (data/reelax8.toml, platform mass dropped so that simulate skips its feasibility LP, which is
not what is timed), simulated on the same poses per size with `simulate(points=True, tracker_frame
offset 5 mm, 2 mrad)`, and calibrated with `calibrate`'s defaults (ODR, Welsch screening, Marginals
covariance): the path a user takes.
- baseline: pose columns only (a PriorFactorPose3 per configuration), results in the tracker's frame;
- points: target points only, 1–3 per configuration, targets known (GTSAM's built-in
  KnownLandmarkFactorPose3 per seen target, in C++);
- points, frame estimated: the same with --tracker-frame estimate tied by the nominal anchors'
  priors (m CustomFactors W a_i − a_i0) and the base-frame covariance;
- points, targets estimated: --estimate anchors,offsets,targets (one CustomFactor per configuration,
  which GTSAM's C++ LM calls with a copy of the whole Values: O(N²), docs/gtsam.md; `calibrate`
  drives LM from Python for it, graph/lm.py). Below the table, one least-squares LM run on that
  graph from the same start, Python-driven against GTSAM's C++ optimizer, in the same run.

The points' extra time is in the Welsch screening stage (the middle number of the last column):
GTSAM's robust LM reweights the cable factors at every iteration and, with points only, converges
linearly in the weakly determined anchor directions (cost change falling by ×0.72 per iteration at
200 configurations, λ at its floor), 36–107 iterations to the 1e-10 tolerance against 11–13 with
pose columns; the least-squares stages take 3–5 in both. FK_LS is not run for configurations with
points (their start is put on the points), which took 60 % of the time before.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.graph.lm import levenberg_marquardt
from factorgraph_cal.calibration.tracker_frame import start_poses
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate

from results import median_time, write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[44, 200, 500])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    robot = load_robot(ROBOT)
    robot = replace(robot, platform_mass=None, uncertainty=replace(robot.uncertainty, target=1e-3))
    rows, lm_rows = [], []
    for n in args.sizes:
        data = simulate(robot, configs=n, validation=0, outliers=0, seed=5, points=True, frame_offset=(0.005, 0.002))
        meas = data.measurements
        poses = replace(meas, target_points=None)
        points = replace(meas, tracker_positions=np.full_like(meas.tracker_positions, np.nan),
                         tracker_rotations=np.full_like(meas.tracker_rotations, np.nan))
        cases = [("pose columns (baseline)", poses, {}), ("points, targets known", points, {}),
                 ("points, frame estimated", points, {"tracker_frame": "estimate"}),
                 ("points, targets estimated", points, {"estimate": ("anchors", "offsets", "targets")})]
        base = None
        for name, m, kw in cases:
            t, res = median_time(lambda: calibrate(data.nominal_robot, m, **kw), args.repeats)
            base = base or t
            rows.append(f"| {n} | {name} | {t:.2f} s | {t / base:.2f}× | {'+'.join(str(s.iterations) for s in res.diagnostics.stages)} |")
            print(rows[-1], flush=True)
        problem = Problem(data.nominal_robot, points, "odr", estimate_targets=True)
        values = initial_values(problem, start_poses(problem, [])[3:])
        graph = build_graph(problem, values).graph
        t_py, st_py = median_time(lambda: levenberg_marquardt(graph, values, 200, backend="python"), args.repeats)
        t_cpp, st_cpp = median_time(lambda: levenberg_marquardt(graph, values, 200), args.repeats)
        lm_rows.append(f"| {n} | {t_py:.2f} s ({st_py.iterations} it.) | {t_cpp:.2f} s ({st_cpp.iterations} it.) | {t_cpp / t_py:.2f}× |")
        print(lm_rows[-1], flush=True)
    body = (__doc__.split("\n", 3)[3].strip() + "\n\n| configurations | data | calibrate (median of "
            f"{args.repeats}) | ratio to pose columns | LM iterations per stage |\n|---|---|---|---|---|\n" + "\n".join(rows)
            + "\n\nOne least-squares LM run with the targets estimated, from the same start:\n\n| configurations | Python-driven | "
            "GTSAM's C++ LM | C++ / Python |\n|---|---|---|---|\n" + "\n".join(lm_rows))
    write_section("Laser-tracker target points (issue 10 §2)", body)


if __name__ == "__main__":
    main()

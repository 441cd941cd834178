"""Forward kinematics: the paper's Figure 2 table for every Jacobian variant, and 10,000 poses at once.

    python benchmarks/bench_fk.py [--poses 1000]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.kinematics import JACOBIANS, forward_kinematics
from factorgraph_cal.model.robot import cable_lengths, unwound_lengths
from factorgraph_cal.files.simulate import random_poses

from results import write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"
PAPER = {"finite-differences": ("2", "10e-7", "7 ms"), "first-order": ("8", "10e-5", "5 ms"),
         "second-order": ("5", "10e-6", "4 ms"), "exact": ("–", "–", "–")}
TOLERANCE = 1e-10  # stop when the step is below this (m, rad)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=10_000)
    args = ap.parse_args()
    robot = load_robot(ROBOT)
    P, R = random_poses(robot, args.poses, np.random.default_rng(2012))
    rho = unwound_lengths(robot, P, R)
    rows = []
    for jac in JACOBIANS:
        batch = forward_kinematics(robot, rho, jacobian=jac, tolerance=TOLERANCE)
        precision = np.abs(cable_lengths(robot, batch.positions, batch.rotations) - (rho + robot.offsets)).max(axis=1)
        times = []
        for k in range(args.poses):  # one solve at a time, as in the paper
            t0 = time.perf_counter()
            forward_kinematics(robot, rho[k : k + 1], jacobian=jac, tolerance=TOLERANCE)
            times.append(time.perf_counter() - t0)
        pi, pp, pt = PAPER[jac]
        rows.append(f"| {jac} | {np.median(batch.iterations):.0f} (max {batch.iterations.max()}) | {pi} | "
                    f"{np.median(precision):.1e} m | {pp} | {statistics.median(times) * 1e3:.2f} ms | {pt} | "
                    f"{int(batch.converged.sum())}/{args.poses} |")
    Pb, Rb = random_poses(robot, args.batch, np.random.default_rng(1))
    rhob = unwound_lengths(robot, Pb, Rb)
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        fk = forward_kinematics(robot, rhob)
        walls.append(time.perf_counter() - t0)
    err = np.abs(fk.positions - Pb).max()
    body = f"""
FK_LS from the home pose (workspace centre, no rotation) to exact cable lengths of {args.poses} random
wrench-feasible poses of `data/reelax8.toml` (±0.30 m, ±5°); Levenberg–Marquardt stops when the step
is below {TOLERANCE:g}. Precision: median over poses of the largest |L_i(pose) − L_i|. Time: median of
single-pose solves (Python call included). The paper's values (Figure 2, a C/GSL toolbox) beside ours.

| Jacobian | iterations (ours) | paper | precision (ours) | paper | time per solve (ours) | paper | converged |
|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

Batched: {args.batch} poses solved together (exact Jacobian) in a median of {statistics.median(walls):.2f} s
over 3 runs (target: under 5 s); largest position error {err:.1e} m.
"""
    write_section("Forward kinematics (Figure 2)", body)
    print(body)


if __name__ == "__main__":
    main()

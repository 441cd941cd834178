"""Forward kinematics (`factorgraph-cal fk`): the paper's Figure 2 table for every Jacobian variant, beside
the paper's own figures, and many poses solved at once.

    python benchmarks/bench_fk.py [--poses 300] [--batch 10000] [--repeats 3] [--smoke]

FK_LS from the home pose to exact cable lengths of random wrench-feasible poses of data/reelax8.toml
(±0.30 m, ±5°); Levenberg–Marquardt stops when the step is below TOLERANCE. Precision: median over
poses of the largest |L_i(pose) − L_i|; time: median of single-pose solves (the Python call included).
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import random_poses
from factorgraph_cal.model.kinematics import JACOBIANS, forward_kinematics
from factorgraph_cal.model.robot import cable_lengths, unwound_lengths
from results import median_time, section, smoke_parser, table

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"
PAPER = {
    "finite-differences": ("2", "10e-7", "7 ms"),
    "first-order": ("8", "10e-5", "5 ms"),
    "second-order": ("5", "10e-6", "4 ms"),
    "exact": ("–", "–", "–"),
}
"""Figure 2 of the paper (a C/GSL toolbox): iterations, precision, time per solve."""
TOLERANCE = 1e-10  # stop when the step is below this (m, rad)


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--batch", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.smoke:
        args.poses, args.batch, args.repeats = 3, 100, 1
    robot = load_robot(ROBOT)
    P, R = random_poses(robot, args.poses, np.random.default_rng(2012))
    rho = unwound_lengths(robot, P, R)
    rows = []
    for jac in JACOBIANS:
        batch = forward_kinematics(robot, rho, jacobian=jac, tolerance=TOLERANCE)
        precision = np.abs(
            cable_lengths(robot, batch.positions, batch.rotations) - (rho + robot.offsets)
        ).max(axis=1)
        times = []
        for k in range(args.poses):  # one solve at a time, as in the paper
            t0 = time.perf_counter()
            forward_kinematics(robot, rho[k : k + 1], jacobian=jac, tolerance=TOLERANCE)
            times.append(time.perf_counter() - t0)
        pi, pp, pt = PAPER[jac]
        rows.append(
            [
                jac,
                f"{np.median(batch.iterations):.0f} (max {batch.iterations.max()})",
                pi,
                f"{np.median(precision):.1e} m",
                pp,
                f"{np.median(times) * 1e3:.2f} ms",
                pt,
                f"{int(batch.converged.sum())}/{args.poses}",
            ]
        )
    Pb, Rb = random_poses(
        replace(robot, platform_mass=None), args.batch, np.random.default_rng(1)
    )  # no feasibility LP: not timed
    wall, fk = median_time(lambda: forward_kinematics(robot, unwound_lengths(robot, Pb, Rb)), args.repeats)
    body = f"""
{args.poses} random poses, one solve at a time (ours) beside the paper's Figure 2 (a C/GSL toolbox).

{table(["Jacobian", "iterations", "paper", "precision", "paper", "time per solve", "paper", "converged"], rows)}

Batched: {args.batch} poses (not checked for wrench feasibility) solved together (exact Jacobian) in {wall:.2f} s (median of {args.repeats}; target under
5 s); largest position error {np.abs(fk.positions - Pb).max():.1e} m.
"""
    return section(
        "Forward kinematics (Figure 2)", __file__, argv if argv is not None else sys.argv[1:], body
    )


if __name__ == "__main__":
    print(main())

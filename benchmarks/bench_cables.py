"""Cable models (pulleys, elastic, catenary): `calibrate` with each model against the ideal model (eq 1,
GTSAM's built-in factor and C++ LM) on the same poses, FK with pulleys against ideal, and on the pulley
graph the Python-driven LM that calibrate uses against GTSAM's C++ LM (the reason for that backend).

    python benchmarks/bench_cables.py [--sizes 60 500] [--repeats 3] [--poses 10000] [--smoke]

`calibrate`'s defaults (ODR, Welsch screening, covariance, 10 validation configurations), no outliers,
seed 11, each model on data simulated with it. ReelAx8 (data/reelax8.toml) with a 10 kg platform and
tensions measured with σ_τ = 1 N: ideal, swivelling pulleys of 5 cm on every cable, elastic cables EA
9·10⁴ N. CoGiRo-like suspended robot (data/cogirolike.toml, tension_min 100 N, workspace ±3 × 2 × 1 m):
ideal, elastic EA 9·10⁴ N, elastic catenary of 0.2 kg/m (Irvine's solve, factors/catenary.py).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import random_poses, simulate
from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.graph.lm import levenberg_marquardt, pulley_batch
from factorgraph_cal.model.kinematics import forward_kinematics
from factorgraph_cal.model.measurements import IDENTIFICATION
from factorgraph_cal.model.robot import unwound_lengths
from results import median_time, section, smoke_parser, table

DATA = Path(__file__).resolve().parents[1] / "data"
TARGET = 3.0
"""Each cable model's calibrate within this factor of the ideal model's."""


def with_pulleys(robot, radius=0.05):
    """A pulley on every cable: upper cables enter running up their post, lower ones running down."""
    axes = np.where(robot.anchors[:, 2:] > robot.anchors[:, 2].mean(), [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])
    return replace(robot, pulley_radius=np.full(robot.m, radius), pulley_axis=axes)


def robots():
    """(robot name, simulate keywords, [(model, robot)]), the ideal model first."""
    base = load_robot(DATA / "reelax8.toml")
    reelax = replace(
        base, platform_mass=10.0, tension_max=3000.0, uncertainty=replace(base.uncertainty, tension=1.0)
    )
    cogiro = load_robot(DATA / "cogirolike.toml")
    cogiro = replace(cogiro, tension_min=100.0, uncertainty=replace(cogiro.uncertainty, tension=1.0))
    elastic = replace(cogiro, stiffness=np.full(cogiro.m, 9e4))
    return [
        (
            "ReelAx8",
            {},
            [
                ("ideal", reelax),
                ("pulleys", with_pulleys(reelax)),
                ("elastic", replace(reelax, stiffness=np.full(base.m, 9e4))),
            ],
        ),
        (
            "CoGiRo-like",
            dict(workspace=(3.0, 2.0, 1.0), rotation_deg=5.0),
            [
                ("ideal", cogiro),
                ("elastic", elastic),
                ("catenary", replace(elastic, linear_mass=np.full(cogiro.m, 0.2))),
            ],
        ),
    ]


def calibration_rows(sizes, repeats):
    rows = []
    for name, keywords, models in robots():
        for n in sizes:
            ideal = None
            for model, robot in models:
                d = simulate(robot, configs=n + 10, validation=10, outliers=0, seed=11, **keywords)
                nominal = replace(
                    d.nominal_robot.with_parameters(stiffness=robot.stiffness), linear_mass=robot.linear_mass
                )
                t, res = median_time(lambda: calibrate(nominal, d.measurements), repeats)
                ideal = ideal or t
                ratio = f"{t / ideal:.2f}×" + (
                    "" if model == "ideal" else f": {'met' if t / ideal <= TARGET else 'NOT met'}"
                )
                rows.append(
                    [
                        name,
                        model,
                        n,
                        f"{t:.2f} s",
                        ratio,
                        "+".join(str(s.iterations) for s in res.diagnostics.stages),
                        f"{res.diagnostics.chi2:.0f}/{res.diagnostics.dof}",
                    ]
                )
                print(rows[-1], file=sys.stderr, flush=True)
    return table(
        [
            "robot",
            "cable model",
            "configurations",
            "calibrate",
            f"ratio to ideal (target ≤ {TARGET:g}×)",
            "LM iterations per stage",
            "χ²/dof",
        ],
        rows,
    )


def backends(n, repeats):
    """One least-squares LM on the pulley graph from nominal: GTSAM's C++ LM (each CustomFactor callback
    copies the whole Values: O(N²)) against the Python-driven LM with the batched factors."""
    robot = with_pulleys(replace(load_robot(DATA / "reelax8.toml"), platform_mass=None))
    d = simulate(robot, configs=n, validation=0, outliers=0, seed=11)
    problem = Problem(d.nominal_robot, d.measurements.of_set(IDENTIFICATION), "odr")
    ident = problem.measurements
    values = initial_values(problem, (ident.tracker_positions, ident.tracker_rotations))
    cg = build_graph(problem, values)
    batch = pulley_batch(problem, cg)
    t_cpp, s_cpp = median_time(lambda: levenberg_marquardt(cg.graph, values, 200, backend="gtsam"), repeats)
    t_py, s_py = median_time(
        lambda: levenberg_marquardt(cg.graph, values, 200, backend="python", batch=batch), repeats
    )
    return t_cpp, s_cpp.iterations, t_py, s_py.iterations


def fk_rows(poses, repeats):
    ideal = replace(load_robot(DATA / "reelax8.toml"), platform_mass=None)
    rows = []
    for name, robot in (("ideal", ideal), ("pulleys, 5 cm", with_pulleys(ideal))):
        P, R = random_poses(robot, poses, np.random.default_rng(1))
        rho = unwound_lengths(robot, P, R)
        wall, fk = median_time(lambda: forward_kinematics(robot, rho), repeats)
        rows.append(
            [
                name,
                f"{wall:.2f} s",
                f"{np.abs(fk.positions - P).max():.1e} m",
                f"{int(fk.converged.sum())}/{poses}",
            ]
        )
    return table(["model", f"FK of {poses} poses", "largest position error", "converged"], rows)


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[60, 500])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--poses", type=int, default=10_000)
    args = ap.parse_args(argv)
    if args.smoke:
        args.sizes, args.repeats, args.poses = [12], 1, 50
    t_cpp, i_cpp, t_py, i_py = backends(args.sizes[-1], args.repeats)
    body = f"""
Median of {args.repeats} runs of `calibrate`, each model against the ideal model of the same robot:

{calibration_rows(args.sizes, args.repeats)}

One least-squares LM on the pulley graph ({args.sizes[-1]} configurations, from nominal): GTSAM's C++ LM {t_cpp:.2f} s
({i_cpp} iterations) against the Python-driven LM with the batched factors, as calibrate runs it, {t_py:.2f} s
({i_py} iterations): {t_cpp / t_py:.1f}×.

Batched FK (median of {args.repeats}; target with pulleys under 5 s):

{fk_rows(args.poses, args.repeats)}
"""
    return section(
        "Cable models: pulleys, elastic, catenary", __file__, argv if argv is not None else sys.argv[1:], body
    )


if __name__ == "__main__":
    print(main())

"""Calibration (`calibrate` in Python): the default robust path and `--robust none` against GTSAM's
Levenberg–Marquardt alone on the same graph and against scipy, tracker target points against pose
columns, and one large problem's time and memory.

    python benchmarks/bench_calibrate.py [--sizes 500 2000] [--repeats 3] [--points 200] [--large 10000] [--smoke]

ODR (§3.1.2) on simulated ReelAx8 data without outliers (seed 5), from the nominal parameters, BLAS on
one thread (threadpoolctl) in every timing:
- default: `calibrate(robot, meas, method="odr")`, robust screening included;
- none: `calibrate(..., robust="none")` (one least-squares solve, covariance, identifiability);
- LM alone: `gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()` on the graph and
  parameters `calibrate` uses, made beforehand: the floor of any GTSAM-based solve;
- scipy: `least_squares` (trf, analytic sparse Jacobian, tolerances 1e-10) and the parameter covariance
  from a sparse LU of JᵀJ, as a user would write it.
The three alternate within each repeat, so that their ratios see the same load; CPU-time ratios
(time.process_time) in brackets.
"""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.sparse.linalg import splu
from scipy.spatial.transform import Rotation

from factorgraph_cal.calibration.pipeline import lm_params
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.model.blas import single_threaded_blas
from factorgraph_cal.model.robot import left_jacobian_so3, skew

from results import median_time, section, smoke_parser, table, verdict

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"
TARGETS = {"none / LM alone": 1.8, "default / none": 2.5}


def dataset(n: int, seed: int = 5, **keywords):
    robot = replace(load_robot(ROBOT), platform_mass=None)  # skip the feasibility LP: it is not what is timed
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=seed, **keywords)
    return data.nominal_robot, data.measurements


def scipy_odr(robot, meas):
    """ODR with scipy: unknowns [δ_k (3), P_k (3)] per pose with R_k = R_meas,k Exp(δ_k), then a, Δl;
    (anchors, offsets, their covariance)."""
    u = robot.uncertainty
    n, m = meas.rho.shape
    Rm, Pm, b = meas.tracker_rotations, meas.tracker_positions, robot.attachments
    npose = 6 * n
    x0 = np.concatenate([np.zeros(3 * n), Pm.ravel(), robot.anchors.ravel(), robot.offsets])

    def unpack(x):
        return x[: 3 * n].reshape(n, 3), x[3 * n : npose].reshape(n, 3), x[npose : npose + 3 * m].reshape(m, 3), x[npose + 3 * m :]

    def arms(x):
        delta, P, a, dl = unpack(x)
        R = Rm @ Rotation.from_rotvec(delta).as_matrix()
        return delta, P, dl, R, P[:, None, :] + np.einsum("nij,mj->nmi", R, b) - a[None]

    def residuals(x):
        delta, P, dl, _, v = arms(x)
        cable = (np.linalg.norm(v, axis=2) - meas.rho - dl) / u.cable_length
        return np.concatenate([cable.ravel(), (delta / u.tracker_rotation).ravel(), ((P - Pm) / u.tracker_position).ravel()])

    k, i, row = np.repeat(np.arange(n), m), np.tile(np.arange(m), n), np.arange(n * m)
    rows = np.concatenate([np.repeat(row, 3), np.repeat(row, 3), np.repeat(row, 3), row,
                           n * m + np.arange(3 * n), n * m + 3 * n + np.arange(3 * n)])
    cols = np.concatenate([(3 * k[:, None] + np.arange(3)).ravel(), (3 * n + 3 * k[:, None] + np.arange(3)).ravel(),
                           (npose + 3 * i[:, None] + np.arange(3)).ravel(), npose + 3 * m + i, np.arange(3 * n), 3 * n + np.arange(3 * n)])
    shape = (n * m + 6 * n, npose + 4 * m)

    def jacobian(x):
        delta, _, _, R, v = arms(x)
        unit = (v / np.linalg.norm(v, axis=2, keepdims=True)).reshape(n * m, 3)
        d_rot = -np.einsum("ki,kij->kj", unit, (R[k] @ skew(b[i])) @ left_jacobian_so3(-delta)[k])  # ∂/∂δ of u·(R_m Exp(δ) b)
        vals = np.concatenate([d_rot.ravel(), unit.ravel(), -unit.ravel(), -np.ones(n * m)]) / u.cable_length
        vals = np.concatenate([vals, np.full(3 * n, 1 / u.tracker_rotation), np.full(3 * n, 1 / u.tracker_position)])
        return sp.csr_matrix((vals, (rows, cols)), shape=shape)

    sol = least_squares(residuals, x0, jac=jacobian, method="trf", x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10)
    J = sol.jac.tocsc()
    par = np.arange(npose, npose + 4 * m)
    rhs = np.zeros((shape[1], len(par)))
    rhs[par, np.arange(len(par))] = 1.0
    _, _, a, dl = unpack(sol.x)
    return a, dl, splu((J.T @ J).tocsc()).solve(rhs)[par]


def lm_alone(robot, meas):
    """(wall, CPU) of GTSAM's LM on calibrate's ODR graph, its construction (which evaluates the initial
    error) and optimize() timed, nothing else."""
    problem = Problem(robot, meas.of_set("identification"), "odr")
    values = initial_values(problem, (problem.measurements.tracker_positions, problem.measurements.tracker_rotations))
    graph = build_graph(problem, values).graph
    params = lm_params(values, 200)
    with single_threaded_blas():
        t0, c0 = time.perf_counter(), time.process_time()
        gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return time.perf_counter() - t0, time.process_time() - c0


def clocked(fn):
    """((wall, CPU), result) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return (time.perf_counter() - t0, time.process_time() - c0), out


def speed(sizes, repeats):
    rows = []
    for n in sizes:
        robot, meas = dataset(n)
        runs = {"default": [], "none": [], "lm": [], "scipy": []}
        for _ in range(repeats):
            runs["default"].append(clocked(lambda: calibrate(robot, meas, method="odr"))[0])
            t, ours = clocked(lambda: calibrate(robot, meas, method="odr", robust="none"))
            runs["none"].append(t)
            runs["lm"].append(lm_alone(robot, meas))
            t, (a, dl, cov) = clocked(lambda: scipy_odr(robot, meas))
            runs["scipy"].append(t)
        w = {k: statistics.median(x for x, _ in v) for k, v in runs.items()}
        c = {k: statistics.median(y for _, y in v) for k, v in runs.items()}
        agree = max(np.abs(ours.robot.anchors - a).max(), np.abs(ours.robot.offsets - dl).max())
        sigma = np.abs(np.sqrt(np.diag(ours.covariance.matrix)) / np.sqrt(np.diag(cov)) - 1).max()
        rows.append([n, f"{w['default']:.3f} s", f"{w['none']:.3f} s", f"{w['lm']:.3f} s",
                     verdict(w["none"] / w["lm"], TARGETS["none / LM alone"], c["none"] / c["lm"]),
                     verdict(w["default"] / w["none"], TARGETS["default / none"], c["default"] / c["none"]),
                     f"{w['scipy']:.3f} s ({w['scipy'] / w['none']:.1f}× none)", f"{agree:.0e} m, σ {100 * sigma:.1f} %"])
        print(rows[-1], file=sys.stderr, flush=True)
    return table(["configurations", "default", "none", "LM alone", *(f"{k} (target ≤ {v:g}×)" for k, v in TARGETS.items()), "scipy",
                  "scipy agrees to"], rows)


def points(n, repeats):
    """calibrate's time with laser-tracker target points (1–3 per configuration, tracker frame 5 mm and
    2 mrad off) against pose columns, on the same poses."""
    robot = load_robot(ROBOT)
    robot = replace(robot, platform_mass=None, uncertainty=replace(robot.uncertainty, target=1e-3))
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=5, points=True, frame_offset=(0.005, 0.002))
    meas = data.measurements
    nan = np.full_like(meas.tracker_positions, np.nan)
    poses, pts = replace(meas, target_points=None), replace(meas, tracker_positions=nan, tracker_rotations=np.full_like(meas.tracker_rotations, np.nan))
    rows, base = [], None
    for name, m, kw in [("pose columns (baseline)", poses, {}), ("target points, targets known", pts, {}),
                        ("target points, `--tracker-frame estimate`", pts, {"tracker_frame": "estimate"}),
                        ("target points, targets estimated", pts, {"estimate": ("anchors", "offsets", "targets")})]:
        t, res = median_time(lambda: calibrate(data.nominal_robot, m, **kw), repeats)
        base = base or t
        rows.append([name, f"{t:.2f} s", f"{t / base:.2f}×", "+".join(str(s.iterations) for s in res.diagnostics.stages)])
    return table(["data", "calibrate", "ratio to pose columns", "LM iterations per stage"], rows)


def large(n: int) -> dict:
    """``--robust none`` on ``n`` configurations in a child process, for its peak memory alone."""
    code = f"""
import json, resource, sys, time
sys.path.insert(0, {str(Path(__file__).parent)!r})
from bench_calibrate import calibrate, dataset
robot, meas = dataset({n})
t0 = time.perf_counter(); calibrate(robot, meas, method="odr", robust="none"); wall = time.perf_counter() - t0
print(json.dumps({{"wall": wall, "peak_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=200, help="configurations of the target-points table (0: none)")
    ap.add_argument("--large", type=int, default=10_000, help="configurations of the large run (0: none)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.sizes, args.repeats, args.points, args.large = [30], 1, 20, 30
    body = f"""
ODR on simulated ReelAx8 data (8 cables, no outliers), BLAS on one thread; medians of {args.repeats} alternating
repeats, CPU-time ratios in brackets. LM alone: `gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()`
on the graph `calibrate` builds. scipy: `least_squares` (trf, sparse analytic Jacobian) and its covariance; it agrees
with `--robust none` to the largest parameter difference and σ ratio shown.

{speed(args.sizes, args.repeats)}
"""
    if args.points:
        body += f"\nTracker target points, {args.points} configurations (1–3 targets seen per configuration):\n\n{points(args.points, args.repeats)}\n"
    if args.large:
        big = large(args.large)
        body += (f"\n{args.large} configurations, `--robust none`, in a child process: {big['wall']:.1f} s, peak memory "
                 f"{big['peak_kb'] / 1024:.0f} MB (targets: under 30 s and 4 GB).\n")
    return section("Calibration: against GTSAM's LM alone and scipy", __file__, argv if argv is not None else sys.argv[1:], body)


if __name__ == "__main__":
    print(main())

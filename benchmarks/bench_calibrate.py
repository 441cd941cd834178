"""Calibration speed: our solve plus covariances against scipy.optimize.least_squares.

    python benchmarks/bench_calibrate.py [--sizes 44 500 2000] [--large 10000] [--repeats 3]

Both solve the same ODR problem (§3.1.2: poses with tracker priors, shared anchors and offsets,
σ from the robot file) from the same start. The baseline is what a Python user would write:
least_squares (trf) with an analytic sparse Jacobian, then the parameter covariance from a
sparse LU of JᵀJ. Ours is the whole `calibrate` call (identifiability check, LM, Marginals,
validation), so it does more than the baseline. The large run is timed in a child process to
measure its peak memory alone.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.sparse.linalg import splu
from scipy.spatial.transform import Rotation

from factorgraph_cal.io import load_robot
from factorgraph_cal.robot import left_jacobian_so3, skew
from factorgraph_cal.simulate import simulate
from factorgraph_cal.graph import Problem, build_graph, initial_values
from factorgraph_cal.solve import _lm, calibrate

from results import write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"


def dataset(n: int, seed: int = 5):
    robot = replace(load_robot(ROBOT), platform_mass=None)  # skip the feasibility LP: it is not what is timed
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=seed)
    return data.nominal_robot, data.measurements


def scipy_odr(robot, meas, same_optimum=False):
    """ODR with scipy: unknowns [δ_k (3), P_k (3)] per pose with R_k = R_meas,k Exp(δ_k), then a, Δl."""
    u = robot.uncertainty
    n, m = meas.rho.shape
    Rm, Pm = meas.tracker_rotations, meas.tracker_positions
    b = robot.attachments
    npose = 6 * n
    x0 = np.concatenate([np.zeros(3 * n), Pm.ravel(), robot.anchors.ravel(), robot.offsets])

    def unpack(x):
        delta = x[: 3 * n].reshape(n, 3)
        P = x[3 * n : npose].reshape(n, 3)
        a = x[npose : npose + 3 * m].reshape(m, 3)
        dl = x[npose + 3 * m :]
        return delta, P, a, dl

    def residuals(x):
        delta, P, a, dl = unpack(x)
        R = Rm @ Rotation.from_rotvec(delta).as_matrix()
        v = P[:, None, :] + np.einsum("nij,mj->nmi", R, b) - a[None]
        cable = (np.linalg.norm(v, axis=2) - meas.rho - dl) / u.cable_length
        return np.concatenate([cable.ravel(), (delta / u.tracker_rotation).ravel(), ((P - Pm) / u.tracker_position).ravel()])

    k = np.repeat(np.arange(n), m)
    i = np.tile(np.arange(m), n)
    row = np.arange(n * m)
    rows = np.concatenate([np.repeat(row, 3), np.repeat(row, 3), np.repeat(row, 3), row,
                           n * m + np.arange(3 * n), n * m + 3 * n + np.arange(3 * n)])
    cols = np.concatenate([(3 * k[:, None] + np.arange(3)).ravel(), (3 * n + 3 * k[:, None] + np.arange(3)).ravel(),
                           (npose + 3 * i[:, None] + np.arange(3)).ravel(), npose + 3 * m + i,
                           np.arange(3 * n), 3 * n + np.arange(3 * n)])
    shape = (n * m + 6 * n, npose + 4 * m)

    def jacobian(x):
        delta, P, a, dl = unpack(x)
        R = Rm @ Rotation.from_rotvec(delta).as_matrix()
        v = P[:, None, :] + np.einsum("nij,mj->nmi", R, b) - a[None]
        unit = (v / np.linalg.norm(v, axis=2, keepdims=True)).reshape(n * m, 3)
        Jr = left_jacobian_so3(-delta)  # right Jacobian of SO(3)
        d_rot = -np.einsum("ki,kij->kj", unit, (R[k] @ skew(b[i])) @ Jr[k])  # ∂/∂δ of u·(R_m Exp(δ) b)
        vals = np.concatenate([d_rot.ravel(), unit.ravel(), -unit.ravel(), -np.ones(n * m)]) / u.cable_length
        vals = np.concatenate([vals, np.full(3 * n, 1 / u.tracker_rotation), np.full(3 * n, 1 / u.tracker_position)])
        return sp.csr_matrix((vals, (rows, cols)), shape=shape)

    # same_optimum: LSMR solved accurately, so that scipy stops at our optimum instead of 2e-7 above it
    tr = {"atol": 1e-12, "btol": 1e-12} if same_optimum else {}
    sol = least_squares(residuals, x0, jac=jacobian, method="trf", x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10, tr_options=tr)
    J = sol.jac.tocsc()
    lu = splu((J.T @ J).tocsc())
    par = np.arange(npose, npose + 4 * m)
    rhs = np.zeros((shape[1], len(par)))
    rhs[par, np.arange(len(par))] = 1.0
    cov = lu.solve(rhs)[par]
    _, _, a, dl = unpack(sol.x)
    return a, dl, cov, sol.nfev


def ours(robot, meas):
    r = calibrate(robot, meas, method="odr", robust="none")
    return r.robot.anchors, r.robot.offsets, r.covariance, r.iterations


def lm_alone(robot, meas):
    """GTSAM's Levenberg–Marquardt on our ODR graph, nothing else: the floor of any GTSAM-based solve."""
    problem = Problem(robot, meas.of_set("identification"), "odr", False, False, None, None)
    values = initial_values(problem, (problem.measurements.tracker_positions, problem.measurements.tracker_rotations))
    graph = build_graph(problem, values).graph
    t0 = time.perf_counter()
    _lm(graph, values, 200, "least squares")
    return time.perf_counter() - t0


def timed(fn, *args, repeats=3):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def large_child(n: int) -> dict:
    code = f"""
import json, resource, sys, time
sys.path.insert(0, {str(Path(__file__).parent)!r})
from bench_calibrate import dataset, ours
robot, meas = dataset({n})
t0 = time.perf_counter(); ours(robot, meas); wall = time.perf_counter() - t0
print(json.dumps({{"wall": wall, "peak_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[44, 500, 2000])
    ap.add_argument("--large", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rows = []
    for n in args.sizes:
        robot, meas = dataset(n)
        t_ours, (a1, dl1, c1, it1) = timed(ours, robot, meas, repeats=args.repeats)
        t_sp, (a2, dl2, c2, nfev) = timed(scipy_odr, robot, meas, repeats=args.repeats)
        t_eq, (a3, dl3, _, _) = timed(scipy_odr, robot, meas, True, repeats=args.repeats)
        t_lm = statistics.median(lm_alone(robot, meas) for _ in range(args.repeats))
        agree_eq = max(np.abs(a1 - a3).max(), np.abs(dl1 - dl3).max())
        agree = max(np.abs(a1 - a2).max(), np.abs(dl1 - dl2).max())
        sig1 = np.sqrt(np.diag(c1))
        sig2 = np.sqrt(np.concatenate([np.diag(c2)[: 3 * robot.m], np.diag(c2)[3 * robot.m :]]))
        sig_agree = np.abs(sig1 / sig2 - 1).max()
        rows.append(f"| {n} | {t_ours:.3f} s | {t_sp:.3f} s | {t_sp / t_ours:.1f}× | {agree:.1e} m | {t_eq:.3f} s | {t_eq / t_ours:.1f}× | "
                    f"{agree_eq:.1e} m | {it1} / {nfev} | {100 * sig_agree:.2f} % | {t_lm:.3f} s ({t_sp / t_lm:.1f}×) |")
        print(rows[-1], flush=True)
    big = large_child(args.large) if args.large else None
    body = f"""
ODR calibration of the ReelAx8-like robot (8 cables, anchors and offsets), simulated data without
outliers, from the nominal parameters. Ours: the whole `calibrate(..., robust="none")` (identifiability
check, LM, gtsam.Marginals covariance, validation). Baseline: `scipy.optimize.least_squares` (trf,
analytic sparse Jacobian, tolerances 1e-10) plus the parameter covariance from a sparse LU of JᵀJ:
once as a user would call it (its inexact LSMR steps stop it about 2e-7 above the optimum in relative
cost), once with LSMR solved accurately so that it reaches the same optimum as ours. Median of
{args.repeats} runs each, in the same process run. "agree": largest parameter difference from our solution;
"σ agree": largest relative difference of the parameter σ. "GTSAM LM alone": `gtsam.LevenbergMarquardtOptimizer`
on the built graph and nothing else (no graph building, identifiability, covariance or validation), with scipy's
default time over it: the most any GTSAM-based solve could gain.

| configurations | ours | scipy (default) | speed-up | agree | scipy (same optimum) | speed-up | agree | our LM iterations / scipy evaluations | σ agree | GTSAM LM alone (scipy default / it) |
|---|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
    if big:
        body += f"\n{args.large} configurations (ours, child process): {big['wall']:.1f} s wall, peak memory {big['peak_kb'] / 1024:.0f} MB (targets: under 30 s and 4 GB).\n"
    write_section("Calibration: ours against scipy.optimize.least_squares", body)
    print(body)


if __name__ == "__main__":
    main()

"""Calibration speed: the `calibrate` call users make, against GTSAM's LM alone and scipy.

    python benchmarks/bench_calibrate.py [--sizes 44 500 2000] [--large 10000] [--repeats 5] [--process-repeats 5]

All solve the same ODR problem (§3.1.2: poses with tracker priors, shared anchors and offsets,
σ from the robot file) from the same start, on simulated ReelAx8 data without outliers.
- ours, default: `calibrate(robot, meas, method="odr")` with its default robust screening (welsch,
  warm-started by huber, then least squares on the inliers with the innovation re-test).
- ours, --robust none: `calibrate(..., robust="none")` (one least-squares solve, covariance,
  identifiability, validation).
- GTSAM LM alone: `LevenbergMarquardtOptimizer(graph, values, params).optimize()` on the graph
  `calibrate` builds, with its parameters, timed alone (graph and parameters made beforehand): the
  floor of any GTSAM-based solve.
- scipy: `least_squares` (trf) with an analytic sparse Jacobian and default stopping as a user
  would call it, and once with LSMR solved accurately so that it reaches our optimum; both plus
  the parameter covariance from a sparse LU of JᵀJ.
- whole process: a fresh interpreter running `factorgraph-cal calibrate ... --no-report` (default
  path and --robust none), beside `python -c "import gtsam, numpy"` (the import floor), same run.
Every figure is a median over repeats, each with its baseline from the same run; the large run
is timed in a child process to measure its peak memory alone.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.sparse.linalg import splu
from scipy.spatial.transform import Rotation

import gtsam

from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.graph.lm import lm_params
from factorgraph_cal.model.robot import left_jacobian_so3, skew
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.model.blas import one_blas_thread

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "data" / "reelax8.toml"
CLI = Path(sys.executable).with_name("factorgraph-cal")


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


def ours(robot, meas, robust="none"):
    r = calibrate(robot, meas, method="odr", robust=robust)
    return r.robot.anchors, r.robot.offsets, r.covariance.matrix, r.diagnostics.iterations


def lm_alone(robot, meas):
    """GTSAM's Levenberg–Marquardt on our ODR graph, nothing else: the floor of any GTSAM-based solve.
    Timed: the optimizer's construction (it evaluates the initial error) and optimize(); BLAS
    single-threaded as in calibrate."""
    problem = Problem(robot, meas.of_set("identification"), "odr", False, False, None, None)
    values = initial_values(problem, (problem.measurements.tracker_positions, problem.measurements.tracker_rotations))
    graph = build_graph(problem, values).graph
    params = lm_params(values, 200)
    with one_blas_thread():
        t0, c0 = time.perf_counter(), time.process_time()
        gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return time.perf_counter() - t0, time.process_time() - c0


def timed(fn, *args, repeats=3):
    """(median wall time, result); the median CPU time of the process is kept in CPU[fn, args]."""
    times, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU[(fn.__name__,) + tuple(a for a in args if isinstance(a, (str, bool)))] = statistics.median(cpu)
    return statistics.median(times), out


CPU: dict = {}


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


def wall(command: list) -> tuple[float, float]:
    """(wall time, CPU time) of a fresh process running ``command`` (it must succeed)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(command, capture_output=True, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.perf_counter() - t0, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def whole_process(folder: Path, repeats: int) -> dict:
    """Median (wall, CPU) of the import floor, `calibrate --no-report` (default) and with --robust none, interleaved."""
    floor = [sys.executable, "-c", "import gtsam, numpy"]
    base = [str(CLI), "calibrate", str(folder / "robot.toml"), str(folder / "measurements.csv"), "--no-report",
            "--method", "odr", "--out", str(folder / "out")]
    runs = {"floor": [], "default": [], "none": []}
    for _ in range(repeats):
        runs["floor"].append(wall(floor))
        runs["default"].append(wall(base))
        runs["none"].append(wall(base + ["--robust", "none"]))
    return {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in runs.items()}


BEFORE_CHILD = """
import json, sys, time
from dataclasses import replace
from pathlib import Path
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate
robot = replace(load_robot(Path({robot!r})), platform_mass=None)
data = simulate(robot, configs={n}, validation=0, outliers=0, seed=5)
calibrate(data.nominal_robot, data.measurements, method="odr", robust="none")  # warm caches and imports
out = {{}}
for robust in ("welsch", "none"):
    t0, c0 = time.perf_counter(), time.process_time()
    calibrate(data.nominal_robot, data.measurements, method="odr", robust=robust)
    out[robust] = [time.perf_counter() - t0, time.process_time() - c0]
print(json.dumps(out))
"""


def before_after(tree: Path, sizes, repeats: int) -> list[str]:
    """The in-process default and --robust none figures of the source tree ``tree`` (e.g. a checkout of
    an earlier commit) and of this one, in child processes that alternate, so that both see the same
    load: median (wall, CPU) per tree, size and path."""
    import os

    rows = []
    for n in sizes:
        runs = {"before": [], "after": []}
        for _ in range(repeats):
            for label, path in (("before", str(tree)), ("after", str(ROOT))):
                env = dict(os.environ, PYTHONPATH=path)
                # cwd outside the checkout: `python -c` puts the working directory first on sys.path, ahead of PYTHONPATH
                out = subprocess.run([sys.executable, "-c", BEFORE_CHILD.format(robot=str(ROBOT), n=n)], env=env,
                                     capture_output=True, text=True, check=True, cwd=tempfile.gettempdir())
                runs[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
        med = {(label, path, i): statistics.median(r[path][i] for r in runs[label])
               for label in runs for path in ("welsch", "none") for i in (0, 1)}
        cells = []
        for path in ("welsch", "none"):
            b, a = med[("before", path, 0)], med[("after", path, 0)]
            cb, ca = med[("before", path, 1)], med[("after", path, 1)]
            cells.append(f"{b:.3f} s → {a:.3f} s ({b / a:.1f}×; CPU {cb / ca:.1f}×)")
        ratio_b = med[("before", "welsch", 1)] / med[("before", "none", 1)]
        ratio_a = med[("after", "welsch", 1)] / med[("after", "none", 1)]
        rows.append(f"| {n} | {cells[0]} | {cells[1]} | {ratio_b:.2f}× → {ratio_a:.2f}× |")
        print(rows[-1], flush=True)
    return rows


def overhead(sizes, repeats: int) -> list[str]:
    """Where `calibrate(..., robust="none")` spends its CPU time beside GTSAM's LM: the initial values,
    the graph, LM alone, the covariance at the solution (linearise, eliminate the poses, Marginals),
    each timed alone in this process (median CPU time of ``repeats``), and the whole call."""
    from factorgraph_cal.graph.factor_graph import parameter_information
    from factorgraph_cal.calibration.pipeline import covariance
    from factorgraph_cal.uncertainty.consider import consider_covariance

    rows = []
    for n in sizes:
        robot, meas = dataset(n)
        ident = meas.of_set("identification")
        poses = (ident.tracker_positions, ident.tracker_rotations)
        cpu = {k: [] for k in ("initial", "graph", "lm", "covariance", "marginals", "none")}
        ours(robot, meas)
        for _ in range(repeats):
            # a new Problem each time, as calibrate makes one: what it caches (the tracker poses' Pose3) is made in the phases timed
            problem = Problem(robot, ident, "odr", False, False, None, None)
            with one_blas_thread():
                c = time.process_time(); values = initial_values(problem, poses); cpu["initial"].append(time.process_time() - c)
                c = time.process_time(); cg = build_graph(problem, values); cpu["graph"].append(time.process_time() - c)
                graph = cg.graph
                params = lm_params(values, 200)
                # as lm_alone: the optimizer, which the Values optimize() returns keeps alive, is freed inside the timing
                # (0.6–1.3 ms at 500; calibrate pays it too, when its solution goes)
                c = time.process_time(); result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
                solution = gtsam.Values(result)
                del result
                cpu["lm"].append(time.process_time() - c)
                c = time.process_time()  # as calibrate: P_x and the identifiability, then the held attachments' consider term
                C, _ = covariance(problem, cg, solution)
                consider_covariance(problem, solution, C)
                cpu["covariance"].append(time.process_time() - c)
                c = time.process_time()  # gtsam.Marginals on the same elimination, for comparison
                gtsam.Marginals(parameter_information(problem, graph, solution), solution).jointMarginalCovariance(gtsam.KeyVector(problem.parameter_keys()))
                cpu["marginals"].append(time.process_time() - c)
            c = time.process_time(); ours(robot, meas); cpu["none"].append(time.process_time() - c)
        med = {k: statistics.median(v) for k, v in cpu.items()}
        rest = med["none"] - med["initial"] - med["graph"] - med["lm"] - med["covariance"]
        rows.append(f"| {n} | {med['none'] * 1e3:.0f} ms | {med['lm'] * 1e3:.0f} ms | {med['none'] / med['lm']:.2f}× | "
                    + " | ".join(f"{med[k] * 1e3:.0f} ms ({med[k] / med['lm']:.2f})" for k in ("graph", "initial", "covariance"))
                    + f" | {rest * 1e3:.0f} ms ({rest / med['lm']:.2f}) | {med['marginals'] * 1e3:.0f} ms ({med['marginals'] / med['lm']:.2f}) | "
                    f"{min(cpu['none']) / min(cpu['lm']):.2f}× |")
        print(rows[-1], flush=True)
    return rows


def in_call(sizes, repeats: int) -> list[str]:
    """The phases of `calibrate(..., robust="none")` timed inside each call (CPU time), so that the
    whole call and its LM see the same load: the initial values, the graph, LM
    (pipeline.levenberg_marquardt: the optimizer made, which evaluates the initial error, and
    optimize(), freeing the optimizer), the covariance (pipeline.covariance and the consider term), and the
    rest (the whole call less these: start poses, residuals, χ², the Result, freeing the graph).
    Medians over ``repeats`` calls of each phase and of the rest, and the median of the per-call
    ratio whole / LM."""
    import factorgraph_cal.calibration.pipeline as pipeline
    import factorgraph_cal.calibration.solve as solve

    phases = {"initial": (solve, "initial_values"), "graph": (solve, "build_graph"), "lm": (pipeline, "levenberg_marquardt"),
              "covariance": (solve, "covariance"), "consider": (solve, "consider_from_information")}
    spent: dict = {}
    originals = {label: getattr(module, name) for label, (module, name) in phases.items()}

    def timed_phase(label, f):
        def run(*args, **kwargs):
            c = time.process_time()
            try:
                return f(*args, **kwargs)
            finally:
                spent[label] = spent.get(label, 0.0) + time.process_time() - c
        return run

    rows = []
    try:
        for label, (module, name) in phases.items():
            setattr(module, name, timed_phase(label, originals[label]))
        for n in sizes:
            robot, meas = dataset(n)
            ours(robot, meas)
            cpu = {k: [] for k in ("none", "initial", "graph", "lm", "covariance", "rest", "ratio")}
            for _ in range(repeats):
                spent.clear()
                c = time.process_time()
                ours(robot, meas)
                whole = time.process_time() - c
                cov = spent["covariance"] + spent.get("consider", 0.0)
                cpu["none"].append(whole)
                for k in ("initial", "graph", "lm"):
                    cpu[k].append(spent[k])
                cpu["covariance"].append(cov)
                cpu["rest"].append(whole - spent["initial"] - spent["graph"] - spent["lm"] - cov)
                cpu["ratio"].append(whole / spent["lm"])
            med = {k: statistics.median(v) for k, v in cpu.items()}
            IN_CALL[n] = med
            rows.append(f"| {n} | {med['none'] * 1e3:.1f} ms | {med['lm'] * 1e3:.1f} ms | {med['ratio']:.3f}× | "
                        + " | ".join(f"{med[k] * 1e3:.1f} ms ({med[k] / med['lm']:.3f})" for k in ("graph", "initial", "covariance", "rest")) + " |")
            print(rows[-1], flush=True)
    finally:
        for label, (module, name) in phases.items():
            setattr(module, name, originals[label])
    return rows


IN_CALL: dict = {}
"""The medians of in_call's last run, by size: {'none', 'initial', 'graph', 'lm', 'covariance', 'rest', 'ratio'}."""

IN_CALL_CHILD = """
import json, sys
sys.path.insert(0, {benchmarks!r})
import bench_calibrate
bench_calibrate.in_call({sizes!r}, {repeats})
print(json.dumps(bench_calibrate.IN_CALL))
"""


def in_call_before_after(tree: Path, sizes, repeats: int, rounds: int) -> list[str]:
    """in_call of the package in the source tree ``tree`` (e.g. an earlier commit, timed by this
    file's in_call: the phases it times have the same names there) and of this one, in child
    processes that alternate ``rounds`` times, so that both see the same load: per size, each round's
    ratio whole / LM, and the medians over the rounds of each phase as a fraction of LM, before → after."""
    import os

    runs = {"before": [], "after": []}
    for _ in range(rounds):
        for label, path in (("before", str(tree)), ("after", str(ROOT))):
            env = dict(os.environ, PYTHONPATH=path)
            code = IN_CALL_CHILD.format(benchmarks=str(Path(__file__).parent), sizes=list(sizes), repeats=repeats)
            # cwd outside the checkout: `python -c` puts the working directory first on sys.path, ahead of PYTHONPATH
            out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                                 cwd=tempfile.gettempdir())
            runs[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(label, {n: round(r["ratio"], 3) for n, r in runs[label][-1].items()}, flush=True)
    rows = []
    for n in sizes:
        k = str(n)
        ratios = {label: ", ".join(f"{r[k]['ratio']:.3f}×" for r in v) for label, v in runs.items()}
        share = {label: {p: statistics.median(r[k][p] / r[k]["lm"] for r in v) for p in ("graph", "initial", "covariance", "rest")}
                 for label, v in runs.items()}
        lm = {label: statistics.median(r[k]["lm"] for r in v) * 1e3 for label, v in runs.items()}
        rows.append(f"| {n} | {ratios['before']} | {ratios['after']} | {lm['before']:.1f} ms, {lm['after']:.1f} ms | "
                    + " | ".join(f"{share['before'][p]:.3f} → {share['after'][p]:.3f}" for p in ("graph", "initial", "covariance", "rest")) + " |")
        print(rows[-1], flush=True)
    return rows


def blas_threads(sizes, blocks: int = 4) -> list[str]:
    """The default `calibrate` with BLAS limited to one thread (as the CLI does) and without the limit, in
    blocks of consecutive runs (OpenBLAS's threads cost most when they have gone to sleep between
    calls, so strict alternation hides part of it): median (wall, CPU) of each."""
    import contextlib

    rows = []
    for n in sizes:
        robot, meas = dataset(n)
        calibrate(robot, meas, method="odr")
        runs = {"limited": [], "unlimited": []}
        for _ in range(blocks):
            for label, ctx in (("unlimited", contextlib.nullcontext), ("limited", one_blas_thread)):
                for _ in range(max(2, 400 // n)):
                    t0, c0 = time.perf_counter(), time.process_time()
                    with ctx():
                        calibrate(robot, meas, method="odr")
                    runs[label].append((time.perf_counter() - t0, time.process_time() - c0))
        med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in runs.items()}
        (wu, cu), (wl, cl) = med["unlimited"], med["limited"]
        rows.append(f"| {n} | {wu:.3f} s | {wl:.3f} s | {wu / wl:.2f}× (CPU {cu / cl:.2f}×) | {len(runs['limited'])} |")
        print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[44, 500, 2000])
    ap.add_argument("--large", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--process-repeats", type=int, default=5)
    ap.add_argument("--before", type=Path, help="a source tree of an earlier commit: only its before → after table is made "
                    "(with --in-call: of the phases inside the call)")
    ap.add_argument("--blas", action="store_true", help="only the table of calibrate with and without the BLAS thread limit")
    ap.add_argument("--overhead", action="store_true", help="only the table of --robust none's CPU time beside LM alone, by phase")
    ap.add_argument("--in-call", action="store_true", help="only the table of --robust none's phases timed inside each call (CPU)")
    ap.add_argument("--rounds", type=int, default=3, help="with --in-call and --before: alternations of the two trees")
    ap.add_argument("--section-suffix", default="", help="appended to the RESULTS.md section titles (a new section beside the previous figures)")
    args = ap.parse_args()
    if args.blas:
        rows = blas_threads(args.sizes)
        body = f"""
The default `calibrate(robot, meas, method="odr")` with numpy's BLAS limited to one thread inside it
(threadpoolctl, as the CLI does for a command) and without the limit (2 OpenBLAS threads), {4} blocks of
consecutive runs each, alternating; medians. GTSAM's own linear algebra does not use OpenBLAS: the
limit acts on numpy's and scipy's small dense matrices (eigh and QR of the 32 × 32 information,
inverse of the covariance, batched 6 × 6 solves of FK).

| configurations | unlimited | limited | speed-up | runs each |
|---|---|---|---|---|
{chr(10).join(rows)}
"""
        write_section("Calibration: BLAS threads" + args.section_suffix, body)
        print(body)
        return
    one_blas_thread()  # for the process, as the CLI does for a command
    if args.in_call and args.before:
        rows = in_call_before_after(args.before, args.sizes, args.repeats, args.rounds)
        body = f"""
`calibrate(robot, meas, method="odr", robust="none")` on the data of the first table, its phases timed
inside each of {args.repeats} calls (CPU time; bench_calibrate.in_call, as in the section "phases inside the
call"), in child processes that alternate {args.rounds} times between the package of the source tree
`{args.before}` ("before") and this one ("after"), so that both see the same load. Per round, the median
over the calls of the ratio whole / LM; the phases (medians over the rounds, as a fraction of LM),
before → after. Target: the whole call ≤ 1.3× LM alone.

| configurations | before: ratio per round | after: ratio per round | LM (median), before, after | graph | initial values | covariance | the rest |
|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
        write_section("Calibration: --robust none, phases inside the call, before and after" + args.section_suffix, body)
        print(body)
        return
    if args.in_call:
        rows = in_call(args.sizes, args.repeats)
        body = f"""
`calibrate(robot, meas, method="odr", robust="none")` on the data of the first table, its phases timed
inside each of {args.repeats} calls (CPU time; bench_calibrate.in_call), so that the whole call and its LM
run under the same load: "LM" is `pipeline.levenberg_marquardt` (the optimizer made, which evaluates the
initial error, and `optimize()`), the graph `build_graph`, the initial values `initial_values`, the
covariance `pipeline.covariance` and the consider term, "the rest" the whole call less these (start poses,
residuals, χ², the Result, freeing the graph; the optimizer is freed inside LM, as LM alone frees it:
before the fifth pass of issue 13 §1 B the solution kept it alive to the end of the call). Medians; "ratio": the median of the
per-call ratio whole / LM. In brackets: each as a fraction of LM. Target: the whole call ≤ 1.3× LM alone.

| configurations | --robust none | LM | ratio | graph | initial values | covariance | the rest |
|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
        write_section("Calibration: --robust none, phases inside the call" + args.section_suffix, body)
        print(body)
        return
    if args.overhead:
        rows = overhead(args.sizes, args.repeats)
        body = f"""
`calibrate(robot, meas, method="odr", robust="none")` on the data of the first table, and its phases
timed alone in one process (CPU time, median of {args.repeats}; BLAS single-threaded): GTSAM's
`LevenbergMarquardtOptimizer(graph, values, params).optimize()` ("LM alone", the floor), the graph
(`build_graph`: one built-in C++ factor per cable and a tracker prior per configuration, made from
Python), the initial values (one Pose3 per configuration) and the covariance at the solution as
`calibrate` computes it (`pipeline.covariance`: `covariance.parameter_covariance`, GTSAM's linearisation
with the poses eliminated, inverted Jacobi-scaled, with the identifiability, then the held attachments'
consider term); "the rest": the whole call less these (residuals, the Result, freeing the
graph). "Marginals", for reference: gtsam.Marginals on the graph with its poses eliminated (without the
consider term). In brackets: each as a fraction of LM alone. Target: the whole call ≤ 1.8× LM alone. Last column: the same ratio of
the fastest of the {args.repeats} runs of each, which another job on a shared machine can only slow down.

| configurations | --robust none | LM alone | ratio | graph | initial values | covariance | the rest | Marginals (reference) | ratio of the minima |
|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
        write_section("Calibration: --robust none beside GTSAM's LM, by phase" + args.section_suffix, body)
        print(body)
        return
    if args.before:
        rows = before_after(args.before, args.sizes, args.repeats)
        body = f"""
The same `calibrate(robot, meas, method="odr")` (default robust screening) and `--robust none` on the data
of the table above, timed in child processes that alternate between the source tree `{args.before.name}` (the
code before) and this one, so that both see the same load; median of {args.repeats} alternations, wall time
before → after, with the speed-up in wall and CPU time; last column: default / none in CPU time.

| configurations | default | --robust none | default / none (CPU) |
|---|---|---|---|
{chr(10).join(rows)}
"""
        write_section("Calibration: before and after issue 13" + args.section_suffix, body)
        print(body)
        return
    rows, speed, process = [], [], []
    for n in args.sizes:
        robot, meas = dataset(n)
        # the default path, --robust none and LM alone alternate, so that their ratios see the same load
        paired = {"default": [], "none": [], "lm": []}
        for _ in range(args.repeats):
            t_default, _ = timed(ours, robot, meas, "welsch", repeats=1)
            paired["default"].append((t_default, CPU[("ours", "welsch")]))
            t_ours, (a1, dl1, c1, it1) = timed(ours, robot, meas, repeats=1)
            paired["none"].append((t_ours, CPU[("ours",)]))
            paired["lm"].append(lm_alone(robot, meas))
        (t_default, c_default), (t_ours, c_ours), (t_lm, c_lm) = (
            (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for v in paired.values())
        t_sp, (a2, dl2, c2, nfev) = timed(scipy_odr, robot, meas, repeats=args.repeats)
        t_eq, (a3, dl3, _, _) = timed(scipy_odr, robot, meas, True, repeats=args.repeats)
        c_sp = CPU[("scipy_odr",)]
        agree_eq = max(np.abs(a1 - a3).max(), np.abs(dl1 - dl3).max())
        agree = max(np.abs(a1 - a2).max(), np.abs(dl1 - dl2).max())
        sig1 = np.sqrt(np.diag(c1))
        sig2 = np.sqrt(np.concatenate([np.diag(c2)[: 3 * robot.m], np.diag(c2)[3 * robot.m :]]))
        sig_agree = np.abs(sig1 / sig2 - 1).max()
        rows.append(f"| {n} | {t_ours:.3f} s | {t_sp:.3f} s | {t_sp / t_ours:.1f}× | {agree:.1e} m | {t_eq:.3f} s | {t_eq / t_ours:.1f}× | "
                    f"{agree_eq:.1e} m | {it1} / {nfev} | {100 * sig_agree:.2f} % |")
        speed.append(f"| {n} | {t_default:.3f} s | {t_ours:.3f} s | {t_default / t_ours:.2f}× ({c_default / c_ours:.2f}×) | "
                     f"{t_lm:.3f} s | {t_ours / t_lm:.2f}× ({c_ours / c_lm:.2f}×) | {t_sp:.3f} s | {t_sp / t_ours:.2f}× ({c_sp / c_ours:.2f}×) |")
        print(rows[-1], speed[-1], sep="\n", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        folders = [("bundled data/reelax8 (44 + 10 validation configurations, 4 outliers)", ROOT / "data" / "reelax8")]
        for n in args.sizes[1:]:
            robot = replace(load_robot(ROBOT), platform_mass=None)
            folders.append((f"simulated, {n} configurations", simulate(robot, configs=n, validation=0, outliers=0, seed=5).write(Path(tmp) / str(n))))
        for label, folder in folders:
            out = Path(tmp) / "out"
            t = whole_process(folder if folder.is_relative_to(Path(tmp)) else _copy(folder, Path(tmp) / "bundled"), args.process_repeats)
            (floor, c_floor), (t_default, c_default), (t_none, c_none) = t["floor"], t["default"], t["none"]
            process.append(f"| {label} | {floor:.2f} s | {t_default:.2f} s: {t_default / floor:.1f}× ({c_default / c_floor:.1f}×) | "
                           f"{t_none:.2f} s: {t_none / floor:.1f}× ({c_none / c_floor:.1f}×) |")
            print(process[-1], flush=True)
    big = large_child(args.large) if args.large else None
    body = f"""
ODR calibration of the ReelAx8-like robot (8 cables, anchors and offsets), simulated data without
outliers (`simulate(..., validation=0, outliers=0, seed=5)`), from the nominal parameters. Median of
{args.repeats} runs each (default, none and LM alone alternating), every ratio within the same run: wall time, and in brackets the ratio of
the process's CPU time (time.process_time), which the other jobs of a shared machine disturb less.
BLAS is single-threaded inside `calibrate` and in the LM-alone timing (threadpoolctl).

**The path users wait for.** "default": `calibrate(robot, meas, method="odr")` with its default robust
screening (welsch warm-started by huber, then least squares without the flagged configurations, the
innovation re-test, and the solve repeated if one is put back: on these data one inlier of 4,000 or
16,000 cable residuals passes the 4.4 σ flag at 500 and 2,000 configurations, so four LM solves run).
"none": `calibrate(..., robust="none")`. "LM alone": `gtsam.LevenbergMarquardtOptimizer(graph, values,
params).optimize()` on the graph and parameters `calibrate` uses, made beforehand. Targets: default
≤ 2.5× none at 500 and 2,000; none ≤ 1.3× LM alone; none ahead of scipy (default stopping).

| configurations | default | none | default / none (CPU) | GTSAM LM alone | none / LM alone (CPU) | scipy (default) | scipy / none (CPU) |
|---|---|---|---|---|---|---|---|
{chr(10).join(speed)}

**Whole process.** A fresh interpreter running `factorgraph-cal calibrate robot.toml measurements.csv
--method odr --no-report --out DIR` (default robust screening, and `--robust none`), beside
`python -c "import gtsam, numpy"`, interleaved, median of {args.process_repeats} each; ratios to the floor in wall
time and (in brackets) in CPU time of the child process. Target (with the CLI's
import work, issue 13 §1): `calibrate --no-report` on the bundled data ≤ 3× the import floor.

| data | import floor (wall) | calibrate (default) / floor | calibrate --robust none / floor |
|---|---|---|---|
{chr(10).join(process)}

**Against scipy.** Ours is the whole `calibrate(..., robust="none")` (identifiability, LM,
the covariance (numpy pose-eliminated information, gtsam.Marginals where it does not apply), validation). Baseline: `scipy.optimize.least_squares` (trf, analytic
sparse Jacobian, tolerances 1e-10) plus the parameter covariance from a sparse LU of JᵀJ: once as a
user would call it (its inexact LSMR steps stop it about 2e-7 above the optimum in relative cost),
once with LSMR solved accurately so that it reaches the same optimum as ours. "agree": largest
parameter difference from our solution; "σ agree": largest relative difference of the parameter σ.

| configurations | ours | scipy (default) | speed-up | agree | scipy (same optimum) | speed-up | agree | our LM iterations / scipy evaluations | σ agree |
|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
    if big:
        body += f"\n{args.large} configurations (ours, --robust none, child process): {big['wall']:.1f} s wall, peak memory {big['peak_kb'] / 1024:.0f} MB (targets: under 30 s and 4 GB).\n"
    write_section("Calibration: ours against scipy.optimize.least_squares" + args.section_suffix, body)
    print(body)


def _copy(folder: Path, to: Path) -> Path:
    """The robot and measurements of ``folder`` in ``to`` (the run writes its results beside them)."""
    to.mkdir(parents=True, exist_ok=True)
    for name in ("robot.toml", "measurements.csv"):
        shutil.copy(folder / name, to / name)
    return to


if __name__ == "__main__":
    main()

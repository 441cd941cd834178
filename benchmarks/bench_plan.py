"""Experiment design: `plan` wall time against the number of candidates and poses, with baselines.

    python benchmarks/bench_plan.py [--candidates 1000 5000 20000] [--poses 30 60] [--repeats 3]

Measured on data/reelax8.toml with the command's defaults (ODR, D-optimal, ±0.30 m, ±5°, 5 mm
clearance, 20 random draws for the baseline curve): `make_plan` as the command calls it (sampling,
feasibility, information, greedy + exchange passes, random baseline, visiting order), median over
repeats, split into its feasibility part and the rest; and the whole command in a child process
(interpreter start, imports, files and figures written) at 5,000 candidates and 60 poses.

Baselines, in the same run:
- feasibility: one scipy linprog per candidate (tension_distribution, what simulate does) against
  the vectorised nullspace-vertex test, on the same 1,000 candidates (and they must agree);
- selection: the greedy step scored by a full log det(M + H_k) per candidate (p × p slogdet, batched)
  against the low-rank update log det(I + G_k M⁻¹ G_kᵀ), the same choice.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from factorgraph_cal.design.optimal import Designer, design_problem, information_factors
from factorgraph_cal.model.feasibility import sample_poses, wrench_feasible
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.blas import one_blas_thread
from factorgraph_cal.design.plan import candidate_poses, make_plan
from factorgraph_cal.model.robot import is_wrench_feasible

from results import median_time, write_section

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "data" / "reelax8.toml"


def feasibility_baseline(robot, n=1000):
    P, R = sample_poses(robot.home_position(), (0.3, 0.3, 0.3), 5.0, n, np.random.default_rng(0))
    t_fast, fast = median_time(lambda: wrench_feasible(robot, P, R), 3)
    t_lp, slow = median_time(lambda: np.array([is_wrench_feasible(robot, p, r) for p, r in zip(P, R)]), 1)
    return t_fast, t_lp, int((fast != slow).sum()), n


def selection_baseline(robot, candidates=5000, steps=10):
    problem = design_problem(robot, "odr", False)
    cand = candidate_poses(robot, candidates)
    G = information_factors(problem, cand.positions[cand.feasible], cand.rotations[cand.feasible])
    d = Designer(problem, G)
    available = np.ones(len(G), bool)

    def ours():
        M, avail, chosen = d.regular.copy(), available.copy(), []
        for _ in range(steps):
            k = int(np.argmax(d.scores(M, avail)))
            chosen.append(k)
            avail[k] = False
            M += d.contribution(k)
        return chosen

    def full():
        M, avail, chosen = d.regular.copy(), available.copy(), []
        for _ in range(steps):
            s = np.full(len(G), -np.inf)
            idx = np.flatnonzero(avail)
            s[idx] = np.linalg.slogdet(M + np.einsum("krp,krq->kpq", d.G[idx], d.G[idx]))[1]
            k = int(np.argmax(s))
            chosen.append(k)
            avail[k] = False
            M += d.contribution(k)
        return chosen

    t_ours, a = median_time(ours, 3)
    t_full, b = median_time(full, 1)
    return t_ours / steps, t_full / steps, a == b, len(G)


def main():
    one_blas_thread()  # for the process, as `plan` does
    ap = argparse.ArgumentParser()
    ap.add_argument("--candidates", type=int, nargs="+", default=[1000, 5000, 20000])
    ap.add_argument("--poses", type=int, nargs="+", default=[30, 60])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    robot = load_robot(ROBOT)
    rows = []
    for k in args.candidates:
        t_check, _ = median_time(lambda: candidate_poses(robot, k), args.repeats)
        for n in args.poses:
            t_plan, plan = median_time(lambda: make_plan(robot, n, candidates=k), args.repeats)
            rows.append(f"| {k} | {n} | {plan.feasible} | {t_plan:.2f} s | {t_check:.2f} s | {t_plan - t_check:.2f} s | "
                        f"{plan.max_sigma()[-1] * 1e3:.2f} mm | {plan.max_sigma(random=True)[-1] * 1e3:.2f} mm |")
            print(rows[-1], flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "factorgraph_cal.cli", "plan", str(ROBOT), "--configs", "60", "--out", tmp, "--quiet"]
        t_cli, _ = median_time(lambda: subprocess.run(cmd, check=True, capture_output=True), args.repeats)
    t_fast, t_lp, disagree, n_lp = feasibility_baseline(robot)
    t_ours, t_full, same, n_sel = selection_baseline(robot)
    body = f"""
`plan` on `data/reelax8.toml` with its defaults (ODR, D-optimal, ±0.30 m, ±5°, 5 mm clearance, 20 random draws
for the baseline curve). "plan": `make_plan` as the command calls it, median of {args.repeats}; "feasibility": sampling
and the three checks alone; "selection and the rest": information, greedy with exchange passes, random baseline,
visiting order. Most candidates fail the clearance check (the crossed cable pairs on each post pass 9 mm
apart at home).

| candidates | poses | feasible | plan | feasibility | selection and the rest | largest anchor σ, designed | random (median) |
|---|---|---|---|---|---|---|---|
""" + "\n".join(rows) + f"""

The whole command (`factorgraph-cal plan data/reelax8.toml --configs 60 --out DIR --quiet`, 5,000 candidates, child
process: interpreter, imports, plan.csv/json/md/html and figures): {t_cli:.2f} s median of {args.repeats} (target: under 10 s).

Baselines in the same run:
- wrench feasibility of {n_lp} candidates: vectorised nullspace-vertex test {t_fast * 1e3:.0f} ms, one scipy linprog
  per candidate {t_lp:.2f} s ({t_lp / t_fast:.0f}× slower); disagreements: {disagree}.
- one greedy step over {n_sel} feasible candidates: low-rank log det(I + G_k M⁻¹ G_kᵀ) {t_ours * 1e3:.1f} ms,
  full log det(M + H_k) per candidate {t_full * 1e3:.1f} ms ({t_full / t_ours:.1f}× slower); same choices: {same}.
"""
    write_section("Experiment design: plan time", body)
    print(body)


if __name__ == "__main__":
    main()

"""Experiment design (`plan`): its time against the number of candidates and poses, the whole command,
the vectorised feasibility and low-rank greedy step against their plain baselines, and the plan's
predicted σ against the σ calibrate reports at the plan's poses.

    python benchmarks/bench_plan.py [--candidates 1000 5000] [--poses 30 60] [--repeats 3] [--seeds 40] [--smoke]

On data/reelax8.toml with the command's defaults (ODR, D-optimal, ±0.30 m, ±5°, 5 mm clearance, 20
random draws for the baseline curve). Baselines in the same run: one scipy linprog per candidate
(`is_wrench_feasible`, what simulate does) against the vectorised nullspace-vertex test; the greedy step
scored by a full log det(M + H_k) per candidate against the low-rank log det(I + G_k M⁻¹ G_kᵀ).
Prediction: per method one plan of 24 poses (1,000 candidates, plan seed 4), then per seed data
measured at its poses and calibrated (robust none) from offsets ±5 cm off (design_study.reported_covariances).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from factorgraph_cal.design.optimal import Designer, design_problem, information_factors
from factorgraph_cal.design.plan import candidate_poses, make_plan
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.feasibility import sample_poses, wrench_feasible
from factorgraph_cal.model.robot import is_wrench_feasible
from factorgraph_cal.paper.design_study import reported_covariances
from results import median_time, section, smoke_parser, table

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"
CASES = (
    ("odr", False, "ODR (tracker)"),
    ("wls", False, "WLS (tracker poses)"),
    ("wls", True, "WLS self-calibration"),
    ("chi2", True, "χ² self-calibration"),
)


def feasibility_baseline(robot, n, repeats):
    P, R = sample_poses(robot.home_position(), (0.3, 0.3, 0.3), 5.0, n, np.random.default_rng(0))
    t_fast, fast = median_time(lambda: wrench_feasible(robot, P, R), repeats)
    t_lp, slow = median_time(lambda: np.array([is_wrench_feasible(robot, p, r) for p, r in zip(P, R)]), 1)
    return t_fast, t_lp, int((fast != slow).sum())


def selection_baseline(robot, candidates, steps, repeats):
    problem, cand = design_problem(robot, "odr", False), candidate_poses(robot, candidates)
    d = Designer(
        problem, information_factors(problem, cand.positions[cand.feasible], cand.rotations[cand.feasible])
    )

    def greedy(score):
        M, avail, chosen = d.regular.copy(), np.ones(len(d.G), bool), []
        for _ in range(steps):
            k = int(np.argmax(score(M, avail)))
            chosen.append(k)
            avail[k] = False
            M += d.contribution(k)
        return chosen

    def full(M, avail):
        s, idx = np.full(len(d.G), -np.inf), np.flatnonzero(avail)
        s[idx] = np.linalg.slogdet(M + np.einsum("krp,krq->kpq", d.G[idx], d.G[idx]))[1]
        return s

    t_ours, a = median_time(lambda: greedy(d.scores), repeats)
    t_full, b = median_time(lambda: greedy(full), 1)
    return t_ours / steps, t_full / steps, a == b, len(d.G)


def prediction(truth, seeds, cases):
    rows = []
    for method, self_calibration, label in cases:
        plan = make_plan(truth, 24, method, self_calibration, candidates=1000, seed=4, draws=0)
        C = reported_covariances(truth, plan, range(seeds))
        free = np.diag(plan.covariance) > 0
        ratio = np.sqrt(
            np.einsum("kii->ki", C)[:, free] / np.diag(plan.covariance)[free]
        )  # σ reported / σ predicted
        mean, se = (
            ratio.mean(axis=0),
            ratio.std(axis=0, ddof=1) / np.sqrt(seeds) if seeds > 1 else np.zeros(free.sum()),
        )
        rows.append(
            [
                label,
                f"{np.median(np.abs(ratio - 1).max(axis=1)):.2%}",
                f"{np.abs(mean - 1).max():.2%}",
                f"{se.max():.2%}",
            ]
        )
        print(rows[-1], file=sys.stderr, flush=True)
    return table(
        [
            "method",
            "one seed: gap (median over seeds)",
            f"mean σ over {seeds} seeds: gap",
            "its largest s.e.",
        ],
        rows,
    )


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--candidates", type=int, nargs="+", default=[1000, 5000])
    ap.add_argument("--poses", type=int, nargs="+", default=[30, 60])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lp", type=int, default=300, help="candidates of the linprog baseline")
    ap.add_argument("--seeds", type=int, default=40, help="seeds of the prediction table")
    args = ap.parse_args(argv)
    cases = CASES
    if args.smoke:
        args.candidates, args.poses, args.repeats, args.lp, args.seeds, cases = (
            [200],
            [8],
            1,
            10,
            2,
            CASES[:1],
        )
    robot = load_robot(ROBOT)
    rows = []
    for k in args.candidates:
        t_check, _ = median_time(lambda: candidate_poses(robot, k), args.repeats)
        for n in args.poses:
            t_plan, plan = median_time(lambda: make_plan(robot, n, candidates=k), args.repeats)
            rows.append(
                [
                    k,
                    n,
                    plan.feasible,
                    f"{t_plan:.2f} s",
                    f"{t_check:.2f} s",
                    f"{plan.max_sigma()[-1] * 1e3:.2f} mm",
                    f"{plan.max_sigma(random=True)[-1] * 1e3:.2f} mm",
                ]
            )
            print(rows[-1], file=sys.stderr, flush=True)
    k, n = args.candidates[-1], args.poses[-1]
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "factorgraph_cal.cli",
            "plan",
            str(ROBOT),
            "--configs",
            str(n),
            "--candidates",
            str(k),
            "--out",
            tmp,
            "--quiet",
        ]
        t_cli, _ = median_time(lambda: subprocess.run(cmd, check=True, capture_output=True), args.repeats)
    t_fast, t_lp, disagree = feasibility_baseline(robot, args.lp, args.repeats)
    t_step, t_full, same, n_sel = selection_baseline(
        robot, args.candidates[-1], 10 if not args.smoke else 2, args.repeats
    )
    body = f"""
`make_plan` as the command calls it, median of {args.repeats}; "feasibility": sampling and the checks alone.

{table(["candidates", "poses", "feasible", "plan", "of which feasibility", "largest anchor σ, designed", "random (median)"], rows)}

The whole command `factorgraph-cal plan data/reelax8.toml --configs {n} --candidates {k} --out DIR --quiet` (a fresh
process: imports, files and figures): {t_cli:.2f} s (target under 10 s). Baselines: wrench feasibility of {args.lp}
candidates, vectorised {t_fast * 1e3:.0f} ms against one linprog each {t_lp:.2f} s ({t_lp / t_fast:.0f}×), disagreements
{disagree}; one greedy step over {n_sel} candidates, low-rank {t_step * 1e3:.1f} ms against full log det {t_full * 1e3:.1f} ms
({t_full / t_step:.1f}×), same choices: {"yes" if same else "NO"}.

The plan's predicted σ against the σ calibrate reports (gap: largest over the parameters of |reported / predicted − 1|):

{prediction(robot, args.seeds, cases)}
"""
    return section("Experiment design: plan", __file__, argv if argv is not None else sys.argv[1:], body)


if __name__ == "__main__":
    print(main())

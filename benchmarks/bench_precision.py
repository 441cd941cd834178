"""Calibrate's σ with very precise sensors against a Monte Carlo of the estimate's spread and the plan.

    python benchmarks/bench_precision.py [--seeds 200] [--scales 0.01 0.003] [--baseline-tree DIR]

ReelAx8 (data/reelax8.toml), one plan per case (24 poses, 1,000 candidates, plan seed 4, made at the
stated noise), its cable-length and tracker σ scaled by --scales (σ_ρ = 0.1 mm × scale). Per seed s,
default_rng(s): the truth's attachments drawn about the file's with their stated σ (0.1 mm: calibrate
holds them at nominal and reports their effect, the consider term, which dominates at µm encoders), its
offsets ±5 cm from the nominal robot's (the start; χ²: the nominal anchors and offsets drawn about
the truth with their priors' σ, as χ² assumes), readings at the plan's poses with the scaled noise;
calibrate (robust none) from the nominal robot. The reference is the spread of the estimate's error
e = estimate − truth over the seeds, which no covariance formula enters:

- NEES/dim: the mean over seeds of eᵀ C⁻¹ e / dim on the free parameters, C what calibrate reported
  for that seed; 1 when the reported covariance is the estimate's (its standard error beside it);
- spread / σ: per parameter the RMS of e over seeds over the median reported σ (median and extreme
  over parameters; ±1/√(2·seeds) of sampling noise each);
- σ / plan: the largest gap of the median reported σ to design.predicted_covariance at the plan's robot.

``--baseline-tree DIR``: the same cases run by another checkout (e.g. ``git archive main`` unpacked),
in a subprocess with that tree first on sys.path, in the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "data" / "reelax8.toml"
CASES = (("wls", True, "WLS self-calibration"), ("chi2", True, "χ² self-calibration"), ("odr", False, "ODR (tracker)"),
         ("wls", False, "WLS (tracker poses)"))
EXACT = "χ² self-calibration, attachments exact (σ_b = 0)"
"""A case with the attachments known exactly (their σ 0: nothing held with a σ, no consider term), so that
the data's own covariance P_x is all that is reported: the frame's curvature (consider.frame_curvature)
is then the whole gap of a first-order covariance."""


def scaled(robot, scale: float):
    from dataclasses import replace

    u = robot.uncertainty
    return replace(robot, uncertainty=replace(u, cable_length=u.cable_length * scale, tracker_position=u.tracker_position * scale,
                                              tracker_rotation=u.tracker_rotation * scale))


def run_case(method: str, self_calibration: bool, scales, seeds: int, exact: bool = False) -> dict:
    """The figures of one case at every scale (this process's factorgraph_cal); ``exact``: the
    attachments' σ set to 0 (EXACT)."""
    import time
    from dataclasses import replace

    from factorgraph_cal.design.optimal import design_problem, predicted_covariance
    from factorgraph_cal.paper.design_study import measure
    from factorgraph_cal.uncertainty.identifiability import NotIdentifiable
    from factorgraph_cal.files.io import load_robot
    from factorgraph_cal.design.plan import make_plan
    from factorgraph_cal.calibration.solve import calibrate

    robot = load_robot(ROBOT)
    plan = make_plan(robot, 24, method, self_calibration, candidates=1000, seed=4, draws=0)
    if exact:
        robot = replace(robot, uncertainty=replace(robot.uncertainty, attachment=0.0))
    out = {}
    for scale in scales:
        nominal0 = scaled(robot, scale)
        predicted = np.sqrt(np.diag(predicted_covariance(design_problem(nominal0, method, self_calibration), plan.positions, plan.rotations)))
        errors, covariances, refused, seconds, iterations = [], [], [], [], []
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            b = nominal0.attachments + rng.normal(0.0, nominal0.uncertainty.attachment, nominal0.attachments.shape)
            if method == "chi2":  # the priors' means drawn about the truth with the priors' σ, as χ² assumes
                u = nominal0.uncertainty
                nominal = nominal0.with_parameters(anchors=nominal0.anchors + rng.normal(0.0, u.anchor, nominal0.anchors.shape),
                                                   offsets=nominal0.offsets + rng.normal(0.0, u.offset, robot.m))
            else:
                nominal = nominal0.with_parameters(offsets=nominal0.offsets + rng.choice([-0.05, 0.05], robot.m))
            truth = nominal0.with_parameters(attachments=b)
            meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
            start = time.perf_counter()
            try:
                r = calibrate(nominal, meas, method=method, self_calibration=self_calibration, robust="none")
            except NotIdentifiable as exc:
                refused.append(str(exc).splitlines()[0])
                continue
            seconds.append(time.perf_counter() - start)
            iterations.append(sum(stage.iterations for stage in r.diagnostics.stages))
            errors.append(np.r_[r.robot.anchors.ravel() - truth.anchors.ravel(), r.robot.offsets - truth.offsets])
            covariances.append(r.covariance.matrix)
        row = {"seeds": seeds, "refused": len(refused), "refusal": refused[0] if refused else "",
               "seconds": float(np.median(seconds)) if seconds else float("nan"),
               "iterations": float(np.median(iterations)) if iterations else float("nan")}
        if errors:
            e, C = np.array(errors), np.array(covariances)
            free = np.diag(C[0]) > 0
            e, C = e[:, free], C[:, free][:, :, free]
            nees = np.array([x @ np.linalg.solve(c, x) for x, c in zip(e, C)]) / free.sum()
            sigma = np.median(np.sqrt(np.einsum("kii->ki", C)), axis=0)
            spread = np.sqrt((e ** 2).mean(axis=0)) / sigma
            pred = predicted[free]
            row |= {"nees": float(nees.mean()), "nees_se": float(nees.std(ddof=1) / np.sqrt(len(nees))) if len(nees) > 1 else float("nan"),
                    "spread_median": float(np.median(spread)), "spread_min": float(spread.min()), "spread_max": float(spread.max()),
                    "plan_gap": float(np.abs(sigma / pred - 1).max()) if np.isfinite(pred).all() else float("inf")}
        out[str(scale)] = row
    return out


def worker(scales, seeds) -> dict:
    out = {label: run_case(method, self_cal, scales, seeds) for method, self_cal, label in CASES}
    return out | {EXACT: run_case("chi2", True, scales, seeds, exact=True)}


def timing_worker(scales, seeds) -> dict:
    """Median calibrate wall time and LM iterations of the χ² self-calibration cases (held and exact
    attachments) over ``seeds`` seeds, per scale (one tree's process; --timing)."""
    return {label: {str(scale): {k: run_case("chi2", True, [scale], seeds, exact)[str(scale)][k] for k in ("seconds", "iterations")}
                    for scale in scales} for label, exact in (("χ² self-calibration", False), (EXACT, True))}


def in_tree(tree: Path, scales, seeds, function: str = "worker") -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OPENBLAS_NUM_THREADS="1")
    code = (f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_precision as b; "
            f"print(json.dumps(b.{function}({list(scales)!r}, {seeds})))")
    run = subprocess.run([sys.executable, "-c", code], env=env, cwd=str(tree), capture_output=True, text=True, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--scales", type=float, nargs="+", default=[0.01, 0.003])
    ap.add_argument("--baseline-tree", type=Path, help="another checkout (e.g. main, unpacked) run beside ours")
    ap.add_argument("--section", default="Numerical conditioning at µm encoders (bench_precision)")
    ap.add_argument("--timing", type=int, metavar="ROUNDS",
                    help="only time the χ² cases: ROUNDS rounds, each running --seeds seeds in every tree in turn (medians over all)")
    args = ap.parse_args()
    trees = {"now": ROOT} | ({"before": args.baseline_tree.resolve()} if args.baseline_tree else {})
    if args.timing:
        return time_cases(args, trees)
    results = {name: in_tree(tree, args.scales, args.seeds) for name, tree in trees.items()}
    lines = ["| case | scale (σ_ρ) | tree | refused | NEES/dim (± se) | spread / σ: median [min, max] | σ / plan, largest gap "
             "| calibrate: median s (LM iterations) |",
             "|---|---|---|---|---|---|---|---|"]
    for label in [c[2] for c in CASES] + [EXACT]:
        for scale in args.scales:
            for name in trees:
                r = results[name][label][str(scale)]
                if "nees" in r:
                    figures = (f"{r['nees']:.3g} ± {r['nees_se']:.2g} | {r['spread_median']:.3f} [{r['spread_min']:.3f}, {r['spread_max']:.3f}] | "
                               f"{100 * r['plan_gap']:.3g} %")
                else:
                    figures = "– | – | –"
                timing = f"{r['seconds']:.2f} ({r['iterations']:.0f})" if "seconds" in r and np.isfinite(r["seconds"]) else "–"
                refused = f"{r['refused']}/{r['seeds']}" + (f" ({r['refusal'][:60]}…)" if r["refused"] else "")
                lines.append(f"| {label} | {scale:g} ({100 * scale:g} µm) | {name} | {refused} | {figures} | {timing} |")
        print("\n".join(lines[-len(args.scales) * len(trees):]), flush=True)
    body = (f"ReelAx8, 24 designed poses per case, {args.seeds} seeds (truth attachments drawn with their 0.1 mm, the readings' "
            "noise), calibrate --robust none. NEES/dim: mean eᵀC⁻¹e/dim of the estimate's error against the covariance calibrate "
            "reported (1 when right); spread / σ: per parameter RMS error over seeds / median reported σ (sampling noise "
            f"±{1 / np.sqrt(2 * args.seeds):.1%}); σ / plan: median reported σ against design.predicted_covariance; "
            "calibrate: median wall time of one calibrate call and of its LM iterations (every stage), over the seeds."
            + (f" before: `{args.baseline_tree}`, in the same run." if args.baseline_tree else "") + "\n\n" + "\n".join(lines))
    from results import write_section

    write_section(args.section, body)


def time_cases(args, trees) -> None:
    """--timing: the χ² cases' calibrate time, the trees interleaved round by round (a shared machine's
    load then falls on both alike); the median of the rounds' medians."""
    rounds = {name: [] for name in trees}
    for _ in range(args.timing):
        for name, tree in trees.items():
            rounds[name].append(in_tree(tree, args.scales, args.seeds, "timing_worker"))
    lines = ["| case | scale (σ_ρ) | " + " | ".join(f"{name}: median s (LM iterations)" for name in trees) + " |",
             "|---|---|" + "---|" * len(trees)]
    for label in ("χ² self-calibration", EXACT):
        for scale in args.scales:
            cells = []
            for name in trees:
                runs = [r[label][str(scale)] for r in rounds[name]]
                cells.append(f"{np.median([r['seconds'] for r in runs]):.3f} ({np.median([r['iterations'] for r in runs]):.0f})")
            lines.append(f"| {label} | {scale:g} ({100 * scale:g} µm) | " + " | ".join(cells) + " |")
    print("\n".join(lines), flush=True)
    body = (f"calibrate (robust none) of the benchmark's χ² cases on seeds 0–{args.seeds - 1}, {args.timing} rounds, each running "
            "every tree once in turn in its own process (OPENBLAS_NUM_THREADS=1): the median over the rounds of each round's "
            "median wall time per calibrate call, and its LM iterations (every stage)."
            + (f" before: `{args.baseline_tree}`." if args.baseline_tree else "") + "\n\n" + "\n".join(lines))
    from results import write_section

    write_section(args.section, body)


if __name__ == "__main__":
    main()

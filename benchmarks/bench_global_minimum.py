"""Self-calibration that finds the global minimum (issue 11 §5): on how many seeds WLS and χ²
self-calibration reach it (χ² test p > 1e-3) from nominal values off by their stated σ, with the
restart from the level start against the first fit alone (the baseline, in the same run), and what
it costs.

    python benchmarks/bench_global_minimum.py [--seeds 10]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from scipy.stats import chi2

from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.uncertainty.identifiability import NotIdentifiable
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.model.measurements import IDENTIFICATION
from factorgraph_cal.calibration.level_start import SCREEN_ROTATION_SIGMA, fit_self_calibration
from factorgraph_cal.calibration.pipeline import choose_gauges, fit, initial_poses
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.model.blas import one_blas_thread

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
TAIL = 1e-3
IRMA8 = dict(workspace=(0.2, 0.2, 0.2), rotation_deg=6.5)
CASES = [  # (label, robot file, simulate keywords)
    ("ReelAx8, simulate's defaults (4 gross errors)", "reelax8.toml", {}),
    ("IRMA8-like, ±6.5°, no gross error", "irma8like.toml", dict(IRMA8, outliers=0)),
    ("IRMA8-like, ±6.5°, 4 gross errors", "irma8like.toml", IRMA8),
    ("IRMA8-like, ±20°, no gross error", "irma8like.toml", dict(IRMA8, rotation_deg=20.0, outliers=0)),
    ("CoGiRo-like suspended, 4 gross errors", "cogirolike.toml", dict(configs=50, validation=10, workspace=(3, 2, 1), rotation_deg=5)),
]


def solve(nominal, measurements, method, restart, held=True):
    """The fit of calibrate (screening from FK_LS with the nominal values, least squares without the
    outliers), with the restart (``restart``: the default path) or without it (the baseline);
    ``held``: the restart's screening holds the platforms near level (the default path), or leaves the
    rotations free (the restart before that prior, a baseline). Returns (χ² test p, seconds, restarted)."""
    t = time.perf_counter()
    with one_blas_thread():
        ident = measurements.of_set(IDENTIFICATION)
        gauge, b_gauge, _ = choose_gauges(nominal, method, True, False)
        problem = Problem(nominal, ident, method, True, False, gauge, b_gauge)
        values0 = initial_values(problem, initial_poses(nominal, ident, True, []))
        stages = []
        graph0 = build_graph(problem, values0)
        if restart:
            done = fit_self_calibration(problem, values0, "welsch", "complete", 200, stages, [], graph0,
                                        SCREEN_ROTATION_SIGMA if held else None)
        else:
            done = fit(problem, values0, "welsch", "complete", 200, stages, [], graph0)
    restarted = any(s.name.startswith("level start") for s in stages)
    return chi2.sf(done.chi2, done.dof), time.perf_counter() - t, restarted


def run_case(robot, keywords, method, seeds):
    before, free, after, restarts, refused, t_before, t_after, t_plain, t_restarted = 0, 0, 0, 0, 0, [], [], [], []
    for seed in range(seeds):
        data = simulate(robot, seed=seed, **keywords)
        p0, dt0, _ = solve(data.nominal_robot, data.measurements, method, False)
        free += solve(data.nominal_robot, data.measurements, method, True, held=False)[0] > TAIL
        p1, dt1, restarted = solve(data.nominal_robot, data.measurements, method, True)
        try:
            result = calibrate(data.nominal_robot, data.measurements, method=method, self_calibration=True)
            assert abs(chi2.sf(result.diagnostics.chi2, result.diagnostics.dof) - p1) <= 1e-9 * max(p1, 1e-300) + 1e-300  # calibrate runs this fit
        except NotIdentifiable:  # the fit kept removed so many configurations that its covariance is singular
            refused += 1
            p1 = 0.0
        before += p0 > TAIL
        after += p1 > TAIL
        restarts += restarted
        t_before.append(dt0)
        t_after.append(dt1)
        (t_restarted if restarted else t_plain).append(dt1 / dt0)
    return before, free, after, restarts, refused, statistics.median(t_before), statistics.median(t_after), t_plain, t_restarted


def ratio(values):
    return f"{statistics.median(values):.2f}×" if values else "–"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    rows = []
    for label, name, keywords in CASES:
        robot = load_robot(ROOT / "data" / name)
        for method in ("wls", "chi2"):
            b, f, a, r, n, tb, ta, plain, restarted = run_case(robot, keywords, method, args.seeds)
            rows.append(f"| {label} | {method} | {b}/{args.seeds} | {f}/{args.seeds} | {a}/{args.seeds} | {r} | {n} | {tb:.2f} s | {ta:.2f} s | "
                        f"{ratio(plain)} | {ratio(restarted)} |")
            print(rows[-1], flush=True)
    body = f"""
Self-calibration (`calibrate(..., self_calibration=True)`, default robust kernel) from the nominal
values `simulate` writes (the truth off by one draw of the stated σ), {args.seeds} seeds per case
(seeds 0…{args.seeds - 1}). A seed reaches the global minimum when the final χ² passes its test
(p > 1e-3). *First fit alone* is the baseline, run on the same data in the same run: screening from
FK_LS with the nominal values and least squares without the outliers, no restart. *With restart*
is the default path: the same, then, only if that solution fails the χ² test, the same fit again
from the level start (factorgraph_cal/calibration/level_start.py; Huber, then Cauchy if that fails too), its
robust screening with the platforms held near level (a rotation prior of σ SCREEN_ROTATION_SIGMA =
0.05 rad, not in the least-squares solve after it), keeping the first that passes. *Restart, rotations
free* is the restart as it was before that prior (a second baseline, same run: it reproduces this
section's figures of 2026-12-14, 9/10 and 6/10 with 4 gross errors); `calibrate` on the same
data is checked to give the same χ². Times: median wall time of the fit (what `calibrate` adds,
validation and covariance, is the same for both), and the median ratio of the default path to the
first fit alone, on the seeds without and with a restart. data/irma8like.toml is a
1.2 × 1.0 × 1.0 m frame with anchors on two levels and ReelAx8's stated σ (2 cm anchors, 10 cm
offsets); its poses are in ±0.2 m. data/cogirolike.toml is the suspended robot of
tests/test_suspended.py (anchors on top only, at 5.4 m; 1 cm anchor and 5 cm offset σ), 40
identification configurations in ±(3, 2, 1) m: a seed on the mirror branch above the anchors would
fail the χ² test.

| case | method | global minimum, first fit alone | restart, rotations free | global minimum, with restart | seeds restarted | refused by calibrate (not identifiable) | first fit alone | with restart | ratio, no restart | ratio, restarted |
|---|---|---|---|---|---|---|---|---|---|---|
""" + "\n".join(rows) + """

Where the restart does not get out the first fit is kept and the χ² warning reports it, as before. Other strategies tried on the IRMA8-like case without
gross errors, from FK_LS, are in level_start.py's docstring (a homotopy in the priors' σ: 3 of 10).
"""
    write_section("Self-calibration: global minimum (issue 11 §5)", body)


if __name__ == "__main__":
    main()

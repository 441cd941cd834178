"""The elastic catenary: calibration with the catenary model against the ideal model, same run.

    python benchmarks/bench_catenary.py [--sizes 60 500] [--linear-mass 0.2] [--stiffness 9e4] [--repeats 3]

The suspended CoGiRo-like robot of data/cogirolike.toml (15 m × 11 m, 100 kg platform; tension_min
raised to 100 N, which a heavy rope needs not to go slack), simulated on the same poses (workspace
±3 × 2 × 1 m, 5°) three times: with inextensible cables (ideal model: eq 1, GTSAM's built-in C++ factor
inside its C++ LM), with elastic cables of EA = --stiffness N, and with elastic cables of
--linear-mass kg/m as well (catenary model: one cable-model CustomFactor per configuration whose sag
terms come from the vectorised Irvine solve, catenary.py; Python drives LM with the batch). Tensions
from the tension distribution measured with σ_τ = 1 N (tau columns). Each is calibrated with
`calibrate`'s defaults (ODR, Welsch screening, Marginals covariance, validation): the path a user takes.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate

from results import median_time, write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "cogirolike.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[60, 500])
    ap.add_argument("--linear-mass", type=float, default=0.2)
    ap.add_argument("--stiffness", type=float, default=9e4)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    base = load_robot(ROBOT)
    ideal = replace(base, tension_min=100.0, uncertainty=replace(base.uncertainty, tension=1.0))
    elastic = replace(ideal, stiffness=np.full(ideal.m, args.stiffness))
    heavy = replace(elastic, linear_mass=np.full(ideal.m, args.linear_mass))
    models = (("ideal", ideal), ("elastic", elastic), ("catenary", heavy))
    rows = []
    for n in args.sizes:
        t, notes = {}, {}
        for name, robot in models:
            d = simulate(robot, configs=n + 10, validation=10, outliers=0, seed=11, workspace=(3.0, 2.0, 1.0), rotation_deg=5.0)
            nominal = d.nominal_robot.with_parameters(stiffness=robot.stiffness)
            nominal = replace(nominal, linear_mass=robot.linear_mass)
            t[name], res = median_time(lambda: calibrate(nominal, d.measurements), args.repeats)
            assert res.estimate.cable_model == ("inextensible" if name == "ideal" else name), res.estimate.cable_model
            assert not res.warnings, (name, res.warnings)
            stages = "+".join(str(s.iterations) for s in res.diagnostics.stages)
            notes[name] = f"{t[name]:.2f} s ({stages}; χ² {res.diagnostics.chi2:.0f}/{res.diagnostics.dof})"
        rows.append(f"| {n} | {notes['ideal']} | {notes['elastic']} | {notes['catenary']} | {t['elastic'] / t['ideal']:.2f}× | "
                    f"**{t['catenary'] / t['ideal']:.2f}×** | {t['catenary'] / t['elastic']:.2f}× |")
        print(rows[-1], flush=True)
    body = f"""
CoGiRo-like suspended robot (data/cogirolike.toml, tension_min 100 N), ODR calibration with `calibrate`'s
defaults (Welsch screening, final least squares, Marginals, 10 validation configurations), no outliers,
seed 11, each model on data simulated with it. Ideal: inextensible cables, eq 1 in GTSAM's built-in factor
and C++ LM. Elastic: EA = {args.stiffness:g} N, measured tensions (σ_τ = 1 N), the cable-model factor per
configuration, Python-driven LM with the batch. Catenary: the same with {args.linear_mass:g} kg/m of cable (the sag
terms by the vectorised Irvine solve, catenary.py). Median of {args.repeats} runs; LM iterations per stage and
the final χ²/dof in brackets.

| configurations | ideal model | elastic model | catenary model | elastic / ideal | catenary / ideal (target ≤ 3×) | catenary / elastic |
|---|---|---|---|---|---|---|
{chr(10).join(rows)}
"""
    write_section("Elastic catenary: calibration against the ideal model", body)
    print(body)


if __name__ == "__main__":
    main()

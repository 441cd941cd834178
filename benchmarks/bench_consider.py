"""The cost of the consider covariance (held attachments keep their stated σ, consider.py).

    python benchmarks/bench_consider.py [--sizes 500 2000] [--repeats 5]

On simulated ReelAx8 data without outliers, ODR, the default path (`calibrate(robot, meas)`,
robust screening included):
- the consider term alone: the wall time of `consider_covariance` inside that call (Jacobians,
  pose-eliminated cross information Λxc, S Σc Sᵀ);
- the calibration with it (the bundled σ_b = 0.1 mm) against the same calibration with σ_b = 0,
  which computes no consider term (the baseline: the solve and everything else are identical),
  run alternately in the same run;
- an incremental session holding the same data: `covariance()` with the term against the joint
  marginal alone (σ_b = 0), and the session's update latency for comparison.
Medians over repeats.
"""
from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

from factorgraph_cal.uncertainty import consider
from factorgraph_cal.calibration import solve
from factorgraph_cal.session.incremental import IncrementalCalibration
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.calibration.solve import calibrate

from results import write_section

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"


def dataset(n: int, seed: int = 5):
    robot = replace(load_robot(ROBOT), platform_mass=None)  # as bench_calibrate: the feasibility LP is not what is timed
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=seed)
    return data.nominal_robot, data.measurements


def with_attachment_sigma(robot, sigma):
    return replace(robot, uncertainty=replace(robot.uncertainty, attachment=sigma))


TERM: list[float] = []


def timed_consider(problem, values, covariance):
    t = time.perf_counter()
    out = consider.consider_covariance(problem, values, covariance)
    if out[1]:  # a term was computed (σ_b = 0 returns at once)
        TERM.append(time.perf_counter() - t)
    return out


def median(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    solve.consider_covariance = timed_consider  # the call calibrate makes, timed where it is made
    rows, session_rows = [], []
    for n in args.sizes:
        robot, meas = dataset(n)
        exact = with_attachment_sigma(robot, 0.0)
        with_term, without, ratios = [], [], []
        TERM.clear()
        for _ in range(args.repeats):  # alternately, so that the machine's load hits both alike
            t = time.perf_counter()
            calibrate(exact, meas)
            without.append(time.perf_counter() - t)
            t = time.perf_counter()
            result = calibrate(robot, meas)
            with_term.append(time.perf_counter() - t)
            ratios.append(with_term[-1] / without[-1])
        assert result.covariance.considered and len(TERM) == args.repeats
        term = statistics.median(TERM)
        rows.append(f"| {n} | {term * 1e3:.1f} ms | {statistics.median(with_term):.2f} s | {statistics.median(without):.2f} s "
                    f"| {statistics.median(ratios):.3f}× | {100 * term / statistics.median(with_term):.1f} % |")
        print(rows[-1], flush=True)
        sessions = {}
        for label, r in (("held", robot), ("exact", exact)):
            s = IncrementalCalibration(r, method="odr")
            s.load(meas)
            sessions[label] = s
        cov_held = median(sessions["held"].covariance, args.repeats)
        cov_exact = median(sessions["exact"].covariance, args.repeats)
        k = [0]

        def update():  # one more configuration, as in bench_incremental (a copy of one, new id)
            row = meas.subset([k[0] % len(meas)])
            k[0] += 1
            sessions["exact"].add(replace(row, ids=(f"extra{k[0]}",)))

        latency = median(update, args.repeats)
        session_rows.append(f"| {n} | {cov_held * 1e3:.1f} ms | {cov_exact * 1e3:.1f} ms | {latency * 1e3:.1f} ms |")
        print(session_rows[-1], flush=True)
    body = f"""
Simulated ReelAx8 data without outliers, ODR, the default path `calibrate(robot, meas)` (robust
screening included) with the bundled σ_b = 0.1 mm, whose attachments are held and considered,
against the same calibration with σ_b = 0 (no consider term; the solve is the same), alternately
in the same run; medians over {args.repeats} repeats. *Consider term*: the wall time of
`consider_covariance` inside the call (numpy: the cable and pose Jacobians at the solution, the
pose-eliminated cross information Λxc, S = −P_x Λxc, S Σc Sᵀ), and its share of the call: the
figures to read. The two calibrations' own medians and their ratio (median of the per-repeat
ratios) carry the shared machine's noise, which is larger than the term.

| configurations | consider term | calibrate with it | calibrate without (σ_b = 0) | ratio | share |
|---|---|---|---|---|---|
{chr(10).join(rows)}

Incremental session holding the same data (`load`): `covariance()` with the term against the joint
marginal alone (σ_b = 0), and one update (`add` of one more configuration, σ_b = 0) for scale. The
session computes the term when σ are asked for (estimate, covariance, to_json), not after every
update; its per-update σ history is the data's.

| configurations | covariance() with the term | without (σ_b = 0) | one update |
|---|---|---|---|
{chr(10).join(session_rows)}
"""
    write_section("Consider covariance of held parameters", body)


if __name__ == "__main__":
    main()

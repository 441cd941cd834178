"""Incremental calibration (`stream`, a session of the service): iSAM2 update latency by size and cable
model, the estimate's latency after an update, and a stream against batch `calibrate` re-run after every
configuration (the baseline).

    python benchmarks/bench_session.py [--sizes 100 1000] [--models-size 150] [--compare 200] [--smoke]

ODR sessions on simulated ReelAx8 data (no outliers, seed 3), one configuration per update, default
robust screening. Latency: the wall time of `IncrementalCalibration.add` (innovation test, iSAM2 update,
marginal σ of every parameter), median and p95 over the WINDOW updates that end at each size; estimate:
the CPU time of `estimate()` (what `stream` prints after every row) after each of those updates. Batch is
timed at every 10th size and summed over all sizes by linear interpolation.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.session.incremental import IncrementalCalibration
from results import section, smoke_parser, table

ROBOT = Path(__file__).resolve().parents[1] / "data" / "reelax8.toml"
WINDOW = 50


def models():
    """(name, robot) of the cable models: ReelAx8 ideal, with 3 cm pulleys, elastic."""
    base = load_robot(ROBOT)
    ideal = replace(base, platform_mass=None)
    pulleys = replace(
        ideal, pulley_radius=np.full(base.m, 0.03), pulley_axis=np.tile([0.0, 0.0, 1.0], (base.m, 1))
    )
    elastic = replace(
        base,
        stiffness=np.full(base.m, 9e4),
        platform_mass=10.0,
        uncertainty=replace(base.uncertainty, tension=1.0, stiffness=0.05),
    )
    return [
        ("ideal (built-in factors)", ideal),
        ("pulleys, r = 3 cm", pulleys),
        ("elastic, EA 9·10⁴ N, 10 kg", elastic),
    ]


def stream(robot, meas, window):
    """(latency of every add, CPU time of estimate() after each of the last ``window`` adds)."""
    session = IncrementalCalibration(robot, method="odr")
    adds, estimates = [], []
    for k in range(len(meas)):
        t0 = time.perf_counter()
        session.add(meas.subset([k]))
        adds.append(time.perf_counter() - t0)
        if k >= len(meas) - window:
            c0 = time.process_time()
            session.estimate()
            estimates.append(time.process_time() - c0)
    return np.array(adds), np.array(estimates)


def latency_rows(name, robot, sizes, window):
    data = simulate(robot, configs=max(sizes), validation=0, outliers=0, seed=3)
    adds, estimates = stream(data.nominal_robot, data.measurements, window)
    rows = []
    for n in sizes:
        w = adds[n - window : n] * 1e3
        est = f"{np.median(estimates) * 1e3:.1f} ms" if n == max(sizes) else ""
        rows.append([name, n, f"{np.median(w):.1f} ms", f"{np.percentile(w, 95):.1f} ms", est])
        print(rows[-1], file=sys.stderr, flush=True)
    return rows


def against_batch(n):
    robot = replace(load_robot(ROBOT), platform_mass=None)
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=4)
    meas = data.measurements
    t0 = time.perf_counter()
    stream(data.nominal_robot, meas, 0)
    total = time.perf_counter() - t0
    sizes, batch = list(range(10, n + 1, 10)), []
    for k in sizes:
        t0 = time.perf_counter()
        calibrate(data.nominal_robot, meas.subset(np.arange(k)), method="odr")
        batch.append(time.perf_counter() - t0)
    batch_total = float(np.interp(np.arange(1, n + 1), sizes, batch).sum())
    return total, batch_total, len(sizes)


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument(
        "--models-size", type=int, default=150, help="configurations of the pulley and elastic sessions"
    )
    ap.add_argument("--compare", type=int, default=200, help="configurations of the stream against batch")
    args = ap.parse_args(argv)
    window = WINDOW
    if args.smoke:
        args.sizes, args.models_size, args.compare, window = [12], 12, 20, 4
    (_, ideal), *others = models()
    rows = latency_rows("ideal (built-in factors)", ideal, args.sizes, window)
    for name, robot in others:
        rows += latency_rows(name, robot, [args.models_size], window)
    total, batch, solves = against_batch(args.compare)
    body = f"""
{table(["cable model", "configurations", "update latency, median", "p95", f"estimate() after an update (CPU, median of {window})"], rows)}

Stream of {args.compare} configurations: {total:.2f} s; batch `calibrate` after every configuration on the same data
(the baseline): {batch:.1f} s ({solves} solves timed, interpolated over all sizes). Ratio {batch / total:.0f}× (target:
at least 20×; p95 at 1,000 configurations under 50 ms).
"""
    return section(
        "Incremental calibration: update latency, estimate, stream against batch",
        __file__,
        argv if argv is not None else sys.argv[1:],
        body,
    )


if __name__ == "__main__":
    print(main())

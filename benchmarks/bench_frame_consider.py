"""Held attachments with the tracker frame estimated: is the reported covariance honest, many seeds.

    python benchmarks/bench_frame_consider.py [--seeds 30]

ReelAx8 (data/reelax8.toml, its σ_b = 0.1 mm held) with three reference points, 60 configurations
measured by a tracker 5 mm and 2 mrad off the base frame, 1–3 targets seen per configuration and
tracker poses in none or half of them, 2 gross cable errors (the data of tests/test_tracker_frame.py),
calibrated with `--tracker-frame estimate` tied by the references or by the anchors' priors. Per
seed, the joint NEES of the base-frame anchors and offsets (32 dimensions) against the truth with
three covariances of the same run:
- reported: the consider term in the tracker's frame on the joint covariance of [W, parameters],
  propagated to the base frame (solve.py since this benchmark);
- base-frame consider (the previous computation, the baseline): S = −P_x Λxc with P_x the
  base-frame covariance, whose anchors W a_i carry W's uncertainty, and Λxc the cable factors';
- data only: no consider term.
Figures: mean NEES per dimension (1 when honest), the share of seeds inside the 95 % ellipsoid, and
the share with joint p < 1e-3 (0.1 % when honest). Tied by the references, W is known to the
tracker's accuracy and the two consider computations agree; tied by the anchors' priors, W is as
uncertain as the nominal anchors and the base-frame computation is overconfident.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_tracker_frame import REFERENCES, dataset, errors  # noqa: E402  (the test's data)

from factorgraph_cal.uncertainty import consider  # noqa: E402
from factorgraph_cal.graph.factor_graph import Problem  # noqa: E402
from factorgraph_cal.files.io import load_robot  # noqa: E402
from factorgraph_cal.calibration.solve import calibrate  # noqa: E402
from factorgraph_cal.calibration.tracker_frame import in_base_frame  # noqa: E402

from results import write_section  # noqa: E402


def base_frame_consider(result, meas, references) -> np.ndarray:
    """The previous computation: consider_at in the base frame on the base-frame covariance of the data."""
    ids = result.diagnostics.identification_ids
    ident = in_base_frame(meas.subset(np.isin(meas.ids, ids)), result.tracker_frame)
    refs = tuple((n, result.estimate.nominal.references[n], m) for n, m in (references or {}).items())
    problem = Problem(result.estimate.nominal, ident, result.method, estimate_frame=True, references=refs)
    rows = [result.poses.ids.index(c) for c in ident.ids]
    return consider.consider_at(problem, result.robot, result.poses.positions[rows], result.poses.rotations[rows],
                                result.covariance.data_matrix.copy())[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=30)
    args = ap.parse_args()
    robot = replace(load_robot(ROOT / "data" / "reelax8.toml"), references=REFERENCES)
    kinds = ("reported", "base-frame consider (before)", "data only")
    lines = ["| tracker poses | tie | covariance | mean NEES / dim | inside 95 % | p < 1e-3 |", "|---|---|---|---|---|---|"]
    for fraction in (0.0, 0.5):
        for tie in ("references", "priors"):
            nees = {k: [] for k in kinds}
            for seed in range(args.seeds):
                data, meas = dataset(robot, seed, fraction)
                refs = data.references if tie == "references" else None
                result = calibrate(data.nominal_robot, meas, tracker_frame="estimate", references=refs)
                e = errors(result, data.true_robot)
                n = len(e)
                for kind, C in zip(kinds, (result.covariance.matrix, base_frame_consider(result, meas, refs), result.covariance.data_matrix)):
                    nees[kind].append(e @ np.linalg.solve(C[:n, :n], e))
            for kind in kinds:
                v = np.array(nees[kind])
                lines.append(f"| {'none' if fraction == 0 else 'half'} | {tie} | {kind} | {v.mean() / n:.2f} | "
                             f"{100 * np.mean(v <= chi2.ppf(0.95, n)):.0f} % | {100 * np.mean(chi2.sf(v, n) < 1e-3):.0f} % |")
            print("\n".join(lines[-3:]), flush=True)
    body = (f"{__doc__.split(chr(10), 4)[4].strip()}\n\n{args.seeds} seeds per row (data seeds 0–{args.seeds - 1}), "
            "the 32 base-frame anchors and offsets.\n\n" + "\n".join(lines))
    write_section("Consider covariance with the tracker frame estimated", body)


if __name__ == "__main__":
    main()

"""Calibrate the bundled ReelAx8-like robot from its laser-tracker measurements (ODR, §3.3 of Inria RR-7879).

    python examples/tracker_calibration.py [OUT]

Writes OUT/results.json, robot.toml, poses.csv, the inputs' copies and the report (report.html,
report.md), as `factorgraph-cal calibrate ... --out OUT` does; OUT is a new temporary folder if not given.
"""

import sys
import tempfile
from pathlib import Path

import factorgraph_cal as fc

DATA = Path(__file__).resolve().parents[1] / "data" / "reelax8"
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="tracker_calibration_"))

robot = fc.load_robot(DATA / "robot.toml")  # the nominal robot
data = fc.load_measurements(DATA / "measurements.csv", robot)
result = fc.calibrate(robot, data, method="odr")  # anchors and offsets, poses estimated, robust to outliers
result.save(out, report=True)
print(result.summary())
outliers = ", ".join(o.config for o in result.diagnostics.outliers)
print(f"\nσ(a3.z) = {result.sigma('a3.z') * 1e3:.2f} mm; outliers removed: {outliers}")
print(f"wrote {out / 'results.json'} and {out / 'report.html'}")

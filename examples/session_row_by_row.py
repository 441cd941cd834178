"""An incremental calibration (iSAM2) fed the bundled measurements one row at a time, as a robot
measuring them would, then refined to the batch estimate.

    python examples/session_row_by_row.py [OUT]

Each row is checked as the service and `factorgraph-cal stream` check theirs (files.rows). Writes
OUT/robot.toml, the session's identified robot (a temporary folder if not given).
"""

import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

import factorgraph_cal as fc
from factorgraph_cal.files.rows import measurements_from_rows

DATA = Path(__file__).resolve().parents[1] / "data" / "reelax8"
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="session_"))

robot = fc.load_robot(DATA / "robot.toml")
session = fc.IncrementalCalibration(robot, method="odr")
with open(DATA / "measurements.csv", newline="") as f:
    for k, row in enumerate(csv.DictReader(f), 1):
        session.add(measurements_from_rows([row], robot, where=f"row {k}"))
        if k % 5 == 0:
            estimate = session.estimate()
            if estimate.identifiable:
                largest = estimate.sigmas.max() * 1e3
                print(f"{k:3d} rows: largest σ {largest:.2f} mm, outliers kept out: {estimate.outliers}")
            else:
                print(f"{k:3d} rows: not identifiable yet ({estimate.state})")
session.refine()  # re-test the outliers and relinearise everything: the batch estimate
estimate = session.estimate()
batch = fc.calibrate(robot, fc.load_measurements(DATA / "measurements.csv", robot), method="odr")
gap = np.abs(estimate.robot.anchors - batch.robot.anchors).max()
print(f"final: {estimate.configurations} configurations, anchors within {gap * 1e3:.1e} mm of batch")
fc.save_robot(estimate.robot, out / "robot.toml")
print(f"wrote {out / 'robot.toml'}")

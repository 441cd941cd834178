"""Calibrate, then certify the calibration: its checks and a Monte Carlo test of its covariance.

    python examples/certify.py [OUT] [TRIALS]

Each of the TRIALS (default 100) re-measures the identified robot at the estimated poses with the
robot file's noise, calibrates again and compares the spread of the estimates with the reported
covariance (NEES), as `factorgraph-cal certify OUT` does. Writes OUT/certificate.json beside the results.
"""

import sys
import tempfile
from pathlib import Path

import factorgraph_cal as fc
from factorgraph_cal.report.certify import write_certificate

DATA = Path(__file__).resolve().parents[1] / "data" / "reelax8"
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="certify_"))
trials = int(sys.argv[2]) if len(sys.argv) > 2 else 100

robot = fc.load_robot(DATA / "robot.toml")
fc.calibrate(robot, fc.load_measurements(DATA / "measurements.csv", robot), method="odr").save(out)
certificate = fc.certify(out, trials=trials, progress=False)
print(certificate.table())
written = write_certificate(certificate, out)
print(f"{'certified' if certificate.certified else 'NOT certified'}; wrote {written}")

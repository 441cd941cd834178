"""Self-calibration of the bundled robot: from its cable lengths alone, no tracker (§3.1, WLS).

    python examples/self_calibration.py [OUT]

The tracker readings are not used to calibrate; they only measure, on the held-out validation
configurations, how far the self-calibrated robot's poses are from the real ones (§4.4.4).
Writes OUT/results.json, robot.toml, poses.csv and the inputs' copies (a temporary folder if not given).
"""

import sys
import tempfile
from pathlib import Path

import factorgraph_cal as fc

DATA = Path(__file__).resolve().parents[1] / "data" / "reelax8"
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="self_calibration_"))

robot = fc.load_robot(DATA / "robot.toml")
data = fc.load_measurements(DATA / "measurements.csv", robot)
result = fc.calibrate(robot, data, method="wls", self_calibration=True)
result.save(out)
print(result.summary())
before, after = result.validation.displacement_initial, result.validation.displacement_final
print(
    f"\nvalidation positioning error: {before.positioning.mean():.2f} % with the nominal robot, "
    f"{after.positioning.mean():.2f} % self-calibrated ({result.validation.registration})"
)
print(f"wrote {out / 'results.json'}")

"""Plan where to measure, measure there, calibrate: the predicted σ of the plan against the σ obtained.

    python examples/plan_then_calibrate.py [OUT] [CONFIGS]

The plan picks CONFIGS (default 20) feasible poses that determine the parameters best (D-optimal,
`factorgraph-cal plan`). The robot "as built" is the bundled truth (data/reelax8/truth.toml): it
is measured at the planned poses with the robot file's noise, as a real robot would be. Writes
OUT/plan/ (plan.csv, plan.html …) and the calibration in OUT/ (a temporary folder if not given).
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

import factorgraph_cal as fc
from factorgraph_cal.design.plan import write_plan
from factorgraph_cal.files.io import load_truth
from factorgraph_cal.files.simulate import tracker_readings
from factorgraph_cal.model.robot import cable_lengths

DATA = Path(__file__).resolve().parents[1] / "data" / "reelax8"
out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="plan_"))
configs = int(sys.argv[2]) if len(sys.argv) > 2 else 20

robot = fc.load_robot(DATA / "robot.toml")  # the nominal robot: all a plan needs
plan = fc.make_plan(robot, configs, method="odr", draws=5)
write_plan(plan, out / "plan")

truth = load_truth(DATA / "truth.toml")[0]  # the robot as built, measured at the planned poses
rng = np.random.default_rng(0)
u = robot.uncertainty  # the noise the robot file states
rho = cable_lengths(truth, plan.positions, plan.rotations) + rng.normal(0, u.cable_length, plan.rho.shape)
P, R = tracker_readings(plan.positions, plan.rotations, u, rng)
ids = tuple(f"p{k + 1:02d}" for k in range(configs))
data = fc.Measurements(ids, rho, P, R, None, np.array(["identification"] * configs))

result = fc.calibrate(robot, data, method="odr")
result.save(out)
predicted = np.sqrt(np.diag(plan.covariance))
for name in ("a1.x", "a3.z", "dl5"):
    planned, obtained = predicted[plan.names.index(name)] * 1e3, result.sigma(name) * 1e3
    print(f"σ({name}): planned {planned:.2f} mm, obtained {obtained:.2f} mm")
print(f"wrote {out / 'plan' / 'plan.html'} and {out / 'results.json'}")

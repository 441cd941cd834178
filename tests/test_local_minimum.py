"""A solve that converged where its χ² is impossible for the data's stated σ is not called converged
(solve.local_minimum_warning): results.json says converged false, the CLI exits 4 with "a local
minimum: …" and the plan command that proposes what to measure."""

import json
import subprocess
import sys
from dataclasses import replace

import pytest
from scipy.stats import chi2

from conftest import ROOT
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.model.units import EXIT_NOT_CONVERGED

DATA = ROOT / "data" / "reelax8"
COGIRO = ROOT / "data" / "cogirolike.toml"
LOCAL_MINIMUM = "a local minimum: "  # how the warning starts (solve.LOCAL_MINIMUM)
LOCAL_MINIMUM_TAIL = 1e-6  # solve.LOCAL_MINIMUM_TAIL: p below it is impossible for the stated σ


def test_a_chi2_impossible_solution_exits_4_from_the_cli(tmp_path):
    """The bundled data with --robust none: its four gross cable errors stay in, least squares converges
    to χ² in the thousands for 208 degrees of freedom. Exit 4, "a local minimum: …" with the plan
    command for these files, converged false in results.json."""
    out = tmp_path / "out"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "factorgraph_cal.cli",
            "calibrate",
            str(DATA / "robot.toml"),
            str(DATA / "measurements.csv"),
            "--robust",
            "none",
            "--out",
            str(out),
            "--no-report",
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == EXIT_NOT_CONVERGED, run.stderr
    assert run.stderr.startswith("error: " + LOCAL_MINIMUM)
    assert (
        f"factorgraph-cal plan {DATA / 'robot.toml'} --existing {DATA / 'measurements.csv'} --method odr"
        " --out plan" in run.stderr
    )
    doc = json.loads((out / "results.json").read_text())
    assert (
        doc["converged"] is False and chi2.sf(doc["chi2"]["value"], doc["chi2"]["dof"]) < LOCAL_MINIMUM_TAIL
    )
    assert any(w.startswith(LOCAL_MINIMUM) for w in doc["warnings"])


@pytest.mark.parametrize("cause", ["outliers left in", "σ understated"])
def test_a_chi2_impossible_solution_is_not_converged_whatever_the_cause(cause):
    """The same verdict when the cause is a σ in the robot file three times too small (the inliers only):
    the optimisation stopped on its tolerance, the χ² says it is not a solution to the stated σ. With
    the robot file's σ the same data converge (the verdict is the χ²'s, not the data's)."""
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    clean = calibrate(robot, meas)
    assert clean.diagnostics.converged and not any(w.startswith(LOCAL_MINIMUM) for w in clean.warnings)
    if cause == "σ understated":
        meas = meas.without(o.config for o in clean.diagnostics.outliers)
        robot = replace(
            robot, uncertainty=replace(robot.uncertainty, cable_length=robot.uncertainty.cable_length / 3)
        )
    result = calibrate(robot, meas, robust="none")
    stage = result.diagnostics.stages[-1]
    assert stage.converged and not result.diagnostics.converged
    assert chi2.sf(result.diagnostics.chi2, result.diagnostics.dof) < LOCAL_MINIMUM_TAIL
    assert any(w.startswith(LOCAL_MINIMUM) for w in result.warnings)


def test_suspended_wls_self_calibration_is_the_global_minimum_or_refused():
    """WLS self-calibration of the CoGiRo-like robot, 120 configurations in its workspace ×1.3, seeds
    pooled (not picked): each reaches the global minimum (χ² consistent with its degrees of freedom
    and validation better than nominal) or is reported a local minimum (converged false: exit 4);
    none is called converged with p ≈ 0."""
    robot = load_robot(COGIRO)
    for seed in range(5):
        data = simulate(robot, configs=120, outliers=0, seed=seed, workspace=(3.9, 2.6, 1.3), rotation_deg=5)
        result = calibrate(data.nominal_robot, data.measurements, method="wls", self_calibration=True)
        dg = result.diagnostics
        p = chi2.sf(dg.chi2, dg.dof)
        if dg.converged:
            assert p > LOCAL_MINIMUM_TAIL, (seed, dg.chi2, dg.dof)
            v = result.validation
            assert v.displacement_final.positioning.mean() < v.displacement_initial.positioning.mean(), seed
        else:
            assert any(w.startswith(LOCAL_MINIMUM) for w in result.warnings), seed

"""The scripts of examples/ run as a user runs them (python examples/NAME.py OUT) and write what they say."""

import re
import subprocess
import sys

import numpy as np

from conftest import ROOT, run_cli
from factorgraph_cal.calibration.results import load_results
from factorgraph_cal.calibration.solve import Result
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.report.certify import read_certificate

EXAMPLES = ROOT / "examples"


def run_example(name, *args, cwd=None):
    run = subprocess.run(
        [sys.executable, str(EXAMPLES / f"{name}.py"), *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def test_every_example_is_tested():
    assert sorted(p.stem for p in EXAMPLES.glob("*.py")) == sorted(
        ["tracker_calibration", "self_calibration", "plan_then_calibrate", "session_row_by_row", "certify"]
    )


def test_tracker_calibration_writes_what_calibrate_writes(tmp_path):
    out = run_example("tracker_calibration", tmp_path / "out", cwd=tmp_path)
    for name in (
        "results.json",
        "robot.toml",
        "poses.csv",
        "nominal.toml",
        "measurements.csv",
        "report.html",
        "report.md",
    ):
        assert (tmp_path / "out" / name).exists(), name
    doc = load_results(tmp_path / "out")
    assert doc.converged and doc.method == "odr" and not doc.self_calibration
    back = Result.load(tmp_path / "out")  # the folder's ResultsFile
    assert type(back) is type(doc) and back.chi2 == doc.chi2 and back.covariance.names == doc.covariance.names
    assert "ODR calibration of" in out and "outliers removed: c001, c007, c009, c024" in out


def test_self_calibration(tmp_path):
    out = run_example("self_calibration", tmp_path)
    doc = load_results(tmp_path)
    assert doc.self_calibration and doc.method == "wls"
    assert "WLS self-calibration of" in out and "validation positioning error" in out


def test_plan_then_calibrate(tmp_path):
    out = run_example("plan_then_calibrate", tmp_path, 16)
    assert (tmp_path / "plan" / "plan.csv").exists() and (tmp_path / "plan" / "plan.html").exists()
    doc = load_results(tmp_path)
    assert doc.converged and len(doc.residual_details.identification.ids) == 16
    pairs = re.findall(r"planned ([\d.]+) mm, obtained ([\d.]+) mm", out)
    planned, obtained = np.array(pairs, float).T
    assert len(pairs) == 3
    np.testing.assert_allclose(obtained, planned, rtol=0.25)  # the plan predicts the σ it gets


def test_session_row_by_row_ends_at_the_batch_estimate(tmp_path):
    out = run_example("session_row_by_row", tmp_path)
    assert "44 configurations, anchors within" in out and "of batch" in out and "not identifiable yet" in out
    gap = float(out.split("anchors within ")[1].split(" mm")[0])
    assert gap < 1e-3  # mm
    assert load_robot(tmp_path / "robot.toml").m == 8


def test_certify_with_few_trials(tmp_path):
    out = run_example("certify", tmp_path, 3)
    cert = read_certificate(tmp_path)
    assert cert.trials == 3 and "pooled NEES" in out
    assert out.strip().splitlines()[-1].startswith("certified" if cert.certified else "NOT certified")


def test_the_readme_script_writes_what_calibrate_writes(tmp_path):
    """The README's Python quick start, run as it is from a folder holding data/: Result.save(report=True)
    writes the files of `factorgraph-cal calibrate --out` (the same bytes) and prints its summary."""
    readme = (ROOT / "README.md").read_text()
    script = re.search(r"In Python .*?```python\n(.*?)```", readme, re.S).group(1)
    assert 'result.save("out", report=True)' in script and "print(result.summary())" in script
    (tmp_path / "data").symlink_to(ROOT / "data")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    cli = run_cli(
        "calibrate",
        "data/reelax8/robot.toml",
        "data/reelax8/measurements.csv",
        "--method",
        "odr",
        "--out",
        "cli",
        cwd=tmp_path,
    )
    assert cli.returncode == 0, cli.stderr
    assert run.stdout.strip() in cli.stdout
    for name in ("results.json", "robot.toml", "poses.csv", "nominal.toml", "measurements.csv", "report.md"):
        assert (tmp_path / "out" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name

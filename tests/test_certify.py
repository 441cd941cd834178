"""Certification passes on the bundled data and fails, naming the check, on inconsistent data."""
import json
from dataclasses import replace

import nbformat
import pytest

from conftest import REELAX8, ROOT, run_cli
from factorgraph_cal.io import load_robot
from factorgraph_cal.simulate import simulate

DATA = ROOT / "data" / "reelax8"


@pytest.fixture(scope="module")
def odr_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("odr")
    assert run_cli("calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", out).returncode == 0
    return out


def test_bundled_calibration_is_certified(odr_dir):
    run = run_cli("certify", odr_dir, "--trials", 60, "--jobs", 2, "--quiet")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "CERTIFIED" in run.stdout and "95 % ellipsoid covers truth: anchors" in run.stdout
    doc = json.loads((odr_dir / "certificate.json").read_text())
    assert doc["certified"] is True and doc["trials"] == 60
    names = [c["name"] for c in doc["checks"]]
    assert names[:4] == ["converged", "full rank", "condition number", "χ² of whitened residuals"]
    assert all(set(c) == {"name", "value", "threshold", "passed"} for c in doc["checks"])
    assert len(doc["nees"]["anchors"]["values"]) == 60


def test_inconsistent_noise_is_not_certified(tmp_path):
    """Cable noise 10× the stated σ: the χ² test must fail, and say so."""
    truth = load_robot(REELAX8)
    noisy = replace(truth, uncertainty=replace(truth.uncertainty, cable_length=10 * truth.uncertainty.cable_length))
    data = simulate(noisy, configs=40, validation=8, outliers=0, seed=4)
    data = replace(data, nominal_robot=replace(data.nominal_robot, uncertainty=truth.uncertainty))
    data.write(tmp_path / "data")
    assert run_cli("calibrate", tmp_path / "data" / "robot.toml", tmp_path / "data" / "measurements.csv", "--robust", "none",
                   "--no-report", "--out", tmp_path / "out").returncode == 0
    run = run_cli("certify", tmp_path / "out", "--trials", 20, "--quiet")
    assert run.returncode == 5
    assert "NOT CERTIFIED: failed χ² of whitened residuals" in run.stdout
    assert json.loads((tmp_path / "out" / "certificate.json").read_text())["certified"] is False


def test_the_notebook_runs(odr_dir):
    template = nbformat.read(ROOT / "reports" / "certification.ipynb", as_version=4)
    assert all(not c.get("outputs") for c in template.cells if c.cell_type == "code")  # stored without outputs
    assert any("parameters" in c.metadata.get("tags", []) for c in template.cells)
    run = run_cli("certify", odr_dir, "--trials", 10, "--notebook", "--quiet")
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""  # no kernel warning (unencrypted TCP, parent exited)
    nb = nbformat.read(odr_dir / "certification.ipynb", as_version=4)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) == 2
    assert any("CERTIFIED" in o.get("text", "") for o in outputs)
    injected = next(c for c in nb.cells if "injected-parameters" in c.metadata.get("tags", []))
    assert "reuse_certificate = True" in injected.source  # the notebook shows the certificate certify wrote


def test_the_notebook_option_runs_the_monte_carlo_once(odr_dir, monkeypatch, capsys):
    import importlib

    from factorgraph_cal import cli

    certify_module = importlib.import_module("factorgraph_cal.certify")  # the attribute is the function certify

    calls = []
    original = certify_module.certify
    monkeypatch.setattr(certify_module, "certify", lambda *a, **k: calls.append(k["trials"]) or original(*a, **k))
    assert cli.main(["certify", str(odr_dir), "--trials", "10", "--notebook", "--quiet"]) == 0
    assert calls == [10]
    assert "wrote the executed notebook" in capsys.readouterr().out


def test_certify_needs_a_results_folder(tmp_path):
    run = run_cli("certify", tmp_path)
    assert run.returncode == 2 and "no results.json" in run.stderr

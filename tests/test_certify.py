"""Certification passes on the bundled data and fails, naming the check, on inconsistent data."""

import json
from dataclasses import replace

import nbformat
import numpy as np
import pytest

from conftest import REELAX8, ROOT, run_cli
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate

DATA = ROOT / "data" / "reelax8"


@pytest.fixture(scope="module")
def odr_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("odr")
    assert (
        run_cli(
            "calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", out
        ).returncode
        == 0
    )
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


def scaled_covariance(monkeypatch, factor):
    """certify's trials recalibrate and report their covariance × ``factor`` (as a covariance bug would)."""
    import importlib

    from factorgraph_cal.uncertainty.covariance import Covariance

    certify_module = importlib.import_module(
        "factorgraph_cal.report.certify"
    )  # the module (factorgraph_cal.report.certify is the function)
    real = certify_module.calibrate

    def scaled(*args, **options):
        result = real(*args, **options)
        return replace(result, covariance=Covariance(result.names, factor * result.covariance.matrix))

    monkeypatch.setattr(certify_module, "calibrate", scaled)
    return certify_module.certify


@pytest.mark.parametrize("factor", [4.0, 0.25], ids=["too wide ×4", "too narrow ÷4"])
@pytest.mark.parametrize("trials", [10, 60])
def test_a_covariance_off_by_4_is_not_certified(odr_dir, monkeypatch, factor, trials):
    """Certify is two-sided: the trials' covariance ×4 (σ ×2) fails as ÷4 does, at 10 trials and at 60.
    The covering rate alone is 100 % with a covariance too wide, inside the binomial bounds below 107
    trials; the NEES pooled over the trials rejects it."""
    cert = scaled_covariance(monkeypatch, factor)(odr_dir, trials=trials, progress=False)
    failed = [c.name for c in cert.checks if not c.passed]
    assert "pooled NEES: anchors" in failed and "pooled NEES: offsets" in failed, cert.table()
    if factor > 1:
        assert (
            cert.nees["anchors"]["coverage"] == 1.0 and "95 % ellipsoid covers truth: anchors" not in failed
        ), cert.table()
    assert not cert.certified


def test_the_pooled_nees_bounds():
    """Σ NEES over trials is χ²(trials × dim): the two-sided bounds at NEES_ALPHA, and the binomial
    test's accepted counts (two-sided at COVERAGE_ALPHA)."""
    from scipy.stats import chi2

    from factorgraph_cal.report.certify import NEES_ALPHA, coverage_bounds, pooled_nees_bounds

    total, lo, hi = pooled_nees_bounds(np.full(60, 24.0), 24)
    assert (
        total == 1440
        and lo == pytest.approx(chi2.ppf(NEES_ALPHA / 2, 1440))
        and hi == pytest.approx(chi2.ppf(1 - NEES_ALPHA / 2, 1440))
    )
    assert 0.85 < lo / 1440 < 0.87 and 1.14 < hi / 1440 < 1.16  # a covariance ×4 gives 0.25
    assert coverage_bounds(60) == (53, 60) and coverage_bounds(200) == (182, 197)


def test_inconsistent_noise_is_not_certified(tmp_path):
    """Cable noise 10× the stated σ: calibrate calls the χ²-impossible solution a local minimum (exit 4,
    results written), and certify's χ² test must fail, and say so."""
    truth = load_robot(REELAX8)
    noisy = replace(
        truth, uncertainty=replace(truth.uncertainty, cable_length=10 * truth.uncertainty.cable_length)
    )
    data = simulate(noisy, configs=40, validation=8, outliers=0, seed=4)
    data = replace(data, nominal_robot=replace(data.nominal_robot, uncertainty=truth.uncertainty))
    data.write(tmp_path / "data")
    assert (
        run_cli(
            "calibrate",
            tmp_path / "data" / "robot.toml",
            tmp_path / "data" / "measurements.csv",
            "--robust",
            "none",
            "--no-report",
            "--out",
            tmp_path / "out",
        ).returncode
        == 4
    )
    run = run_cli("certify", tmp_path / "out", "--trials", 20, "--quiet")
    assert run.returncode == 5
    assert "NOT CERTIFIED: failed converged, χ² of whitened residuals" in run.stdout
    assert json.loads((tmp_path / "out" / "certificate.json").read_text())["certified"] is False


def test_the_notebook_runs(odr_dir):
    template = nbformat.read(ROOT / "reports" / "certification.ipynb", as_version=4)
    assert all(
        not c.get("outputs") for c in template.cells if c.cell_type == "code"
    )  # stored without outputs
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

    certify_module = importlib.import_module(
        "factorgraph_cal.report.certify"
    )  # the attribute is the function certify

    calls = []
    original = certify_module.certify
    monkeypatch.setattr(
        certify_module, "certify", lambda *a, **k: calls.append(k["trials"]) or original(*a, **k)
    )
    assert cli.main(["certify", str(odr_dir), "--trials", "10", "--notebook", "--quiet"]) == 0
    assert calls == [10]
    assert "wrote the executed notebook" in capsys.readouterr().out


def test_certify_needs_a_results_folder(tmp_path):
    run = run_cli("certify", tmp_path)
    assert run.returncode == 2 and "no results.json" in run.stderr


@pytest.mark.parametrize(
    "tracker_frame, pose_fraction, estimate",
    [
        ("estimate", 0.5, ("anchors", "offsets")),
        ("tracker", 0.0, ("anchors", "offsets")),
        ("estimate", 0.5, ("anchors", "offsets", "targets")),
    ],
    ids=["frame", "points-only", "frame-targets"],
)
def test_certify_simulates_target_points_and_the_tracker_frame(
    tmp_path, monkeypatch, tracker_frame, pose_fraction, estimate
):
    """Data with tracker target points (1–3 seen per configuration, tracker poses in ``pose_fraction``
    of them, the others points-only), measured by a tracker 5 mm and 2 mrad off the base frame, whose
    frame is estimated (tied by the references) or taken as the base frame: certified. Each Monte Carlo
    trial measures what the user's data hold: the same targets seen, the same tracker poses, in the
    tracker's frame; with the frame estimated the references too, and W's covariance is checked;
    estimated targets (nominal 1 mm off) start from nominal targets drawn by their σ."""
    import importlib

    from factorgraph_cal.calibration.results import write_results
    from factorgraph_cal.calibration.solve import calibrate

    references = {"R1": [-2.0, -1.5, 0.0], "R2": [2.0, -1.5, 0.0], "R3": [0.0, 1.5, 0.0]}
    robot = load_robot(REELAX8)
    robot = replace(
        robot,
        references={n: np.array(p) for n, p in references.items()},
        uncertainty=replace(robot.uncertainty, target=1e-3 if "targets" in estimate else None),
    )  # else the targets are exact
    data = simulate(
        robot,
        configs=40,
        validation=0,
        outliers=0,
        seed=2,
        points=True,
        frame_offset=(0.005, 0.002),
        workspace=(0.5, 0.5, 0.5),
        rotation_deg=10.0,
    )
    meas = data.measurements
    hide = np.random.default_rng(7).random(len(meas)) >= pose_fraction
    meas = replace(
        meas,
        tracker_positions=np.where(hide[:, None], np.nan, meas.tracker_positions),
        tracker_rotations=np.where(hide[:, None, None], np.nan, meas.tracker_rotations),
    )
    refs = data.references if tracker_frame == "estimate" else None
    result = calibrate(
        data.nominal_robot,
        meas,
        robust="none",
        tracker_frame=tracker_frame,
        references=refs,
        estimate=estimate,
    )
    write_results(result, tmp_path, meas)
    certify_module = importlib.import_module(
        "factorgraph_cal.report.certify"
    )  # the module (factorgraph_cal.report.certify is the function)
    seen = []
    real = certify_module.calibrate

    nominal_targets = []

    def spy(nominal, trial, **options):
        seen.append((trial, options))
        nominal_targets.append(nominal.targets)
        return real(nominal, trial, **options)

    monkeypatch.setattr(certify_module, "calibrate", spy)
    cert = certify_module.certify(tmp_path, trials=40, progress=False)
    assert cert.certified, cert.table()
    assert ("tracker frame" in cert.nees) == (tracker_frame == "estimate") and ("targets" in cert.nees) == (
        "targets" in estimate
    )
    trial, options = seen[0]
    np.testing.assert_array_equal(trial.seen_targets, meas.seen_targets)
    np.testing.assert_array_equal(trial.has_tracker, meas.has_tracker)
    assert options["tracker_frame"] == tracker_frame and options["estimate"] == estimate
    if "targets" in estimate:
        assert (
            0 < np.abs(nominal_targets[0] - result.robot.targets).max() < 5e-3
        )  # drawn around the truth by σ_target
    if tracker_frame == "estimate":
        assert sorted(options["references"]) == ["R1", "R2", "R3"]
        # the simulated readings are in the tracker's frame: W maps them onto the base-frame poses
        W = result.tracker_frame
        has = trial.has_tracker
        P = result.poses.positions[np.isin(result.poses.ids, trial.ids)]
        np.testing.assert_allclose(
            trial.tracker_positions[has] @ W.rotation.T + W.position, P[has], atol=5e-4
        )
        assert np.abs(trial.tracker_positions[has] - P[has]).max() > 2e-3
    else:
        assert options["references"] is None

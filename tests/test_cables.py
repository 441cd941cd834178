"""The cable-model check against hand-computed and published catenaries, and the command."""

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import brentq

from conftest import ROOT, run_cli
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.model.robot import GRAVITY
from factorgraph_cal.report.cables import CableProperties, check_cables, elastic_catenary

DATA = ROOT / "data" / "reelax8"
INEXTENSIBLE = CableProperties(diameter=0.01, youngs_modulus=1e20, linear_mass=1 / GRAVITY)  # w = 1 N/m


def test_level_span_by_hand():
    """A 10 m level span with H = 20 N and w = 1 N/m: a = H/w = 20 m, S = 2a sinh(l/2a), V_end = wS/2."""
    a = 20.0
    tension = a * np.cosh(10 / (2 * a))  # at the end: H cosh(l/2a)
    c = elastic_catenary([0, 0, 0], [10, 0, 0], tension, INEXTENSIBLE)
    assert c.arc_length == pytest.approx(2 * a * np.sinh(0.25), abs=1e-9)
    assert c.horizontal_force == pytest.approx(20.0, abs=1e-9)
    assert c.vertical_force == pytest.approx(c.arc_length / 2, abs=1e-9)


def test_published_catenary_span_100_sag_10():
    """The textbook catenary of 100 m span and 10 m sag is 102.6 m long."""
    a = brentq(lambda a: a * (np.cosh(50 / a) - 1) - 10, 10, 1e4)
    c = elastic_catenary([0, 0, 0], [100, 0, 0], a * np.cosh(50 / a), INEXTENSIBLE)
    assert c.arc_length == pytest.approx(102.62, abs=0.005)


def test_weightless_cable_only_stretches():
    cable = CableProperties(diameter=0.0012, youngs_modulus=1e11, linear_mass=1e-9)
    c = elastic_catenary([0, 0, 3], [1.0, 1.5, 1.0], 80.0, cable)
    assert c.arc_length == pytest.approx(c.chord, abs=1e-12)
    assert c.chord - c.unstretched_length == pytest.approx(
        80.0 * c.unstretched_length / cable.axial_stiffness, rel=1e-6
    )


def test_inclined_steel_cable_sags_by_the_parabolic_estimate():
    """Small sag (Irvine): S ≈ chord (1 + (w l_h cos θ / H)² / 24),
    l_h the horizontal span, θ the chord's slope."""
    cable = CableProperties()
    c = elastic_catenary([0, 0, 0], [3.0, 0, 1.5], 10.0, cable)
    w, cos = cable.weight_per_length, 3.0 / c.chord
    estimate = c.chord * (w * 3.0 * cos / c.horizontal_force) ** 2 / 24
    assert c.arc_length - c.chord == pytest.approx(estimate, rel=0.05)


def test_check_on_the_bundled_data(tmp_path):
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    check = check_cables(robot, meas, meas.tracker_positions, meas.tracker_rotations)
    L = np.linalg.norm(
        meas.tracker_positions[:, None]
        + np.einsum("nij,mj->nmi", meas.tracker_rotations, robot.attachments)
        - robot.anchors,
        axis=2,
    )
    np.testing.assert_allclose(check.stretch, meas.tensions * L / CableProperties().axial_stiffness)
    assert (check.sag > 0).all() and check.sag.max() < check.stretch.max()
    run = run_cli("check-cables", DATA / "robot.toml", DATA / "measurements.csv", "--out", tmp_path)
    assert run.returncode == 0 and "verdict (AIC, lowest wins):" in run.stdout
    doc = json.loads((tmp_path / "cables.json").read_text())
    assert (
        doc["stretch_max"] == pytest.approx(check.stretch.max()) and doc["prediction"]["holds"] is check.holds
    )


def test_a_stiff_cable_passes(tmp_path):
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    stiff = CableProperties(diameter=0.006, youngs_modulus=2e11, linear_mass=0.002)
    check = check_cables(robot, meas, meas.tracker_positions, meas.tracker_rotations, stiff)
    assert check.holds and check.verdict().startswith(
        "the massless, inextensible cable model holds by the prediction (the data not compared)"
    )


def test_tensions_from_the_distribution_when_not_measured(tmp_path):
    frame = pd.read_csv(DATA / "measurements.csv")
    frame.drop(columns=[c for c in frame.columns if c.startswith("tau_")]).to_csv(
        tmp_path / "m.csv", index=False
    )
    run = run_cli("check-cables", DATA / "robot.toml", tmp_path / "m.csv")
    assert run.returncode == 0 and "tension distribution for the platform mass (10 kg)" in run.stdout
    robot = replace(load_robot(DATA / "robot.toml"), platform_mass=None)
    meas = load_measurements(tmp_path / "m.csv", robot)
    with pytest.raises(ValueError, match="needs tensions"):
        check_cables(robot, meas, meas.tracker_positions, meas.tracker_rotations)


def test_bad_cable_option():
    run = run_cli("check-cables", DATA / "robot.toml", DATA / "measurements.csv", "--diameter", "-1")
    assert (
        run.returncode == 2 and "--diameter must be positive" in run.stderr and "Traceback" not in run.stderr
    )


def test_report_shows_the_cable_check(tmp_path):
    """On the bundled data the predicted stretch (EA of the default cable options) exceeds σ, but the
    data support the inextensible model: check-cables says one verdict, the data's, with the prediction
    beside it, and the report shows that verdict and no other."""
    assert (
        run_cli(
            "calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", tmp_path
        ).returncode
        == 0
    )
    run = run_cli("check-cables", DATA / "robot.toml", DATA / "measurements.csv", "--out", tmp_path)
    assert run.returncode == 0, run.stderr
    verdicts = [line for line in run.stdout.splitlines() if "verdict" in line or "recommended" in line]
    assert len(verdicts) == 1 and "does not hold" not in run.stdout
    assert verdicts[0].startswith(
        "  verdict (AIC, lowest wins): the data support the inextensible cable model: AIC "
    )
    assert verdicts[0].endswith(
        "; the prediction (stretch up to 2.316 mm and sag up to 0.0716 mm predicted against σ_cable_length = "
        "0.100 mm) is not borne out by the data (are the cable options those of this cable?)"
    )
    assert (
        "  predicted from the cable options: stretch up to 2.316 mm, above σ_cable_length = 0.100 mm ("
        in run.stdout
    )
    doc = json.loads((tmp_path / "cables.json").read_text())
    assert (
        verdicts[0] == f"  verdict (AIC, lowest wins): {doc['verdict']}"
        and doc["prediction"]["holds"] is False
    )
    assert run_cli("report", tmp_path).returncode == 0
    md = (tmp_path / "report.md").read_text()
    assert (
        "report_files/cables_check.png" in md
        and "Cable model check: stretch and sag predicted from the cable options" in md
    )
    assert (
        f"| cable model | pass | calibrated with the inextensible model; check-cables: {doc['verdict']} |"
        in md
    )
    assert "does not hold" not in md and md.count("the data support") == 1

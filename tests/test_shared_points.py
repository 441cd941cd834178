"""Cables that share a point: an anchor of the frame two cables leave from, or an attachment two
cables pull on (NIST's RoboCrane, the octahedral crane: 3 anchors and 3 attachments, each shared by
2 of its 6 cables). A shared point is one variable: declared in the robot file (anchor_of /
attachment_of) or found on CASPR import, calibrated once with its covariance, and listed once."""

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import run_cli
from factorgraph_cal.calibration.results import load_results, write_results
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.design.optimal import design_problem, predicted_covariance
from factorgraph_cal.design.plan import make_plan
from factorgraph_cal.files.caspr import export_caspr, import_caspr
from factorgraph_cal.files.io import InputError, load_robot, robot_from_toml, robot_to_dict
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.model.kinematics import forward_kinematics
from factorgraph_cal.model.robot import is_wrench_feasible, jacobian_classical, unwound_lengths
from factorgraph_cal.paper.design_study import measure
from factorgraph_cal.report.report import parameter_rows
from factorgraph_cal.session.incremental import IncrementalCalibration
from factorgraph_cal.uncertainty.covariance import Covariance
from test_caspr import bodies_file, cables_file
from test_covariance import assert_equals_marginals, solved
from truth import coverage

FALSE_FAIL = 1e-3
"""Two-sided false-fail rate of the pooled NEES checks (χ² bounds of the pooled dof)."""

# The octahedral crane: anchors on a 2.5 m triangle 3 m up, attachments on a 0.4 m triangle turned
# 60° from it; each anchor pulls on its two nearest attachments, each attachment hangs from two anchors.
ANCHOR_ANGLES = {1: 90, 2: 210, 3: 330}
ATTACHMENT_ANGLES = (30, 150, 270)
CABLES = [(1, 30), (1, 150), (2, 150), (2, 270), (3, 270), (3, 30)]  # (anchor, attachment angle) per cable
ANCHOR_OF = {2: 1, 4: 3, 6: 5}  # 1-based: cable 2's anchor is cable 1's
ATTACHMENT_OF = {3: 2, 5: 4, 6: 1}


def _point(radius, degrees, z):
    t = np.radians(degrees)
    return [round(radius * float(np.cos(t)), 9), round(radius * float(np.sin(t)), 9), z]


def octahedral_toml(shared_keys=True, omit_shared=False) -> str:
    lines = [
        'name = "octahedral"',
        "platform_mass = 20.0",
        "tension_min = 5.0",
        "tension_max = 2000.0",
        "home = [0.0, 0.0, 1.5]",
        "",
    ]
    for k, (a, b) in enumerate(CABLES, 1):
        lines.append("[[cables]]")
        if not (omit_shared and k in ANCHOR_OF):
            lines.append(f"anchor = {_point(2.5, ANCHOR_ANGLES[a], 3.0)}")
        if not (omit_shared and k in ATTACHMENT_OF):
            lines.append(f"attachment = {_point(0.4, b, 0.0)}")
        lines.append(f"offset = {0.5 + 0.01 * k}")
        if shared_keys and k in ANCHOR_OF:
            lines.append(f"anchor_of = {ANCHOR_OF[k]}")
        if shared_keys and k in ATTACHMENT_OF:
            lines.append(f"attachment_of = {ATTACHMENT_OF[k]}")
        lines.append("")
    lines += [
        "[uncertainty]",
        "anchor = 0.02",
        "attachment = 0.0001",
        "offset = 0.1",
        "cable_length = 0.0001",
        "tracker_position = 0.00005",
        "tracker_rotation = 0.00015",
    ]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def octahedral():
    return robot_from_toml(octahedral_toml(), "octahedral.toml")


def cogiro_shared():
    """A CoGiRo-like suspended robot (8 cables) whose posts each have one exit point for their two
    cables: 4 anchors, each shared by 2 cables (m = 8 ≥ 7: self-calibration is possible)."""
    c = load_robot(Path(__file__).resolve().parents[1] / "data" / "cogirolike.toml")
    a = c.anchors.copy()
    for i in (0, 2, 4, 6):
        a[i] = a[i + 1] = 0.5 * (a[i] + a[i + 1])
    return replace(c, anchors=a, anchor_of=np.array([0, 0, 2, 2, 4, 4, 6, 6]))


def pooled_nees(results_and_truths, scale=1.0) -> tuple[float, float, float]:
    """(pooled NEES / dim, its two-sided χ² bounds / dim at FALSE_FAIL) of calibrations against their
    truths, the covariance multiplied by ``scale``."""
    total, dim = 0.0, 0
    for result, truth in results_and_truths:
        _, nees_per_dim = coverage(result, truth)
        n = int((result.sigmas > 0).sum())
        total += nees_per_dim * n / scale
        dim += n
    return total / dim, chi2.ppf(FALSE_FAIL / 2, dim) / dim, chi2.isf(FALSE_FAIL / 2, dim) / dim


# ---------------------------------------------------------------- the robot file


def test_the_robot_file_declares_shared_points(octahedral):
    """anchor_of / attachment_of (1-based) make the sharing; a shared point's coordinates may be left
    out (taken from its owner) or stated equal; the file round-trips."""
    r = octahedral
    assert r.shared_of("anchors").tolist() == [0, 0, 2, 2, 4, 4] and r.distinct("anchors").tolist() == [
        0,
        2,
        4,
    ]
    assert r.shared_of("attachments").tolist() == [0, 1, 1, 3, 3, 0] and r.distinct(
        "attachments"
    ).tolist() == [0, 1, 3]
    np.testing.assert_array_equal(r.anchors[1], r.anchors[0])
    omitted = robot_from_toml(octahedral_toml(omit_shared=True), "omitted.toml")
    np.testing.assert_array_equal(omitted.anchors, r.anchors)
    np.testing.assert_array_equal(omitted.attachments, r.attachments)
    import tomli_w

    back = robot_from_toml(tomli_w.dumps(robot_to_dict(r)), "back.toml")
    assert back.sharing == r.sharing
    np.testing.assert_array_equal(back.anchors, r.anchors)


def test_the_octahedron_is_wrench_feasible_and_fk_well_posed(octahedral):
    """At its home pose every cable is in tension under the platform weight and the 6 × 6 Jacobian is
    well conditioned (the octahedron's singularity is the platform turned 90°, not here)."""
    P, R = octahedral.home, np.eye(3)
    assert is_wrench_feasible(octahedral, P, R)
    s = np.linalg.svd(jacobian_classical(octahedral, P, R), compute_uv=False)
    assert s.min() > 0.2 and s.max() / s.min() < 10


BAD = {  # cable 2's (or 4's) anchor_of line replaced: the one message, naming its line
    "itself": (2, "anchor_of = 2", "cable 2 cannot share its anchor with itself"),
    "out of range": (2, "anchor_of = 9", "9 is not a cable of this robot (1 to 6)"),
    "not a number": (2, 'anchor_of = "1"', "'1' is not a cable number (1 to 6)"),
    "a chain": (
        4,
        "anchor_of = 2",
        "cable 2 shares its anchor with cable 1: write anchor_of = 1 (the cable that owns the point)",
    ),
    "an attachment chain": (
        6,
        "attachment_of = 3",
        "cable 3 shares its attachment with cable 2: write attachment_of = 2 (the cable that owns the point)",
    ),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_sharing_is_refused_naming_the_line(case):
    cable, line, message = BAD[case]
    key = line.split(" =")[0]
    text = octahedral_toml().split("[[cables]]")
    text[cable] = text[cable].replace(
        f"{key} = {(ANCHOR_OF if key == 'anchor_of' else ATTACHMENT_OF)[cable]}", line
    )
    text = "[[cables]]".join(text)
    with pytest.raises(InputError) as err:
        robot_from_toml(text, "r.toml")
    number = [n for n, t in enumerate(text.splitlines(), 1) if t == line][0]
    assert str(err.value) == f"r.toml: line {number}, cable {cable}, {key}: {message}"


def test_a_shared_point_stated_otherwise_is_refused():
    text = octahedral_toml().split("[[cables]]")
    text[2] = text[2].replace("anchor = [0.0, 2.5, 3.0]", "anchor = [0.0, 2.4, 3.0]")
    text = "[[cables]]".join(text)
    with pytest.raises(InputError) as err:
        robot_from_toml(text, "r.toml")
    number = text.splitlines().index("anchor = [0.0, 2.4, 3.0]") + 1
    assert (
        str(err.value)
        == f"r.toml: line {number}, cable 2, anchor: cable 2's anchor [0.0, 2.4, 3.0] is not cable 1's [0.0,"
        " 2.5, 3.0], which anchor_of = 1 says it shares: give the same point or leave 'anchor' out"
    )


def test_coinciding_anchors_without_anchor_of_say_how_to_share():
    with pytest.raises(InputError) as err:
        robot_from_toml(octahedral_toml(shared_keys=False), "r.toml")
    first = str(err.value).splitlines()[0]
    assert (
        first
        == "r.toml: line 13, cable 2, anchor: cables 1 and 2 have the same anchor: if they leave from one"
        " point, write anchor_of = 1 in cable 2"
    )


# ---------------------------------------------------------------- CASPR


def test_caspr_import_of_a_robocrane_shares_the_points_and_says_so(octahedral, tmp_path):
    """A RoboCrane-like CASPR model (cables from common anchors to common attachments) is imported,
    not refused: the coinciding points become shared, in the file and in the command's message."""
    cables = cables_file(tmp_path, octahedral.anchors, octahedral.attachments, name="robocrane_cables.xml")
    bodies = bodies_file(
        tmp_path,
        q_initial="0 0 1.5 0 0 0",
        limits=' q_min="-0.3 -0.3 1.2 -0.1 -0.1 -0.1" q_max="0.3 0.3 1.8 0.1 0.1 0.1"',
    )
    run = run_cli("import-caspr", cables, "--bodies", bodies, "--out", tmp_path / "robot.toml")
    assert run.returncode == 0, run.stderr
    assert (
        "cables 1 and 2 share one anchor (the same point in the CASPR model): one variable, anchor_of = 1 in"
        " the robot file" in run.stdout.splitlines()
    )
    assert (
        "cables 1 and 6 share one attachment (the same point in the CASPR model): one variable, attachment_of"
        " = 1 in the robot file" in run.stdout
    )
    robot = load_robot(tmp_path / "robot.toml")
    assert robot.sharing == octahedral.sharing
    messages = []
    import_caspr(cables, tmp_path / "again.toml", bodies, messages=messages)
    assert len(messages) == 6
    exported, _ = export_caspr(
        robot, tmp_path / "out"
    )  # every cable's own point written: read back shared again
    assert load_robot(import_caspr(exported, tmp_path / "back.toml")).sharing == octahedral.sharing


def test_calibrate_on_the_command_line(tmp_path):
    """simulate, calibrate and the summary on a robot file with shared points, as a user runs them."""
    (tmp_path / "octahedral.toml").write_text(octahedral_toml())
    run = run_cli(
        "simulate", tmp_path / "octahedral.toml", "--out", tmp_path / "sim", "--configs", 30, "--outliers", 0
    )
    assert run.returncode == 0, run.stderr
    run = run_cli(
        "calibrate",
        tmp_path / "sim" / "robot.toml",
        tmp_path / "sim" / "measurements.csv",
        "--out",
        tmp_path / "out",
        "--robust",
        "none",
    )
    assert run.returncode == 0, run.stderr
    rows = [line.split() for line in run.stdout.splitlines() if line.strip().startswith(("1 ", "2 ", "6 "))]
    assert [r[0] for r in rows] == ["1", "2", "6"] and rows[1][1:7] == rows[0][
        1:7
    ]  # cable 2's anchor and σ: cable 1's
    assert run.stdout.count("one point)") == 3 and "(= a5: one point)" in run.stdout
    assert (
        load_robot(tmp_path / "out" / "robot.toml").sharing
        == robot_from_toml(octahedral_toml(), "o.toml").sharing
    )


# ---------------------------------------------------------------- FK, calibration


def test_fk_on_shared_points(octahedral):
    data = simulate(octahedral, configs=20, validation=0, outliers=0, seed=2)
    truth = data.true_robot
    assert (truth.anchors[1] == truth.anchors[0]).all() and (
        truth.attachments[5] == truth.attachments[0]
    ).all()
    rho = unwound_lengths(
        truth, data.true_positions, data.true_rotations
    )  # exact lengths: FK from home recovers the poses
    fk = forward_kinematics(truth, rho)
    assert (
        np.abs(fk.positions - data.true_positions).max() < 1e-9
        and np.abs(fk.rotations - data.true_rotations).max() < 1e-9
    )
    noisy = forward_kinematics(
        truth, data.measurements.rho
    )  # σ_ρ 0.1 mm, 6 cables: no redundancy, the pose takes the noise
    assert np.abs(noisy.positions - data.true_positions).max() < 0.01


@pytest.fixture(scope="module")
def odr_runs(octahedral):
    """ODR calibrations of 5 pooled seeds: (shared result, truth, independent-anchors result)."""
    out = []
    for seed in range(5):
        data = simulate(octahedral, configs=30, validation=5, outliers=0, seed=seed)
        shared = calibrate(data.nominal_robot, data.measurements, method="odr", robust="none")
        independent = calibrate(
            replace(data.nominal_robot, anchor_of=None, attachment_of=None),
            data.measurements,
            method="odr",
            robust="none",
        )
        out.append((shared, data.true_robot, independent, data))
    return out


def test_odr_estimates_shared_anchors_against_the_truth(odr_runs):
    """NEES/dim pooled over 5 seeds inside its two-sided χ² bounds; the same covariance 4× too wide
    falls below them (the check rejects an inflated σ), 4× too narrow above."""
    pairs = [(r, t) for r, t, _, _ in odr_runs]
    nees, low, high = pooled_nees(pairs)
    assert low <= nees <= high, (nees, low, high)
    assert pooled_nees(pairs, scale=4.0)[0] < low
    assert pooled_nees(pairs, scale=0.25)[0] > high
    for r, _t in pairs:
        assert r.names[:9] == ["a1.x", "a1.y", "a1.z", "a3.x", "a3.y", "a3.z", "a5.x", "a5.y", "a5.z"]
        np.testing.assert_array_equal(r.robot.anchors[1], r.robot.anchors[0])


def test_two_independent_anchors_are_less_certain(odr_runs):
    """The pair treated as two independent anchors (the same data): each of them has a larger σ
    than the one shared point, so the sharing matters."""
    for shared, _, independent, _ in odr_runs:
        for i in (0, 2, 4):
            for c in "xyz":
                one = shared.sigma(f"a{i + 1}.{c}")
                assert (
                    independent.sigma(f"a{i + 1}.{c}") > 1.2 * one
                    and independent.sigma(f"a{i + 2}.{c}") > 1.2 * one
                )


def test_results_json_holds_the_shared_anchor_once(odr_runs, tmp_path):
    result = odr_runs[0][0]
    write_results(result, tmp_path)
    doc = json.loads((tmp_path / "results.json").read_text())
    names = doc["covariance"]["names"]
    assert "a1.x" in names and "a2.x" not in names and len(names) == 9 + 6
    C = Covariance(names, np.array(doc["covariance"]["matrix"]))
    assert C.sigma("a1.x") > 0
    assert doc["cables"][1]["anchor_of"] == 1 and "anchor_of" not in doc["cables"][0]
    assert doc["cables"][1]["anchor_sigma"] == doc["cables"][0]["anchor_sigma"]
    assert doc["cables"][5]["attachment_of"] == 1
    back = load_results(tmp_path)
    assert back.cables[1].anchor_of == 1
    rows = parameter_rows(back)
    labels = [r[0] for r in rows]
    assert "a1.x = a2.x" in labels and not any(label.startswith("a2.") for label in labels)
    assert "a5.z = a6.z" in labels
    del doc["cables"][1][
        "anchor_of"
    ]  # cable 2 then claims its own anchor, which the covariance does not name
    (tmp_path / "results.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        load_results(tmp_path)
    assert str(err.value).endswith(
        "key covariance.names: anchors of cables 1, 3, 5, but cables has its own anchor at 1, 2, 3, 5"
        " (anchor_of)"
    )


def test_the_report_lists_shared_anchors_once(odr_runs, tmp_path):
    result = odr_runs[0][0]
    write_results(result, tmp_path)
    run = run_cli("report", tmp_path)
    assert run.returncode == 0, run.stderr
    md = (tmp_path / "report.md").read_text()
    assert "| a3.y = a4.y |" in md and "| a4.y |" not in md


def test_the_numpy_covariance_is_marginals_with_shared_points(octahedral):
    """The pose-eliminated information in numpy (a shared point's cables summed) is GTSAM's Marginals
    on the graph with one key per point, for ODR, WLS (one factor per configuration, its keys
    deduplicated) and χ², with attachments estimated too."""
    for method in ("odr", "wls", "chi2"):
        for attachments in (False, True):
            assert_equals_marginals(*solved(octahedral, method, False, attachments, configs=30))


def test_a_session_matches_batch_with_shared_points(odr_runs):
    _, _, _, data = odr_runs[1]
    nominal, meas = data.nominal_robot, data.measurements
    session = IncrementalCalibration(nominal, method="odr", robust="none")
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    session.refine()
    est = session.estimate()
    batch = calibrate(nominal, meas, method="odr", robust="none")
    assert est.identifiable and est.names == batch.names
    assert np.abs(est.robot.anchors - batch.robot.anchors).max() < 1e-6
    np.testing.assert_allclose(est.sigmas, batch.sigmas, rtol=1e-5)


# ---------------------------------------------------------------- self-calibration, plan


def test_self_calibration_of_six_cables_is_refused(octahedral):
    data = simulate(octahedral, configs=20, validation=0, outliers=0, seed=0, tracker=False)
    with pytest.raises(Exception, match="self-calibration needs at least 7 cables, this robot has 6"):
        calibrate(data.nominal_robot, data.measurements, method="chi2", self_calibration=True)


@pytest.mark.parametrize("method", ["chi2", "wls"])
def test_self_calibration_with_shared_anchors(method):
    """m = 8, 4 anchors each shared by 2 cables: χ² and WLS self-calibration estimate the 4 points
    (WLS holds its gauge on them), NEES pooled over 3 seeds inside the two-sided bounds."""
    robot = cogiro_shared()
    pairs = []
    for seed in range(3):
        data = simulate(robot, configs=60, validation=0, outliers=0, seed=seed, tracker=False)
        result = calibrate(
            data.nominal_robot, data.measurements, method=method, self_calibration=True, robust="none"
        )
        assert [n for n in result.names if n.startswith("a")] == [
            f"a{i}.{c}" for i in (1, 3, 5, 7) for c in "xyz"
        ]
        assert all(n.split(".")[0] in ("a1", "a3", "a5", "a7") for n in result.estimate.gauge or [])
        pairs.append((result, data.true_robot))
    nees, low, high = pooled_nees(pairs)
    assert low <= nees <= high, (nees, low, high)


def test_plan_predicts_what_calibrate_reports_with_shared_points(octahedral):
    """plan on the octahedral crane: its parameters are calibrate's (one per shared point) and its σ
    are those calibrate reports on data measured at its poses (to 2 %)."""
    plan = make_plan(octahedral, 20, "odr", candidates=400, seed=4, draws=0)
    rng = np.random.default_rng(5)
    nominal = octahedral.with_parameters(offsets=octahedral.offsets + rng.choice([-0.05, 0.05], octahedral.m))
    meas = measure(octahedral, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(20)])
    result = calibrate(nominal, meas, method="odr", robust="none")
    assert plan.names == result.names and len(plan.names) == 15
    np.testing.assert_allclose(result.sigmas, plan.sigma[-1], rtol=0.02)
    at_solution = predicted_covariance(
        replace(design_problem(nominal, "odr", False), robot=result.robot),
        result.poses.positions,
        result.poses.rotations,
    )
    np.testing.assert_allclose(result.sigmas, np.sqrt(np.diag(at_solution)), rtol=1e-4)


def test_a_served_session_with_shared_points_matches_batch_across_a_restart(tmp_path):
    """The service, a real server process: a session on the octahedral crane's robot file tracks, its
    estimate has one variable per shared point and is batch's, the same after a restart (replay), and
    its report is drawn."""
    import httpx
    import pandas as pd

    from factorgraph_cal.files.io import load_measurements
    from servers import Server

    robot_text = octahedral_toml()
    data = simulate(robot_from_toml(robot_text, "o.toml"), configs=30, validation=0, outliers=0, seed=3)
    (tmp_path / "sim").mkdir()
    data.write(tmp_path / "sim")
    nominal_text = (tmp_path / "sim" / "robot.toml").read_text()
    rows = pd.read_csv(tmp_path / "sim" / "measurements.csv", dtype=str, keep_default_na=False).to_dict(
        orient="records"
    )
    nominal = load_robot(tmp_path / "sim" / "robot.toml")
    batch = calibrate(
        nominal,
        load_measurements(tmp_path / "sim" / "measurements.csv", nominal),
        method="odr",
        robust="none",
    )
    server = Server(tmp_path / "store.sqlite").start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            created = c.post("/sessions", json={"robot": nominal_text, "method": "odr", "robust": "none"})
            assert created.status_code == 201, created.text
            sid = created.json()["id"]
            assert c.post(f"/sessions/{sid}/configurations", json={"configurations": rows}).status_code == 200
            before = c.get(f"/sessions/{sid}/estimate").json()
            assert before["state"] == "tracking" and before["covariance"]["names"] == batch.names
            assert before["cables"][1]["anchor_of"] == 1
            anchors = np.array([cable["anchor"] for cable in before["cables"]])
            assert np.abs(anchors - batch.robot.anchors).max() < 1e-6
            report = c.get(f"/sessions/{sid}/report")
            assert report.status_code == 200 and "a1.x = a2.x" in report.text
        server.stop()
        server.start()
        with httpx.Client(base_url=server.url, timeout=120) as c:
            for _ in range(200):  # the store is replayed in the background
                after = c.get(f"/sessions/{sid}/estimate").json()
                if after.get("configurations") == 30 and after.get("state") == "tracking":
                    break
                time.sleep(0.05)
            np.testing.assert_allclose(
                np.array([cable["anchor"] for cable in after["cables"]]), anchors, atol=1e-9
            )
    finally:
        server.stop()

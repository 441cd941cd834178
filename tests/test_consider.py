"""Held parameters keep their uncertainty (issue 11 §3): the consider covariance P_x + S Σc Sᵀ.

Its information equals GTSAM's for every method (with pulleys too), its sensitivity S equals the
estimate's finite-difference response to the held parameters, σ = 0 gives exactly the covariance
from the data, and on data whose attachments are off nominal by their stated σ the consider
covariance covers the truth jointly while the covariance from the data alone does not."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.calibration.pipeline import choose_gauges, covariance
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import (
    Problem,
    build_graph,
    initial_values,
    parameter_information,
    robot_from_values,
)
from factorgraph_cal.graph.lm import levenberg_marquardt
from factorgraph_cal.uncertainty import consider
from test_pulleys import with_pulleys
from truth import assert_covers, assert_does_not_cover, coverage

DATA = ROOT / "data" / "reelax8"
METHODS = [("odr", False), ("wls", False), ("chi2", False), ("wls", True), ("chi2", True)]
IDS = ["odr", "wls", "chi2", "wls-self", "chi2-self"]


def with_attachment_sigma(robot, sigma):
    return replace(robot, uncertainty=replace(robot.uncertainty, attachment=sigma))


@pytest.mark.parametrize("model", ["eq1", "pulleys", "elastic", "catenary"])
@pytest.mark.parametrize("method,self_calibration", METHODS, ids=IDS)
def test_information_equals_gtsam(reelax8, method, self_calibration, model):
    """Λ over anchors, offsets and attachments (all GTSAM variables here, so that GTSAM computes the
    cross terms the consider covariance uses) with the poses eliminated, against GTSAM's
    parameter_information; χ² priors and the gauge's held diagonal are GTSAM's alone. Elastic cables
    (steel, 50 kg): each cable's propagated σ and the stretch factor on the offsets, as the factors have them;
    the catenary (a 2 kg/m rope over 5 cm pulleys): the sag term's
    gradient in the pose, anchor and attachment rows.
    """
    from test_catenary import catenary
    from test_elastic import STEEL, elastic

    robot = {
        "eq1": reelax8,
        "pulleys": with_pulleys(reelax8, 0.05),
        "elastic": elastic(reelax8, STEEL, 50.0),
        "catenary": catenary(with_pulleys(reelax8, 0.05), linear_mass=2.0, mass=50.0),
    }[model]
    data = simulate(robot, configs=20, validation=0, outliers=0, seed=3, tracker=not self_calibration)
    meas = data.measurements
    gauge, b_gauge, _ = choose_gauges(robot, method, self_calibration, True)
    problem = Problem(data.nominal_robot, meas, method, self_calibration, True, gauge, b_gauge)
    # linearised at the tracker poses (there the tracker prior's Jacobian is exactly I), else the true ones
    P, R = (
        (data.true_positions, data.true_rotations)
        if self_calibration
        else (meas.tracker_positions, meas.tracker_rotations)
    )
    values = initial_values(problem, (P, R))
    order = gtsam.Ordering()
    for key in problem.parameter_keys():
        order.push_back(key)
    H = problem.layout.to_user(
        parameter_information(problem, build_graph(problem, values).graph, values).hessian(order)[0]
    )
    u, m = problem.robot.uncertainty, robot.m
    if method == "chi2":
        H -= np.diag(
            np.r_[np.full(3 * m, u.anchor**-2), np.full(m, u.offset**-2), np.full(3 * m, u.attachment**-2)]
        )
    groups = [consider.CABLE_PARAMETERS[g.name] for g in problem.layout.groups]
    L = consider.information(problem, problem.robot, P, R, groups)
    held = problem.layout.held_indices
    H[held, held] = L[held, held] = 0.0  # the gauge's 1e12
    np.testing.assert_allclose(L, H, rtol=0, atol=1e-9 * np.abs(H).max())


def _odr_solution(nominal, meas):
    problem = Problem(nominal, meas, "odr")
    values = initial_values(problem, (meas.tracker_positions, meas.tracker_rotations))
    cg = build_graph(problem, values)
    values = levenberg_marquardt(cg.graph, values, 100).values
    return problem, values, covariance(problem, cg, values)[0]


def test_sensitivity_is_the_estimates_response(reelax8):
    """S = −P_x Λxc against re-solving with the nominal attachments moved by δ (10 µm per coordinate):
    x̂(b + δ) − x̂(b) = S δ to first order. On exact data (and exact attachments), where Gauss–Newton's
    information is the exact Hessian: on noisy data the residuals' curvature, which the covariance
    leaves out too, makes a difference of 2e-3."""
    robot = with_pulleys(reelax8, 0.03)
    exact = replace(
        robot,
        uncertainty=replace(
            robot.uncertainty, cable_length=1e-12, tracker_position=1e-12, tracker_rotation=1e-12
        ),
    )
    data = simulate(exact, configs=30, validation=0, outliers=0, seed=5)
    nominal = replace(data.nominal_robot, uncertainty=robot.uncertainty).with_parameters(
        attachments=robot.attachments
    )
    problem, values, P_x = _odr_solution(nominal, data.measurements)
    held = consider.held_groups(problem)
    assert [h.group.name for h in held] == ["attachments"]
    S = consider.sensitivity(
        problem, robot_from_values(problem, values), *consider.solution_poses(problem, values), P_x, held
    )
    delta = np.random.default_rng(0).normal(0, 1e-5, (robot.m, 3))
    moved, moved_values, _ = _odr_solution(
        nominal.with_parameters(attachments=nominal.attachments + delta), data.measurements
    )
    response = moved.layout.vector(moved_values) - problem.layout.vector(values)
    predicted = S @ delta.ravel()
    assert np.abs(response - predicted).max() < 1e-4 * np.abs(predicted).max()


@pytest.fixture(scope="module")
def bundled():
    robot = load_robot(DATA / "robot.toml")
    return robot, load_measurements(DATA / "measurements.csv", robot)


@pytest.mark.parametrize("method,self_calibration", [("odr", False), ("wls", True)], ids=["odr", "wls-self"])
def test_zero_sigma_is_the_covariance_of_the_data(bundled, method, self_calibration):
    """σ = 0: nothing considered, the covariance is the data's, bit for bit. The bundled σ_b = 0.1 mm:
    the same data covariance (the solve does not change) plus a positive semi-definite consider term;
    gauge components stay exactly 0."""
    robot, meas = bundled
    exact = calibrate(
        with_attachment_sigma(robot, 0.0), meas, method=method, self_calibration=self_calibration
    )
    assert exact.covariance.considered == [] and exact.covariance.matrix is exact.covariance.data_matrix
    held = calibrate(robot, meas, method=method, self_calibration=self_calibration)
    np.testing.assert_array_equal(held.covariance.data_matrix, exact.covariance.matrix)
    [c] = held.covariance.considered
    assert c.group == "attachments" and c.names[:2] == ["b1.x", "b1.y"] and (c.sigmas == 1e-4).all()
    extra = held.covariance.matrix - exact.covariance.matrix
    assert np.linalg.eigvalsh(extra).min() > -1e-12 * np.abs(extra).max()
    assert (held.sigmas >= exact.sigmas).all() and (held.sigmas > exact.sigmas).any()
    if held.estimate.gauge:
        gauge = [held.names.index(n) for n in held.estimate.gauge]
        assert not held.covariance.matrix[gauge].any() and not held.covariance.matrix[:, gauge].any()


def _coverage(result, truth):
    """(share inside 3σ, joint NEES per dimension) with the reported covariance and with the
    covariance of the data alone (tests/truth.coverage)."""
    return coverage(result, truth), coverage(result, truth, data_only=True)


@pytest.mark.parametrize("method,self_calibration", [("odr", False), ("wls", True)], ids=["odr", "wls-self"])
def test_attachments_off_by_their_sigma(reelax8, method, self_calibration):
    """Attachments off nominal by draws of their stated σ = 1 mm, 60 identification configurations, 5
    seeds: with the consider term ≥ 95 % of the parameters lie inside 3σ and the joint NEES pooled over
    the seeds is inside its two-sided χ² bounds; the covariance of the data alone fails it (the issue: 7–48).
    """
    truth = with_attachment_sigma(reelax8, 1e-3)
    ours, data_only = [], []
    for seed in range(5):
        data = simulate(truth, configs=70, validation=10, outliers=0, seed=seed, tracker=not self_calibration)
        assert np.abs(data.nominal_robot.attachments - truth.attachments).max() > 1e-3
        result = calibrate(
            data.nominal_robot,
            data.measurements,
            method=method,
            self_calibration=self_calibration,
            robust="none",
        )
        a, b = _coverage(result, truth)
        ours.append(a)
        data_only.append(b)
    assert_covered_only_with_the_term(ours, data_only)


def test_results_json_records_what_was_considered(bundled, tmp_path):
    """results.json ``considered`` and load_results; a file written before it (no key) reads as none."""
    import json

    from factorgraph_cal.calibration.results import load_results, summary, write_results

    robot, meas = bundled
    result = calibrate(robot, meas)
    write_results(result, tmp_path, meas)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert (
        list(doc["considered"]) == ["attachments"]
        and doc["considered"]["attachments"]["sigma"] == [1e-4] * 24
    )
    back = load_results(tmp_path).covariance
    [c] = back.considered
    assert (
        c.names == result.covariance.considered[0].names
        and back.considered_text() == "includes held attachments ±0.1 mm"
    )
    np.testing.assert_array_equal(back.matrix, result.covariance.matrix)
    assert "σ includes held attachments ±0.1 mm" in summary(result)
    del doc["considered"]
    (tmp_path / "results.json").write_text(json.dumps(doc))
    assert load_results(tmp_path).covariance.considered == []


def test_incremental_session_reports_the_consider_covariance(reelax8):
    """The session's σ and covariance (after refine) are batch's consider covariance; its per-update
    σ history stays the data's alone (the term is computed when σ are asked for)."""
    from factorgraph_cal.session.incremental import IncrementalCalibration

    truth = with_attachment_sigma(reelax8, 1e-3)
    data = simulate(truth, configs=40, validation=0, outliers=0, seed=2)
    session = IncrementalCalibration(data.nominal_robot, robust="none")
    for k in range(len(data.measurements)):
        session.add(data.measurements.subset([k]))
    session.refine()
    batch = calibrate(data.nominal_robot, data.measurements, robust="none")
    scale = np.abs(batch.covariance.matrix).max()
    np.testing.assert_allclose(session.covariance(), batch.covariance.matrix, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(session.estimate().sigmas, batch.sigmas, rtol=1e-5)
    assert (
        batch.sigmas > 1.1 * np.sqrt(np.diag(batch.covariance.data_matrix))
    ).any()  # the term matters here
    np.testing.assert_allclose(
        session.data_sigmas(), np.sqrt(np.diag(batch.covariance.data_matrix)), rtol=1e-5
    )


@pytest.fixture(scope="module")
def held_off_results(tmp_path_factory, reelax8):
    """A calibration of data whose attachments are off nominal by draws of their stated σ = 1 mm."""
    from factorgraph_cal.calibration.results import write_results

    truth = with_attachment_sigma(reelax8, 1e-3)
    data = simulate(truth, configs=40, validation=0, outliers=0, seed=6)
    out = tmp_path_factory.mktemp("held-off")
    write_results(calibrate(data.nominal_robot, data.measurements, robust="none"), out, data.measurements)
    return out


def test_certify_passes_with_attachments_off_by_their_sigma(held_off_results, monkeypatch):
    """certify's Monte Carlo draws the attachments off by their stated σ, as every other parameter:
    with the consider covariance the ellipsoids cover the truth; without it (the covariance of the
    data alone) they do not."""
    from factorgraph_cal.report.certify import certify

    cert = certify(held_off_results, trials=40, progress=False)
    assert cert.certified, cert.table()
    monkeypatch.setattr(consider, "held_groups", lambda problem: [])
    cert = certify(held_off_results, trials=40, progress=False)
    failed = [c.name for c in cert.checks if not c.passed]
    assert "95 % ellipsoid covers truth: anchors" in failed and cert.nees["anchors"]["coverage"] < 0.5, (
        cert.table()
    )


def assert_covered_only_with_the_term(ours, data_only):
    """Over seeds: the consider covariance covers the truth (truth.assert_covers: pooled NEES inside
    its two-sided χ² bounds, and ×4 or ÷4 rejected); the data-only covariance fails that check, so the
    test can fail."""
    assert_covers(ours)
    assert_does_not_cover(data_only)


def test_a_registered_group_is_considered(reelax8, monkeypatch):
    """The interface for held groups of other models: pulley radii off their nominal 5 cm by draws
    of a stated σ = 1 mm, registered as a CableParameter (consider.RADII: group, Jacobian, σ), are
    carried into the covariance; without them the joint NEES fails. Attachments exact here (σ_b = 0)."""
    nominal_robot = replace(
        with_pulleys(reelax8, 0.05),
        uncertainty=replace(reelax8.uncertainty, attachment=0.0, pulley_radius=1e-3),
    )
    ours, data_only = [], []
    for seed in range(3):
        truth = replace(
            nominal_robot, pulley_radius=0.05 + np.random.default_rng(100 + seed).normal(0, 1e-3, reelax8.m)
        )
        data = simulate(truth, configs=50, validation=0, outliers=0, seed=seed)
        nominal = replace(data.nominal_robot, pulley_radius=nominal_robot.pulley_radius).with_parameters(
            attachments=truth.attachments
        )
        result = calibrate(nominal, data.measurements, robust="none")
        assert [c.group for c in result.covariance.considered] == ["pulleys"]
        a, b = _coverage(result, truth)
        ours.append(a)
        data_only.append(b)
    assert_covered_only_with_the_term(ours, data_only)


def _with_points(robot, pose_fraction, seed, exact=False):
    """Data with 1–3 tracker targets seen per configuration, tracker poses in ``pose_fraction`` of
    them (the others points-only); ``exact``: noise-free data, solved with the file's σ."""
    sigmas = robot.uncertainty
    if exact:
        robot = replace(
            robot,
            uncertainty=replace(
                sigmas,
                cable_length=1e-12,
                tracker_position=1e-12,
                tracker_rotation=1e-12,
                tracker_point=1e-12,
                target=None,
            ),
        )
    data = simulate(
        robot,
        configs=30,
        validation=0,
        outliers=0,
        seed=seed,
        points=True,
        workspace=(0.5, 0.5, 0.5),
        rotation_deg=10.0,
    )
    meas = data.measurements
    hide = np.random.default_rng(seed).random(len(meas)) >= pose_fraction
    meas = replace(
        meas,
        tracker_positions=np.where(hide[:, None], np.nan, meas.tracker_positions),
        tracker_rotations=np.where(hide[:, None, None], np.nan, meas.tracker_rotations),
    )
    nominal = (
        replace(data.nominal_robot, uncertainty=replace(sigmas, tracker_point=sigmas.tracker_position))
        if exact
        else data.nominal_robot
    )
    return data, meas, nominal


@pytest.mark.parametrize("pose_fraction", [0.0, 0.5], ids=["points-only", "mixed"])
def test_information_with_target_points_equals_gtsam(reelax8, pose_fraction):
    """Seen targets inform the poses eliminated (points-only configurations have no tracker pose prior),
    and estimated targets share those poses with the cable residuals: Λ over anchors, offsets and
    attachments, and Λ between the targets and them (target_information), against GTSAM's."""
    data, meas, _ = _with_points(reelax8, pose_fraction, seed=4)
    problem = Problem(data.nominal_robot, meas, "odr", False, True, estimate_targets=True)
    has = meas.has_tracker
    P = np.where(
        has[:, None], meas.tracker_positions, data.true_positions
    )  # the tracker prior's Jacobian is I at its pose
    R = np.where(has[:, None, None], meas.tracker_rotations, data.true_rotations)
    values = initial_values(problem, (P, R))
    order = gtsam.Ordering()
    for key in problem.parameter_keys():
        order.push_back(key)
    H = problem.layout.to_user(
        parameter_information(problem, build_graph(problem, values).graph, values).hessian(order)[0]
    )
    groups = [consider.CABLE_PARAMETERS[g.name] for g in problem.layout.groups if g.per_cable]
    index = problem.layout.indices()
    cable = np.concatenate([index[g.group.name] for g in groups])
    scale = np.abs(H[np.ix_(cable, cable)]).max()
    np.testing.assert_allclose(
        consider.information(problem, problem.robot, P, R, groups),
        H[np.ix_(cable, cable)],
        rtol=0,
        atol=1e-9 * scale,
    )
    L = consider.target_information(problem, problem.robot, P, R, groups)
    block = H[np.ix_(index["targets"], cable)]
    assert np.abs(block).max() > 1e-3 * scale  # the poses couple them
    np.testing.assert_allclose(L, block, rtol=0, atol=1e-9 * np.abs(block).max())


def test_sensitivity_of_estimated_targets_is_their_response(reelax8):
    """Estimated targets, points-only configurations: S = −P_x Λxc (the targets' rows of Λxc from
    target_information) against re-solving with the attachments moved by δ, as above. Without the
    targets' rows (the cable residuals' alone) S is wrong in every row, by more than the response."""
    data, meas, nominal = _with_points(reelax8, 0.0, seed=5, exact=True)
    problem = Problem(nominal, meas, "odr", estimate_targets=True)

    def solve(problem):
        values = initial_values(problem, (data.true_positions, data.true_rotations))
        cg = build_graph(problem, values)
        values = levenberg_marquardt(cg.graph, values, 100).values
        return values, covariance(problem, cg, values)[0]

    values, P_x = solve(problem)
    held = consider.held_groups(problem)
    robot, poses = robot_from_values(problem, values), consider.solution_poses(problem, values)
    S = consider.sensitivity(problem, robot, *poses, P_x, held)
    delta = np.random.default_rng(0).normal(0, 1e-5, (reelax8.m, 3))
    moved = replace(problem, robot=nominal.with_parameters(attachments=nominal.attachments + delta))
    response = problem.layout.vector(solve(moved)[0]) - problem.layout.vector(values)
    predicted = S @ delta.ravel()
    targets = problem.layout.indices()["targets"]
    assert np.abs(response[targets]).max() > 0.1 * np.abs(response).max()  # the targets move too
    assert np.abs(response - predicted).max() < 1e-3 * np.abs(predicted).max()
    cable = [consider.CABLE_PARAMETERS[g.name] for g in problem.layout.groups if g.per_cable]
    L_cable = consider.information(problem, robot, *poses, cable, [h.parameter for h in held])
    without = -P_x[:, : len(L_cable)] @ L_cable @ delta.ravel()
    assert np.abs(response - without).max() > np.abs(response).max()

"""The parameters' covariance of a solved calibration (covariance.parameter_covariance, the one
computation: GTSAM's linearisation with the poses eliminated, inverted Jacobi-scaled) is
gtsam.Marginals' on the whole solved graph, to 1e-9 relative, for every problem class: every method
variant with its gauges, attachments, pulley radii and stiffness estimated, pulleys, elastic cables
and the catenary, robust kernels, tracker targets, an estimated tracker frame (and shared points,
test_shared_points); the covariance calibrate reports is that with the consider term."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from factorgraph_cal.calibration.pipeline import choose_gauges, initial_poses
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import (
    FRAME_KEY,
    Problem,
    build_graph,
    condition_on_gauge,
    initial_values,
)
from factorgraph_cal.graph.lm import backend_for, levenberg_marquardt
from factorgraph_cal.uncertainty import information
from factorgraph_cal.uncertainty.covariance import parameter_covariance
from test_pulleys import with_pulleys

METHODS = [("odr", False), ("wls", False), ("chi2", False), ("wls", True), ("chi2", True)]
IDS = ["odr", "wls", "chi2", "wls-self", "chi2-self"]


def solved(
    robot,
    method,
    self_calibration,
    attachments=False,
    configs=20,
    seed=3,
    solve=True,
    kernel=None,
    outliers=0,
    **estimate,
):
    """A problem, its graph (least squares, or with the robust ``kernel``) and solution (``solve`` False:
    its start) on simulated data."""
    data = simulate(
        robot, configs=configs, validation=0, outliers=outliers, seed=seed, tracker=not self_calibration
    )
    gauge, b_gauge, _ = choose_gauges(robot, method, self_calibration, attachments)
    problem = Problem(
        data.nominal_robot,
        data.measurements,
        method,
        self_calibration,
        attachments,
        gauge,
        b_gauge,
        **estimate,
    )
    P, R = initial_poses(problem.robot, problem.measurements, self_calibration, [])
    values = initial_values(problem, (P, R))
    cg = build_graph(problem, values, kernel)
    if solve:
        values = levenberg_marquardt(cg.graph, values, 200, backend=backend_for(problem)).values
    return problem, cg, values


def marginals(problem, cg, values, frame=False):
    """gtsam.Marginals on the whole solved graph: the joint covariance of the parameter keys (``frame``:
    the tracker frame W first), conditioned on the gauge's held components (graph.condition_on_gauge)."""
    keys = ([FRAME_KEY] if frame else []) + problem.parameter_keys()
    joint = np.array(
        gtsam.Marginals(cg.graph, values).jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
    )
    if frame:
        assert not problem.layout.held_mask.any()
        return joint
    return condition_on_gauge(problem, joint)


def assert_equals_marginals(problem, cg, values, frame=False):
    fast = parameter_covariance(problem, cg, values, frame)[0]
    reference = marginals(problem, cg, values, frame)
    free = np.flatnonzero(~np.r_[np.zeros(6 if frame else 0, bool), problem.layout.held_mask])
    F, M = fast[np.ix_(free, free)], reference[np.ix_(free, free)]
    s = np.sqrt(np.diag(M))
    # two double-precision inversions of one matrix agree to about cond × ε: 1e-9 relative, or that
    # where the correlations are so ill-conditioned that it is larger (WLS self-calibration: cond 8e7)
    tol = max(1e-9, 1e-15 * np.linalg.cond(M / np.outer(s, s)))
    np.testing.assert_allclose(F, M, rtol=0, atol=tol * np.abs(M).max())
    np.testing.assert_allclose(np.sqrt(np.diag(F)), s, rtol=tol)


@pytest.mark.parametrize("method,self_calibration", METHODS, ids=IDS)
@pytest.mark.parametrize("attachments", [False, True], ids=["ab", "abb"])
def test_equals_marginals(reelax8, method, self_calibration, attachments):
    configs = (
        40 if attachments and self_calibration else 20
    )  # 20: attachments not identifiable from cable lengths alone
    assert_equals_marginals(*solved(reelax8, method, self_calibration, attachments, configs=configs))


@pytest.mark.parametrize(
    "model,method,self_calibration",
    [
        (model, method, self_calibration)
        for model in ("pulleys", "elastic", "radii", "stiffness", "catenary")
        for method, self_calibration in [("odr", False), ("wls", False)]
        + ([("wls", True)] if model in ("pulleys", "stiffness") else [])
    ],
)
def test_cable_models_equal_marginals(reelax8, method, self_calibration, model):
    """Pulleys, elastic cables and the catenary (the cable-model factor),
    pulley radii and stiffness estimated with their priors."""
    from test_elastic import STEEL, elastic

    robot = {
        "pulleys": with_pulleys(reelax8, 0.05),
        "elastic": elastic(reelax8, STEEL, 50.0),
        "radii": with_pulleys(
            replace(reelax8, uncertainty=replace(reelax8.uncertainty, pulley_radius=2e-3)), 0.05
        ),
        "stiffness": elastic(reelax8, STEEL, 50.0),
        "catenary": replace(
            elastic(reelax8, STEEL, 50.0), linear_mass=np.full(reelax8.m, 0.2), tension_min=100.0
        ),
    }[model]
    estimate = {"radii": {"estimate_pulleys": True}, "stiffness": {"estimate_stiffness": True}}.get(model, {})
    assert_equals_marginals(*solved(robot, method, self_calibration, **estimate))


@pytest.mark.parametrize(
    "method,self_calibration", [("odr", False), ("chi2", True)], ids=["odr", "chi2-self"]
)
def test_robust_kernels_equal_marginals(reelax8, method, self_calibration):
    """Robust graphs with two gross cable errors: Huber, then the redescending Cauchy warm-started from
    it; their reweighted linearisation, as Marginals has it."""
    problem, cg, values = solved(reelax8, method, self_calibration, configs=30, kernel="huber", outliers=2)
    assert cg.kernel == "huber"
    assert_equals_marginals(problem, cg, values)
    cauchy = build_graph(problem, values, "cauchy")
    values = levenberg_marquardt(cauchy.graph, values, 200).values
    assert_equals_marginals(problem, cauchy, values)


def test_unidentifiable_raises(reelax8):
    """Attachments from 20 configurations' cable lengths alone: Λ is singular; it raises as Marginals does."""
    problem, cg, values = solved(reelax8, "wls", True, True, configs=20, solve=False)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        gtsam.Marginals(cg.graph, values)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        parameter_covariance(problem, cg, values)


def calibrated(monkeypatch, robot, data, **options):
    """(problem, graph, solution) of the final covariance of calibrate(robot, data, **options)."""
    from factorgraph_cal.calibration import solve

    seen, original = {}, solve.covariance

    def spy(problem, cg, values, start=None):
        seen.update(problem=problem, cg=cg, values=values)
        return original(problem, cg, values, start)

    monkeypatch.setattr(solve, "covariance", spy)
    solve.calibrate(robot, data, **options)
    return seen["problem"], seen["cg"], seen["values"]


@pytest.mark.parametrize(
    "case", ["huber", "welsch-self", "targets", "estimated targets", "frame by references", "frame by priors"]
)
def test_pipeline_classes_equal_marginals(reelax8, monkeypatch, case):
    """The graphs calibrate solves: robust kernels (with outliers), tracker targets seen beside
    poses, estimated targets, an estimated tracker frame tied by references or by the anchors'
    priors (the parameters with W eliminated, and the joint covariance of [W, parameters])."""
    refs = {
        "R1": np.array([-2.0, -1.5, 0.0]),
        "R2": np.array([2.0, -1.5, 0.0]),
        "R3": np.array([0.0, 1.5, 0.0]),
    }
    robot = replace(reelax8, references=refs) if case.startswith("frame") else reelax8
    if case == "estimated targets":
        robot = replace(robot, uncertainty=replace(robot.uncertainty, target=1e-3))
    points = case in ("targets", "estimated targets") or case.startswith("frame")
    data = simulate(
        robot,
        configs=30,
        validation=0,
        outliers=2 if case in ("huber", "welsch-self") else 0,
        seed=5,
        points=points,
        tracker=case != "welsch-self",
        frame_offset=(0.005, 0.002) if case.startswith("frame") else (0.0, 0.0),
    )
    options = {
        "huber": {"robust": "huber"},
        "welsch-self": {"method": "chi2", "self_calibration": True},
        "targets": {"robust": "none"},
        "estimated targets": {"robust": "none", "estimate": ("anchors", "offsets", "targets")},
        "frame by references": {"robust": "none", "tracker_frame": "estimate", "references": data.references},
        "frame by priors": {"robust": "none", "tracker_frame": "estimate"},
    }[case]
    problem, cg, values = calibrated(monkeypatch, data.nominal_robot, data.measurements, **options)
    assert_equals_marginals(problem, cg, values)
    if case.startswith("frame"):
        assert problem.estimate_frame
        assert_equals_marginals(problem, cg, values, frame=True)
    if points:
        assert problem.uses_targets


@pytest.mark.parametrize(
    "method,self_calibration", [("odr", False), ("wls", False), ("wls", True)], ids=["odr", "wls", "wls-self"]
)
def test_consider_covariance_is_considers(reelax8, method, self_calibration):
    """With the attachments held at σ = 1 mm (a consider term larger than P_x): the covariance
    calibrate reports (pipeline.covariance, then the consider term) is consider.consider_covariance
    on Marginals' P_x."""
    from factorgraph_cal.calibration.pipeline import covariance
    from factorgraph_cal.uncertainty import consider

    robot = replace(reelax8, uncertainty=replace(reelax8.uncertainty, attachment=1e-3))
    problem, cg, values = solved(robot, method, self_calibration, configs=30)
    C, _ = covariance(problem, cg, values)
    full, considered = consider.consider_covariance(problem, values, C)
    reference, expected = consider.consider_covariance(
        problem, values, problem.layout.user_covariance(marginals(problem, cg, values))
    )
    assert [c.names for c in considered] == [c.names for c in expected] and considered
    assert (np.sqrt(np.diag(reference)) > 1.1 * np.sqrt(np.diag(C))).any()  # the term matters
    s = np.sqrt(np.diag(C))
    free = s > 0  # rounding grows with the conditioning of P_x, from which the term is computed
    tol = max(1e-9, 1e-15 * np.linalg.cond(C[np.ix_(free, free)] / np.outer(s[free], s[free])))
    np.testing.assert_allclose(full, reference, rtol=0, atol=tol * np.abs(reference).max())


def test_projected_inverse_is_numpys():
    """Bᵀ A⁻¹ B by the stacked Cholesky against numpy.linalg.solve, on badly scaled 6 × 6 matrices."""
    rng = np.random.default_rng(0)
    M = rng.normal(size=(300, 6, 6))
    scale = np.logspace(0, 8, 6)
    A = (M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(6)) * np.outer(scale, scale)
    B = rng.normal(size=(300, 6, 8))
    expected = np.swapaxes(B, 1, 2) @ np.linalg.solve(A, B)
    np.testing.assert_allclose(
        information.projected_inverse(A, B), expected, rtol=0, atol=1e-12 * np.abs(expected).max()
    )


@pytest.mark.parametrize("case", ["some without a tracker pose", "every one with one", "self-calibration"])
def test_fast_graph_and_initial_values_are_the_factor_by_factor_ones(reelax8, case):
    """build_graph's loop for eq 1's built-in factors (shared tracker Pose3s, pose_keys; made as they
    are added where every configuration has a tracker prior or none has) and initial_values (a start
    at the tracker pose shares its prior's Pose3) give, bit for bit, what configuration_factors and a
    Pose3 per configuration give; configurations without a tracker pose included (no prior, and their
    start made from the arrays)."""
    from factorgraph_cal.graph.factor_graph import OFFSETS, configuration_factors, pose_key, pose_keys

    data = simulate(reelax8, configs=12, validation=0, outliers=0, seed=4)
    meas = data.measurements
    P, R = meas.tracker_positions.copy(), meas.tracker_rotations.copy()
    P[[2, 7]] += 1e-3  # two starts away from their tracker pose
    if case == "some without a tracker pose":
        tp = meas.tracker_positions.copy()
        tp[[4, 9]] = np.nan  # two configurations without one
        meas = replace(meas, tracker_positions=tp)
        P[[4, 9]] = data.measurements.tracker_positions[[4, 9]]
    problem = Problem(
        data.nominal_robot, meas, "wls" if case == "self-calibration" else "odr", case == "self-calibration"
    )
    assert pose_keys(len(meas)) == [pose_key(k) for k in range(len(meas))]
    values = initial_values(problem, (P, R))
    for k in range(len(meas)):
        assert values.atPose3(pose_key(k)).equals(gtsam.Pose3(gtsam.Rot3(R[k]), P[k]), 0.0)
    assert (
        values.atDouble(OFFSETS.key(0)) == -data.nominal_robot.offsets[0]
    )  # a double, inserted by keyword (graph.insert_stored)
    cg = build_graph(problem, values)
    fast = cg.graph
    slow, where = gtsam.NonlinearFactorGraph(), []
    for k in range(len(meas)):
        for factor, cable in configuration_factors(problem, k, k):
            if cable != "tracker":
                where.append((slow.size(), k, cable))
            slow.add(factor)
    assert cg.cable_factors == where  # made when first read (CalibrationGraph.cable_factors)
    assert fast.size() == slow.size()  # ODR: no parameter factors
    for i in range(slow.size()):
        f, s = fast.at(i), slow.at(i)
        assert list(f.keys()) == list(s.keys()) and type(f) is type(s)
        assert f.error(values) == s.error(values)
        np.testing.assert_array_equal(f.linearize(values).jacobian()[0], s.linearize(values).jacobian()[0])


def assert_same_identifiability(got, want, rtol=1e-6):
    """Two Identifiability reports say the same: verdict, rank, names, base parameters, combinations."""
    assert (got.identifiable, got.rank, got.names, got.held, got.free_frame) == (
        want.identifiable,
        want.rank,
        want.names,
        want.held,
        want.free_frame,
    )
    assert got.base_parameters == want.base_parameters
    assert [[n for n, _ in c] for c in got.combinations] == [[n for n, _ in c] for c in want.combinations]
    np.testing.assert_allclose(
        got.singular_values, want.singular_values, rtol=rtol, atol=rtol * want.singular_values.max()
    )
    if want.identifiable:
        assert abs(got.condition_number / want.condition_number - 1) < rtol


@pytest.mark.parametrize("method,self_calibration", METHODS, ids=IDS)
def test_eliminated_identifiability_is_the_covariances(reelax8, method, self_calibration):
    """identifiability.analyse_eliminated on the information parameter_covariance inverted (what
    pipeline.covariance analyses) gives the report of GTSAM's own linearisation
    (identifiability.analyse) to 1e-8, and the verdict, rank and base parameters analyse_information
    gave on the inverse of that covariance, whose round trip loses the weakest directions' last
    digits (WLS self-calibration, condition number 1e4: 6e-5 relative); every method variant."""
    from factorgraph_cal.graph.factor_graph import parameter_factor_information
    from factorgraph_cal.uncertainty.identifiability import analyse, analyse_eliminated, analyse_information

    problem, cg, values = solved(reelax8, method, self_calibration, configs=30)
    P_x, eliminated = parameter_covariance(problem, cg, values)
    prior = parameter_factor_information(problem, cg, values, skip=cg.gauge_factors)
    got = analyse_eliminated(problem, eliminated, prior)
    assert got.identifiable
    layout = problem.layout
    free = np.flatnonzero(~layout.held_mask)
    back = np.zeros_like(P_x)
    back[np.ix_(free, free)] = np.linalg.inv(P_x[np.ix_(free, free)])
    assert_same_identifiability(got, analyse(problem, cg, values), rtol=1e-8)
    assert_same_identifiability(
        got, analyse_information(problem, layout.information_to_user(back), prior), rtol=1e-3
    )


def test_eliminated_identifiability_names_what_is_not_identifiable(reelax8):
    """Attachments from 20 configurations' cable lengths alone: the parameters' information with the
    poses eliminated (graph.parameter_information) is called unidentifiable by analyse_eliminated
    with the rank, the combinations and the words of GTSAM's linearisation (identifiability.analyse)."""
    from factorgraph_cal.graph.factor_graph import parameter_factor_information, parameter_information
    from factorgraph_cal.uncertainty.identifiability import analyse, analyse_eliminated

    problem, cg, values = solved(reelax8, "wls", True, True, configs=20, solve=False)
    eliminated = parameter_information(problem, cg.graph, values).hessian(
        gtsam.Ordering(problem.parameter_keys())
    )[0]
    got = analyse_eliminated(
        problem, eliminated, parameter_factor_information(problem, cg, values, skip=cg.gauge_factors)
    )
    want = analyse(problem, cg, values)
    assert not got.identifiable and got.rank < len(got.names)
    assert_same_identifiability(got, want)
    assert got.explain().splitlines()[0] == want.explain().splitlines()[0]
    assert "attachments" in got.explain() or "b1" in got.explain()


@pytest.mark.parametrize(
    "options",
    [
        {"method": "odr"},
        {"method": "wls"},
        {"method": "chi2"},
        {"method": "chi2", "self_calibration": True},
        {"method": "odr", "robust": "none"},
    ],
    ids=["odr", "wls", "chi2", "self", "robust-none"],
)
def test_bundled_calibration_equals_marginals(monkeypatch, options):
    """The bundled ReelAx8 calibration (data/reelax8), as the CLI
    runs it: its final covariance is Marginals'."""
    from conftest import ROOT
    from factorgraph_cal.files.io import load_measurements, load_robot

    robot = load_robot(ROOT / "data" / "reelax8" / "robot.toml")
    data = load_measurements(ROOT / "data" / "reelax8" / "measurements.csv", robot)
    assert_equals_marginals(*calibrated(monkeypatch, robot, data, **options))

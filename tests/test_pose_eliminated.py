"""The parameters' covariance from the numpy pose-eliminated information (pose_eliminated.py) is
gtsam.Marginals' (graph.parameter_covariance), to 1e-9 relative, at a least-squares solution of
every method variant, with the gauge of a WLS self-calibration, with attachments, pulley radii and
stiffness estimated, pulleys and elastic cables; and where it does not apply Marginals is used."""
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from factorgraph_cal.uncertainty import information, pose_eliminated
from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values, parameter_covariance
from factorgraph_cal.calibration.pipeline import choose_gauges, initial_poses
from factorgraph_cal.graph.lm import backend_for, levenberg_marquardt
from factorgraph_cal.files.simulate import simulate
from test_pulleys import with_pulleys
from factorgraph_cal.uncertainty.pose_eliminated import solution_covariance

METHODS = [("odr", False), ("wls", False), ("chi2", False), ("wls", True), ("chi2", True)]
IDS = ["odr", "wls", "chi2", "wls-self", "chi2-self"]


def solved(robot, method, self_calibration, attachments=False, configs=20, seed=3, solve=True, **estimate):
    """A problem, its least-squares graph and solution (``solve`` False: its start) on simulated data."""
    data = simulate(robot, configs=configs, validation=0, outliers=0, seed=seed, tracker=not self_calibration)
    gauge, b_gauge, _ = choose_gauges(robot, method, self_calibration, attachments)
    problem = Problem(data.nominal_robot, data.measurements, method, self_calibration, attachments, gauge, b_gauge, **estimate)
    P, R = initial_poses(problem.robot, problem.measurements, self_calibration, [])
    values = initial_values(problem, (P, R))
    cg = build_graph(problem, values)
    if solve:
        values = levenberg_marquardt(cg.graph, values, 200, backend=backend_for(problem)).values
    return problem, cg, values


def assert_equals_marginals(problem, cg, values):
    fast = pose_eliminated.covariance(problem, cg, values)
    assert fast is not None
    reference = parameter_covariance(problem, cg.graph, values)
    free = np.flatnonzero(~problem.layout.held_mask)
    F, M = fast[0][np.ix_(free, free)], reference[np.ix_(free, free)]
    s = np.sqrt(np.diag(M))
    # two double-precision inversions of one matrix agree to about cond × ε: 1e-9 relative, or that
    # where the correlations are so ill-conditioned that it is larger (WLS self-calibration: cond 8e7)
    tol = max(1e-9, 1e-15 * np.linalg.cond(M / np.outer(s, s)))
    np.testing.assert_allclose(F, M, rtol=0, atol=tol * np.abs(M).max())
    np.testing.assert_allclose(np.sqrt(np.diag(F)), s, rtol=tol)


@pytest.mark.parametrize("method,self_calibration", METHODS, ids=IDS)
@pytest.mark.parametrize("attachments", [False, True], ids=["ab", "abb"])
def test_equals_marginals(reelax8, method, self_calibration, attachments):
    configs = 40 if attachments and self_calibration else 20  # 20: attachments not identifiable from cable lengths alone
    assert_equals_marginals(*solved(reelax8, method, self_calibration, attachments, configs=configs))


@pytest.mark.parametrize("model,method,self_calibration", [
    (model, method, self_calibration) for model in ("pulleys", "elastic", "radii", "stiffness", "catenary")
    for method, self_calibration in [("odr", False), ("wls", False)] + ([("wls", True)] if model in ("pulleys", "stiffness") else [])])
def test_cable_models_equal_marginals(reelax8, method, self_calibration, model):
    """Pulleys, elastic cables and the catenary (the cable-model factor), pulley radii and stiffness estimated with their priors."""
    from test_elastic import STEEL, elastic

    robot = {"pulleys": with_pulleys(reelax8, 0.05), "elastic": elastic(reelax8, STEEL, 50.0),
             "radii": with_pulleys(replace(reelax8, uncertainty=replace(reelax8.uncertainty, pulley_radius=2e-3)), 0.05), "stiffness": elastic(reelax8, STEEL, 50.0),
             "catenary": replace(elastic(reelax8, STEEL, 50.0), linear_mass=np.full(reelax8.m, 0.2), tension_min=100.0)}[model]
    estimate = {"radii": {"estimate_pulleys": True}, "stiffness": {"estimate_stiffness": True}}.get(model, {})
    assert_equals_marginals(*solved(robot, method, self_calibration, **estimate))


def test_unidentifiable_is_left_to_marginals(reelax8):
    """Attachments from 20 configurations' cable lengths alone: Λ is singular, Marginals raises as before."""
    problem, cg, values = solved(reelax8, "wls", True, True, configs=20, solve=False)
    assert pose_eliminated.covariance(problem, cg, values) is None
    with pytest.raises(RuntimeError, match="Indeterminate"):
        solution_covariance(cg, problem, values)


def test_not_applied_where_it_does_not_compute_marginals(reelax8):
    """A robust graph, a graph with a factor added after build_graph, target points: Marginals."""
    problem, cg, values = solved(reelax8, "odr", False)
    assert pose_eliminated.applies(problem, cg)
    robust = build_graph(problem, values, "huber")
    assert not pose_eliminated.applies(problem, robust)
    cg.graph.add(gtsam.PriorFactorPoint3(gtsam.symbol("a", 1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    assert not pose_eliminated.applies(problem, cg) and pose_eliminated.covariance(problem, cg, values) is None
    targets = replace(problem, estimate_targets=True)
    assert not pose_eliminated.applies(targets, build_graph(problem, values))


def test_tracker_prior_jacobian_is_gtsams():
    """Jr⁻¹(Logmap(T_m⁻¹ T)), the tracker prior's Jacobian, against Pose3.LogmapDerivative, up to 0.3 rad and 0.3 m."""
    rng = np.random.default_rng(1)
    Rm, tm, R, t, want = [], [], [], [], []
    for scale in (1e-6, 1e-3, 0.1, 0.3):
        Tm = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
        T = Tm.compose(gtsam.Pose3.Expmap(scale * rng.uniform(-1, 1, 6)))
        Rm.append(Tm.rotation().matrix()), tm.append(Tm.translation()), R.append(T.rotation().matrix()), t.append(T.translation())
        want.append((gtsam.Pose3.Logmap(Tm.between(T)), gtsam.Pose3.LogmapDerivative(Tm.between(T))))
    xi = pose_eliminated.se3_log(np.array(Rm), np.array(tm), np.array(R), np.array(t))
    np.testing.assert_allclose(xi, [w[0] for w in want], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pose_eliminated.right_jacobian_inverse(xi), [w[1] for w in want], rtol=0, atol=1e-12)


@pytest.mark.parametrize("method,self_calibration", [("odr", False), ("wls", False), ("wls", True)], ids=["odr", "wls", "wls-self"])
def test_consider_covariance_is_considers(reelax8, method, self_calibration):
    """With the attachments held at σ = 1 mm (a consider term larger than P_x): the covariance
    calibrate reports, from the information of the numpy covariance, is consider.consider_covariance
    on Marginals' P_x."""
    from factorgraph_cal.uncertainty import consider
    from factorgraph_cal.calibration.pipeline import covariance

    robot = replace(reelax8, uncertainty=replace(reelax8.uncertainty, attachment=1e-3))
    problem, cg, values = solved(robot, method, self_calibration, configs=30)
    C, _ = covariance(problem, cg, values)
    assert cg.information_at(values) is not None  # the numpy path was taken
    full, considered = pose_eliminated.consider_covariance(problem, cg, values, C)
    reference, expected = consider.consider_covariance(problem, values, problem.layout.user_covariance(parameter_covariance(problem, cg.graph, values)))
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
    np.testing.assert_allclose(information.projected_inverse(A, B), expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_a_jacobian_not_the_factors_is_left_to_marginals(reelax8, monkeypatch):
    """A cable Jacobian 1 % off the factors' (a model consider.py does not follow): the one-configuration
    check against GTSAM's linearisation refuses the numpy path, and the covariance is Marginals'."""
    from factorgraph_cal.uncertainty import consider

    problem, cg, values = solved(reelax8, "odr", False)
    P, R = consider.solution_poses(problem, values)
    rows = [consider.CABLE_PARAMETERS[g.name] for g in problem.layout.groups]
    robot = pose_eliminated.robot_from_values(problem, values)
    assert pose_eliminated.agrees_with_gtsam(problem, values, robot, rows, P, R)
    offsets = consider.CABLE_PARAMETERS["offsets"]
    monkeypatch.setitem(consider.CABLE_PARAMETERS, "offsets", replace(offsets, jacobian=lambda *a: 1.01 * offsets.jacobian(*a)))
    assert pose_eliminated.covariance(problem, cg, values) is None
    np.testing.assert_array_equal(solution_covariance(cg, problem, values), parameter_covariance(problem, cg.graph, values))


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
    problem = Problem(data.nominal_robot, meas, "wls" if case == "self-calibration" else "odr", case == "self-calibration")
    assert pose_keys(len(meas)) == [pose_key(k) for k in range(len(meas))]
    values = initial_values(problem, (P, R))
    for k in range(len(meas)):
        assert values.atPose3(pose_key(k)).equals(gtsam.Pose3(gtsam.Rot3(R[k]), P[k]), 0.0)
    assert values.atDouble(OFFSETS.key(0)) == -data.nominal_robot.offsets[0]  # a double, inserted by keyword (graph.insert_stored)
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


def test_reused_directions_are_the_directions(reelax8):
    """robot.reused_directions: the same (robot, P, R) objects give the same read-only array, equal to
    model_directions outside it; other objects (equal contents or not) are computed anew; none is kept after."""
    from factorgraph_cal.model.robot import model_directions, reused_directions

    data = simulate(reelax8, configs=5, validation=0, outliers=0, seed=1)
    P, R = data.measurements.tracker_positions, data.measurements.tracker_rotations
    outside = model_directions(reelax8, P, R)
    with reused_directions():
        first = model_directions(reelax8, P, R)
        assert model_directions(reelax8, P, R) is first and not first.flags.writeable
        np.testing.assert_array_equal(first, outside)
        moved = P + 0.01
        assert model_directions(reelax8, moved, R) is not first
        np.testing.assert_array_equal(model_directions(reelax8, moved, R), model_directions(reelax8, P + 0.01, R))
    after = model_directions(reelax8, P, R)
    assert after is not first and after.flags.writeable


def assert_same_identifiability(got, want, rtol=1e-6):
    """Two Identifiability reports say the same: verdict, rank, names, base parameters, combinations."""
    assert (got.identifiable, got.rank, got.names, got.held, got.free_frame) == (want.identifiable, want.rank, want.names, want.held, want.free_frame)
    assert got.base_parameters == want.base_parameters
    assert [[n for n, _ in c] for c in got.combinations] == [[n for n, _ in c] for c in want.combinations]
    np.testing.assert_allclose(got.singular_values, want.singular_values, rtol=rtol, atol=rtol * want.singular_values.max())
    if want.identifiable:
        assert abs(got.condition_number / want.condition_number - 1) < rtol


@pytest.mark.parametrize("method,self_calibration", METHODS, ids=IDS)
def test_eliminated_identifiability_is_the_covariances(reelax8, method, self_calibration):
    """identifiability.analyse_eliminated on the information the numpy covariance inverted (what
    pipeline.covariance now analyses) gives the report of GTSAM's own linearisation
    (identifiability.analyse) to 1e-8, and the verdict, rank and base parameters analyse_information
    gave on the inverse of that covariance, whose round trip loses the weakest directions' last
    digits (WLS self-calibration, condition number 1e4: 6e-5 relative); every method variant."""
    from factorgraph_cal.graph.factor_graph import parameter_factor_information
    from factorgraph_cal.uncertainty.identifiability import analyse, analyse_eliminated, analyse_information

    problem, cg, values = solved(reelax8, method, self_calibration, configs=30)
    P_x = solution_covariance(cg, problem, values)
    eliminated = cg.eliminated_information_at(values)
    assert eliminated is not None  # the numpy path was taken
    prior = parameter_factor_information(problem, cg, values, skip=cg.gauge_factors)
    got = analyse_eliminated(problem, eliminated, prior)
    assert got.identifiable
    layout = problem.layout
    free = np.flatnonzero(~layout.held_mask)
    back = np.zeros_like(P_x)
    back[np.ix_(free, free)] = np.linalg.inv(P_x[np.ix_(free, free)])
    assert_same_identifiability(got, analyse(problem, cg, values), rtol=1e-8)
    assert_same_identifiability(got, analyse_information(problem, layout.information_to_user(back), prior), rtol=1e-3)


def test_eliminated_identifiability_names_what_is_not_identifiable(reelax8):
    """Attachments from 20 configurations' cable lengths alone: the information eliminated_information
    computes (Marginals then decides the covariance) is called unidentifiable by analyse_eliminated
    with the rank, the combinations and the words of GTSAM's linearisation (identifiability.analyse)."""
    from factorgraph_cal.graph.factor_graph import parameter_factor_information
    from factorgraph_cal.uncertainty.identifiability import analyse, analyse_eliminated

    problem, cg, values = solved(reelax8, "wls", True, True, configs=20, solve=False)
    eliminated, _ = pose_eliminated.eliminated_information(problem, cg, values)
    got = analyse_eliminated(problem, eliminated, parameter_factor_information(problem, cg, values, skip=cg.gauge_factors))
    want = analyse(problem, cg, values)
    assert not got.identifiable and got.rank < len(got.names)
    assert_same_identifiability(got, want)
    assert got.explain().splitlines()[0] == want.explain().splitlines()[0]
    assert "attachments" in got.explain() or "b1" in got.explain()

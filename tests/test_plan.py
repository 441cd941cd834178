"""Experiment design: feasibility checks, the per-pose information against the graph's, plans
against random poses and against calibrate's covariance, --existing, next_best, the plan command."""

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from conftest import REELAX8, ring_robot, run_cli
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.cli import main
from factorgraph_cal.design.optimal import (
    DesignError,
    design_problem,
    information_factors,
    predicted_covariance,
    prior_information,
)
from factorgraph_cal.design.plan import (
    MEASURED_DISTANCE,
    make_plan,
    next_best,
    platform_radius,
    pose_distances,
    visiting_order,
)
from factorgraph_cal.files.io import save_measurements, save_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import build_graph, initial_values, parameter_information
from factorgraph_cal.model.feasibility import (
    cable_clearances,
    check_poses,
    inside_frame,
    sample_poses,
    segment_distances,
    wrench_feasible,
)
from factorgraph_cal.model.measurements import IDENTIFICATION, Measurements
from factorgraph_cal.model.robot import Robot, Uncertainty, is_wrench_feasible, unwound_lengths
from factorgraph_cal.paper.design_study import measure
from factorgraph_cal.session.incremental import IncrementalCalibration


def gantry8() -> Robot:
    """A second geometry: a long 6 m × 2.4 m gantry, posts 3.2 m, a 0.6 m × 0.3 m platform, upper
    cables to the upper platform corners and lower cables to the lower ones on their side (not crossed)."""
    unc = Uncertainty(
        anchor=0.01,
        attachment=1e-4,
        offset=0.05,
        cable_length=2e-4,
        tracker_position=1e-4,
        tracker_rotation=3e-4,
    )
    anchors, attachments = [], []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        anchors += [[3.0 * sx, 1.2 * sy, 3.2], [2.9 * sx, 1.25 * sy, 0.2]]
        attachments += [[0.3 * sx, -0.15 * sy, 0.1], [0.3 * sx, 0.15 * sy, -0.1]]
    return Robot(
        "gantry8",
        np.array(anchors),
        np.array(attachments),
        np.full(8, 0.5),
        unc,
        platform_mass=20.0,
        tension_min=20.0,
        tension_max=1500.0,
    )


def identification(robot, P, R) -> Measurements:
    """Exact readings at (P, R) with tracker poses, all identification."""
    n = len(P)
    return Measurements(
        tuple(f"c{k:03d}" for k in range(n)),
        unwound_lengths(robot, P, R).reshape(n, robot.m),
        P,
        R,
        None,
        np.array([IDENTIFICATION] * n),
    )


# ---------------------------------------------------------------- feasibility


@pytest.mark.parametrize("m", [6, 7, 8, 9])
def test_vectorised_wrench_feasibility_agrees_with_linprog(reelax8, m):
    robot = reelax8 if m == 8 else ring_robot(m, mass=20.0)
    rng = np.random.default_rng(m)
    P, R = sample_poses(robot.home_position(), (0.8, 0.8, 0.9), 25, 250, rng)
    fast = wrench_feasible(robot, P, R)
    slow = np.array([is_wrench_feasible(robot, p, r) for p, r in zip(P, R)])
    assert 0.05 < slow.mean() < 0.95  # both kinds of pose present, so the comparison can fail
    np.testing.assert_array_equal(fast, slow)


def test_segment_distance_against_dense_sampling():
    rng = np.random.default_rng(0)
    p1, q1, p2, q2 = rng.normal(size=(4, 40, 3))
    d1 = q1[:10] - p1[:10]
    normal = np.cross(d1, rng.normal(size=(10, 3)))
    normal *= 0.3 / np.linalg.norm(normal, axis=1, keepdims=True)
    p2[:10], q2[:10] = (
        p1[:10] + normal + 0.5 * d1,
        q1[:10] + normal + 0.5 * d1,
    )  # parallel, overlapping, 0.3 apart
    s = np.linspace(0, 1, 201)
    A = p1[:, None] + s[None, :, None] * (q1 - p1)[:, None]
    B = p2[:, None] + s[None, :, None] * (q2 - p2)[:, None]
    dense = np.linalg.norm(A[:, :, None] - B[:, None, :], axis=-1).min(axis=(1, 2))
    d = segment_distances(p1, q1, p2, q2)
    assert np.all(d <= dense + 1e-12) and np.all(dense - d < 2e-2)
    np.testing.assert_allclose(d[:10], 0.3, rtol=1e-9)


def test_reelax8_crossed_cables_pass_9_mm_apart_at_home(reelax8):
    """The crossed pairs on each post nearly touch: the clearance check is what removes most candidates."""
    c = cable_clearances(reelax8, reelax8.home_position(), np.eye(3))
    assert 0.008 < c[0] < 0.010
    assert inside_frame(reelax8, reelax8.home_position(), np.eye(3))[0]
    assert not inside_frame(reelax8, reelax8.home_position() + [1.9, 0, 0], np.eye(3))[0]


# ---------------------------------------------------------------- information


@pytest.mark.parametrize(
    "method,self_calibration",
    [("wls", False), ("odr", False), ("chi2", False), ("wls", True), ("chi2", True)],
)
def test_pose_information_equals_the_graphs_schur_complement(reelax8, method, self_calibration):
    rng = np.random.default_rng(1)
    P, R = sample_poses(reelax8.home_position(), (0.3, 0.3, 0.3), 5, 15, rng)
    problem = replace(
        design_problem(reelax8, method, self_calibration), measurements=identification(reelax8, P, R)
    )
    G = information_factors(problem, P, R)
    H = np.einsum("krp,krq->pq", G, G) + (prior_information(problem) if method == "chi2" else 0)
    cg = build_graph(problem, initial_values(problem, (P, R)))
    order = gtsam.Ordering()
    for key in problem.parameter_keys():
        order.push_back(key)
    Hg = parameter_information(problem, cg.graph, cg.initial).hessian(order)[0]
    s = problem.parameter_signs()
    free = [j for j, n in enumerate(problem.parameter_names()) if n not in problem.held_names()]
    np.testing.assert_allclose(
        H[np.ix_(free, free)],
        (Hg * np.outer(s, s))[np.ix_(free, free)],
        rtol=1e-9,
        atol=1e-9 * np.abs(Hg).max(),
    )


# ---------------------------------------------------------------- plans


@pytest.fixture(scope="module")
def reelax8_plans(reelax8):
    return {
        key: make_plan(reelax8, 20, *key, candidates=1500, seed=2) for key in (("odr", False), ("wls", True))
    }


def test_designed_plans_are_feasible(reelax8, reelax8_plans):
    for plan in reelax8_plans.values():
        checks = check_poses(reelax8, plan.positions, plan.rotations)
        assert checks.feasible.all()
        assert all(
            is_wrench_feasible(reelax8, p, r) for p, r in zip(plan.positions, plan.rotations)
        )  # linprog agrees
        assert (cable_clearances(reelax8, plan.positions, plan.rotations) >= 0.005).all()
        np.testing.assert_allclose(plan.rho, unwound_lengths(reelax8, plan.positions, plan.rotations))
        assert np.all(np.abs(plan.positions - reelax8.home_position()) <= 0.3 + 1e-12)


@pytest.mark.parametrize("geometry", ["reelax8", "gantry8"])
def test_a_designed_plan_predicts_a_smaller_max_anchor_sigma_than_random(reelax8, reelax8_plans, geometry):
    for key in (("odr", False), ("wls", True)):
        plan = (
            reelax8_plans[key]
            if geometry == "reelax8"
            else make_plan(gantry8(), 20, *key, candidates=1500, seed=2)
        )
        designed, random = plan.max_sigma()[-1], plan.max_sigma(random=True)[-1]
        assert designed < 0.8 * random, (geometry, key, designed, random)
        assert plan.condition_number < plan.condition_random


@pytest.mark.parametrize(
    "method,self_calibration,rtol",
    [("odr", False, 0.01), ("wls", False, 0.01), ("wls", True, 0.03), ("chi2", True, 0.03)],
)
def test_predicted_covariance_is_the_one_calibrate_reports(reelax8, method, self_calibration, rtol):
    """The plan is made for the robot the data are then simulated on; calibrate starts from nominal
    offsets 5 cm off (anchors at the truth: the held gauge components are then the truth's, see
    test_plan_and_calibrate_hold_the_same_gauge_after_2_cm_anchor_errors for anchors off).

    With a tracker the estimate lands within a fraction of a millimetre of the truth and the
    prediction holds to 1 %. Self-calibration's estimate is 1–5 cm (its σ) from the truth, so
    calibrate linearises elsewhere: 1.0–2.3 % apart here (the gap scales with the noise:
    test_self_calibration_prediction_gap_is_the_linearisation_point); at calibrate's own solution
    the same formula gives its σ to 1e-4."""
    truth = reelax8
    plan = make_plan(truth, 24, method, self_calibration, candidates=1000, seed=4, draws=0)
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
    result = calibrate(nominal, meas, method=method, self_calibration=self_calibration, robust="none")
    # both carry the held attachments' stated σ (consider.py, design.held_factors)
    data_sigmas = result.sigmas
    reported, predicted = data_sigmas, plan.sigma[-1]
    held = predicted == 0
    assert held.sum() == (6 if (method, self_calibration) == ("wls", True) else 0)
    assert np.all(reported[held] == 0)
    np.testing.assert_allclose(reported[~held], predicted[~held], rtol=rtol)
    poses = (
        (meas.tracker_positions, meas.tracker_rotations)
        if method == "wls" and not self_calibration
        else (result.poses.positions, result.poses.rotations)
    )
    at_solution = predicted_covariance(
        replace(design_problem(nominal, method, self_calibration), robot=result.robot), *poses
    )
    # to 1e-4: at the solution a tracker prior's Jacobian is no longer exactly the identity
    np.testing.assert_allclose(data_sigmas, np.sqrt(np.diag(at_solution)), rtol=1e-4)


@pytest.mark.parametrize("method", ["odr", "chi2"])
def test_a_plan_for_estimated_attachments_predicts_what_calibrate_reports(reelax8, method, tmp_path):
    """plan --estimate anchors,offsets,attachments: the plan's parameters are calibrate's with the same
    --estimate (56), and its σ are those calibrate reports on data at its poses: to 3 %, since the
    estimate lands σ (mm) from the truth the plan linearises at (1.5 % here), and to 1e-4 when the
    design is evaluated at calibrate's solution; the default plan (attachments held with their σ)
    predicts other σ for the anchors."""
    truth = replace(reelax8, uncertainty=replace(reelax8.uncertainty, attachment=2e-3))
    estimate = ("anchors", "offsets", "attachments")
    plan = make_plan(truth, 30, method, candidates=1000, seed=4, draws=0, estimate=estimate)
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(30)])
    result = calibrate(nominal, meas, method=method, robust="none", estimate=estimate)
    assert plan.names == result.names and len(plan.names) == 56
    np.testing.assert_allclose(result.sigmas, plan.sigma[-1], rtol=0.03)
    at_solution = predicted_covariance(
        replace(design_problem(nominal, method, False, estimate), robot=result.robot),
        result.poses.positions,
        result.poses.rotations,
    )
    np.testing.assert_allclose(result.sigmas, np.sqrt(np.diag(at_solution)), rtol=1e-4)
    held = make_plan(truth, 30, method, candidates=1000, seed=4, draws=0)
    assert np.abs(held.sigma[-1][:24] / plan.sigma[-1][:24] - 1).max() > 0.05
    if method == "odr":  # the CLI option
        run = run_cli(
            "plan",
            save_robot(truth, tmp_path / "r.toml"),
            "--configs",
            "12",
            "--candidates",
            "400",
            "--quiet",
            "--estimate",
            "anchors,offsets,attachments",
            "--out",
            tmp_path / "plan",
        )
        assert run.returncode == 0, run.stderr
        assert json.loads((tmp_path / "plan" / "plan.json").read_text())["names"][-3:] == [
            "b8.x",
            "b8.y",
            "b8.z",
        ]


def test_criteria_each_improve_their_own_measure(reelax8):
    plans = {c: make_plan(reelax8, 15, "odr", criterion=c, candidates=500, seed=3, draws=0) for c in "dae"}
    info = {c: np.linalg.inv(p.covariance) for c, p in plans.items()}
    assert np.linalg.slogdet(info["d"])[1] >= max(np.linalg.slogdet(info[c])[1] for c in "ae") - 0.05
    assert np.trace(plans["a"].covariance) <= 1.02 * min(np.trace(plans[c].covariance) for c in "de")
    with pytest.raises(DesignError, match="criterion"):
        make_plan(reelax8, 5, "odr", criterion="x", candidates=100)


def test_visiting_order_is_shorter_than_the_selection_order(reelax8_plans, reelax8):
    plan = reelax8_plans["odr", False]
    r = platform_radius(reelax8)
    D = pose_distances(plan.positions, plan.rotations, plan.positions, plan.rotations, r)
    visiting = sum(D[k, k + 1] for k in range(len(D) - 1))
    sel = plan.selection_order
    selection = sum(D[sel[k], sel[k + 1]] for k in range(len(sel) - 1))
    assert visiting < 0.8 * selection
    assert sorted(visiting_order(plan.positions, plan.rotations, r, plan.positions[0])) == list(range(len(D)))


# ---------------------------------------------------------------- the command


def test_plan_command_writes_every_file(tmp_path, capsys):
    assert (
        main(
            ["plan", str(REELAX8), "--configs", "8", "--candidates", "600", "--out", str(tmp_path), "--quiet"]
        )
        == 0
    )
    assert "largest anchor σ" in capsys.readouterr().out
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["plan.csv", "plan.html", "plan.json", "plan.md", "plan_files"]  # no temporary files left
    import pandas as pd

    frame = pd.read_csv(tmp_path / "plan.csv")
    assert list(frame.columns) == ["config", "x", "y", "z", "qw", "qx", "qy", "qz"] + [
        f"rho_{i}" for i in range(1, 9)
    ]
    doc = json.loads((tmp_path / "plan.json").read_text())
    assert len(doc["designed"]) == 8 and len(doc["random"]["sigma"]) == 8 and doc["criterion"] == "d"
    assert doc["condition_number"]["designed"] > 0
    assert doc["designed"][-1]["max_anchor_sigma"] < doc["random"]["sigma"][-1]["max_anchor_sigma"]
    assert "data:image/png;base64" in (tmp_path / "plan.html").read_text()
    assert (tmp_path / "plan_files" / "sigma.png").stat().st_size > 1000


def test_existing_measurements_are_never_proposed_again(tmp_path, reelax8):
    first = tmp_path / "first"
    args = ["plan", str(REELAX8), "--configs", "10", "--candidates", "500", "--seed", "7", "--quiet"]
    assert main(args + ["--out", str(first)]) == 0
    import pandas as pd

    a = pd.read_csv(first / "plan.csv")
    P = a[["x", "y", "z"]].to_numpy()
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(a[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True).as_matrix()
    meas = identification(reelax8, P, R)
    meas = replace(
        meas, tracker_positions=np.full_like(P, np.nan), tracker_rotations=np.full_like(R, np.nan)
    )  # poses from FK_LS
    save_measurements(meas, tmp_path / "measured.csv")
    assert main(args + ["--out", str(tmp_path / "again")]) == 0
    again = pd.read_csv(tmp_path / "again" / "plan.csv")
    assert np.allclose(
        again[["x", "y", "z"]].to_numpy(), P
    )  # the same seed proposes the same poses without --existing
    assert main(args + ["--out", str(tmp_path / "next"), "--existing", str(tmp_path / "measured.csv")]) == 0
    b = pd.read_csv(tmp_path / "next" / "plan.csv")
    Rb = Rotation.from_quat(b[["qw", "qx", "qy", "qz"]].to_numpy(), scalar_first=True).as_matrix()
    assert (
        pose_distances(b[["x", "y", "z"]].to_numpy(), Rb, P, R, platform_radius(reelax8)).min()
        >= MEASURED_DISTANCE
    )
    doc = json.loads((tmp_path / "next" / "plan.json").read_text())
    assert doc["existing_configurations"] == 10 and doc["rejected_candidates"]["measured"] >= 10
    # the existing information is the start: one more pose already gives a determined, smaller σ
    first_doc = json.loads((first / "plan.json").read_text())
    assert doc["designed"][0]["max_anchor_sigma"] < first_doc["designed"][-1]["max_anchor_sigma"]


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--configs", "0"], "--configs must be at least 1"),
        (["--configs", "5", "--center", "10", "10", "10"], "no feasible pose"),
        (["--configs", "5", "--self", "--method", "odr"], "odr weighs the tracker poses"),
        (["--configs", "5", "--candidates", "0"], "--candidates must be at least 1"),
        (["--configs", "5", "--existing", "nowhere.csv"], "nowhere.csv"),
        (["--configs", "500", "--candidates", "100"], "feasible candidate poses for 500"),
    ],
)
def test_plan_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    assert main(["plan", str(REELAX8), "--out", str(tmp_path / "out"), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_plan_command_bad_input_in_a_real_process(tmp_path):
    proc = run_cli("plan", REELAX8, "--configs", "-3", "--out", tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "--configs" in proc.stderr


# ---------------------------------------------------------------- next best during a session


@pytest.fixture(scope="module")
def session_data(reelax8):
    return simulate(reelax8, configs=16, validation=0, outliers=0, seed=3)


def test_next_best_reduces_the_sessions_uncertainty(session_data):
    s = IncrementalCalibration(session_data.nominal_robot, method="odr")
    s.add(session_data.measurements)
    assert s.isam is not None
    nb = next_best(s, 4, candidates=800)
    now = nb.current_sigma.max()
    assert len(nb.positions) == 4 and np.all(np.diff(nb.sigma.max(axis=1)) < 0) and nb.sigma[0].max() < now
    robot = s.current_robot()
    assert check_poses(robot, nb.positions, nb.rotations).feasible.all()
    np.testing.assert_allclose(nb.rho, unwound_lengths(robot, nb.positions, nb.rotations))
    received = s.measurements
    assert (
        pose_distances(
            nb.positions,
            nb.rotations,
            received.tracker_positions,
            received.tracker_rotations,
            platform_radius(robot),
        ).min()
        >= MEASURED_DISTANCE
    )
    assert not nb.done and nb.reached_after is None
    assert next_best(s, 4, target_sigma=1.01 * nb.sigma[1].max(), candidates=800).reached_after == 2
    assert next_best(s, 1, target_sigma=10 * now, candidates=800).done
    doc = nb.to_json()
    assert len(doc["poses"]) == 4 and len(doc["poses"][0]["quaternion"]) == 4 and doc["done"] is False


def test_next_best_before_the_session_is_identifiable(session_data):
    s = IncrementalCalibration(session_data.nominal_robot, method="wls", self_calibration=True)
    s.add(session_data.measurements.subset(np.arange(6)))
    assert s.isam is None
    nb = next_best(s, 8, candidates=800, target_sigma=0.05)
    assert np.isinf(nb.current_sigma).any() and not nb.done
    assert np.isfinite(nb.sigma[-1]).all()  # eight designed poses make it identifiable
    with pytest.raises(DesignError, match="count"):
        next_best(s, 0)


def test_next_best_predicts_the_sigma_the_session_then_reports(reelax8):
    """Attachments held with σ = 1 mm: next_best keeps the information of the session's data and the
    held parameters' term apart (session_information), so the σ it predicts after its first pose is
    the σ the session reports once that pose is measured (an exact reading at the current estimate;
    both polished, so that iSAM2 is linearised at the estimate). The inverse of the session's consider
    covariance as the starting information, what next_best used before, is far off."""
    from factorgraph_cal.design.optimal import Designer

    truth = replace(reelax8, uncertainty=replace(reelax8.uncertainty, attachment=1e-3))
    data = simulate(truth, configs=16, validation=0, outliers=0, seed=3)
    s = IncrementalCalibration(data.nominal_robot, method="odr")
    s.add(data.measurements)
    s.polish()
    nb = next_best(s, 2, candidates=800)
    np.testing.assert_allclose(nb.current_sigma, s.estimate().sigmas, rtol=1e-6)
    robot, before = s.current_robot(), s.covariance()
    P, R = nb.positions[:1], nb.rotations[:1]
    s.add(
        Measurements(
            ("next",),
            unwound_lengths(robot, P, R).reshape(1, robot.m),
            P,
            R,
            None,
            np.array([IDENTIFICATION]),
        )
    )
    s.polish()
    np.testing.assert_allclose(nb.sigma[0], s.estimate().sigmas, rtol=1e-6)
    problem = replace(design_problem(s.robot, "odr"), robot=robot)
    old = Designer(problem, information_factors(problem, P, R), np.linalg.inv(before))
    assert np.abs(np.sqrt(np.diag(old.embed(old.start + old.contribution(0)))) / nb.sigma[0] - 1).max() > 0.2


@pytest.mark.parametrize("case", ["attachments", "pulleys", "stiffness"])
def test_next_best_for_a_session_that_estimates_more(reelax8, case):
    """A session estimating attachments, pulley radii or stiffness too: next_best plans for the
    session's parameters (it once planned for anchors and offsets only, its σ then not the session's),
    its current σ are the session's, and the σ it predicts after its first pose are those the session
    reports once that pose is measured (exact reading, both polished). Stiffness to 1 %: the session's
    factors weigh the tension noise with the nominal EA (graph.elastic_sigmas), the prediction with the
    current estimate, 25 % off nominal here (0.5 %; 0.15 % with EA 8 % off)."""
    from factorgraph_cal.model.feasibility import distributed_tensions
    from test_elastic import STEEL, elastic
    from test_pulleys import with_pulleys

    u = reelax8.uncertainty
    truth = {
        "attachments": replace(reelax8, uncertainty=replace(u, attachment=1e-3)),
        "pulleys": with_pulleys(replace(reelax8, uncertainty=replace(u, pulley_radius=0.002)), 0.03),
        "stiffness": elastic(reelax8, STEEL, 50.0, relative=0.10),
    }[case]
    data = simulate(truth, configs=24, validation=0, outliers=0, seed=3)
    s = IncrementalCalibration(data.nominal_robot, method="odr", estimate=("anchors", "offsets", case))
    s.add(data.measurements)
    s.polish()
    nb = next_best(s, 2, candidates=800)
    assert nb.names == s.estimate().names and len(nb.names) > 32
    np.testing.assert_allclose(nb.current_sigma, s.estimate().sigmas, rtol=1e-6)
    robot = s.current_robot()
    P, R = nb.positions[:1], nb.rotations[:1]
    tau = distributed_tensions(robot, P, R) if case == "stiffness" else None
    s.add(
        Measurements(
            ("next",),
            unwound_lengths(robot, P, R, tau).reshape(1, robot.m),
            P,
            R,
            tau,
            np.array([IDENTIFICATION]),
        )
    )
    s.polish()
    np.testing.assert_allclose(nb.sigma[0], s.estimate().sigmas, rtol=1e-2 if case == "stiffness" else 1e-6)


def test_next_best_for_a_session_that_reads_target_points():
    """A session whose tracker reads target points, not poses: next_best predicts each pose's
    information from the targets' readings (every target seen), so the σ it predicts after its first
    pose are those the session reports once that pose is measured with its three targets, to 1e-6
    (it predicted a tracker pose there, 4 % off)."""
    from test_targets import points_and_poses

    robot, meas = points_and_poses(seed=1, pose_fraction=0.0)
    s = IncrementalCalibration(robot)
    s.add(meas)
    s.polish()
    nb = next_best(s, 1, candidates=800)
    np.testing.assert_allclose(nb.current_sigma, s.estimate().sigmas, rtol=1e-6)
    now = s.current_robot()
    P, R = nb.positions[:1], nb.rotations[:1]
    points = P[:, None, :] + np.einsum("kab,jb->kja", R, now.targets)
    s.add(
        Measurements(
            ("next",),
            unwound_lengths(now, P, R).reshape(1, now.m),
            np.full((1, 3), np.nan),
            np.full((1, 3, 3), np.nan),
            None,
            np.array([IDENTIFICATION]),
            target_points=points,
        )
    )
    s.polish()
    np.testing.assert_allclose(nb.sigma[0], s.estimate().sigmas, rtol=1e-6)


# ---------------------------------------------------------------- robots with pulleys


def test_feasibility_follows_the_cables_off_their_pulleys(reelax8):
    """With pulleys a cable runs from where it leaves its pulley, not from the entry point: the
    clearance is that of the straight parts A_i B_i (pulleys.py), the frame check that of B_i."""
    from factorgraph_cal.model.robot import attachment_points
    from test_pulleys import ideal, with_pulleys

    robot = with_pulleys(reelax8, 0.05)
    P, R = sample_poses(robot.home_position(), (0.3, 0.3, 0.3), 5, 300, np.random.default_rng(11))
    A, B = robot.pulley_geometry(P, R).leaving_points, attachment_points(robot, P, R)
    pairs = [
        (i, j) for i in range(8) for j in range(i + 1, 8)
    ]  # ReelAx8 shares no anchor or attachment point
    expected = np.min([segment_distances(A[:, i], B[:, i], A[:, j], B[:, j]) for i, j in pairs], axis=0)
    np.testing.assert_allclose(cable_clearances(robot, P, R), expected, rtol=1e-12)
    straight = cable_clearances(ideal(robot), P, R)
    assert np.abs(expected - straight).max() > 2e-4  # the entry points are not where the cables leave
    verdict = check_poses(robot, P, R).clearance
    assert (verdict != (straight >= 0.005)).sum() >= 3  # so the straight-cable check would decide other poses
    B_far = attachment_points(robot, robot.home_position() + [1.9, 0, 0], np.eye(3))
    assert (
        not inside_frame(robot, robot.home_position() + [1.9, 0, 0], np.eye(3))[0]
        and (B_far[0, :, 0] > robot.anchors[:, 0].max()).any()
    )


def test_plan_for_a_pulley_robot_uses_its_cable_model_and_predicts_calibrates_covariance(reelax8):
    """A plan for ReelAx8 with 5 cm pulleys: its poses pass the checks with the pulleys, its cable
    lengths include the wrap on the pulley, and ODR with tracker poses simulated at its poses reports
    the covariance the plan predicts (to 1 %)."""
    from test_pulleys import ideal, with_pulleys

    truth = with_pulleys(reelax8, 0.05)
    plan = make_plan(truth, 24, "odr", candidates=1000, seed=4, draws=0)
    assert check_poses(truth, plan.positions, plan.rotations).feasible.all()
    assert not check_poses(
        ideal(truth), plan.positions, plan.rotations
    ).feasible.all()  # straight cables would refuse some
    np.testing.assert_allclose(plan.rho, unwound_lengths(truth, plan.positions, plan.rotations))
    assert np.abs(plan.rho - unwound_lengths(ideal(truth), plan.positions, plan.rotations)).min() > 1e-3
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(
        anchors=truth.anchors + rng.normal(0, 0.01, truth.anchors.shape),
        offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m),
    )
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
    result = calibrate(nominal, meas, method="odr", robust="none")
    np.testing.assert_allclose(result.sigmas, plan.sigma[-1], rtol=0.01)
    ideal_plan = predicted_covariance(design_problem(ideal(truth), "odr"), plan.positions, plan.rotations)
    assert (
        np.abs(np.sqrt(np.diag(ideal_plan)) / result.sigmas - 1).max() > 0.01
    )  # the pulleys' Jacobians matter


# ----------------------------------------------------------------
# gauge and linearisation point of self-calibration


@pytest.mark.parametrize("geometry", ["reelax8", "gantry8"])
def test_the_gauge_does_not_move_with_2_cm_anchor_errors(reelax8, geometry):
    """Many gauges are nearly as well conditioned (ReelAx8's best few agree to 1e-4): the best one
    changes with 2 cm anchor errors, choose_gauge's first acceptable one in a fixed order does not."""
    from factorgraph_cal.graph.gauge import choose_gauge, conditioning, gauge_candidates

    anchors = (reelax8 if geometry == "reelax8" else gantry8()).anchors
    candidates = gauge_candidates(len(anchors))
    chosen, best = choose_gauge(anchors).held, int(np.argmax(conditioning(anchors, candidates)))
    rng = np.random.default_rng(21)
    best_moved = 0
    for _ in range(30):
        off = anchors + rng.normal(0, 0.02, anchors.shape)
        assert choose_gauge(off).held == chosen
        best_moved += int(np.argmax(conditioning(off, candidates))) != best
    assert best_moved >= 5  # taking the best would have changed the gauge


def test_plan_and_calibrate_hold_the_same_gauge_after_2_cm_anchor_errors(reelax8):
    """A WLS self-calibration plan made on one nominal robot and the calibration from another one,
    2 cm (anchors) and 5 cm (offsets) off, hold the same six anchor components."""
    plan = make_plan(reelax8, 20, "wls", True, candidates=600, seed=4, draws=0)
    rng = np.random.default_rng(8)
    nominal = reelax8.with_parameters(
        anchors=reelax8.anchors + rng.normal(0, 0.02, reelax8.anchors.shape),
        offsets=reelax8.offsets + rng.choice([-0.05, 0.05], reelax8.m),
    )
    meas = measure(reelax8, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(20)])
    result = calibrate(nominal, meas, method="wls", self_calibration=True, robust="none")
    assert result.estimate.gauge == plan.held and len(plan.held) == 6
    assert np.all(result.sigmas[[result.names.index(n) for n in plan.held]] == 0)


def scaled_noise(robot: Robot, scale: float) -> Robot:
    """The robot with its sensor noise (cable length, tracker) scaled."""
    u = robot.uncertainty
    return replace(
        robot,
        uncertainty=replace(
            u,
            cable_length=u.cable_length * scale,
            tracker_position=u.tracker_position * scale,
            tracker_rotation=u.tracker_rotation * scale,
        ),
    )


@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_self_calibration_prediction_gap_is_the_linearisation_point(reelax8, method):
    """Self-calibration's reported σ differs from the plan's by 1–1.7 % at the stated noise because
    calibrate linearises at its estimate, 1–5 cm from the plan's robot. The same data with a tenth of
    the noise (the same poses and random draws, scaled) put the estimate ten times closer, and the
    gap shrinks with it, below 1 %: the prediction itself is right. One plan for both scales (made at
    the stated noise; the prediction at a tenth is design.predicted_covariance at its poses), so the
    poses do not change with the scale: a re-made plan can pick other poses, and the ratio then
    compares two experiments instead of two noise levels."""
    from factorgraph_cal.design.optimal import design_problem, predicted_covariance

    plan = make_plan(reelax8, 24, method, True, candidates=1000, seed=4, draws=0)
    gaps = {}
    for scale in (1.0, 0.1):
        truth = scaled_noise(reelax8, scale)
        rng = np.random.default_rng(5)
        nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
        meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
        result = calibrate(nominal, meas, method=method, self_calibration=True, robust="none")
        predicted = np.sqrt(
            np.diag(predicted_covariance(design_problem(truth, method, True), plan.positions, plan.rotations))
        )
        if scale == 1.0:
            np.testing.assert_allclose(predicted, plan.sigma[-1], rtol=1e-9)  # the plan's own prediction
        free = plan.sigma[-1] > 0
        gaps[scale] = np.abs(result.sigmas[free] / predicted[free] - 1).max()
    assert 0.005 < gaps[1.0] < 0.03 and gaps[0.1] < 0.01, gaps
    # mostly proportional to the estimate's distance from the linearisation point: 7.9× (WLS) and 5.2×
    # (χ²) for 10× less noise here, 2.0–3.2× for 3.3× less
    assert 4 < gaps[1.0] / gaps[0.1] < 20, gaps


@pytest.mark.parametrize("method,seeds", [("wls", 40), ("chi2", 10)])
def test_self_calibration_prediction_is_the_mean_over_seeds(reelax8, method, seeds):
    """Self-calibration's gap of one seed (calibrate linearises at its estimate, σ away from the plan's
    robot: up to 5 % with WLS here, 2 % with χ²) is a first-order term in the estimate's error, of mean
    zero: over seeds of data at the plan's poses, the mean reported σ is the plan's to 1 % for every
    parameter. benchmarks/bench_plan.py over 800 seeds: within 0.2 % (WLS) and 0.03 % (χ²); WLS
    needs about 40 seeds for 1 % (its per-seed gap is 2.8 % in the median), χ² 5."""
    from factorgraph_cal.paper.design_study import reported_covariances

    plan = make_plan(reelax8, 24, method, True, candidates=1000, seed=4, draws=0)
    free = plan.sigma[-1] > 0
    C = reported_covariances(reelax8, plan, range(seeds))
    ratio = np.sqrt(np.einsum("kii->ki", C)[:, free]) / plan.sigma[-1][free]
    assert (
        np.abs(ratio - 1).max() > 0.01
    )  # single seeds miss the 1 % (by 1.5–2 % at worst here with χ², 5 % with WLS)
    np.testing.assert_allclose(ratio.mean(axis=0), 1, atol=0.01)


def test_a_plan_predicts_the_held_attachments_share_of_the_reported_sigma(reelax8):
    """Attachments held with σ = 1 mm (consider.py): the plan's σ carry it as calibrate's do (to 1 %),
    and a plan without it would be well below what calibrate reports."""
    truth = replace(reelax8, uncertainty=replace(reelax8.uncertainty, attachment=1e-3))
    plan = make_plan(truth, 24, "odr", candidates=1000, seed=4, draws=0)
    rng = np.random.default_rng(5)
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
    result = calibrate(truth, meas, method="odr", robust="none")
    np.testing.assert_allclose(plan.sigma[-1], result.sigmas, rtol=0.01)
    data_only = predicted_covariance(
        design_problem(replace(truth, uncertainty=replace(truth.uncertainty, attachment=0.0)), "odr"),
        plan.positions,
        plan.rotations,
    )
    assert (
        np.sqrt(np.diag(data_only)) < 0.8 * result.sigmas
    ).any()  # up to a third of some σ is the attachments'
    with_existing = make_plan(truth, 4, "odr", candidates=500, seed=6, draws=0, existing=meas)
    # the measured 24 poses' held share is carried over (without it the
    # first σ would fall to the data-only ones, up to a third lower)
    np.testing.assert_allclose(with_existing.sigma[0], plan.sigma[-1], rtol=0.1)


@pytest.mark.parametrize("mass", [10.0, 50.0])
def test_a_plan_for_elastic_cables_predicts_what_calibrate_reports(reelax8, mass):
    """Steel cables (EA 9·10⁴ N) under a 10 or 50 kg platform, tensions read with σ 1 N: a plan's
    poses take the tension distribution's tensions (design.at_poses), which set the stretch on
    ∂e/∂Δl and each cable's propagated σ. Its prediction is what calibrate reports on data measured
    at those poses (ODR, to 1 %); the same poses predicted as inextensible cables miss by more."""
    from factorgraph_cal.model.feasibility import least_total_tensions
    from factorgraph_cal.model.robot import tension_distribution

    truth = replace(
        reelax8,
        stiffness=np.full(reelax8.m, 9e4),
        platform_mass=mass,
        tension_max=3000.0,
        uncertainty=replace(reelax8.uncertainty, tension=1.0),
    )
    plan = make_plan(truth, 24, "odr", False, candidates=1000, seed=4, draws=0)
    # the vectorised tension distribution is linprog's
    np.testing.assert_allclose(
        least_total_tensions(truth, plan.positions[:5], plan.rotations[:5]),
        [tension_distribution(truth, p, r).tensions for p, r in zip(plan.positions[:5], plan.rotations[:5])],
        atol=1e-8,
    )
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
    assert meas.tensions is not None
    result = calibrate(nominal, meas, method="odr", robust="none")
    np.testing.assert_allclose(result.sigmas, plan.sigma[-1], rtol=0.01)
    inextensible = np.sqrt(
        np.diag(
            predicted_covariance(
                design_problem(replace(truth, stiffness=None), "odr", False), plan.positions, plan.rotations
            )
        )
    )
    assert np.abs(inextensible / result.sigmas - 1).max() > 0.02


def test_the_tension_distribution_of_a_designs_poses_is_solved_once(reelax8, monkeypatch):
    """design.at_poses knows its own result by the poses its measurements keep, also where the tracker
    reads only targets (no pose to compare): information_factors and held_factors of a measured
    problem solve no tension distribution again; other poses, or other readings, are measured anew."""
    import factorgraph_cal.model.feasibility as feasibility
    from factorgraph_cal.design.optimal import at_poses, held_factors
    from factorgraph_cal.design.plan import plan_centre

    truth = replace(
        reelax8,
        stiffness=np.full(reelax8.m, 9e4),
        platform_mass=10.0,
        tension_max=3000.0,
        targets=0.05 * np.eye(3),
        uncertainty=replace(reelax8.uncertainty, tension=1.0, attachment=1e-3, tracker_point=1e-5),
    )
    problem = design_problem(truth, "odr")
    P, R = sample_poses(plan_centre(truth), [0.1, 0.1, 0.1], 5.0, 6, np.random.default_rng(0))
    calls = []
    solve = feasibility.least_total_tensions
    monkeypatch.setattr(feasibility, "least_total_tensions", lambda *a: calls.append(1) or solve(*a))
    for readings in ((True, False), (False, True)):
        calls.clear()
        measured = at_poses(problem, P, R, *readings)
        assert at_poses(measured, P, R) is measured and len(calls) == 1
        information_factors(measured, P, R), held_factors(measured, P, R)
        assert len(calls) == 1
        assert at_poses(measured, P[::-1], R[::-1]) is not measured and len(calls) == 2
        assert at_poses(measured, P, R, not readings[0], True) is not measured
        assert at_poses(measured, P[:3], R[:3]).measurements.has_tracker.any() == readings[0]


def test_a_plan_for_a_catenary_robot_predicts_what_calibrate_reports():
    """The 15 m suspended robot with a heavy rope (test_catenary; its platform hangs below the
    anchors, which all lie at one level: feasibility.frame_box): the sag term's gradient and its
    tension noise (∂c/∂τ up to 0.7 mm/N) enter the plan through the same tensions (design.at_poses).
    calibrate's σ (ODR) are within 3 % of the prediction on each of 6 seeds (2.5 % at worst) and their mean
    within 1 % (the sag's derivatives are taken at the noisy measured tensions, the plan's at the true ones);
    the straight elastic cable's prediction misses by more than half."""
    from test_catenary import SUSPENDED, catenary
    from test_suspended import HOME, cogiro

    truth = catenary(cogiro(home=HOME))
    truth = replace(truth, uncertainty=replace(truth.uncertainty, attachment=0.0))
    plan = make_plan(
        truth,
        30,
        "odr",
        False,
        candidates=1000,
        seed=4,
        draws=0,
        workspace=SUSPENDED["workspace"],
        rotation_deg=SUSPENDED["rotation_deg"],
    )
    reported = []
    for seed in range(6):
        meas = measure(
            truth, plan.positions, plan.rotations, np.random.default_rng(seed), [f"d{k}" for k in range(30)]
        )
        result = calibrate(truth, meas, method="odr", robust="none")
        assert result.estimate.cable_model == "catenary"
        reported.append(result.sigmas)
    ratios = np.array(reported) / plan.sigma[-1]
    assert np.abs(ratios - 1).max() < 0.03 and np.abs(ratios.mean(axis=0) - 1).max() < 0.01
    straight = np.sqrt(
        np.diag(
            predicted_covariance(
                design_problem(replace(truth, linear_mass=None), "odr", False), plan.positions, plan.rotations
            )
        )
    )
    assert np.abs(straight / plan.sigma[-1] - 1).max() > 0.5


def test_a_plan_for_the_bundled_suspended_robot(tmp_path):
    """data/cogirolike.toml: every anchor at 5.4 m, so the anchors' box has no height; the frame's
    volume reaches down to the floor (feasibility.frame_box). Before, no candidate was 'inside the
    frame' and, with the check passed, the poses figure raised a singular-matrix traceback."""
    import pandas as pd

    from conftest import ROOT
    from factorgraph_cal.files.io import load_robot
    from factorgraph_cal.model.feasibility import frame_box
    from factorgraph_cal.model.rotations import quaternion_to_matrix

    robot = load_robot(ROOT / "data" / "cogirolike.toml")
    low, high = frame_box(robot)
    assert high[2] == 5.4 and low[2] == 0.0 and (low[:2] == robot.anchors.min(axis=0)[:2]).all()
    run = run_cli(
        "plan",
        ROOT / "data" / "cogirolike.toml",
        "--configs",
        "12",
        "--out",
        tmp_path / "p",
        "--candidates",
        "500",
        "--workspace",
        "3",
        "2",
        "1",
        "--quiet",
    )
    assert run.returncode == 0, run.stderr
    plan = pd.read_csv(tmp_path / "p" / "plan.csv")
    P = plan[["x", "y", "z"]].to_numpy()
    R = quaternion_to_matrix(plan[["qw", "qx", "qy", "qz"]].to_numpy())
    assert len(P) == 12 and check_poses(robot, P, R).feasible.all() and (P[:, 2] < 5.4).all()
    assert (tmp_path / "p" / "plan_files" / "poses.png").stat().st_size > 10_000


def test_precise_encoders_are_not_called_unidentifiable(reelax8):
    """χ² self-calibration with ReelAx8's sensors 30 times more precise (σ_ρ a few µm): the directions
    only the nominal values' priors determine fall below the relative rank tolerance (the cables are
    10⁵ times more precise than a 1 cm prior), and this was 'not identifiable, rank 31 for 32'. They
    are determined, by their priors (identifiability.PRIOR_SHARE), so calibrate answers, with the σ
    the plan predicts (to 1 %); a direction nothing determines is still refused."""
    from factorgraph_cal.uncertainty.identifiability import analyse_information

    truth = scaled_noise(reelax8, 0.03)
    plan = make_plan(reelax8, 24, "chi2", True, candidates=1000, seed=4, draws=0)
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(24)])
    result = calibrate(nominal, meas, method="chi2", self_calibration=True, robust="none")
    predicted = np.sqrt(
        np.diag(predicted_covariance(design_problem(truth, "chi2", True), plan.positions, plan.rotations))
    )
    np.testing.assert_allclose(result.sigmas, predicted, rtol=0.01)
    assert result.diagnostics.identifiability.identifiable
    # the rule on a controlled information: one direction 10¹¹ times weaker than the others
    problem = design_problem(truth, "chi2", True)
    n = len(problem.layout.names)
    information = np.diag(np.r_[10.0, np.full(n - 1, 1e12)])
    assert not analyse_information(problem, information).identifiable  # below RANK_RTOL
    assert analyse_information(
        problem, information, np.diag(np.full(n, 10.0))
    ).identifiable  # its prior determines it
    hollow = np.diag(np.r_[1e-12, np.full(n - 1, 1e12)])  # neither data nor prior
    assert not analyse_information(problem, hollow, np.diag(np.r_[0.0, np.full(n - 1, 10.0)])).identifiable

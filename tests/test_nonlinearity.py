"""calibrate says when its linear σ cannot be trusted: the second-order error along the weakest
directions (nonlinearity.py) flags WLS self-calibration from 44 configurations (whose anchors'
ellipsoid certify finds short of 95 %), and neither 120 configurations nor ODR on the 44."""

import json
from dataclasses import replace

import numpy as np
import pytest

from conftest import REELAX8, ROOT, run_cli
from factorgraph_cal.calibration.level_start import fit_self_calibration
from factorgraph_cal.calibration.pipeline import calibration_problem, covariance
from factorgraph_cal.calibration.results import load_results
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.calibration.tracker_frame import start_poses
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import build_graph, initial_values
from factorgraph_cal.graph.lm import lm_params
from factorgraph_cal.model.measurements import IDENTIFICATION
from factorgraph_cal.report.certify import Certificate, Check, coverage_cause
from factorgraph_cal.report.report import verdicts
from factorgraph_cal.uncertainty.nonlinearity import THRESHOLD, LinearSystem, measure

DATA = ROOT / "data" / "reelax8"
WARNING = "the σ reported are linear; this design would not certify"


@pytest.fixture(scope="module")
def wls_self(tmp_path_factory):
    out = tmp_path_factory.mktemp("wls-self")
    run = run_cli(
        "calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--method", "wls", "--self", "--out", out
    )
    assert run.returncode == 0, run.stderr
    return out, run


def test_wls_self_calibration_on_44_configurations_is_flagged(wls_self):
    out, run = wls_self
    assert (
        f"warning: {WARNING}" in run.stderr
        and "use χ² (--method chi2), or measure the plan's poses" in run.stderr
    )
    assert (
        "nonlinearity: second-order error²" in run.stdout and "the linear σ cannot be trusted" in run.stdout
    )
    doc = json.loads((out / "results.json").read_text())
    n = doc["nonlinearity"]
    assert n["flagged"] is True and n["group"] == "anchors" and n["figure"] > THRESHOLD
    anchors = next(g for g in n["groups"] if g["group"] == "anchors")
    assert anchors["coverage"] < 0.9  # certify: 86 % of 100 trials on these results
    assert any(w.startswith(WARNING) for w in doc["warnings"])
    back = load_results(out)
    assert back.nonlinearity.flagged and back.nonlinearity.figure == pytest.approx(n["figure"])
    assert ["linear σ", "FAIL"] == verdicts(back)[-1][:2]
    assert "linear σ | FAIL | second-order error²" in (out / "report.md").read_text()


def test_odr_on_the_same_44_configurations_is_not_flagged(tmp_path):
    run = run_cli(
        "calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", tmp_path
    )
    assert run.returncode == 0, run.stderr
    assert WARNING not in run.stderr + run.stdout
    n = json.loads((tmp_path / "results.json").read_text())["nonlinearity"]
    assert n["flagged"] is False and n["figure"] < 0.01 * THRESHOLD


def test_120_configurations_are_not_flagged(tmp_path):
    """The same robot and sensors, 120 configurations (`simulate` as `make data`, seed 8 of the Makefile):
    the weak directions shrink and the second-order error with them."""
    assert (
        run_cli(
            "simulate",
            REELAX8,
            "--out",
            tmp_path / "d",
            "--configs",
            120,
            "--validation",
            10,
            "--outliers",
            4,
            "--seed",
            8,
        ).returncode
        == 0
    )
    run = run_cli(
        "calibrate",
        tmp_path / "d" / "robot.toml",
        tmp_path / "d" / "measurements.csv",
        "--method",
        "wls",
        "--self",
        "--no-report",
        "--out",
        tmp_path / "out",
    )
    assert run.returncode == 0, run.stderr
    assert WARNING not in run.stderr + run.stdout
    n = json.loads((tmp_path / "out" / "results.json").read_text())["nonlinearity"]
    assert n["flagged"] is False


@pytest.mark.parametrize("configs, flagged", [(44, True), (120, False)])
def test_the_flag_holds_over_seeds(configs, flagged):
    """Pooled over seeds (none picked): 44 configurations flagged in each, 120 in none."""
    truth = load_robot(REELAX8)
    figures = []
    for seed in (1, 2, 3):
        data = simulate(truth, configs=configs, validation=10, outliers=4, seed=seed)
        result = calibrate(data.nominal_robot, data.measurements, method="wls", self_calibration=True)
        figures.append(result.nonlinearity.figure)
        assert result.nonlinearity.flagged is flagged, (seed, figures)
        assert any(w.startswith(WARNING) for w in result.warnings) is flagged


def test_the_figure_shrinks_as_the_noise_squared():
    """The second-order error grows as σ², the linear one as σ: their ratio squared, the figure, as σ².
    With the encoders' σ ×0.3 (the same poses and draws) it falls about 11× (pooled over seeds), and
    the design is no longer flagged (certify's coverage recovers as the noise shrinks)."""
    truth = load_robot(REELAX8)
    quiet = replace(
        truth, uncertainty=replace(truth.uncertainty, cable_length=0.3 * truth.uncertainty.cable_length)
    )
    figures = {}
    for robot in (truth, quiet):
        runs = [
            calibrate(d.nominal_robot, d.measurements, method="wls", self_calibration=True).nonlinearity
            for d in (simulate(robot, configs=44, validation=10, outliers=4, seed=seed) for seed in (1, 2))
        ]
        figures[robot is quiet] = sum(n.figure for n in runs)
        assert all(n.flagged is (robot is truth) for n in runs)
    assert 0.3**-2 / 2 < figures[False] / figures[True] < 0.3**-2 * 2.5, figures


def _solved_wls_self():
    robot = load_robot(DATA / "robot.toml")
    ident = load_measurements(DATA / "measurements.csv", robot).of_set(IDENTIFICATION)
    problem, _ = calibration_problem(robot, ident, "wls", True)
    _, _, _, P, R = start_poses(problem, [])
    values = initial_values(problem, (P, R))
    done = fit_self_calibration(
        problem, values, "welsch", "complete", 200, [], [], build_graph(problem, values)
    )
    return done.problem, done.graph, done.values


def test_the_second_order_term_is_the_nonlinear_solve():
    """The quadratic model the measure is built on, against least squares itself: data whose linear
    solution moves the estimate z σ along its weakest direction (data covariance) are solved again;
    what the solve adds beyond z σ u, whitened, is Q z² to a few per cent (and grows as z², which a
    linear model would not)."""
    import gtsam

    problem, cg, values = _solved_wls_self()
    cov, _ = covariance(problem, cg, values)
    n = measure(problem, cg, values, cov)
    assert n is not None
    signs = problem.layout.signs
    Px = cov / np.outer(signs, signs)
    free = np.flatnonzero(np.diag(Px) > 0)
    lam, V = np.linalg.eigh(Px[np.ix_(free, free)])
    u = np.zeros(len(signs))
    u[free] = V[:, -1]
    system = LinearSystem(problem, cg, values)
    assert system.eliminate()
    d = system.full(np.sqrt(lam[-1]) * u)
    D2 = system.product(system.jacobian(system.retract(d)), d) - system.product(system.J, d)
    predicted = -0.5 * Px @ system.gradient(D2)
    meas, m, sigma = problem.measurements, problem.robot.m, problem.robot.uncertainty.cable_length
    K = len(meas)
    r0 = np.asarray(cg.graph.linearize(values).jacobian()[1])[: K * m].reshape(K, m) * -sigma
    W = (V / np.sqrt(lam)).T
    ratios = []
    for z in (0.5, 1.0):
        eps = -system.product(system.J, z * d)[: K * m].reshape(K, m)
        moved = replace(problem, measurements=replace(meas, rho=meas.rho + r0 - sigma * eps))
        graph = build_graph(moved, values)
        out = gtsam.LevenbergMarquardtOptimizer(graph.graph, values, lm_params(values, 200)).optimize()
        error = (problem.layout.vector(out) - problem.layout.vector(values)) / signs - z * np.sqrt(
            lam[-1]
        ) * u
        actual, model = W @ error[free], W @ (z**2 * predicted)[free]
        assert np.linalg.norm(model) > 1.0  # a second-order error beyond the linear σ
        ratios.append(np.linalg.norm(actual - model) / np.linalg.norm(model))
    assert max(ratios) < 0.05, ratios


def test_a_results_file_before_the_measure_loads(wls_self, tmp_path):
    out, _ = wls_self
    doc = json.loads((out / "results.json").read_text())
    del doc["nonlinearity"]
    for name in ("results.json", "robot.toml", "nominal.toml", "measurements.csv", "poses.csv"):
        (tmp_path / name).write_bytes((out / name).read_bytes())
    (tmp_path / "results.json").write_text(json.dumps(doc))
    back = load_results(tmp_path)
    assert back.nonlinearity is None
    assert all(row[0] != "linear σ" for row in verdicts(back))
    assert load_results(ROOT / "reports" / "paper" / "wls-self").schema_version == back.schema_version


def test_certify_names_the_cause_when_the_measure_flagged(wls_self):
    out, _ = wls_self
    doc = load_results(out)
    failed = [
        Check("converged", "1", "", True),
        Check("95 % ellipsoid covers truth: anchors", "86.0 % of 100", "95 ± 5.6 %", False),
    ]
    nees = {"anchors": {"coverage": 0.86}}
    cause = coverage_cause(doc, failed, nees)
    assert (
        cause.startswith("nonlinearity: the weakest directions") and "anchors" in cause and "use χ²" in cause
    )
    table = Certificate(str(out), failed, 100, nees, cause).table()
    assert table.splitlines()[-2].startswith("NOT CERTIFIED") and table.splitlines()[-1] == f"cause: {cause}"
    passed = [replace(c, passed=True) for c in failed]
    assert coverage_cause(doc, passed, nees) is None  # nothing failed: nothing to explain
    other = [Check("χ² of whitened residuals", "1", "", False), passed[1]]
    assert coverage_cause(doc, other, nees) is None  # not a coverage failure
    assert (
        coverage_cause(doc, failed, {"anchors": {"coverage": 1.0}}) is None
    )  # too wide an ellipsoid is not this
    unflagged = doc.model_copy(update={"nonlinearity": replace(doc.nonlinearity, threshold=1e9)})
    assert coverage_cause(unflagged, failed, nees) is None


@pytest.mark.parametrize(
    "options", [dict(method="odr"), dict(method="odr", estimate_frame=True), dict(method="wls")]
)
def test_the_poses_are_eliminated_as_a_dense_solve_would(options):
    """LinearSystem's J T (poses, and an estimated tracker frame, following the parameters) against the
    dense whitened Jacobian of the same graph: J T = J_θ − J_ξ (J_ξᵀ J_ξ)⁻¹ J_ξᵀ J_θ."""
    import gtsam

    robot = load_robot(DATA / "robot.toml")
    ident = load_measurements(DATA / "measurements.csv", robot).of_set(IDENTIFICATION).subset(np.arange(12))
    problem, _ = calibration_problem(
        robot, ident, options["method"], False, estimate_frame=options.get("estimate_frame", False)
    )
    frame, _, _, P, R = start_poses(problem, [])
    values = initial_values(problem, (P, R), frame)
    cg = build_graph(problem, values)
    system = LinearSystem(problem, cg, values)
    assert system.eliminate()
    A, _ = cg.graph.linearize(values).jacobian(gtsam.Ordering(system.keys))
    Jt, Jx = A[:, system.theta], A[:, system.nuisance]
    expected = Jt - Jx @ np.linalg.solve(Jx.T @ Jx, Jx.T @ Jt) if Jx.size else Jt
    np.testing.assert_allclose(system.JT, expected, atol=1e-9 * np.abs(expected).max())
    y = np.random.default_rng(0).standard_normal(len(A))
    np.testing.assert_allclose(system.gradient(y), expected.T @ y, atol=1e-9 * np.abs(expected.T @ y).max())

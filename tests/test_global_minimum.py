"""Self-calibration that finds the global minimum (issue 11 §5): the level start, and the final
least-squares solve from the screened solution.

Few seeds here (the suite stays fast); benchmarks/bench_calibrate.py runs more."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import ROOT, ring_robot
from factorgraph_cal.calibration.level_start import fit_self_calibration, level_start
from factorgraph_cal.calibration.pipeline import (
    choose_gauges,
    fit,
    initial_poses,
    optimise,
    screen,
    solve_without,
    subset_values,
)
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values, poses_from_values
from factorgraph_cal.model.kinematics import physical_position
from factorgraph_cal.model.measurements import IDENTIFICATION
from factorgraph_cal.uncertainty.identifiability import NotIdentifiable
from test_suspended import HOME as SUSPENDED_HOME
from test_suspended import TOP as SUSPENDED_TOP
from test_suspended import cogiro

IRMA8 = ROOT / "data" / "irma8like.toml"
IRMA8_POSES = dict(workspace=(0.2, 0.2, 0.2), rotation_deg=6.5)
TAIL = 1e-3


def _p(result) -> float:
    return chi2.sf(result.diagnostics.chi2, result.diagnostics.dof)


def _restarted(result) -> bool:
    return any(s.name.startswith("level start") for s in result.diagnostics.stages)


@pytest.fixture(scope="module")
def irma8():
    return load_robot(IRMA8)


@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_irma8_like_self_calibration_reaches_the_global_minimum(irma8, method):
    """From nominal values off by their stated σ (σ_Δl = 10 cm on a 1 m frame), FK_LS puts the
    platforms 30–160° off and the solve from there stops in a local minimum: the level start gets
    out of it. 4 seeds here (10 in the benchmark); at least 3 of them needed the restart, whose first
    fit is checked to fail the χ² test, so the test can fail."""
    trapped = 0
    for seed in range(4):
        data = simulate(irma8, outliers=0, seed=seed, **IRMA8_POSES)
        result = calibrate(data.nominal_robot, data.measurements, method=method, self_calibration=True)
        assert _p(result) > TAIL, (seed, result.diagnostics.chi2, result.diagnostics.dof)
        # the global minimum is the truth's: every anchor within 5σ of it (chi2: same frame as the truth)
        if method == "chi2":
            z = (result.robot.anchors - irma8.anchors).ravel() / result.sigmas[:24]
            assert np.abs(z).max() < 5, seed
        trapped += _restarted(result)
        if _restarted(
            result
        ):  # the first fit, from FK_LS, was a local minimum: the first least-squares stage says so
            first = next(s for s in result.diagnostics.stages if s.name.startswith("least squares"))
            assert chi2.sf(2 * first.final_error, result.diagnostics.dof) < TAIL
    assert trapped >= 3  # the case is the hard one: most seeds needed the restart


def test_level_start_alone_is_what_gets_out(irma8):
    """The same fit from FK_LS and from the level start: only the second reaches the global minimum."""
    data = simulate(irma8, outliers=0, seed=0, **IRMA8_POSES)
    nominal, ident = data.nominal_robot, data.measurements.of_set(IDENTIFICATION)
    gauge, _, _ = choose_gauges(nominal, "wls", True, False)
    problem = Problem(nominal, ident, "wls", True, False, gauge)
    values0 = initial_values(problem, initial_poses(nominal, ident, True, []))
    graph0 = build_graph(problem, values0)
    stages = []
    from_fk = fit(problem, values0, "welsch", "complete", 200, stages, [], graph0)
    levelled = level_start(problem, values0, 200, stages)
    from_level = fit(problem, levelled, "welsch", "complete", 200, stages, [], graph0)
    assert not from_fk.consistent and from_fk.chi2 > 100 * from_fk.dof
    assert from_level.consistent and from_level.outliers == []


@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_reelax8_self_calibration_reaches_the_global_minimum(reelax8, method):
    """simulate's defaults (44 configurations, 4 gross errors): the first fit already fits, and no
    restart is run (the default path is unchanged)."""
    for seed in range(3):
        data = simulate(reelax8, seed=seed)
        result = calibrate(data.nominal_robot, data.measurements, method=method, self_calibration=True)
        assert _p(result) > TAIL, seed
        assert {o.config for o in result.diagnostics.outliers} == {o["config"] for o in data.outliers}
        assert not _restarted(result)


def test_ring_robot_local_minimum_is_left():
    """The 7-cable ring robot whose nominal values were too rough (FK_LS fails for some configurations)
    stopped in a local minimum; from the level start it reaches the global minimum."""
    robot = ring_robot(7)
    data = simulate(
        robot, configs=40, validation=0, outliers=0, seed=7, rotation_deg=15, workspace=(0.4, 0.4, 0.4)
    )
    result = calibrate(
        data.nominal_robot, data.measurements, method="chi2", self_calibration=True, robust="none"
    )
    assert _restarted(result) and _p(result) > TAIL
    assert not any(w.startswith("χ² = ") for w in result.warnings)
    assert any("FK_LS with the nominal parameters did not converge" in w for w in result.warnings)


def test_gross_errors_that_broke_the_level_start_s_screening_are_found_by_consensus(irma8):
    """With gross errors as well, the level start alone did not get out on this seed (9 of 10 with χ²
    in the benchmark): its screening broke down. The consensus of subsets (pipeline.consensus_screen)
    screens it: the global minimum, exactly the gross errors flagged. (A local minimum that remains is
    reported as such: test_local_minimum.py.)"""
    data = simulate(irma8, seed=0, **IRMA8_POSES)
    result = calibrate(data.nominal_robot, data.measurements, method="chi2", self_calibration=True)
    assert _restarted(result) and _p(result) > TAIL
    assert any("consensus of subsets" in s.name for s in result.diagnostics.stages)
    assert {o.config for o in result.diagnostics.outliers} == {o["config"] for o in data.outliers}


def test_final_solve_starts_from_the_screened_solution_and_is_the_inliers_own(reelax8):
    """The least-squares solve without the outliers starts where the screening ended, and its answer is
    the least-squares solution of the inliers alone (the same data without the outliers, no screening)."""
    data = simulate(reelax8, configs=30, validation=0, seed=5, rotation_deg=20)
    result = calibrate(data.nominal_robot, data.measurements, method="chi2", self_calibration=True)
    bad = {o["config"] for o in data.outliers}
    assert {o.config for o in result.diagnostics.outliers} == bad
    inliers = data.measurements.without(bad)
    alone = calibrate(data.nominal_robot, inliers, method="chi2", self_calibration=True, robust="none")
    assert np.allclose(result.robot.anchors, alone.robot.anchors, atol=1e-8)
    assert np.allclose(result.robot.offsets, alone.robot.offsets, atol=1e-8)
    # the screened solution is the start: the final stage starts at its error on the inliers
    problem = Problem(data.nominal_robot, data.measurements, "chi2", True)
    values0 = initial_values(problem, initial_poses(data.nominal_robot, data.measurements, True, []))
    stages = []
    screened, flagged = screen(problem, values0, "welsch", "complete", 200, stages)
    kept, values, outliers, cg = solve_without(problem, screened, flagged, "complete", 200, stages)
    final = stages[-1]
    assert final.initial_error == pytest.approx(
        cg.graph.error(subset_values(problem, kept.measurements, screened)), rel=1e-12
    )
    nominal_start = initial_values(
        replace(problem, measurements=kept.measurements),
        initial_poses(data.nominal_robot, kept.measurements, True, []),
    )
    assert final.initial_error < 1e-3 * cg.graph.error(nominal_start)
    _, from_nominal, _ = optimise(kept, nominal_start, None, "complete", 200, "from nominal")
    assert final.final_error <= from_nominal.final_error * (1 + 1e-9)


def _fit(nominal, measurements, method, **keywords):
    """calibrate's fit (pipeline.fit with the level-start restarts) on the identification set."""
    ident = measurements.of_set(IDENTIFICATION)
    gauge, b_gauge, _ = choose_gauges(nominal, method, True, False)
    problem = Problem(nominal, ident, method, True, False, gauge, b_gauge)
    values0 = initial_values(problem, initial_poses(nominal, ident, True, []))
    return fit_self_calibration(
        problem, values0, "welsch", "complete", 200, [], [], build_graph(problem, values0), **keywords
    )


@pytest.mark.parametrize("seed", [2])
def test_gross_errors_are_screened_with_the_platforms_held_near_level(irma8, seed):
    """χ² self-calibration of the IRMA8-like robot with 4 gross errors: screened from the level start
    with the rotations free, the gross errors drag the poses 30–90° off and the screening breaks down
    (seeds 2 and 8 stayed in a local minimum; on 8 the consensus of subsets now gets out with the
    rotations free too); held near level by a rotation prior during the screening only, it flags
    exactly the gross errors and reaches the global minimum."""
    data = simulate(irma8, seed=seed, **IRMA8_POSES)
    free = _fit(data.nominal_robot, data.measurements, "chi2", screen_rotation_sigma=None)
    assert not free.consistent
    result = calibrate(data.nominal_robot, data.measurements, method="chi2", self_calibration=True)
    assert _restarted(result) and _p(result) > TAIL
    assert {o.config for o in result.diagnostics.outliers} == {o["config"] for o in data.outliers}
    assert any("platforms held near level" in s.name for s in result.diagnostics.stages)
    assert not any("broke down" in w for w in result.warnings)


@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_suspended_robot_self_calibration_is_never_the_mirror_branch(method):
    """The CoGiRo-like suspended robot (anchors on top only), nominal values off by their σ, 4 gross
    errors: self-calibration reaches the global minimum with every platform below the anchors. Started
    on the mirror branch above the anchors, the first fit stays there (χ² ~ 10⁵) and the level start,
    which takes FK_LS's physical branch for such a pose, gets out. WLS with too few configurations is
    refused as not identifiable (the CLI's exit 3), not answered from a local minimum."""
    truth = cogiro(home=SUSPENDED_HOME)
    data = simulate(truth, configs=50, validation=10, outliers=4, seed=0, workspace=(3, 2, 1), rotation_deg=5)
    result = calibrate(data.nominal_robot, data.measurements, method=method, self_calibration=True)
    assert _p(result) > TAIL
    assert {o.config for o in result.diagnostics.outliers} == {o["config"] for o in data.outliers}
    assert physical_position(result.robot, result.poses.positions).all()
    assert np.abs(result.poses.positions[:, 2] - np.concatenate([data.true_positions[:, 2]])).max() < 0.05

    ident = data.measurements.of_set(IDENTIFICATION)
    gauge, b_gauge, _ = choose_gauges(data.nominal_robot, method, True, False)
    problem = Problem(data.nominal_robot, ident, method, True, False, gauge, b_gauge)
    P, R = initial_poses(data.nominal_robot, ident, True, [])
    P[:, 2] = 2 * SUSPENDED_TOP - P[:, 2]  # the mirror image through the anchors' plane
    mirror = initial_values(problem, (P, R))
    graph = build_graph(problem, mirror)
    stuck = fit(problem, mirror, "welsch", "complete", 200, [], [], graph)
    assert not stuck.consistent and stuck.chi2 > 1000 * stuck.dof
    out = fit_self_calibration(problem, mirror, "welsch", "complete", 200, [], [], graph)
    assert out.consistent
    assert physical_position(truth, poses_from_values(out.values, len(out.problem.measurements))[0]).all()

    if method == "wls":  # (χ² is always determined: its priors hold every parameter)
        few = data.measurements.subset(np.isin(np.array(data.measurements.ids), ident.ids[:4]))
        with pytest.raises(NotIdentifiable):
            calibrate(data.nominal_robot, few, method=method, self_calibration=True)

"""Calibration against simulated ground truth and the paper's Tables 1 and 2."""

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import ROOT, ring_robot, run_cli
from factorgraph_cal.calibration.results import write_results
from factorgraph_cal.calibration.solve import ProblemError, calibrate
from factorgraph_cal.files.io import load_measurements, load_robot, load_truth
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.gauge import PAPER_CHOICE, choose_gauge, in_gauge_frame
from factorgraph_cal.paper.tables import PAPER, column_of, predicted_orienting, worse_than_paper
from factorgraph_cal.uncertainty.identifiability import NotIdentifiable

DATA = ROOT / "data" / "reelax8"
METHODS = [("wls", False), ("odr", False), ("chi2", False), ("wls", True), ("chi2", True)]


@pytest.fixture(scope="module")
def bundled():
    robot = load_robot(DATA / "robot.toml")
    return robot, load_measurements(DATA / "measurements.csv", robot), load_truth(DATA / "truth.toml")


@pytest.fixture(scope="module")
def bundled_results(bundled):
    robot, meas, _ = bundled
    return {(m, s): calibrate(robot, meas, method=m, self_calibration=s) for m, s in METHODS}


@pytest.mark.parametrize("key", METHODS, ids=lambda k: f"{k[0]}{'-self' if k[1] else ''}")
def test_bundled_outliers_flagged_exactly(bundled, bundled_results, key):
    _, _, (_, _, outliers) = bundled
    result = bundled_results[key]
    assert result.diagnostics.converged
    assert sorted(o.config for o in result.diagnostics.outliers) == sorted(o["config"] for o in outliers)
    assert len(result.diagnostics.identification_ids) == 30 and len(result.validation.ids) == 10


def test_flagged_cable_is_the_slipped_one(bundled, bundled_results):
    _, _, (_, _, outliers) = bundled
    flagged = {o.config: o.cables for o in bundled_results["odr", False].diagnostics.outliers}
    for o in outliers:
        assert o["cable"] in flagged[o["config"]]


PAPER_GAPS = {("chi2", True): ["orienting final"]}


@pytest.mark.parametrize("key", list(PAPER), ids=lambda k: f"{k[0]}{'-self' if k[1] else ''}")
def test_final_errors_no_worse_than_the_papers(bundled_results, key):
    worse = worse_than_paper(column_of(bundled_results[key]), PAPER[key])
    assert worse == PAPER_GAPS.get(key, []), worse


@pytest.mark.parametrize("key", list(PAPER), ids=lambda k: f"{k[0]}{'-self' if k[1] else ''}")
def test_orienting_error_is_what_the_covariance_predicts(bundled, bundled_results, key):
    """The orienting row is information-limited: each result's orienting error lies inside what its
    covariance predicts for an estimate that uncertain (reports/paper/orienting.md)."""
    robot, meas, (truth, _, _) = bundled
    result = bundled_results[key]
    predicted = predicted_orienting(result, truth, meas.of_set("validation"))
    low, high = np.percentile(predicted, [2.5, 97.5])
    assert low <= result.validation.displacement_final.orienting.mean() <= high
    if key == (
        "chi2",
        True,
    ):  # the paper's 1.9 % is below what nine in ten such estimates reach on these data
        assert np.percentile(predicted, 10) > PAPER[key].orienting[1]


@pytest.mark.parametrize("key", METHODS, ids=lambda k: f"{k[0]}{'-self' if k[1] else ''}")
def test_estimates_match_the_truth_within_their_sigma(bundled, bundled_results, key):
    robot, _, (truth, _, _) = bundled
    result = bundled_results[key]
    true_anchors = in_gauge_frame(
        truth.anchors, result.estimate.gauge, robot.anchors
    )  # self-calibration: in the estimate's frame
    truth_vector = np.concatenate([true_anchors.ravel(), truth.offsets])
    estimate = np.concatenate([result.robot.anchors.ravel(), result.robot.offsets])
    sigma = result.sigmas
    free = sigma > 0
    z = (estimate - truth_vector)[free] / sigma[free]
    assert np.abs(z).max() < 4.5, np.abs(z).max()
    nominal_error = np.abs(np.concatenate([robot.anchors.ravel(), robot.offsets]) - truth_vector)
    if not key[1]:  # with tracker poses the parameters are far better than nominal
        assert np.linalg.norm(estimate - truth_vector) < 0.15 * np.linalg.norm(nominal_error)


def test_self_calibration_gauge_is_chosen_and_held(bundled, bundled_results):
    robot, _, _ = bundled
    result = bundled_results["wls", True]
    assert result.estimate.gauge == [
        "a1.x",
        "a1.y",
        "a1.z",
        "a2.x",
        "a2.y",
        "a3.y",
    ]  # gauge.choose_gauge: the first at half the best conditioning
    assert "a2.y" in result.estimate.gauge_note and "instead" in result.estimate.gauge_note
    for name in result.estimate.gauge:
        i, c = int(name[1]) - 1, "xyz".index(name[-1])
        assert result.robot.anchors[i, c] == pytest.approx(robot.anchors[i, c], abs=1e-8)
        assert result.sigma(name) == 0.0
    assert bundled_results["chi2", True].estimate.gauge is None


def test_paper_gauge_kept_where_it_is_well_conditioned():
    anchors = np.array(
        [[0, 0, 0], [4, 0, 0], [0, 3, 0], [4, 3, 0], [0, 0, 3], [4, 0, 3], [0, 3, 3], [4, 3, 3.0]]
    )
    assert choose_gauge(anchors).held == PAPER_CHOICE
    anchors[1] = [0.0, 0.05, 2.0]  # a2 on a1's post: a2.y, a2.z no longer fix two rotations
    g = choose_gauge(anchors)
    assert g.held != PAPER_CHOICE and g.paper_choice_ratio < 0.1


def test_results_files(tmp_path, bundled_results, bundled):
    robot, meas, _ = bundled
    result = bundled_results["odr", False]
    write_results(result, tmp_path)
    doc = json.loads((tmp_path / "results.json").read_text())
    for key in (
        "method",
        "self_calibration",
        "scheme",
        "converged",
        "iterations",
        "gauge",
        "cables",
        "covariance",
        "condition_number",
        "correlated_pairs",
        "outliers",
        "residuals",
        "validation",
    ):
        assert key in doc
    assert (
        doc["covariance"]["names"][:3] == ["a1.x", "a1.y", "a1.z"] and doc["covariance"]["names"][24] == "dl1"
    )
    C = np.array(doc["covariance"]["matrix"])
    assert C.shape == (32, 32) and np.allclose(C, C.T) and (np.linalg.eigvalsh(C) > -1e-15).all()
    cable = doc["cables"][2]
    assert cable["anchor_sigma"][0] == pytest.approx(np.sqrt(C[6, 6])) and cable["attachment_sigma"] == [
        0,
        0,
        0,
    ]
    assert set(doc["residuals"]["identification"]) >= {
        "initial_mean",
        "initial_std",
        "final_mean",
        "final_std",
    }
    assert set(doc["validation"]["positioning_error_pct"]) == {
        "initial_mean",
        "initial_max",
        "final_mean",
        "final_max",
    }
    again = load_robot(tmp_path / "robot.toml")
    np.testing.assert_allclose(again.anchors, result.robot.anchors)
    poses = (tmp_path / "poses.csv").read_text().splitlines()
    assert poses[0] == "config,x,y,z,qw,qx,qy,qz,residual_rms" and len(poses) == 45


def test_offsets_sign_in_covariance(bundled_results):
    """The graph stores β = −Δl; the reported covariance is Δl's:
    its correlation with the anchors is not flipped."""
    result = bundled_results["odr", False]
    C = result.covariance.matrix
    i, j = result.names.index("a1.z"), result.names.index("dl1")
    # raising a1.z shortens cable 1 (it runs down from a1): Δl1 must rise with it for the same lengths
    u = result.robot.anchors[0] - result.poses.positions[0]
    assert np.sign(C[i, j]) == np.sign(u[2] / np.linalg.norm(u))


def test_alternating_scheme_is_slower_than_complete_identification():
    """§3.2.2: Algorithm 1 (FK, then identification) lowers the cost but crawls; Algorithm 2 converges."""
    robot = load_robot(ROOT / "data" / "reelax8.toml")
    data = simulate(robot, configs=30, validation=0, outliers=0, seed=11)
    complete = calibrate(
        data.nominal_robot, data.measurements, method="chi2", self_calibration=True, robust="none"
    )
    alternating = calibrate(
        data.nominal_robot,
        data.measurements,
        method="chi2",
        self_calibration=True,
        robust="none",
        scheme="alternating",
        max_iterations=30,
    )
    a, c = alternating.diagnostics.stages[-1], complete.diagnostics.stages[-1]
    assert complete.diagnostics.converged and c.iterations < 30
    assert a.initial_error == pytest.approx(c.initial_error)
    assert a.final_error < 0.05 * a.initial_error  # it does descend …
    assert a.final_error > 10 * c.final_error  # … but far from the optimum after as many rounds
    assert not alternating.diagnostics.converged


def _seven_cable_reelax():
    robot = load_robot(ROOT / "data" / "reelax8.toml")
    keep = slice(0, 7)  # without cable 8: still fully constrained, one redundant cable per configuration
    return replace(
        robot, anchors=robot.anchors[keep], attachments=robot.attachments[keep], offsets=robot.offsets[keep]
    )


@pytest.mark.parametrize("m", [7, 12])
def test_other_cable_counts_self_calibrate(m):
    """χ² self-calibration reaches the global minimum (χ² consistent with its degrees of freedom)
    and brings anchors and offsets closer to the truth than the nominal values."""
    robot, rotation, workspace = (_seven_cable_reelax(), 10, 0.3) if m == 7 else (ring_robot(m), 15, 0.4)
    data = simulate(
        robot, configs=40, validation=0, outliers=0, seed=7, rotation_deg=rotation, workspace=(workspace,) * 3
    )
    result = calibrate(
        data.nominal_robot, data.measurements, method="chi2", self_calibration=True, robust="none"
    )
    assert result.robot.m == m and result.diagnostics.converged
    assert chi2.sf(result.diagnostics.chi2, result.diagnostics.dof) > 1e-3 and not any(
        "χ²" in w for w in result.warnings
    )
    for estimate, nominal, truth in (
        (result.robot.anchors, data.nominal_robot.anchors, robot.anchors),
        (result.robot.offsets, data.nominal_robot.offsets, robot.offsets),
    ):
        assert np.abs(estimate - truth).max() < np.abs(nominal - truth).max()


def test_attachments_estimated_with_large_rotations():
    """Attachments estimated from 30° rotations: anchors, offsets and attachments cover the truth over
    3 seeds (truth.assert_covers: the NEES pooled, two-sided)."""
    from truth import assert_covers, coverage

    robot = load_robot(ROOT / "data" / "reelax8.toml")
    out = []
    for seed in range(3):
        data = simulate(robot, configs=30, validation=0, outliers=0, seed=seed, rotation_deg=30.0)
        result = calibrate(
            data.nominal_robot,
            data.measurements,
            method="odr",
            estimate=("anchors", "offsets", "attachments"),
            robust="none",
        )
        assert result.names[-1] == "b8.z" and result.covariance.matrix.shape == (56, 56)
        out.append(coverage(result, robot))
    assert_covers(out)


def test_unidentifiable_attachments_named(tmp_path):
    robot = load_robot(ROOT / "data" / "reelax8.toml")
    data = simulate(robot, configs=30, validation=0, outliers=0, seed=3, rotation_deg=0.0)
    with pytest.raises(NotIdentifiable) as err:
        calibrate(
            data.nominal_robot,
            data.measurements,
            method="odr",
            estimate=("anchors", "offsets", "attachments"),
            robust="none",
        )
    text = str(err.value)
    assert "cannot be separated by these configurations" in text and "larger platform rotations" in text
    first = err.value.report.combinations[0]
    names = {n[:2] for n, _ in first}  # one cable's anchor and attachment: a4 and b4
    assert len(names) == 2 and {n[0] for n in names} == {"a", "b"} and len({n[1] for n in names}) == 1
    data.write(tmp_path)
    run = run_cli(
        "calibrate",
        tmp_path / "robot.toml",
        tmp_path / "measurements.csv",
        "--estimate",
        "anchors,offsets,attachments",
        "--robust",
        "none",
        "--out",
        tmp_path / "out",
    )
    assert run.returncode == 3 and "cannot be separated" in run.stderr and "Traceback" not in run.stderr


def test_free_frame_is_explained():
    robot = load_robot(ROOT / "data" / "reelax8.toml")
    data = simulate(robot, configs=30, validation=0, outliers=0, seed=3, tracker=False)
    with pytest.raises(NotIdentifiable) as err:
        calibrate(data.nominal_robot, data.measurements, method="odr", robust="none")
    assert err.value.report.free_frame == 6 and "nothing fixes the frame" in str(err.value)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (
            dict(method="wls", self_calibration=True),
            "self-calibration needs at least 7 cables, this robot has 6",
        ),
        (dict(method="odr", self_calibration=True), "odr weighs the tracker poses"),
        (dict(method="odr", scheme="alternating"), "alternating scheme is Algorithm 1"),
        (dict(method="odr", estimate=("offsets",)), "--estimate takes"),
        (dict(method="lsq"), "unknown method 'lsq'"),
        (dict(method="odr", robust="bisquare"), "unknown robust kernel 'bisquare'"),
    ],
)
def test_requests_that_cannot_be_served(kwargs, message):
    robot = (
        ring_robot(6)
        if kwargs.get("self_calibration") and kwargs["method"] == "wls"
        else load_robot(ROOT / "data" / "reelax8.toml")
    )
    data = simulate(robot, configs=10, validation=0, outliers=0, seed=1)
    with pytest.raises(ProblemError, match=message.replace("(", r"\(")):
        calibrate(data.nominal_robot, data.measurements, **kwargs)


def test_wls_calibration_needs_every_tracker_pose(tmp_path):
    lines = (DATA / "measurements.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = lines[1].split(",")
    for c in ("x", "y", "z", "qw", "qx", "qy", "qz"):
        row[header.index(c)] = ""
    lines[1] = ",".join(row)
    (tmp_path / "m.csv").write_text("\n".join(lines) + "\n")
    run = run_cli(
        "calibrate", DATA / "robot.toml", tmp_path / "m.csv", "--method", "wls", "--out", tmp_path / "out"
    )
    assert (
        run.returncode == 2 and "configuration c001 has none" in run.stderr and "Traceback" not in run.stderr
    )
    run = run_cli(
        "calibrate", DATA / "robot.toml", tmp_path / "m.csv", "--method", "odr", "--out", tmp_path / "out"
    )
    assert run.returncode == 0, run.stderr  # odr starts that pose from FK_LS instead


def test_cli_calibrate_and_not_converged_exit(tmp_path):
    run = run_cli(
        "calibrate",
        DATA / "robot.toml",
        DATA / "measurements.csv",
        "--method",
        "chi2",
        "--out",
        tmp_path / "a",
    )
    assert run.returncode == 0, run.stderr
    planted = ", ".join(sorted(o["config"] for o in load_truth(DATA / "truth.toml")[2]))
    assert f"outliers removed: {planted}" in run.stdout and "validation residual" in run.stdout
    run = run_cli(
        "calibrate",
        DATA / "robot.toml",
        DATA / "measurements.csv",
        "--self",
        "--method",
        "wls",
        "--robust",
        "none",
        "--max-iterations",
        "2",
        "--out",
        tmp_path / "b",
    )
    assert run.returncode == 4 and "did not converge" in run.stderr
    assert json.loads((tmp_path / "b" / "results.json").read_text())["converged"] is False


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_self_calibration_flags_only_the_planted_outliers_on_other_seeds(seed, method):
    """The re-test of flagged configurations includes the parameters' uncertainty (the innovation
    test): weakly observed self-calibration does not throw inliers away."""
    data = simulate(load_robot(ROOT / "data" / "reelax8.toml"), seed=seed)
    result = calibrate(data.nominal_robot, data.measurements, method=method, self_calibration=True)
    assert sorted(o.config for o in result.diagnostics.outliers) == sorted(o["config"] for o in data.outliers)


def test_screening_breakdown_is_reported_not_disguised():
    """Self-calibration of the IRMA8-like robot (1 m frame, offsets 100 mm off) with 14 gross outliers
    among 34 configurations (with four, the consensus of subsets now screens this seed): the robust
    screening flags most configurations. That is a breakdown, not 24 outliers: nothing is removed,
    the result says so and is not presented as converged, and no false 'not identifiable'."""
    robot = load_robot(ROOT / "data" / "irma8like.toml")
    data = simulate(robot, seed=0, outliers=14, workspace=(0.2, 0.2, 0.2), rotation_deg=6.5)
    result = calibrate(data.nominal_robot, data.measurements, method="chi2", self_calibration=True)
    assert result.diagnostics.outliers == []
    assert any("broke down" in w and "flagged 24 of the 34" in w for w in result.warnings)
    assert not result.diagnostics.converged or any(w.startswith("χ² = ") for w in result.warnings)


def test_screening_breakdown_from_fk_ls_is_left_by_the_level_start():
    """ReelAx8 from nominal anchors 5 mm off and offsets 100 mm off, with four gross outliers: from
    FK_LS the screening broke down (it flagged more than a third); from the consensus of subsets (or,
    before it existed, the level start) it flags exactly the four and the solution passes the χ² test."""
    robot = load_robot(ROOT / "data" / "reelax8.toml")
    robot = replace(robot, uncertainty=replace(robot.uncertainty, anchor=0.005))
    data = simulate(robot, seed=11)
    result = calibrate(data.nominal_robot, data.measurements, method="wls", self_calibration=True)
    assert any(
        s.name.startswith("level start") or "consensus of subsets" in s.name
        for s in result.diagnostics.stages
    )
    assert sorted(o.config for o in result.diagnostics.outliers) == sorted(o["config"] for o in data.outliers)
    assert chi2.sf(result.diagnostics.chi2, result.diagnostics.dof) > 1e-3 and result.diagnostics.converged
    assert not any("broke down" in w for w in result.warnings)

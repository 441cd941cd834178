"""The iSAM2 session agrees with batch at the end of a stream, and says what it cannot estimate yet."""

import gtsam
import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.calibration.solve import ProblemError, calibrate
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.session.incremental import IncrementalCalibration
from factorgraph_cal.session.json_doc import estimate_json

DATA = ROOT / "data" / "reelax8"
METHODS = [("wls", False), ("odr", False), ("chi2", False), ("wls", True), ("chi2", True)]


@pytest.fixture(scope="module")
def data():
    robot = load_robot(DATA / "robot.toml")
    return robot, load_measurements(DATA / "measurements.csv", robot)


@pytest.mark.parametrize(
    "method,self_calibration", METHODS, ids=["wls", "odr", "chi2", "wls-self", "chi2-self"]
)
def test_stream_matches_batch(data, method, self_calibration):
    robot, meas = data
    session = IncrementalCalibration(robot, method=method, self_calibration=self_calibration)
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    session.refine()
    est = session.estimate()
    batch = calibrate(robot, meas, method=method, self_calibration=self_calibration)
    assert est.identifiable and sorted(est.outliers) == sorted(o.config for o in batch.diagnostics.outliers)
    assert np.abs(est.robot.anchors - batch.robot.anchors).max() < 1e-6
    assert np.abs(est.robot.offsets - batch.robot.offsets).max() < 1e-6
    free = batch.sigmas > 0
    np.testing.assert_allclose(est.sigmas[free], batch.sigmas[free], rtol=0.01)
    assert (est.sigmas[~free] == 0).all()
    np.testing.assert_allclose(
        session.covariance(), batch.covariance.matrix, atol=0.01 * np.abs(batch.covariance.matrix).max()
    )


@pytest.mark.parametrize("method", ["odr", "wls", "chi2"])
def test_robust_none_keeps_every_configuration_as_batch_does(data, method):
    """--robust none is plain least squares of every configuration in batch, and in a session: the
    bundled data's gross outliers included, no configuration is held out. Before, the session still
    tested each one; its audit then took every configuration out and refine raised GTSAM's IndexError
    (odr, wls: a traceback from `stream --robust none`), or chi2 ended 0.24 m off batch."""
    robot, meas = data
    session = IncrementalCalibration(robot, method=method, robust="none")
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    session.refine()
    est, batch = session.estimate(), calibrate(robot, meas, method=method, robust="none")
    assert est.state == "tracking" and est.outliers == [] and batch.diagnostics.outliers == []
    assert np.abs(est.robot.anchors - batch.robot.anchors).max() < 1e-6
    np.testing.assert_allclose(est.sigmas, batch.sigmas, rtol=1e-5)


def test_a_session_whose_data_stop_determining_the_parameters_says_so_as_batch(data):
    """WLS self-calibration of the bundled data with --robust none: the gross outliers, admitted
    unscreened, pull the estimate to where cable 4's anchor and offset are no longer separated. Batch
    refuses (not identifiable, naming them); the session says the same: not identifiable, those
    parameters free, the explanation in its warnings. Before, it said identifiable and tracking with
    σ of 10⁹ m."""
    from factorgraph_cal.uncertainty.identifiability import NotIdentifiable

    robot, meas = data
    with pytest.raises(NotIdentifiable) as refused:
        calibrate(robot, meas, method="wls", self_calibration=True, robust="none")
    session = IncrementalCalibration(robot, method="wls", self_calibration=True, robust="none")
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    est = session.estimate()
    assert not est.identifiable and est.robot is None and est.sigmas is None
    assert {"a4.x", "dl4"} <= set(est.free) and {"a4.x", "dl4"} <= set(refused.value.report.undetermined)
    assert (
        "no longer determine every parameter" in est.warnings[-1]
        and "cannot be separated" in est.warnings[-1]
    )
    assert estimate_json(session)["cables"] is None
    # an identifiable session is untouched by the check: the same data screened (default welsch)
    screened = IncrementalCalibration(robot, method="wls", self_calibration=True)
    screened.add(meas)
    assert screened.estimate().identifiable


def test_a_sessions_steps_run_on_one_blas_thread(data, monkeypatch, capsys):
    """The session's linear algebra is small (26 × 26 here): fed by the command line (`stream`) or the
    service (test_service.py), its steps run with numpy's BLAS on
    one thread (blas.py), as calibrate's and plan's do.
    """
    import io

    from threadpoolctl import threadpool_info

    import factorgraph_cal.session.estimate as session_estimate
    from factorgraph_cal import cli

    seen = []
    check = session_estimate.determined

    def recording(*args, **kwargs):
        seen.append({p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"})
        return check(*args, **kwargs)

    monkeypatch.setattr(session_estimate, "determined", recording)
    monkeypatch.setattr("sys.stdin", io.StringIO((DATA / "measurements.csv").read_text()))
    assert cli.main(["stream", str(DATA / "robot.toml"), "--method", "odr"]) == 0
    capsys.readouterr()
    assert seen and all(threads == {1} for threads in seen)


def test_an_audit_that_would_hold_out_most_configurations_takes_none_out(data, monkeypatch):
    """Every configuration flagged by the audit (its threshold made 0): batch's breakdown rule, none
    taken out, said once; refine still polishes to batch's estimate. Before, the audit emptied the
    graph and refine raised GTSAM's IndexError (a 500 from the service's estimate)."""
    import factorgraph_cal.session.admission as admission

    robot, meas = data
    session = IncrementalCalibration(robot, method="odr")
    session.add(meas)
    held = session.estimate().outliers
    monkeypatch.setattr(admission, "kernel_threshold", lambda dim: 0.0)
    session.refine()
    session.refine()
    est, batch = session.estimate(), calibrate(robot, meas, method="odr")
    assert est.state == "tracking" and est.outliers == held == sorted(
        o.config for o in batch.diagnostics.outliers
    )
    assert (
        sum(
            "more than a third of the 34 cannot all be outliers, so none was taken out" in w
            for w in est.warnings
        )
        == 1
    )
    assert np.abs(est.robot.anchors - batch.robot.anchors).max() < 1e-6


def test_session_says_what_is_still_free(data):
    robot, meas = data
    session = IncrementalCalibration(robot, method="odr")
    session.add(meas.subset([1, 2]))
    est = session.estimate()
    assert not est.identifiable and est.robot is None and est.configurations == 2
    assert est.free and set(est.free) <= set(est.names)
    session.add(meas.subset(range(3, 20)))
    assert session.estimate().identifiable and session.estimate().free == []


def test_a_session_waiting_for_redundancy_lists_nothing_free():
    """WLS self-calibration: after 14 configurations every parameter is determined but there are too
    few equations to screen outliers (the session starts at 29): the session collects with no
    parameter free (it listed the 15 of an earlier count), then tracks."""
    from factorgraph_cal.files.simulate import simulate

    robot = load_robot(ROOT / "data" / "reelax8.toml")
    data = simulate(robot, configs=30, validation=0, outliers=0, seed=3, sampling="border")
    session = IncrementalCalibration(data.nominal_robot, method="wls", self_calibration=True)
    session.add(data.measurements.subset(range(13)))
    assert session.estimate().free  # not determined yet
    session.add(data.measurements.subset(range(13, 20)))
    est = session.estimate()
    assert not est.identifiable and est.state == "collecting" and est.free == []
    session.add(data.measurements.subset(range(20, 30)))
    assert session.estimate().identifiable


def test_sigma_history_shrinks(data):
    robot, meas = data
    session = IncrementalCalibration(robot, method="odr", robust="none")
    session.add(meas.of_set("identification").without(["c001", "c007", "c009", "c024"]))
    counts = [n for n, _ in session.history]
    assert counts == sorted(counts) and len(counts) >= 10
    first, last = session.history[0][1], session.history[-1][1]
    assert (last <= first + 1e-12).all() and last.mean() < 0.7 * first.mean()


def test_validation_configurations_are_kept_out(data):
    robot, meas = data
    session = IncrementalCalibration(robot, method="odr")
    session.add(meas)
    assert len(session) == 44 and len(session.ident) == 34


def test_bad_session_requests(data):
    robot, meas = data
    with pytest.raises(ProblemError, match="odr weighs the tracker poses"):
        IncrementalCalibration(robot, method="odr", self_calibration=True)
    session = IncrementalCalibration(robot, method="odr")
    session.add(meas.subset([0]))
    with pytest.raises(ProblemError, match="duplicate configuration id 'c001'"):
        session.add(meas.subset([0]))


def test_a_singular_first_solve_is_a_state_and_more_data_recover(data, monkeypatch):
    """c017–c026 at once, GTSAM calling the first iSAM2 solves singular (indeterminate near a7). These
    rows made that failure themselves while the screening of their first 8 broke down and left 4
    configurations; the consensus of subsets now screens them (only c024 flagged), so GTSAM's
    error is given here."""
    robot, meas = data
    session = IncrementalCalibration(robot, method="odr")
    start, singular = session.graph.start, [True]

    def first_starts_singular(*args):
        if singular[0]:
            raise RuntimeError(
                f"Indeterminate linear system detected while working near variable {gtsam.symbol('a', 7)}"
                " (Symbol: a7)."
            )
        return start(*args)

    monkeypatch.setattr(session.graph, "start", first_starts_singular)
    session.add(meas.subset(range(16, 26)))
    singular[0] = False
    est = session.estimate()
    assert not est.identifiable and est.state == "collecting" and {"a7.x", "a7.y", "a7.z"} == set(est.free)
    assert "singular system" in est.warnings[0] and "a7" in est.warnings[0]
    session.add(meas.subset(range(26, 44)))
    session.add(meas.subset(range(0, 16)))
    session.refine()
    batch = calibrate(robot, meas, method="odr")
    est = session.estimate()
    assert est.state == "tracking" and np.abs(est.robot.anchors - batch.robot.anchors).max() < 1e-6
    assert sorted(est.outliers) == sorted(o.config for o in batch.diagnostics.outliers)


def test_a_failure_while_tracking_rebuilds_from_the_accepted_data(data):
    """A numerical failure inside an iSAM2 update: the configuration is kept, the engine re-bootstraps
    with one batch solve of every accepted configuration, and the estimate is batch's."""
    robot, meas = data
    session = IncrementalCalibration(robot, method="odr")
    session.add(meas.subset(range(0, 30)))
    assert session.state == "tracking"
    real = session.isam

    class Failing:
        def __getattr__(self, name):
            if name == "update":
                raise RuntimeError(
                    f"Indeterminate linear system detected while working near variable {gtsam.symbol('a', 3)}"
                    " (Symbol: a3)."
                )
            return getattr(real, name)

    session.isam = Failing()
    k = next(k for k in range(30, 44) if meas.sets[k] == "identification")
    session.add(meas.subset([k]))
    assert (
        session.state == "tracking"
        and len(session) == 31
        and session.isam is not real
        and not isinstance(session.isam, Failing)
    )
    assert session.warnings[-1].startswith(
        "update: singular system (GTSAM: indeterminate linear system near a3); rebuilt from the"
    )
    session.add(meas.subset([j for j in range(30, 44) if j != k]))
    session.refine()
    batch = calibrate(robot, meas, method="odr")
    assert np.abs(session.estimate().robot.anchors - batch.robot.anchors).max() < 1e-6


def test_load_is_one_batch_solve_that_agrees_with_the_stream(data):
    robot, meas = data
    streamed, loaded = (
        IncrementalCalibration(robot, method="odr"),
        IncrementalCalibration(robot, method="odr"),
    )
    streamed.add(meas)
    loaded.load(meas)
    assert len(loaded.history) == 1 and len(streamed.history) > 10
    streamed.refine()
    loaded.refine()
    assert np.abs(streamed.estimate().robot.anchors - loaded.estimate().robot.anchors).max() < 1e-9
    with pytest.raises(ProblemError, match="load"):
        loaded.load(meas)


def test_a_session_whose_estimate_rejects_most_rows_rebuilds(monkeypatch):
    """A bootstrap that lands on a wrong estimate makes every later row fail the innovation test.
    Observed with target points when the bootstrap started every pose from FK with the nominal
    robot (before it started on the seen targets, as batch does): 24 of 30 rows held out, anchors
    up to 0.98 m off batch. That start is put back here; more than a third held out is batch's
    breakdown rule, and the session rebuilds from every row, says so, and ends on batch's estimate."""
    import factorgraph_cal.session.lifecycle as lifecycle
    from factorgraph_cal.calibration.pipeline import initial_poses
    from factorgraph_cal.session.admission import Admission
    from test_targets import points_and_poses

    nominal, meas = points_and_poses(seed=5, pose_fraction=0.5)
    batch = calibrate(nominal, meas)

    def fk_start(problem, warnings):
        P, R = initial_poses(problem.robot, problem.measurements, False, warnings)
        return None, P, R, P, R

    monkeypatch.setattr(lifecycle, "start_poses", fk_start)
    session = IncrementalCalibration(nominal)
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    session.refine()
    assert any("more than a third cannot all be outliers" in w for w in session.warnings), session.warnings
    assert (
        session.estimate().outliers == []
        and np.abs(session.estimate().robot.anchors - batch.robot.anchors).max() < 1e-6
    )
    monkeypatch.setattr(
        Admission, "broke_down", lambda self, n: False
    )  # without the rule: the wrong estimate stays
    stuck = IncrementalCalibration(nominal)
    for k in range(15):
        stuck.add(meas.subset([k]))
    assert len(stuck.estimate().outliers) > 15 / 3

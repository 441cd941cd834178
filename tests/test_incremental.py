"""The iSAM2 session agrees with batch at the end of a stream, and says what it cannot estimate yet."""
import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.incremental import IncrementalCalibration
from factorgraph_cal.io import load_measurements, load_robot
from factorgraph_cal.solve import ProblemError, calibrate

DATA = ROOT / "data" / "reelax8"
METHODS = [("wls", False), ("odr", False), ("chi2", False), ("wls", True), ("chi2", True)]


@pytest.fixture(scope="module")
def data():
    robot = load_robot(DATA / "robot.toml")
    return robot, load_measurements(DATA / "measurements.csv", robot.m)


@pytest.mark.parametrize("method,self_calibration", METHODS, ids=["wls", "odr", "chi2", "wls-self", "chi2-self"])
def test_stream_matches_batch(data, method, self_calibration):
    robot, meas = data
    session = IncrementalCalibration(robot, method=method, self_calibration=self_calibration)
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    session.refine()
    est = session.estimate()
    batch = calibrate(robot, meas, method=method, self_calibration=self_calibration)
    assert est.identifiable and sorted(est.outliers) == sorted(o.config for o in batch.outliers)
    assert np.abs(est.robot.anchors - batch.robot.anchors).max() < 1e-6
    assert np.abs(est.robot.offsets - batch.robot.offsets).max() < 1e-6
    free = batch.sigmas > 0
    np.testing.assert_allclose(est.sigmas[free], batch.sigmas[free], rtol=0.01)
    assert (est.sigmas[~free] == 0).all()
    np.testing.assert_allclose(session.covariance(), batch.covariance, atol=0.01 * np.abs(batch.covariance).max())


def test_session_says_what_is_still_free(data):
    robot, meas = data
    session = IncrementalCalibration(robot, method="odr")
    session.add(meas.subset([1, 2]))
    est = session.estimate()
    assert not est.identifiable and est.robot is None and est.configurations == 2
    assert est.free and set(est.free) <= set(est.names)
    session.add(meas.subset(range(3, 20)))
    assert session.estimate().identifiable and session.estimate().free == []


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

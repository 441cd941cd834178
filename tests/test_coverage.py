"""Honest covariances: the truth falls inside the 95 % intervals about 95 % of the time."""

import numpy as np
import pytest

from conftest import REELAX8
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_robot
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.gauge import in_gauge_frame

DATASETS = 20
Z95 = 1.959964


def coverage(method, self_calibration, datasets=DATASETS):
    truth = load_robot(REELAX8)
    inside, total = 0, 0
    for seed in range(datasets):
        data = simulate(truth, configs=30, validation=0, outliers=0, seed=1000 + seed)
        result = calibrate(
            data.nominal_robot,
            data.measurements,
            method=method,
            self_calibration=self_calibration,
            robust="none",
        )
        assert result.diagnostics.converged
        anchors = in_gauge_frame(truth.anchors, result.estimate.gauge, data.nominal_robot.anchors)
        error = np.concatenate([result.robot.anchors.ravel(), result.robot.offsets]) - np.concatenate(
            [anchors.ravel(), truth.offsets]
        )
        sigma = result.sigmas
        free = sigma > 0
        inside += int((np.abs(error[free]) <= Z95 * sigma[free]).sum())
        total += int(free.sum())
    return inside / total


@pytest.mark.parametrize(
    "method,self_calibration",
    [("wls", False), ("odr", False), ("chi2", False), ("wls", True), ("chi2", True)],
    ids=["wls", "odr", "chi2", "wls-self", "chi2-self"],
)
def test_95_percent_intervals_cover_the_truth(method, self_calibration):
    rate = coverage(method, self_calibration)
    assert 0.90 <= rate <= 0.99, rate

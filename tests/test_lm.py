"""Levenberg–Marquardt's two backends (graph/lm.py): on a graph of built-in factors, where either
applies, GTSAM's optimizer and the Python-driven loop reach the same solution."""

import pytest

from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import Problem, build_graph, initial_values
from factorgraph_cal.graph.lm import backend_for, levenberg_marquardt
from test_pulleys import with_pulleys


@pytest.mark.parametrize("method, self_calibration", [("odr", False), ("chi2", True)])
def test_the_backends_reach_the_same_solution(reelax8, method, self_calibration):
    """ODR from tracker poses and χ² self-calibration, 30 configurations, least squares on eq 1's
    built-in factors: the same error to 1e-11 and the same values to 1e-9 (m, rad)."""
    data = simulate(reelax8, configs=30, validation=0, outliers=0, seed=1)
    problem = Problem(data.nominal_robot, data.measurements, method, self_calibration)
    values = initial_values(
        problem, (data.measurements.tracker_positions, data.measurements.tracker_rotations)
    )
    graph = build_graph(problem, values).graph
    assert backend_for(problem) == "gtsam"
    cpp = levenberg_marquardt(graph, values, 100, backend="gtsam")
    python = levenberg_marquardt(graph, values, 100, backend="python")
    assert cpp.converged and python.converged
    assert python.initial_error == pytest.approx(cpp.initial_error, rel=1e-14)
    assert python.error == pytest.approx(cpp.error, rel=1e-11)
    assert python.values.equals(cpp.values, 1e-9)


def test_the_backend_rule(reelax8):
    """Per-configuration CustomFactors on the poses (a cable model, estimated targets): Python drives
    LM; eq 1's built-in factors: GTSAM. An unknown backend is refused."""
    data = simulate(reelax8, configs=10, validation=0, outliers=0, seed=1)
    assert backend_for(Problem(reelax8, data.measurements, "odr")) == "gtsam"
    assert backend_for(Problem(with_pulleys(reelax8, 0.05), data.measurements, "odr")) == "python"
    with pytest.raises(ValueError, match="unknown LM backend"):
        levenberg_marquardt(None, None, 10, backend="c++")

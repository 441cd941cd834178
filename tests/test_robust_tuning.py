"""The robust screening: the Welsch kernel's tuning for factors of several cables (graph.robust_noise,
shifted_welsch: an inlier weighs about what it weighs in a one-cable factor, the 3 % weight stays at
the threshold), and the least-squares check that answers clean data without screening."""

import math
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.graph.factor_graph import OUTLIER_WEIGHT, kernel_threshold, robust_noise, shifted_welsch


def _weights(dim: int, noise, n: int = 4000, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, dim))
    return np.array([noise.weight(v) for v in x])


@pytest.mark.parametrize("dim", [2, 8, 12])
def test_an_inlier_weighs_as_in_a_one_cable_factor(dim):
    one = _weights(1, robust_noise(gtsam.noiseModel.Unit.Create(1), "welsch", 1)).mean()
    many = _weights(dim, robust_noise(gtsam.noiseModel.Unit.Create(dim), "welsch", dim)).mean()
    assert one == pytest.approx(0.86, abs=0.01)
    assert abs(many - one) < 0.05, (dim, many, one)
    # the plain Welsch on the norm, c = t(dim)/√ln(1/0.03) (the
    # tuning before): inliers half-weighted at 8 cables
    plain = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Welsch.Create(
            kernel_threshold(dim) / math.sqrt(math.log(1 / OUTLIER_WEIGHT))
        ),
        gtsam.noiseModel.Unit.Create(dim),
    )
    if dim == 8:
        assert _weights(dim, plain).mean() < 0.55 and plain.weight(np.ones(dim)) == pytest.approx(
            0.47, abs=0.01
        )


@pytest.mark.parametrize("dim", [1, 2, 8])
def test_outliers_are_cut_at_the_threshold_and_the_loss_is_the_weights_integral(dim):
    noise = robust_noise(gtsam.noiseModel.Unit.Create(dim), "welsch", dim)
    e = np.zeros(dim)
    e[0] = kernel_threshold(dim)
    assert noise.weight(e) == pytest.approx(OUTLIER_WEIGHT, rel=1e-9)
    e[0] = 100.0  # a gross error: weight 0
    assert noise.weight(e) < 1e-100
    if dim > 1:
        est, h = shifted_welsch(dim), 1e-6
        for r in (0.3, math.sqrt(dim - 1) + 0.2, 5.0, 9.0):
            assert (est.loss(r + h) - est.loss(r - h)) / (2 * h) == pytest.approx(
                r * est.weight(r), rel=1e-6, abs=1e-9
            )
        # the plain quadratic inside the dead zone, continuous across it
        r0 = math.sqrt(dim - 1)
        assert est.loss(r0 - 1e-9) == pytest.approx(est.loss(r0 + 1e-9), abs=1e-8) and est.loss(
            0.5 * r0
        ) == pytest.approx(0.125 * r0 * r0)


def test_wls_with_tracker_poses_flags_the_gross_errors(reelax8):
    """WLS holds every pose at its tracker reading: one 8-cable factor per configuration with this
    kernel. The planted gross errors are flagged and nothing else."""
    for seed in (1, 2):
        data = simulate(reelax8, seed=seed)
        result = calibrate(data.nominal_robot, data.measurements, method="wls")
        assert {o.config for o in result.diagnostics.outliers} == {o["config"] for o in data.outliers}, seed


def test_clean_data_are_answered_by_least_squares_without_screening(reelax8, monkeypatch):
    """pipeline.least_squares_first: least squares on all the data passes the χ² test and flags
    nothing, so no robust solve runs and the answer is --robust none's; the screening, forced, would
    have confirmed it (the same estimate, nothing flagged)."""
    import factorgraph_cal.calibration.pipeline as pipeline

    data = simulate(reelax8, outliers=0, seed=3)
    quick = calibrate(data.nominal_robot, data.measurements, method="odr")
    plain = calibrate(data.nominal_robot, data.measurements, method="odr", robust="none")
    assert [s.name for s in quick.diagnostics.stages] == ["least squares (outlier check before screening)"]
    assert quick.diagnostics.outliers == [] and not quick.warnings
    assert np.array_equal(quick.robot.anchors, plain.robot.anchors) and np.array_equal(
        quick.covariance.matrix, plain.covariance.matrix
    )
    monkeypatch.setattr(pipeline, "least_squares_first", lambda *args, **kwargs: None)
    screened = calibrate(data.nominal_robot, data.measurements, method="odr")
    assert any(s.name.startswith("robust (welsch)") for s in screened.diagnostics.stages)
    assert screened.diagnostics.outliers == []
    assert np.abs(screened.robot.anchors - quick.robot.anchors).max() < 1e-3 * quick.sigmas.min()


def test_gross_errors_fail_the_check_and_are_screened(reelax8):
    data = simulate(reelax8, seed=4)
    result = calibrate(data.nominal_robot, data.measurements, method="odr")
    names = [s.name for s in result.diagnostics.stages]
    assert names[0] == "least squares (outlier check before screening)" and "robust (welsch)" in names
    assert {o.config for o in result.diagnostics.outliers} == {o["config"] for o in data.outliers}


def test_a_flagged_configuration_that_fails_the_innovation_test_is_screened(reelax8, monkeypatch):
    """A 1 mm (10 σ) error on one cable: χ² on all the data still passes, least squares flags the
    configuration, it fails the innovation test against the solution without it, so the screening
    runs and keeps it out, as the screening alone does (same outliers, same χ²)."""
    import factorgraph_cal.calibration.pipeline as pipeline

    data = simulate(reelax8, outliers=0, seed=3)
    rho = data.measurements.rho.copy()
    rho[2, 4] += 1e-3
    meas = replace(data.measurements, rho=rho)
    result = calibrate(data.nominal_robot, meas, method="odr")
    names = [s.name for s in result.diagnostics.stages]
    assert names[:2] == [
        "least squares (outlier check before screening)",
        "least squares without the flagged configurations (innovation test)",
    ]
    assert "robust (welsch)" in names and [o.config for o in result.diagnostics.outliers] == [meas.ids[2]]
    monkeypatch.setattr(pipeline, "least_squares_first", lambda *args, **kwargs: None)
    alone = calibrate(data.nominal_robot, meas, method="odr")
    assert [o.config for o in alone.diagnostics.outliers] == [meas.ids[2]]
    assert result.diagnostics.chi2 == pytest.approx(alone.diagnostics.chi2, rel=1e-9)

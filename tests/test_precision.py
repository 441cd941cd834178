"""Very precise sensors (σ_ρ of a few µm): calibrate and the plan stay right, and stay honest.

ReelAx8 at 24 designed poses with its cable-length and tracker noise scaled down (test_plan.scaled_noise;
the attachments, held at nominal with their stated 0.1 mm, are not scaled, so they dominate what is
reported). Three defects made calibrate wrong or refuse here (benchmarks/RESULTS.md, "Numerical
conditioning at µm encoders"):

- the gauge was priors of σ 1e-6 m on the held components, whose 1e-12 m² of rigid-motion variance the
  covariance kept (graph.condition_on_gauge); the consider term S = −P_x Λxc, with Λxc ~ σ_ρ⁻², then
  multiplied it into millimetres: WLS self-calibration's σ 255 % off the plan at 0.01×, 3,995 % at 0.003×;
- the rank test inverted the covariance back to an information matrix, which loses the prior-determined
  directions once cond nears 10¹⁰ (χ²: priors of 2,500 m⁻² beside data of 10¹³): 'rank 31 for 32';
- the plan's own rank rule (design.Designer.embed) did not count the χ² priors' directions and
  predicted σ = inf for the same problem;
- where the numpy covariance does not apply, gtsam.Marginals' unscaled Cholesky called that χ² graph
  indeterminate (graph.free_information_inverse now inverts the same information Jacobi-scaled);
- WLS with tracker poses lost Σ_F's correlations in GTSAM's "smart" noise model (σ 32 % off at 0.1×).
"""
from __future__ import annotations

import numpy as np
import pytest
from test_plan import make_plan, measure, scaled_noise

from factorgraph_cal.design import design_problem, predicted_covariance
from factorgraph_cal.identifiability import NotIdentifiable
from factorgraph_cal.simulate import simulate
from factorgraph_cal.solve import calibrate

SCALE = 0.01  # σ_ρ = 1 µm, tracker 0.5 µm and 1.5 µrad


@pytest.fixture(scope="module")
def plans(reelax8):
    return {method: make_plan(reelax8, 24, method, True, candidates=1000, seed=4, draws=0) for method in ("wls", "chi2")}


def precise_calibration(robot, plan, method, self_calibration=True, scale=SCALE, robust="none"):
    """(calibrate's σ, the plan's predicted σ) for the data of one seed at the plan's poses."""
    truth = scaled_noise(robot, scale)
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(len(plan.positions))])
    result = calibrate(nominal, meas, method=method, self_calibration=self_calibration, robust=robust)
    predicted = np.sqrt(np.diag(predicted_covariance(design_problem(truth, method, self_calibration), plan.positions, plan.rotations)))
    return result, predicted


@pytest.mark.parametrize("scale", [0.01, 0.003])
def test_chi2_self_calibration_from_um_encoders_is_answered_with_the_plans_sigma(reelax8, plans, scale):
    """Was 'not identifiable: rank 31 for 32' (28 at 0.003×), and the plan σ = inf."""
    result, predicted = precise_calibration(reelax8, plans["chi2"], "chi2", scale=scale)
    assert np.isfinite(predicted).all()
    assert result.diagnostics.identifiability.identifiable
    np.testing.assert_allclose(result.sigmas, predicted, rtol=0.01)


@pytest.mark.parametrize("robust", ["none", "welsch"])
def test_wls_self_calibration_sigma_from_um_encoders_is_the_plans(reelax8, plans, robust):
    """Was 255 % off at 0.01×: the gauge priors' variance times Λxc. The default kernel too."""
    result, predicted = precise_calibration(reelax8, plans["wls"], "wls", robust=robust)
    free = predicted > 0
    assert (result.sigmas[~free] == 0).all()
    np.testing.assert_allclose(result.sigmas[free], predicted[free], rtol=0.01)


def test_odr_from_um_sensors_is_the_plans(reelax8):
    plan = make_plan(reelax8, 24, "odr", False, candidates=1000, seed=4, draws=0)
    result, predicted = precise_calibration(reelax8, plan, "odr", self_calibration=False, scale=0.003)
    np.testing.assert_allclose(result.sigmas, predicted, rtol=0.01)


def test_marginals_is_conditioned_on_the_gauge_as_the_numpy_covariance(reelax8, plans):
    """gtsam.Marginals (graph.parameter_covariance, the path of robust graphs, targets …) and the numpy
    covariance give the same P_x with the held components exactly held, at µm encoders too."""
    from factorgraph_cal import solve
    from factorgraph_cal.graph import parameter_covariance
    from factorgraph_cal.pose_eliminated import covariance

    seen = {}
    original = solve.covariance

    def spy(problem, cg, values, start=None):
        seen.update(problem=problem, cg=cg, values=values)
        return original(problem, cg, values, start)

    solve.covariance = spy
    try:
        precise_calibration(reelax8, plans["wls"], "wls")
    finally:
        solve.covariance = original
    problem, cg, values = seen["problem"], seen["cg"], seen["values"]
    fast = covariance(problem, cg, values)[0]
    marginals = parameter_covariance(problem, cg.graph, values)
    held = problem.layout.held_mask
    assert (marginals[held] == 0).all() and (marginals[:, held] == 0).all()
    np.testing.assert_allclose(np.sqrt(np.diag(marginals)), np.sqrt(np.diag(fast)), rtol=1e-6)


def test_unidentifiable_from_um_sensors_is_still_refused(reelax8):
    """The rank test on the information itself still finds what no data determine: attachments without
    rotations, and a frame nothing fixes."""
    robot = scaled_noise(reelax8, SCALE)
    flat = simulate(robot, configs=30, validation=0, outliers=0, seed=3, rotation_deg=0.0)
    with pytest.raises(NotIdentifiable, match="cannot be separated by these configurations"):
        calibrate(flat.nominal_robot, flat.measurements, method="odr", estimate=("anchors", "offsets", "attachments"), robust="none")
    untracked = simulate(robot, configs=30, validation=0, outliers=0, seed=3, tracker=False)
    with pytest.raises(NotIdentifiable) as err:
        calibrate(untracked.nominal_robot, untracked.measurements, method="odr", robust="none")
    assert err.value.report.free_frame == 6


def test_chi2_from_um_encoders_where_marginals_computes_the_covariance(reelax8, plans, monkeypatch):
    """Where the numpy covariance does not apply (robust graphs, targets, an estimated tracker frame),
    gtsam.Marginals' unscaled Cholesky calls the χ² graph indeterminate from 0.03× on; the parameters'
    information from the same elimination, inverted Jacobi-scaled (graph.free_information_inverse),
    answers with the plan's σ."""
    from factorgraph_cal import pose_eliminated

    monkeypatch.setattr(pose_eliminated, "applies", lambda problem, cg: False)
    result, predicted = precise_calibration(reelax8, plans["chi2"], "chi2")
    assert result.diagnostics.identifiability.identifiable
    np.testing.assert_allclose(result.sigmas, predicted, rtol=0.01)


@pytest.mark.parametrize("scale", [0.1, 0.01])
def test_wls_with_tracker_poses_keeps_sigma_f_correlations(reelax8, scale):
    """WLS with tracker poses weighs each configuration with Σ_F = σ_ρ² I + J_M Σ_M J_Mᵀ. GTSAM's
    noiseModel.Gaussian.Covariance reads a covariance whose off-diagonal entries are all below 1e-9
    (absolute) as diagonal and drops them: from a tenth of ReelAx8's sensor noise on (σ_ρ 10 µm,
    entries ~10⁻¹¹ m²) the factors lost Σ_F's correlations, and the σ were 32 % off the plan (191 % at
    0.01×). With them kept (smart=False) calibrate is the plan again."""
    plan = make_plan(reelax8, 24, "wls", False, candidates=1000, seed=4, draws=0)
    result, predicted = precise_calibration(reelax8, plan, "wls", self_calibration=False, scale=scale)
    np.testing.assert_allclose(result.sigmas, predicted, rtol=0.01)


def test_chi2_from_sub_um_encoders_converges_to_the_optimum(reelax8, plans):
    """σ_ρ = 0.3 µm: GTSAM's LM with its Cholesky steps crept 200 iterations along the directions only the
    2 cm priors determine, stopped unconverged and 1.8σ from the optimum (χ² 26.8 for 23.5); a second pass
    with QR (pipeline.QR_FALLBACK) converges there."""
    result, predicted = precise_calibration(reelax8, plans["chi2"], "chi2", scale=0.003)
    assert result.diagnostics.converged
    truth = scaled_noise(reelax8, 0.003)
    z = (result.robot.anchors - truth.anchors).ravel() / result.sigmas[: 3 * reelax8.m]
    assert np.abs(z).max() < 0.1  # the truth is the priors' mean: the optimum sits on it


@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_an_incremental_session_from_um_encoders_reports_batch_s_sigma(reelax8, method):
    """Self-calibration at σ_ρ = 1 µm, 40 designed poses (enough redundancy to screen: the session
    starts at 32–36), one configuration at a time into an iSAM2 session, refined: batch's σ.
    WLS: the session's data covariance is conditioned on the gauge as batch's (it was 5× off: the
    gauge priors' variance times Λxc, as in batch before). χ²: iSAM2's Cholesky calls the system
    indeterminate at the bootstrap; the session switches to QR and says so (it stayed collecting)."""
    from factorgraph_cal.incremental import IncrementalCalibration

    plan = make_plan(reelax8, 40, method, True, candidates=1000, seed=4, draws=0)
    truth = scaled_noise(reelax8, SCALE)
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(40)])
    batch = calibrate(nominal, meas, method=method, self_calibration=True, robust="none")
    session = IncrementalCalibration(nominal, method=method, self_calibration=True, robust="none")
    for k in range(len(meas)):
        session.add(meas.subset([k]))
    session.refine()
    now = session.estimate()
    assert now.identifiable, (now.free, session.warnings)
    free = batch.sigmas > 0
    np.testing.assert_allclose(np.asarray(now.sigmas)[free], batch.sigmas[free], rtol=1e-5)
    assert (session.factorization == "QR") == (method == "chi2")
    assert any("factorises with QR" in w for w in now.warnings) == (method == "chi2")

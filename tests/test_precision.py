"""Very precise sensors (σ_ρ of a few µm): calibrate and the plan stay right, and stay honest.

ReelAx8 at 24 designed poses with its cable-length and tracker noise scaled down (test_plan.scaled_noise;
the attachments, held at nominal with their stated 0.1 mm, are not scaled, so they dominate what is
reported). Three defects made calibrate wrong or refuse here (benchmarks/RESULTS.md, calibration,
µm sensors):

- the gauge was priors of σ 1e-6 m on the held components, whose 1e-12 m² of rigid-motion variance the
  covariance kept (graph.condition_on_gauge); the consider term S = −P_x Λxc, with Λxc ~ σ_ρ⁻², then
  multiplied it into millimetres: WLS self-calibration's σ 255 % off the plan at 0.01×, 3,995 % at 0.003×;
- the rank test inverted the covariance back to an information matrix, which loses the prior-determined
  directions once cond nears 10¹⁰ (χ²: priors of 2,500 m⁻² beside data of 10¹³): 'rank 31 for 32';
- the plan's own rank rule (design.Designer.embed) did not count the χ² priors' directions and
  predicted σ = inf for the same problem;
- gtsam.Marginals' unscaled Cholesky calls that χ² graph indeterminate (covariance.parameter_covariance
  inverts the same information Jacobi-scaled);
- WLS with tracker poses lost Σ_F's correlations in GTSAM's "smart" noise model (σ 32 % off at 0.1×).
"""

from __future__ import annotations

import numpy as np
import pytest

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.design.optimal import design_problem, predicted_covariance
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.uncertainty.identifiability import NotIdentifiable
from test_plan import make_plan, measure, scaled_noise
from truth import assert_covers, coverage

SCALE = 0.01  # σ_ρ = 1 µm, tracker 0.5 µm and 1.5 µrad


@pytest.fixture(scope="module")
def plans(reelax8):
    return {
        method: make_plan(reelax8, 24, method, True, candidates=1000, seed=4, draws=0)
        for method in ("wls", "chi2")
    }


def precise_calibration(robot, plan, method, self_calibration=True, scale=SCALE, robust="none"):
    """(calibrate's σ, the plan's predicted σ) for the data of one seed at the plan's poses."""
    truth = scaled_noise(robot, scale)
    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(len(plan.positions))])
    result = calibrate(nominal, meas, method=method, self_calibration=self_calibration, robust=robust)
    predicted = np.sqrt(
        np.diag(
            predicted_covariance(
                design_problem(truth, method, self_calibration), plan.positions, plan.rotations
            )
        )
    )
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


def test_marginals_is_conditioned_on_the_gauge_as_the_covariance(reelax8, plans):
    """gtsam.Marginals conditioned on the gauge (graph.condition_on_gauge) and covariance.parameter_covariance
    give the same P_x with the held components exactly held, at µm encoders too."""
    from factorgraph_cal.calibration import solve
    from factorgraph_cal.uncertainty.covariance import parameter_covariance
    from test_covariance import marginals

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
    fast = parameter_covariance(problem, cg, values)[0]
    reference = marginals(problem, cg, values)
    held = problem.layout.held_mask
    assert (reference[held] == 0).all() and (reference[:, held] == 0).all()
    np.testing.assert_allclose(np.sqrt(np.diag(reference)), np.sqrt(np.diag(fast)), rtol=1e-6)


def test_unidentifiable_from_um_sensors_is_still_refused(reelax8):
    """The rank test on the information itself still finds what no data determine: attachments without
    rotations, and a frame nothing fixes."""
    robot = scaled_noise(reelax8, SCALE)
    flat = simulate(robot, configs=30, validation=0, outliers=0, seed=3, rotation_deg=0.0)
    with pytest.raises(NotIdentifiable, match="cannot be separated by these configurations"):
        calibrate(
            flat.nominal_robot,
            flat.measurements,
            method="odr",
            estimate=("anchors", "offsets", "attachments"),
            robust="none",
        )
    untracked = simulate(robot, configs=30, validation=0, outliers=0, seed=3, tracker=False)
    with pytest.raises(NotIdentifiable) as err:
        calibrate(untracked.nominal_robot, untracked.measurements, method="odr", robust="none")
    assert err.value.report.free_frame == 6


def test_chi2_from_um_encoders_is_the_plans(reelax8, plans):
    """gtsam.Marginals' unscaled Cholesky calls the χ² graph indeterminate from 0.03× on; the parameters'
    information from the same elimination, inverted Jacobi-scaled (covariance.parameter_covariance),
    answers with the plan's σ."""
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
    with QR (lm.QR_FALLBACK) converged there in 56 more. What crept was the frame: a linear step
    along its rotation leaves the rigid-motion orbit by ½ |a| ω², which the encoders' information caps
    (QR from the start crept too: 145 iterations). A frame step (pipeline.FrameStep) after
    CREEP_ITERATIONS moves the frame there at once: converged in 27 (256 before)."""
    from factorgraph_cal.graph.lm import CREEP_ITERATIONS

    result, predicted = precise_calibration(reelax8, plans["chi2"], "chi2", scale=0.003)
    assert result.diagnostics.converged
    assert result.diagnostics.iterations <= 2 * CREEP_ITERATIONS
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
    from factorgraph_cal.session.incremental import IncrementalCalibration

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


def test_frame_curvature_is_the_second_moment_of_a_rotation_of_the_frame(reelax8):
    """consider.frame_curvature against a Monte Carlo of exact rotations: the anchors' covariance of a
    frame whose rotation ω (about the anchors' centroid) has covariance Σ_ω gives E[b bᵀ] of
    b_i = R(ω) r_i − r_i − ω×r_i, the part of a rotation its tangent leaves out (mean included)."""
    from factorgraph_cal.model.rotations import rotvec_to_matrix
    from factorgraph_cal.uncertainty.consider import frame_curvature, frame_tangent

    problem = design_problem(reelax8, "chi2", True)
    m, p = reelax8.m, len(problem.parameter_names())
    sigma_g = np.diag([3.5e-3, 2.9e-3, 2.9e-3, 0.01, 0.01, 0.01]) ** 2
    sigma_g[0, 1] = sigma_g[1, 0] = 0.5 * 3.5e-3 * 2.9e-3
    C = np.diag(np.full(p, 1e-10))
    T = frame_tangent(problem)[0]
    C[: 3 * m, : 3 * m] += T @ sigma_g @ T.T
    B = frame_curvature(problem, C)
    w = np.random.default_rng(0).multivariate_normal(np.zeros(3), sigma_g[:3, :3], 200_000)
    r = reelax8.anchors - reelax8.anchors.mean(axis=0)
    b = (np.einsum("kab,ib->kia", rotvec_to_matrix(w), r) - r - np.cross(w[:, None, :], r)).reshape(
        len(w), -1
    )
    np.testing.assert_allclose(B[: 3 * m, : 3 * m], b.T @ b / len(w), atol=0.02 * np.abs(B).max())
    assert (B[3 * m :] == 0).all() and (B[:, 3 * m :] == 0).all()  # offsets: a rigid motion leaves them
    assert frame_curvature(design_problem(reelax8, "wls", True), C) is None  # the gauge holds the frame
    assert frame_curvature(design_problem(reelax8, "odr", False), C) is None  # the tracker does


def test_chi2_self_calibration_from_sub_um_encoders_covers_its_error_in_the_anchors_coordinates(
    reelax8, plans
):
    """σ_ρ = 0.3 µm, attachments known exactly (nothing considered): the data fix the anchors' shape to
    ~0.05 µm, the 2 cm priors place it, a rotation of the frame uncertain to ~3 mrad. A first-order
    covariance left out that rotation's second-order term (½ |a − c| ω² ≈ 16 µm), so the error
    estimate − truth was ~10⁴ times its σ² in the shape's directions (NEES/dim 2.8·10⁴ on these four seeds);
    with the frame's curvature (consider.frame_curvature) it is covered. Four seeds of the benchmark's
    draws (priors about the truth, as χ² assumes)."""
    from dataclasses import replace

    truth = replace(
        scaled_noise(reelax8, 0.003),
        uncertainty=replace(scaled_noise(reelax8, 0.003).uncertainty, attachment=0.0),
    )
    plan, u = plans["chi2"], truth.uncertainty
    nees = []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        nominal = truth.with_parameters(
            anchors=truth.anchors + rng.normal(0.0, u.anchor, truth.anchors.shape),
            offsets=truth.offsets + rng.normal(0.0, u.offset, truth.m),
        )
        meas = measure(
            truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(len(plan.positions))]
        )
        result = calibrate(nominal, meas, method="chi2", self_calibration=True, robust="none")
        nees.append(coverage(result, truth, ("anchors", "offsets")))
    assert_covers(nees)  # pooled χ²(128) two-sided; NEES/dim 4·10⁴ before


def test_a_frame_step_moves_the_frame_to_the_priors_and_leaves_the_cable_factors(reelax8, plans):
    """pipeline.FrameStep on a χ² self-calibration graph whose anchors and poses were moved together by a
    rigid motion (0.012 rad, 22 mm): the cable factors' error stays what it was (eq 1 holds in any
    frame), and the step brings the anchors back onto their prior means (here the truth) to 1e-9 m. A
    tracker (ODR) or a gauge (WLS self-calibration) fixes the frame: no frame step there."""
    import gtsam

    from factorgraph_cal.calibration.pipeline import calibration_problem, frame_step
    from factorgraph_cal.graph.factor_graph import anchor_key, build_graph, initial_values, pose_key

    truth, plan = scaled_noise(reelax8, 0.003), plans["chi2"]
    meas = measure(
        truth,
        plan.positions,
        plan.rotations,
        np.random.default_rng(1),
        [f"d{k}" for k in range(len(plan.positions))],
    )
    problem = calibration_problem(truth, meas, "chi2", True)[0]
    values = initial_values(problem, (plan.positions, plan.rotations))
    cg = build_graph(problem, values)
    cables = gtsam.NonlinearFactorGraph()
    for i in range(cg.parameter_start):
        cables.add(cg.graph.at(i))
    G = gtsam.Pose3(gtsam.Rot3.Expmap(np.array([0.01, -0.004, 0.006])), np.array([0.01, 0.0, -0.02]))
    moved = gtsam.Values(values)
    for i in range(truth.m):
        moved.update(anchor_key(i), G.transformFrom(values.atPoint3(anchor_key(i))))
    for k in range(len(meas)):
        moved.update(pose_key(k), G.compose(values.atPose3(pose_key(k))))
    back = frame_step(problem, cg)(cg.graph, moved)
    np.testing.assert_allclose(cables.error(back), cables.error(values), rtol=1e-9)
    anchors = np.array([back.atPoint3(anchor_key(i)) for i in range(truth.m)])
    np.testing.assert_allclose(anchors, truth.anchors, atol=1e-9)
    for method, self_calibration in (("odr", False), ("wls", True)):
        other = calibration_problem(truth, meas, method, self_calibration)[0]
        assert (
            frame_step(other, build_graph(other, initial_values(other, (plan.positions, plan.rotations))))
            is None
        )


@pytest.fixture(scope="module")
def chi2_plan40(reelax8):
    return make_plan(reelax8, 40, "chi2", True, candidates=1000, seed=4, draws=0)


def test_chi2_consider_term_at_0_1_um_is_the_plans_and_the_exact_one(reelax8, chi2_plan40):
    """σ_ρ = 0.1 µm, 40 designed poses, attachments held with their 0.1 mm. The held attachments cannot
    move the frame (data and attachments are the same in any frame, and the anchors' priors are equal),
    so the exact consider sensitivity lies in the complement U of the frame's motion T:
    S = −U (UᵀΛU)⁻¹ Uᵀ Λxc. As −P_x Λxc, rounding of P_x's frame–shape coupling times Λxc ~ 10¹⁶ gave
    the plan a consider σ of 33 mm for a1.x (0.26 mm exact) and calibrate 9.2 mm beside the plan's
    35 mm (σ 0.23–0.27 of the plan's). consider.frame_projection: the plan is the exact form, and
    calibrate is the plan."""
    from factorgraph_cal.design import optimal as design
    from factorgraph_cal.uncertainty.consider import frame_curvature, frame_tangent

    plan, truth = chi2_plan40, scaled_noise(reelax8, 0.001)
    problem = design_problem(truth, "chi2", True)
    d = design.Designer(
        problem,
        design.information_factors(problem, plan.positions, plan.rotations),
        held=design.held_factors(problem, plan.positions, plan.rotations),
    )
    M, Mc = d.start + np.einsum("krp,krq->pq", d.G, d.G), np.einsum("krp,krc->pc", d.G, d.Gc)
    C = d.embed(M)
    T = np.zeros((len(M), 6))
    T[: 3 * truth.m] = frame_tangent(problem)[0]
    U = np.linalg.svd(np.eye(len(M)) - T @ np.linalg.pinv(T))[0][:, : len(M) - 6]
    exact = -U @ np.linalg.solve(U.T @ M @ U, U.T @ Mc) * d.held_sigmas
    exact = C + exact @ exact.T
    exact = exact + frame_curvature(problem, exact)
    np.testing.assert_allclose(np.sqrt(np.diag(d.consider(C, Mc))), np.sqrt(np.diag(exact)), rtol=1e-4)
    assert np.sqrt(exact[0, 0] - C[0, 0]) < 1e-3  # the consider σ of a1.x: 0.26 mm (33 mm before)

    rng = np.random.default_rng(5)
    nominal = truth.with_parameters(offsets=truth.offsets + rng.choice([-0.05, 0.05], truth.m))
    meas = measure(truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(len(plan.positions))])
    result = calibrate(nominal, meas, method="chi2", self_calibration=True, robust="none")
    predicted = np.sqrt(np.diag(predicted_covariance(problem, plan.positions, plan.rotations)))
    np.testing.assert_allclose(result.sigmas, predicted, rtol=0.01)


def test_python_driven_lm_with_pulleys_from_sub_um_encoders_gets_the_qr_pass(reelax8):
    """Pulleys make the graph per-configuration CustomFactors, which Python's LM loop drives
    (lm.py, backend "python"). χ² self-calibration at σ_ρ = 0.3 µm, 30 configurations: its Cholesky steps
    creep (200 iterations, unconverged, 2.7 s) as GTSAM's do; it had no QR pass. With a budget of 30 it
    stopped unconverged 0.36 above the optimum's error; the QR pass (lm.levenberg_marquardt's QR_FALLBACK)
    converges there in 8 more."""
    from dataclasses import replace

    from test_pulleys import with_pulleys

    robot = replace(reelax8, uncertainty=replace(reelax8.uncertainty, anchor=0.005, offset=0.01))
    truth = scaled_noise(with_pulleys(robot, 0.05), 0.003)
    data = simulate(truth, configs=30, validation=0, outliers=0, seed=2, tracker=False)
    nominal = data.nominal_robot.with_parameters(attachments=truth.attachments)
    result = calibrate(
        nominal, data.measurements, method="chi2", self_calibration=True, robust="none", max_iterations=30
    )
    stage = result.diagnostics.stages[-1]
    assert result.diagnostics.converged and stage.iterations > 30  # the QR pass ran, and converged
    assert stage.final_error < 28.89  # the optimum's 28.8885 (the Cholesky pass alone: 29.248)


def test_estimated_tracker_frame_from_sub_um_sensors(reelax8):
    """--tracker-frame estimate, ODR from tracker poses 5 mm and 2 mrad off the base frame, σ_ρ = 0.03 µm.
    Tied by three references, W is known to the tracker's accuracy and the base-frame σ are the plan's
    (design.predicted_covariance at the true poses, which knows no tracker frame) to 1 %. Tied by the
    anchors' priors, W's rotation is uncertain to ~3 mrad and the base-frame anchors W a_i carry its
    second-order term (consider.frame_curvature in tracker_frame.to_base_frame): without it the error
    was ~40 times its covariance (NEES/dim 39.7 on one seed), now consistent over three (pooled, two-sided).
    The joint covariance of [W, parameters] is the Jacobi-scaled inverse of their information
    (covariance.parameter_covariance)."""
    from dataclasses import replace

    references = {
        "R1": np.array([-2.0, -1.5, 0.0]),
        "R2": np.array([2.0, -1.5, 0.0]),
        "R3": np.array([0.0, 1.5, 0.0]),
    }
    robot = scaled_noise(replace(reelax8, references=references), 0.0003)
    robot = replace(
        robot, uncertainty=replace(robot.uncertainty, tracker_point=robot.uncertainty.tracker_position)
    )
    nees = []
    for seed in range(3):
        data = simulate(
            robot,
            configs=30,
            validation=0,
            outliers=0,
            seed=seed,
            frame_offset=(0.005, 0.002),
            workspace=(0.5, 0.5, 0.5),
            rotation_deg=10.0,
        )
        truth = data.true_robot
        if seed == 0:
            tied = calibrate(
                data.nominal_robot,
                data.measurements,
                robust="none",
                tracker_frame="estimate",
                references=data.references,
            )
            predicted = np.sqrt(
                np.diag(
                    predicted_covariance(
                        design_problem(truth, "odr", False), data.true_positions, data.true_rotations
                    )
                )
            )
            np.testing.assert_allclose(tied.sigmas, predicted, rtol=0.01)
        result = calibrate(data.nominal_robot, data.measurements, robust="none", tracker_frame="estimate")
        nees.append(coverage(result, truth, ("anchors", "offsets")))
    assert_covers(nees)

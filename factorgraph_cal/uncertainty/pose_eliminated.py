"""The parameters' covariance from the pose-eliminated information in numpy (issue 13 §1).

gtsam.Marginals on the graph with its poses eliminated (graph.parameter_covariance) linearises every
factor, eliminates the N poses and inverts what is left: at 2,000 configurations a fifth of what LM
itself costs, on top of which the consider covariance (consider.py) computes the same
pose-eliminated information again in numpy, for its cross terms Λxc. Here both come from one numpy
computation, vectorised over configurations: per configuration k with whitened cable Jacobians
J_θ (parameters, user signs) and J_p (its pose, Pose3 tangent [ω, v]),

    Λ = Σ_k J_θᵀ (W − W J_p (J_pᵀ W J_p + Λ_k)⁻¹ J_pᵀ W) J_θ + the parameter factors' information,

Λ_k = H_kᵀ Σ_T⁻¹ H_k the tracker pose prior's, with its exact Jacobian at the solution:
the prior's error is Logmap(T_m⁻¹ T), so H_k = Jr⁻¹(ξ_k), the inverse right Jacobian of SE(3) at
ξ_k = Logmap(T_m,k⁻¹ T_k). The χ² priors and the gauge's factors are GTSAM's own, linearised (a
few dozen small factors). P_x is Λxx⁻¹ on the free components in GTSAM's variables, the gauge's held
ones held exactly (rows 0), Jacobi-scaled (scaled_inverse), as graph.parameter_covariance returns it.

information.pose_information takes H_k = I by default, exact only at the tracker pose (O(|ξ|) ~ 10⁻⁴ relative
at a solution). Its Λxc is kept as it is, computed here from the same pose and cable Jacobians
with that H_k, so the consider covariance is what consider.consider_covariance gives (to rounding):
with 1 mm attachments held, using the exact H_k in Λxc too would move σ by ~4·10⁻⁵ relative and
small cross-covariances by up to 5 %, and the incremental session (consider.py's Λxc) would then
differ from the batch. Whether Λxc should use the exact H_k is consider.py's question.

Where it applies (``applies``): a least-squares graph exactly as build_graph made it (no robust
kernel, no factor added after), cable factors eq 1's or the cable-model factor's (pulleys,
elastic cables, estimated radii and stiffness), no tracker target points (their information is
consider.target_information's, not covered here) and no estimated tracker frame. Elsewhere,
whenever Λ is not clearly positive definite (the unidentifiable cases, which Marginals detects and
pipeline.covariance explains), and when the first configuration's numpy information is not GTSAM's
linearisation of its own factors (agrees_with_gtsam: a cable model consider.py's Jacobians do not
follow), Marginals is used as before. tests/test_pose_eliminated.py holds the two equal to 1e-9
for every method variant, with pulleys and elastic cables.
"""
from __future__ import annotations

import gtsam
import numpy as np

from . import consider
from . import information as pose_elimination
from ..graph.factor_graph import Problem, free_information_inverse, parameter_factor_information, pose_key, robot_from_values, parameter_covariance
from ..model.robot import Robot, reused_directions, skew

SERIES_RADIUS = 0.5
"""|ξ| (tracker pose to estimated pose, rad and m) up to which Jr⁻¹'s Bernoulli series, cut after
ad⁸, is exact to double precision (the next term is |ξ|¹⁰/4.8·10⁹ relative): beyond, Marginals."""
SERIES_NEGLIGIBLE = 1e-17
"""A term of Jr⁻¹'s series whose norm bound is below this (relative to I, a tenth of double precision's
ε) is left out: it could not change the sum beyond rounding."""
CHECK_TOLERANCE = 1e-7
"""Largest difference, relative to the largest entry, between the numpy and GTSAM's information of one
configuration (agrees_with_gtsam): rounding is ~1e-12; a Jacobian not the factors' is far above."""


def se3_log(Rm, tm, R, t) -> np.ndarray:
    """ξ_k = Logmap(T_m,k⁻¹ T_k) = [ω, v] of every pair of poses, shape (K, 6) (GTSAM's Pose3 Logmap:
    ω the rotation vector of R_mᵀ R, v = J_l(ω)⁻¹ R_mᵀ (t − t_m))."""
    from ..model.rotations import matrix_to_rotvec

    Rmt = np.swapaxes(Rm, 1, 2)
    Rd = Rmt @ R
    td = (Rmt @ (t - tm)[:, :, None])[:, :, 0]  # R_mᵀ (t − t_m); batched matmuls, not einsum (a fifth of its time at 500)
    w = matrix_to_rotvec(Rd)
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    W = skew(w)
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    c = np.where(small, 1 / 12 + theta**2 / 720, 1 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(th)))
    Jl_inv = np.eye(3) - 0.5 * W + c * (W @ W)
    return np.concatenate([w, (Jl_inv @ td[:, :, None])[:, :, 0]], axis=1)


def right_jacobian_inverse(xi) -> np.ndarray:
    """Jr⁻¹(ξ) of SE(3), shape (K, 6, 6): GTSAM's Pose3.LogmapDerivative, as its Bernoulli series
    I + ad/2 + ad²/12 − ad⁴/720 + ad⁶/30240 − ad⁸/1209600 in ad_ξ = [[ω×, 0], [v×, ω×]] (valid for
    |ξ| ≤ SERIES_RADIUS)."""
    xi = np.atleast_2d(xi)
    ad = np.zeros((len(xi), 6, 6))
    w, v = skew(xi[:, :3]), skew(xi[:, 3:])
    ad[:, :3, :3] = ad[:, 3:, 3:] = w
    ad[:, 3:, :3] = v
    ad2 = ad @ ad
    # ‖ad^n‖ ≤ r^n (r the largest Frobenius norm): a term below SERIES_NEGLIGIBLE of I is left out, as
    # all but I + ad/2 + ad²/12 (+ ad⁴/720) are at a solution (|ξ| ~ 10⁻⁴): the same to rounding, 2–3 products fewer
    r = float(np.sqrt((ad * ad).sum(axis=(1, 2)).max())) if len(xi) else 0.0
    out = np.eye(6) + ad / 2 + ad2 / 12
    if r**4 / 720 > SERIES_NEGLIGIBLE:
        ad4 = ad2 @ ad2
        out = out - ad4 / 720
        if r**6 / 30240 > SERIES_NEGLIGIBLE:
            out = out + (ad4 @ ad2) / 30240
            if r**8 / 1209600 > SERIES_NEGLIGIBLE:
                out = out - (ad4 @ ad4) / 1209600
    return out


def applies(problem: Problem, cg) -> bool:
    """The numpy covariance computes what Marginals would on ``cg`` (module docstring)."""
    return (getattr(cg, "built_size", None) == cg.graph.size() and cg.kernel is None and not problem.uses_targets
            and not problem.estimate_frame and not problem.estimate_targets)


def tracker_information(problem: Problem, P, R) -> np.ndarray | None:
    """H_kᵀ Σ_T⁻¹ H_k of each configuration with a tracker pose (rows: those configurations), shape
    (K', 6, 6), H_k = Jr⁻¹(Logmap(T_m,k⁻¹ T_k)); None without tracker priors; raises ValueError when
    a pose is too far from its tracker pose for the series (SERIES_RADIUS)."""
    if problem.self_calibration or problem.poses_fixed:
        return None
    meas, u = problem.measurements, problem.robot.uncertainty
    has = ~np.isnan(meas.tracker_positions[:, 0])
    xi = se3_log(meas.tracker_rotations[has], meas.tracker_positions[has], R[has], P[has])
    if len(xi) and np.abs(xi).max() > SERIES_RADIUS:
        raise ValueError("a pose is far from its tracker pose")
    H = right_jacobian_inverse(xi) / np.r_[[u.tracker_rotation] * 3, [u.tracker_position] * 3][:, None]
    return np.swapaxes(H, 1, 2) @ H


def information(problem: Problem, robot: Robot, P, R, rows, columns, tracker=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Λ over the CableParameters ``rows`` with the tracker prior's exact information ``tracker``
    (tracker_information): what Marginals inverts; Λ between ``rows`` and ``columns`` with the prior's
    information at the tracker pose: consider's Λxc; the first configuration's term of the first
    alone, for agrees_with_gtsam), names order of the groups in turn, user signs.
    information.py's W̃_k and block assembly; one pose Jacobian, one stacked Cholesky and one cable
    Jacobian for both (the two W̃_k differ only in A_k's tracker term; without ``columns``, Λxc is
    empty and only the exact one is computed)."""
    m = robot.m
    with reused_directions():  # ∂f/∂B once for the pose Jacobian, ∂f/∂a and ∂f/∂b
        if tracker is None or not columns:
            exact = at_tracker = pose_elimination.residual_information(problem, robot, P, R, tracker)
        else:
            exact, at_tracker = pose_elimination.residual_informations(problem, robot, P, R, [tracker, None])
        J = pose_elimination.cable_jacobian(problem, robot, P, R, list(rows) + list(columns))  # (K, m, dr + dc)
    dr = sum(p.group.dim for p in rows)
    r = pose_elimination.names_index(rows, m, robot).ravel()
    c = pose_elimination.names_index(columns, m, robot).ravel() if columns else np.zeros(0, int)
    Jr = J[..., :dr]
    return (pose_elimination.cable_blocks(exact, Jr, Jr, r, r), pose_elimination.cable_blocks(at_tracker, Jr, J[..., dr:], r, c),
            pose_elimination.cable_blocks(exact[:1], Jr[:1], Jr[:1], r, r))


def agrees_with_gtsam(problem: Problem, values: gtsam.Values, robot: Robot, rows, P, R, first=None) -> bool:
    """The numpy information of the first configuration (``first``: information's third term, computed
    with the others; None: computed here) equals, to CHECK_TOLERANCE, GTSAM's linearisation of that
    configuration's own factors (graph.configuration_factors) with its pose eliminated: a guard, so
    that a cable model whose factors consider.py's Jacobians do not follow is left to Marginals rather
    than given a wrong covariance. GTSAM's side, one configuration: about 0.2 ms."""
    from dataclasses import replace

    from ..graph.factor_graph import configuration_factors

    one = replace(problem, measurements=problem.measurements.subset([0]))
    L = information(one, robot, P[:1], R[:1], rows, [], tracker_information(one, P[:1], R[:1]))[0] if first is None else first
    graph = gtsam.NonlinearFactorGraph()
    for factor, _ in configuration_factors(one, 0, 0):
        graph.add(factor)
    lin = graph.linearize(values)
    if not problem.poses_fixed:
        lin = lin.eliminatePartialSequential(gtsam.Ordering([pose_key(0)]))[1]
    H = lin.hessian(gtsam.Ordering(problem.layout.keys))[0]
    if H.shape != L.shape:  # a parameter in no factor of the configuration: not the model this module knows
        return False
    H = problem.layout.information_to_user(H)
    return bool(np.abs(H - L).max() <= CHECK_TOLERANCE * np.abs(H).max())


def eliminated_information(problem: Problem, cg, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray] | None:
    """(Λ over the parameter keys in GTSAM's variables: the data's information with every pose
    eliminated and the parameter factors' (χ² priors, priors of radii and stiffness, the gauge), what
    Marginals inverts; consider's Λxc, estimated × held parameters, user signs) at the solution
    ``values``, or None where Marginals must decide (``applies`` false, a pose too far from its
    tracker pose, the first configuration's information not GTSAM's)."""
    if not applies(problem, cg):
        return None
    layout = problem.layout
    P, R = consider.solution_poses(problem, values)
    try:
        tracker = tracker_information(problem, P, R)
    except ValueError:
        return None
    rows = [consider.CABLE_PARAMETERS[g.name] for g in layout.groups]
    robot = robot_from_values(problem, values)
    Lxx, Lxc, first = information(problem, robot, P, R, rows, [h.parameter for h in consider.held_groups(problem)], tracker)
    if not agrees_with_gtsam(problem, values, robot, rows, P, R, first):
        return None
    return layout.information_to_stored(Lxx) + parameter_factor_information(problem, cg, values), Lxc


def covariance(problem: Problem, cg, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(P_x over the parameter keys in GTSAM's variables, as graph.parameter_covariance returns it;
    consider's Λxc, estimated × held parameters, user signs: consider_covariance's; Λ, whose free
    block P_x inverts: eliminated_information's, for the identifiability, identifiability.analyse_eliminated)
    at the solution ``values``, or None where Marginals must decide (eliminated_information None, Λ
    not clearly positive definite)."""
    out = eliminated_information(problem, cg, values)
    if out is None:
        return None
    inverse = free_information_inverse(problem, out[0])  # the gauge's held components held exactly, as the plan has them
    return None if inverse is None else (inverse, out[1], out[0])


def consider_covariance(problem: Problem, cg, values: gtsam.Values, covariance: np.ndarray):
    """consider.consider_covariance at the solution ``values`` (no tracker frame), its Λxc the one
    computed with ``cg``'s covariance at ``values`` (cg.information_at) rather than computed again;
    without it, consider.consider_covariance itself (consider.considered_covariance either way)."""
    Lxc = cg.information_at(values)
    held = consider.held_groups(problem)
    if Lxc is None or not held:
        return consider.consider_covariance(problem, values, covariance)
    return consider.considered_covariance(problem, covariance, Lxc, held, anchors=robot_from_values(problem, values).anchors)


def solution_covariance(cg, problem: Problem, values: gtsam.Values) -> np.ndarray:
    """The parameters' covariance at the solution ``values`` of the graph ``cg``, computed once per solution.

    The cache is keyed by the identity of ``values`` (``is``), not its contents: comparing two
    Values costs as much as the covariance, and a solution's Values object is never modified
    after the solve that returned it (every solve returns a new one). Pass the same object to
    reuse the covariance (the innovation test and the final covariance of one solution do);
    a Values modified in place would be served a stale covariance."""
    if cg._covariance is None or cg._covariance[0] is not values:
        fast = covariance(problem, cg, values)  # the same matrix from the numpy information, where it applies
        cg.information, cg.eliminated_information = (None, None) if fast is None else fast[1:]
        if fast is not None:
            cg._covariance = (values, fast[0])
            return fast[0]
        graph = cg.graph
        if cg.batch is not None:
            from ..graph.lm import BatchedGraph

            graph = BatchedGraph(cg.graph, cg.batch)  # the same linearisation, vectorised
        cg._covariance = (values, parameter_covariance(problem, graph, values))
    return cg._covariance[1]

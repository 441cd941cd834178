"""The information of the data on the shared parameters, with every configuration's pose eliminated.

A configuration k measures its m cable lengths (eq 1) and, with a tracker, its pose and the tracker
targets it sees. Its pose ξ_k (Pose3 tangent [ω, v]) is a variable of that configuration alone, so it
is eliminated: the Schur complement of the identifiability analysis (§3.1.4) leaves, on the
parameters θ of the cable residuals,

    Λ = Σ_k J_θᵀ W̃_k J_θ,      W̃_k = W_k − W_k J_p (J_pᵀ W_k J_p + Λ_k)⁻¹ J_pᵀ W_k,          (1)

with J_θ the residuals' Jacobians on the parameters (consider.CABLE_PARAMETERS, user signs), J_p their
pose Jacobians (robot.jacobian_pose3), W_k = diag(σ_{k,i}⁻²) the weights the factors give them
(consider.cable_sigmas: σ_ρ, or for elastic cables the encoder and tension noise propagated), and
Λ_k the information on ξ_k from the configuration's other data:

- ODR and χ² with a tracker (§3.1.2, §3.1.3): the tracker pose prior diag(σ_rot⁻² I₃, σ_pos⁻² I₃),
  where the configuration has a tracker pose (every pose of a design);
- the tracker targets it saw: Σ_j J_jᵀ J_j / σ_t² (target_point_information);
- self-calibration (§3.2.2): nothing, so W̃_k has rank m − 6;
- WLS with tracker poses (§3.1.1) holds the pose and weighs the residuals with
  Σ_F = W_k⁻¹ + J_M Σ_M J_Mᵀ. By Woodbury Σ_F⁻¹ is (1) with Λ_k = Σ_M⁻¹ and J_p = J_M, the nominal
  robot's Jacobian (the factors' noise model is computed once, on it): one formula for every method.

χ² priors and the gauge are not in Λ (P_x and the designer add them). Pulleys and elasticity enter
through the Jacobians and σ the factors have (J_θ, J_p with the cable leaving its pulley, the
stretch factor on ∂e/∂Δl, each cable's propagated σ, the catenary's sag gradient in the pose
Jacobian). test_consider holds Λ to GTSAM's
parameter_information (1e-9) for every method, with pulleys, elastic cables and target points;
test_plan holds the design's factors to it too. Users: consider.py (Λxx and Λxc of the consider
covariance) and design.py (the per-pose factors G_k, G_kᵀ G_k = J_kᵀ W̃_k J_k, of the greedy selection).
"""

from __future__ import annotations

import numpy as np

from ..graph.factor_graph import Problem, elastic_sigmas
from ..model.robot import Robot, jacobian_pose3, model_directions, skew


def residual_sigmas(problem: Problem, K: int) -> np.ndarray:
    """σ_{k,i} of every configuration's cable residuals as the factors weigh them, shape (K, m)
    (consider.cable_sigmas, where each cable model states its own)."""

    return cable_sigmas(problem, K)


def target_point_jacobian(robot: Robot, R) -> np.ndarray:
    """∂(T p_j)/∂ξ = R(−[p_j]× ω + v) of every target j at every pose (Pose3 tangent [ω, v], right
    perturbation), shape (K, J, 3, 6); p_j from ``robot`` (the estimate where targets are estimated)."""
    p = np.asarray(robot.targets, float)
    R = np.reshape(R, (-1, 3, 3))
    rot = -np.einsum("kab,jbc->kjac", R, skew(p))
    return np.concatenate([rot, np.broadcast_to(R[:, None], (len(R), len(p), 3, 3))], axis=-1)


def target_point_information(robot: Robot, seen: np.ndarray, R) -> np.ndarray:
    """Σ_j seen J_jᵀ J_j / σ_t², the information on each pose of its seen tracker targets, shape (K, 6, 6),
    J_j = target_point_jacobian."""
    J = target_point_jacobian(robot, R) * seen[:, :, None, None]
    return np.einsum("kjai,kjaq->kiq", J, J) / robot.uncertainty.tracker_point**2


def pose_information(problem: Problem, robot: Robot, P, R) -> tuple[np.ndarray, np.ndarray]:
    """(J_p/σ, A_k): the whitened pose Jacobians of configuration k's cable residuals, shape (K, m, 6),
    and A_k = J_pᵀ W_k J_p + Λ_k, the information on its pose from all its data (module docstring, (1)),
    shape (K, 6, 6). WLS with tracker poses: J_M of the nominal robot and Λ_k = Σ_M⁻¹ (Woodbury)."""
    u = problem.robot.uncertainty
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    if (
        problem.poses_fixed
    ):  # Σ_F's J_M: the nominal robot's straight cables, as the factors' noise model (graph.wls_covariance)
        Jp = jacobian_pose3(problem.robot, P, R)
    else:  # the catenary's sag gradient on top of the cable direction (robot.model_directions)
        Jp = jacobian_pose3(robot, P, R, model_directions(robot, P, R, problem.sag_tensions))
    Jp = Jp / residual_sigmas(problem, len(P))[..., None]
    # Σ_i J_p[i]ᵀ J_p[i] per configuration. einsum, not the batched matmul: the other rounding tips
    # test_plan's µm-encoder χ² self-calibration (cond ~1e13) into 'rank 31 for 32'
    A = np.einsum("kmi,kmj->kij", Jp, Jp)
    if (
        not problem.self_calibration
    ):  # a tracker pose prior where there is a tracker pose (every pose of a design: no measurements)
        has = (
            slice(None)
            if problem.measurements is None
            else ~np.isnan(problem.measurements.tracker_positions[:, 0])
        )
        A[has] += np.diag([u.tracker_rotation**-2] * 3 + [u.tracker_position**-2] * 3)
    if problem.measurements is not None and problem.uses_targets:
        A += target_point_information(robot, problem.measurements.seen_targets, R)
    return Jp, A


def whitened_residual_information(problem: Problem, robot: Robot, P, R) -> tuple[np.ndarray, np.ndarray]:
    """(σ W̃_k σ, σ): W̃_k of (1) for the whitened residuals, I − J̃_p A_k⁻¹ J̃_pᵀ, shape (K, m, m),
    and the residuals' σ (residual_sigmas), shape (K, m)."""
    Jp, A = pose_information(problem, robot, P, R)
    K, m = Jp.shape[:2]
    return np.eye(m) - projected_inverse(A, np.swapaxes(Jp, 1, 2)), residual_sigmas(problem, K)


def projected_inverse(A, B) -> np.ndarray:
    """Bᵀ A⁻¹ B for a stack of symmetric positive definite A (K, n, n) and B (K, n, p): Cholesky
    A = L Lᵀ, Y = L⁻¹ B, Bᵀ A⁻¹ B = Yᵀ Y, computed column by column for the whole stack at once
    (numpy's batched solve calls LAPACK once per 6 × 6 matrix; tested against numpy.linalg.solve)."""
    K, n, _ = np.shape(A)
    a = np.ascontiguousarray(np.transpose(A, (1, 2, 0)))  # (n, n, K): each step acts on contiguous rows of K
    y = np.array(np.transpose(B, (1, 2, 0)), float)  # (n, p, K), becomes L⁻¹ B in place
    L = np.zeros_like(a)
    for j in range(n):
        d = np.sqrt(a[j, j] - (L[j, :j] ** 2).sum(0))
        L[j, j] = d
        if j + 1 < n:
            L[j + 1 :, j] = (a[j + 1 :, j] - (L[j + 1 :, :j] * L[j, :j]).sum(1)) / d
        y[j] = (y[j] - (L[j, :j, None] * y[:j]).sum(0)) / d
    Y = np.transpose(y, (2, 0, 1))  # (K, n, p)
    return np.swapaxes(Y, 1, 2) @ Y


def residual_information(problem: Problem, robot: Robot, P, R) -> np.ndarray:
    """W̃_k of (1), the information of configuration k's m cable residuals on the parameters with its
    pose eliminated, shape (K, m, m): Σ_F⁻¹ where WLS holds the tracker poses."""
    W, s = whitened_residual_information(problem, robot, P, R)
    return W / (s[:, :, None] * s[:, None, :])


def residual_square_root(problem: Problem, robot: Robot, P, R) -> tuple[np.ndarray, np.ndarray]:
    """(L̃_k, σ): σ W̃_k σ = L̃_k L̃_kᵀ for the whitened residuals (whitened_residual_information), shape
    (K, m, r), r = m − 6 in self-calibration (the pose takes 6 of the m residuals' information), else
    m, from its eigenvectors; and the residuals' σ (K, m). So W̃_k = (L̃_k/σ)(L̃_k/σ)ᵀ."""
    W, s = whitened_residual_information(problem, robot, P, R)
    lam, V = np.linalg.eigh(0.5 * (W + np.swapaxes(W, 1, 2)))
    r = W.shape[1] - 6 if problem.self_calibration else W.shape[1]
    return V[:, :, -r:] * np.sqrt(np.clip(lam[:, None, -r:], 0, None)), s


def names_index(parameters, m: int, robot: Robot | None = None) -> np.ndarray:
    """Per (cable i, component a of the groups' stacked per-cable columns): its index in names order
    (group after group, cable-major), shape (m, Σ dim). With ``robot``'s shared points (Robot.sharing)
    a cable's columns are its owner's: one variable, the names of the distinct points only."""
    shared = dict(robot.sharing) if robot is not None else {}
    out, start = [], 0
    for p in parameters:
        d = p.group.dim
        of = shared.get(p.group.name)
        if of is None:
            out.append(start + d * np.arange(m)[:, None] + np.arange(d))
            start += m * d
        else:
            of = np.asarray(of)
            distinct = np.flatnonzero(of == np.arange(m))
            out.append(start + d * np.searchsorted(distinct, of)[:, None] + np.arange(d))
            start += len(distinct) * d
    return np.concatenate(out, axis=1)


def _placed(full: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``full`` (len r × len c) summed into the names indices r × c (a shared point's cables add up)."""
    nr, nc = (int(x.max()) + 1 if len(x) else 0 for x in (r, c))
    if len(np.unique(r)) == len(r) == nr and len(np.unique(c)) == len(c) == nc:
        out = np.empty((nr, nc))
        out[np.ix_(r, c)] = full
        return out
    Tr, Tc = np.zeros((len(r), nr)), np.zeros((len(c), nc))
    Tr[np.arange(len(r)), r] = 1.0
    Tc[np.arange(len(c)), c] = 1.0
    return Tr.T @ full @ Tc


def cable_jacobian(problem: Problem, robot: Robot, P, R, parameters) -> np.ndarray:
    """Per configuration and cable, ∂f_{k,i}/∂(cable i's parameters of each group of ``parameters``
    (consider.CableParameter)), the groups' columns side by side, shape (K, m, Σ dim): f_{k,i} depends
    on cable i's parameters only."""
    return np.concatenate([p.jacobian(problem, robot, P, R) for p in parameters], axis=-1)


def parameter_jacobian(problem: Problem, robot: Robot, P, R, parameters) -> np.ndarray:
    """J_θ of (1): ∂f_k/∂(the parameters of ``parameters``, names order), shape (K, m, Σ m dim);
    cable i's row holds its own columns only (cable_jacobian)."""
    m = robot.m
    Jc = cable_jacobian(problem, robot, P, R, parameters)
    index = names_index(parameters, m, robot)  # (m, Σ dim)
    J = np.zeros((len(Jc), m, int(index.max()) + 1))
    J[:, np.arange(m)[:, None], index] = Jc
    return J


def square_root_information(problem: Problem, robot: Robot, P, R, parameters) -> np.ndarray:
    """G_k = L̃_kᵀ J_θ/σ, configuration k's information on the parameters of ``parameters`` (names
    order) in square-root form, G_kᵀ G_k = J_θᵀ W̃_k J_θ (1), shape (K, r, Σ m dim) (residual_square_root)."""
    L, s = residual_square_root(problem, robot, P, R)
    return np.swapaxes(L, 1, 2) @ (parameter_jacobian(problem, robot, P, R, parameters) / s[:, :, None])


def information(problem: Problem, robot: Robot, P, R, rows, columns=None) -> np.ndarray:
    """Λ = Σ_k J_rowsᵀ W̃_k J_columns (1), the information of the cable factors with the poses eliminated,
    between the groups of ``rows`` and of ``columns`` (CableParameters; default: ``rows``), names
    order, user signs; no χ² priors, no gauge. At the poses (P, R) of problem.measurements, with the
    parameters of ``robot``. Block (i, j) of cables i, j is Σ_k J_r[k, i]ᵀ W̃_k[i, j] J_c[k, j]: one
    batched matrix product over the cables, O(K m² dim²)."""
    columns = rows if columns is None else columns
    W = residual_information(problem, robot, P, R)  # (K, m, m)
    Jr = cable_jacobian(problem, robot, P, R, rows)  # (K, m, dr)
    Jc = Jr if columns is rows else cable_jacobian(problem, robot, P, R, columns)  # (K, m, dc)
    return cable_blocks(
        W, Jr, Jc, names_index(rows, robot.m, robot).ravel(), names_index(columns, robot.m, robot).ravel()
    )


def cable_blocks(W: np.ndarray, Jr: np.ndarray, Jc: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Σ_k J_rᵀ W̃_k J_c from per-cable Jacobians Jr (K, m, dr), Jc (K, m, dc) (cable_jacobian) and W̃
    (K, m, m): block (i, a) × (j, b) of cables i, j is Σ_k J_r[k, i, a] W̃_k[i, j] J_c[k, j, b], placed at
    the names indices r (m dr) × c (m dc); one batched matrix product over the cables."""
    K, m, dr = Jr.shape
    dc = Jc.shape[-1]
    if not dc:
        return np.empty((int(r.max()) + 1 if len(r) else 0, 0))
    # [i, (j, b), k] = W̃_k[i, j] J_c[k, j, b], configurations last: the product's inner loop runs over K
    # (with the 1–4 components last it took twice as long), the same numbers as [i, k, (j, b)]
    X = (
        np.ascontiguousarray(W.transpose(1, 2, 0))[:, :, None, :]
        * np.ascontiguousarray(Jc.transpose(1, 2, 0))[None]
    )
    full = (Jr.transpose(1, 2, 0) @ X.reshape(m, m * dc, K).transpose(0, 2, 1)).reshape(
        m * dr, m * dc
    )  # [(i, a), (j, b)]
    return _placed(full, r, c)  # at the names indices; a shared point's cables summed


def target_information(problem: Problem, robot: Robot, P, R, columns) -> np.ndarray:
    """Λ between estimated tracker targets p_j (rows: names order, 3 per target) and the cable parameters
    of ``columns``, with the poses eliminated. No factor holds both, but a pose does: a seen target's
    reading T_k p_j − m_kj (∂/∂p_j = R_k, ∂/∂ξ = G_kj) and the cable residuals (∂/∂ξ = J_p, ∂/∂c = J_c)
    share ξ_k, so eliminating it leaves
        Λ_{p_j c} = −Σ_k seen_kj R_kᵀ G_kj A_k⁻¹ J_pᵀ W_k J_c / σ_t²
    (A_k, pose_information). Shape (3 J, Σ m dim of columns)."""
    u, m = problem.robot.uncertainty, robot.m
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    Jp, A = pose_information(problem, robot, P, R)
    Jc = (
        cable_jacobian(problem, robot, P, R, columns) / residual_sigmas(problem, len(P))[..., None]
    )  # (K, m, d), whitened
    K, d = Jc.shape[0], Jc.shape[-1]
    X = np.linalg.solve(
        A, np.einsum("kmi,kmb->kmib", Jp, Jc).reshape(K, m, 6, d).transpose(0, 2, 1, 3).reshape(K, 6, m * d)
    )  # A⁻¹ J_pᵀ J_c per cable's columns
    G = target_point_jacobian(robot, R) * problem.measurements.seen_targets[:, :, None, None]  # (K, J, 3, 6)
    RtG = np.einsum("kba,kjbi->kjai", R, G)  # R_kᵀ G_kj
    blocks = -np.einsum("kjai,kic->jac", RtG, X) / u.tracker_point**2  # [(j, a), (i, b)]
    c = names_index(columns, m, robot).ravel()
    return _placed(blocks.reshape(3 * robot.n_targets, m * d), np.arange(3 * robot.n_targets), c)


def cable_sigmas(problem: Problem, K: int) -> np.ndarray:
    """σ of each configuration's cable residuals, as the factors weigh them, shape (K, m): σ_ρ, or for
    elastic cables graph.elastic_sigmas (the tension noise propagated, nominal Δl and EA)."""
    robot = problem.robot
    if problem.measurements is not None and problem.elastic:
        return elastic_sigmas(
            robot, problem.measurements.rho, problem.measurements.tensions, problem.sag_chords
        )
    return np.full((K, robot.m), robot.uncertainty.cable_length)

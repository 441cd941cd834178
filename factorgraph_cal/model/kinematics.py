"""Forward kinematics (§2.1.3): FK_LS for m > 6 cables and FK_NR on a 6-cable subset.

Both solve eq 1 for the pose given cable lengths L_i = ρ_i + Δl_i, batched over many
configurations at once, in the paper's coordinates X = [x, y, z, α v].

Eq 1 has several solutions (branches): on a suspended robot, the mirror of the platform through the
anchors' plane nearly fits the lengths too. A solution counts as physical when the platform lies below
the highest anchor and within the anchors' horizontal extent. FK restarts any configuration whose
first solution is not physical, or whose residual is inconsistent with σ_cable_length, from starts
that cover the workspace: a non-physical first solution gives way to the lowest residual among the
physical, wrench-feasible restarts that converged within RESTART_ITERATIONS (wrench-feasible under
the platform weight, when platform_mass is given); a physical one only to a restart whose residual
is consistent where its own is not. A configuration started from a given pose (a tracker pose, or the
previous estimate) whose first solution is physical is not restarted, consistent or not: the start is
the pose measured, so the branch it reached is the measured one, and an inconsistent residual there is
the model's (nominal parameters off by centimetres, as on the bundled data, where all 44 first
solutions are inconsistent and none of 27 restarts each was consistent either), which no other start mends.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from .robot import (
    ROTATION_VECTOR_JACOBIANS,
    Robot,
    attachment_points,
    cable_directions,
    cable_lengths,
    catenary_sag,
    is_wrench_feasible,
    jacobian_rotation_vector,
    model_sigmas,
)
from .rotations import matrix_to_quaternion, matrix_to_rotvec, rotvec_to_matrix

JACOBIANS = ("finite-differences",) + ROTATION_VECTOR_JACOBIANS
CONSISTENCY_TAIL = 1e-5  # a solution at the true pose fails the consistency test with this probability
EXACT_BOUND = 1e-6  # no redundant cable (6 used): consistent when Σ(r/σ)² is below this
RESTART_LEVELS = (0.25, 0.5, 0.75)  # restart grid per axis, as fractions of the start box
RESTART_ITERATIONS = 30  # a restart that has not converged by then is not a candidate


@cache
def consistency_bound(cables: int) -> float:
    """The bound on Σ_i (r_i/σ_cable_length)² at an FK solution from ``cables`` lengths: the
    1 − CONSISTENCY_TAIL quantile of χ² with cables − 6 degrees of freedom (6 pose unknowns)."""
    from scipy.stats import chi2

    dof = cables - 6
    if dof <= 0:
        return EXACT_BOUND
    return float(chi2.isf(CONSISTENCY_TAIL, dof))


@dataclass(frozen=True)
class FKResult:
    """Poses solved from cable lengths, one per configuration."""

    positions: np.ndarray
    """P, shape (N, 3), m."""
    rotations: np.ndarray
    """R, shape (N, 3, 3)."""
    residual_rms: np.ndarray
    """RMS over cables of L_i(pose) − (ρ_i + Δl_i) at the solution (m): the quality index of §2.1.3."""
    iterations: np.ndarray
    """Iterations used per configuration."""
    converged: np.ndarray
    """Per configuration: the step fell below the tolerance before the iteration limit."""
    consistent: np.ndarray | None = None
    """Per configuration: the residual is consistent with σ_cable_length, Σ_i (r_i/σ)² ≤
    consistency_bound(cables) (χ², cables − 6 dof, tail CONSISTENCY_TAIL); with tensions on elastic
    cables and a stated tension noise σ_i is each cable's with it propagated (cable_sigmas_at), and
    FK is the least squares weighted by them (``weighted``) wherever the unweighted one does not
    already prove the configuration inconsistent. Converged but not
    consistent: "to an inconsistent residual" (see ``inconsistent`` and ``summary``)."""
    physical: np.ndarray | None = None
    """Per configuration: the platform is below the highest anchor and within the anchors' horizontal
    extent; where a restart replaced the first solution, also wrench-feasible under the platform weight."""
    restarted: np.ndarray | None = None
    """Per configuration: the first solution was not physical, or not consistent from the home position
    (from a given pose a physical solution is kept), so FK compared solutions from starts covering the
    workspace."""

    @property
    def inconsistent(self) -> np.ndarray:
        """Converged, but to a residual inconsistent with σ_cable_length (counted apart)."""
        return self.converged & ~self.consistent

    def summary(self) -> str:
        """One line for the user: how many converged, and of those how many to a consistent and to an
        inconsistent residual (the largest RMS residual among those), then how many did not converge,
        e.g. "converged 44/44: 40 to a consistent residual, 4 to an inconsistent one of up to 3.2 mm RMS"."""
        n, converged, bad = len(self.converged), int(self.converged.sum()), self.inconsistent
        text = f"converged {converged}/{n}"
        if bad.any():
            text += (
                f": {converged - int(bad.sum())} to a consistent residual, {int(bad.sum())} to an"
                f" inconsistent one of up to {self.residual_rms[bad].max() * 1e3:.3f} mm RMS"
            )
        elif converged:
            text += ", all to a consistent residual"
        if converged < n:
            text += f"; {n - converged} did not converge"
        return text

    @property
    def quaternions(self) -> np.ndarray:
        """Scalar-first unit quaternions (qw, qx, qy, qz), shape (N, 4)."""
        return matrix_to_quaternion(self.rotations)


def _lengths_from_x(robot: Robot, X: np.ndarray, cables) -> np.ndarray:
    R = rotvec_to_matrix(X[:, 3:])
    return cable_lengths(robot, X[:, :3], R).reshape(len(X), -1)[:, cables]


def _jacobian(
    robot: Robot, X: np.ndarray, cables, kind: str, step: float = 1e-6, directions=None
) -> np.ndarray:
    if kind == "finite-differences":
        J = np.empty((len(X), len(cables), 6))
        for k in range(6):
            dX = np.zeros(6)
            dX[k] = step
            J[:, :, k] = (_lengths_from_x(robot, X + dX, cables) - _lengths_from_x(robot, X - dX, cables)) / (
                2 * step
            )
        return J
    return jacobian_rotation_vector(robot, X[:, :3], X[:, 3:], kind, directions).reshape(len(X), robot.m, 6)[
        :, cables
    ]


def restart_positions(robot: Robot) -> np.ndarray:
    """Starts covering the workspace, shape (27, 3): a 3×3×3 grid over the [workspace] box, or
    without one over the anchors' horizontal extent and, vertically, from the highest anchor down by
    the larger horizontal extent (or to the lowest anchor, if lower): below a suspended robot's anchors."""
    if robot.workspace is not None:
        low, high = robot.workspace.min, robot.workspace.max
    else:
        low, high = robot.anchors.min(axis=0).copy(), robot.anchors.max(axis=0).copy()
        low[2] = min(low[2], high[2] - (high[:2] - low[:2]).max())
    f = np.array(np.meshgrid(RESTART_LEVELS, RESTART_LEVELS, RESTART_LEVELS, indexing="ij")).reshape(3, -1).T
    return low + f * (high - low)


def physical_position(robot: Robot, P) -> np.ndarray:
    """Per position (N, 3): below the highest anchor and within the anchors' horizontal extent."""
    P = np.atleast_2d(P)
    low, high = robot.anchors.min(axis=0), robot.anchors.max(axis=0)
    return (P[:, 2] <= high[2]) & np.all((P[:, :2] >= low[:2]) & (P[:, :2] <= high[:2]), axis=1)


def _initial_x(robot: Robot, n: int, initial) -> tuple[np.ndarray, np.ndarray]:
    """The starts, shape (n, 6), and per configuration whether it was given (else the home position)."""
    X = np.zeros((n, 6))
    X[:, :3] = robot.home_position()
    if initial is None:
        return X, np.zeros(n, bool)
    P, R = initial
    P = np.atleast_2d(np.asarray(P, float))
    R = np.reshape(np.asarray(R, float), (-1, 3, 3))
    given = np.isfinite(P).all(axis=1) & np.isfinite(R).all(
        axis=(1, 2)
    )  # NaN rows: no pose for that configuration
    if given.all():
        return np.hstack([P, matrix_to_rotvec(R)]), given
    X[given] = np.hstack([P[given], matrix_to_rotvec(R[given])]) if given.any() else X[given]
    return X, given


def _model_lengths_from_x(robot: Robot, X: np.ndarray, cables, tensions=None):
    """(L_i(X) of the cables, per row whether the cable model holds there, ∂L/∂B or None): with the
    catenary (robot.catenary and ``tensions``) L_i + c_i(X), False where a cable is slack at X (its c
    then 0), and robot.model_directions."""
    if tensions is None or not robot.catenary:
        return _lengths_from_x(robot, X, cables), np.ones(len(X), bool), None
    R = rotvec_to_matrix(X[:, 3:])
    sag = catenary_sag(robot, X[:, :3], R, tensions, strict=False)
    L = cable_lengths(robot, X[:, :3], R).reshape(len(X), -1) + sag.terms
    return (
        L[:, cables],
        sag.converged[:, cables].all(axis=1),
        cable_directions(robot, X[:, :3], R) + sag.gradient,
    )


def _lm(robot, target, X, jacobian, cables, max_iterations, tolerance, tensions=None, weights=None):
    """Levenberg–Marquardt on every row of X at once: (X, cost, iterations, converged). With the
    catenary (``tensions`` on a robot with stiffness and linear mass) the residual is the model's,
    L_i + c_i − target, and the Jacobian has ∂(L + c)/∂B (robot.model_directions); a row whose
    catenary fails where it ends is not converged. ``weights`` (N, cables): each residual's weight
    σ_ρ/σ_i (cost Σ (w r)²)."""
    w = 1.0 if weights is None else weights
    L, ok, g = _model_lengths_from_x(robot, X, cables, tensions)
    r = (L - target) * w
    cost = np.einsum("ni,ni->n", r, r)
    mu = np.full(len(X), 1e-6)
    iterations = np.zeros(len(X), int)
    active = np.ones(len(X), bool)
    for _ in range(max_iterations):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        J = _jacobian(robot, X[idx], cables, jacobian, directions=None if g is None else g[idx])
        if weights is not None:
            J = J * weights[idx, :, None]
        JtJ = np.einsum("nki,nkj->nij", J, J)
        Jtr = np.einsum("nki,nk->ni", J, r[idx])
        damped = JtJ + mu[idx, None, None] * np.eye(6) * (1 + np.einsum("nii->ni", JtJ)[:, :, None])
        step = -np.linalg.solve(damped, Jtr[..., None])[..., 0]
        X_new = X[idx] + step
        L_new, ok_new, g_new = _model_lengths_from_x(
            robot, X_new, cables, None if tensions is None else tensions[idx]
        )
        r_new = (L_new - target[idx]) * (1.0 if weights is None else weights[idx])
        cost_new = np.einsum("ni,ni->n", r_new, r_new)
        better = cost_new <= cost[idx]
        accept = idx[better]
        X[accept], r[accept], cost[accept], ok[accept] = (
            X_new[better],
            r_new[better],
            cost_new[better],
            ok_new[better],
        )
        if g is not None:
            g[accept] = g_new[better]
        mu[accept] = np.maximum(mu[accept] / 10, 1e-12)
        mu[idx[~better]] *= 10
        iterations[idx] += 1
        done = (np.linalg.norm(step, axis=1) < tolerance) | (mu[idx] > 1e8)
        active[idx[done]] = False
    return X, cost, iterations, ~active & ok


def weighted(robot: Robot, tensions) -> bool:
    """FK weighs each cable by its own σ: tensions on elastic cables with a stated tension noise."""
    return tensions is not None and robot.elastic and bool(robot.uncertainty.tension)


def cable_sigmas_at(robot: Robot, rho, tensions, X) -> np.ndarray:
    """σ of each cable's FK residual, shape (N, m): σ_cable_length, or with tensions on elastic cables
    the encoder and tension noise propagated (robot.model_sigmas;
    the catenary's over the chords at the poses X).
    """
    if tensions is None or not robot.elastic:
        return np.full(np.shape(rho), robot.uncertainty.cable_length)
    P, R = X[:, :3], rotvec_to_matrix(X[:, 3:])
    return model_sigmas(
        robot, rho, tensions, attachment_points(robot, P, R) - robot.anchors if robot.catenary else None
    )


def _choose_branches(
    robot,
    target,
    X,
    cost,
    iterations,
    converged,
    bad,
    bound,
    jacobian,
    cables,
    max_iterations,
    tolerance,
    tensions=None,
    weights=None,
):
    """For the configurations ``bad``, solve again from restart_positions. A first solution that is not
    physical is replaced by the lowest residual among the physical, wrench-feasible, converged restarts
    (wrench-feasible under the platform weight when platform_mass is given); a physical first
    solution only by a restart whose residual is consistent where the first one's is not (a better
    branch, not a rounding-level improvement). Updates X, cost, iterations and converged in place;
    returns per configuration False where no physical, wrench-feasible solution was found.

    With the catenary the restarts hold each configuration's sag terms at those of its first solution
    (they find the branch; c changes by ∂c/∂B ≈ c/L with the pose), and the chosen one is then solved
    with the full model from there."""
    starts = restart_positions(robot)
    idx = np.flatnonzero(bad)
    k = len(starts)
    Xs = np.zeros((len(idx) * k, 6))
    Xs[:, :3] = np.tile(starts, (len(idx), 1))
    sagging = tensions is not None and robot.catenary
    frozen = target[idx]
    if sagging:
        frozen = (
            frozen
            - _model_lengths_from_x(robot, X[idx], cables, tensions[idx])[0]
            + _lengths_from_x(robot, X[idx], cables)
        )
    Xr, cr, itr, cvr = _lm(
        robot,
        np.repeat(frozen, k, axis=0),
        Xs,
        jacobian,
        cables,
        min(max_iterations, RESTART_ITERATIONS),
        tolerance,
        weights=None if weights is None else np.repeat(weights[idx], k, axis=0),
    )
    found = np.ones(len(X), bool)
    polish = []
    for j, c in enumerate(idx):
        rows = j * k + np.arange(k)
        rows = rows[physical_position(robot, Xr[rows, :3]) & cvr[rows]]
        first_physical = physical_position(robot, X[c, :3])[0]
        if first_physical:
            rows = rows[cr[rows] <= bound] if cost[c] > bound else rows[:0]
        chosen = None
        for q in rows[np.argsort(cr[rows], kind="stable")]:
            if robot.platform_mass is None or is_wrench_feasible(
                robot, Xr[q, :3], rotvec_to_matrix(Xr[q, 3:])
            ):
                chosen = q
                break
        if chosen is None:
            found[c] = first_physical
            continue
        X[c], cost[c], iterations[c], converged[c] = (
            Xr[chosen],
            cr[chosen],
            iterations[c] + itr[chosen],
            cvr[chosen],
        )
        polish.append(c)
    if sagging and polish:
        X[polish], cost[polish], it, converged[polish] = _lm(
            robot,
            target[polish],
            X[polish],
            jacobian,
            cables,
            max_iterations,
            tolerance,
            tensions[polish],
            None if weights is None else weights[polish],
        )
        iterations[polish] += it
    return found


def _solve(robot, rho, initial, jacobian, cables, max_iterations, tolerance, tensions=None) -> FKResult:
    if jacobian not in JACOBIANS:
        raise ValueError(f"unknown Jacobian {jacobian!r}; choose one of {JACOBIANS}")
    rho = np.atleast_2d(np.asarray(rho, float))
    tensions = None if tensions is None else np.reshape(np.asarray(tensions, float), rho.shape)
    stretch = robot.stretch_factors(tensions)
    target = ((rho + robot.offsets) * stretch)[:, cables]  # elastic cables: the stretched lengths
    X, given = _initial_x(robot, len(rho), initial)
    X, cost, iterations, converged = _lm(
        robot, target, X, jacobian, cables, max_iterations, tolerance, tensions
    )
    bound = consistency_bound(len(cables)) * robot.uncertainty.cable_length**2
    weights = None
    if weighted(
        robot,
        tensions,
        # each cable by its own σ (the tension noise propagated; the
        # catenary's at the chords of this first solution)
    ):
        sigma = cable_sigmas_at(robot, rho, tensions, X)[:, cables]
        weights = robot.uncertainty.cable_length / sigma
        # Σ r² ≥ Σ r_unweighted² > bound · max σ²/σ_ρ² proves a configuration inconsistent under any weights:
        # it keeps its unweighted solution (a large residual, where the
        # weighted problem converges slowly) and its verdict
        maybe = cost <= consistency_bound(len(cables)) * (sigma**2).max(axis=1)
        weights[~maybe] = 1.0
        if maybe.any():
            X[maybe], cost[maybe], more, converged[maybe] = _lm(
                robot,
                target[maybe],
                X[maybe],
                jacobian,
                cables,
                max_iterations,
                tolerance,
                None if tensions is None else tensions[maybe],
                weights[maybe],
            )
            iterations[maybe] += more
    physical = physical_position(robot, X[:, :3])
    restarted = ~physical | (
        (cost > bound) & ~given
    )  # a physical solution from a given pose is kept (module docstring)
    if restarted.any():
        feasible = _choose_branches(
            robot,
            target,
            X,
            cost,
            iterations,
            converged,
            restarted,
            bound,
            jacobian,
            cables,
            max_iterations,
            tolerance,
            tensions,
            weights,
        )
        physical = physical_position(robot, X[:, :3]) & feasible
    R = rotvec_to_matrix(X[:, 3:])
    r = _model_lengths_from_x(robot, X, cables, tensions)[0] - target if weights is not None else None
    return FKResult(
        positions=X[:, :3].copy(),
        rotations=R,
        residual_rms=np.sqrt(cost / len(cables)) if r is None else np.sqrt((r**2).mean(axis=1)),
        iterations=iterations,
        converged=converged,
        consistent=cost <= bound,
        physical=physical,
        restarted=restarted,
    )


def forward_kinematics(
    robot: Robot,
    rho,
    initial=None,
    jacobian: str = "exact",
    max_iterations: int = 100,
    tolerance: float = 1e-12,
    tensions=None,
) -> FKResult:
    """FK_LS (§2.1.3): the pose minimising Σ_i (L_i(pose) − ρ_i − Δl_i)² per configuration (L_i of
    eq 1, or over the pulleys), on the physical branch (module docstring).

    ``rho``: unwound lengths, shape (N, m). ``initial``: (P, R) to start from, e.g. the tracker poses
    (rows of NaN: no pose for that configuration), else Robot.home_position(). ``jacobian``: one of JACOBIANS
    (§2.1.4). Levenberg–Marquardt, batched over configurations. ``tensions`` (N, m), N: elastic cables
    (a robot with stiffness) solve L_i(pose) = (ρ_i + Δl_i)(1 + τ_i/EA_i) instead, the catenary (linear
    mass too) L_i(pose) + c_i(pose) = (ρ_i + Δl_i)(1 + τ_i/EA_i) (catenary.py), each weighted by its
    cable's σ when the tension noise is stated (FKResult.consistent).
    """
    return _solve(robot, rho, initial, jacobian, np.arange(robot.m), max_iterations, tolerance, tensions)


def forward_kinematics_nr(
    robot: Robot,
    rho,
    cables,
    initial=None,
    jacobian: str = "exact",
    max_iterations: int = 100,
    tolerance: float = 1e-12,
    tensions=None,
) -> FKResult:
    """FK_NR (§2.1.3): Newton–Raphson on a chosen subset of exactly 6 cables (0-based indices)."""
    cables = np.asarray(cables, int)
    if len(cables) != 6 or len(set(cables.tolist())) != 6 or cables.min() < 0 or cables.max() >= robot.m:
        raise ValueError(f"FK_NR needs 6 distinct cables among 0..{robot.m - 1}, got {cables.tolist()}")
    return _solve(robot, rho, initial, jacobian, cables, max_iterations, tolerance, tensions)

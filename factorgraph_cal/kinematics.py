"""Forward kinematics (§2.1.3): FK_LS for m > 6 cables and FK_NR on a 6-cable subset.

Both solve eq 1 for the pose given cable lengths L_i = ρ_i + Δl_i, batched over many
configurations at once, in the paper's coordinates X = [x, y, z, α v].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .robot import ROTATION_VECTOR_JACOBIANS, Robot, cable_lengths, jacobian_rotation_vector

JACOBIANS = ("finite-differences",) + ROTATION_VECTOR_JACOBIANS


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

    @property
    def quaternions(self) -> np.ndarray:
        """Scalar-first unit quaternions (qw, qx, qy, qz), shape (N, 4)."""
        return Rotation.from_matrix(self.rotations).as_quat(scalar_first=True)


def _lengths_from_x(robot: Robot, X: np.ndarray, cables) -> np.ndarray:
    R = Rotation.from_rotvec(X[:, 3:]).as_matrix()
    return cable_lengths(robot, X[:, :3], R).reshape(len(X), -1)[:, cables]


def _jacobian(robot: Robot, X: np.ndarray, cables, kind: str, step: float = 1e-6) -> np.ndarray:
    if kind == "finite-differences":
        J = np.empty((len(X), len(cables), 6))
        for k in range(6):
            dX = np.zeros(6)
            dX[k] = step
            J[:, :, k] = (_lengths_from_x(robot, X + dX, cables) - _lengths_from_x(robot, X - dX, cables)) / (2 * step)
        return J
    return jacobian_rotation_vector(robot, X[:, :3], X[:, 3:], kind).reshape(len(X), robot.m, 6)[:, cables]


def _initial_x(robot: Robot, n: int, initial) -> np.ndarray:
    if initial is None:
        X = np.zeros((n, 6))
        X[:, :3] = robot.home_position()
        return X
    P, R = initial
    return np.hstack([np.atleast_2d(P), Rotation.from_matrix(np.reshape(R, (-1, 3, 3))).as_rotvec()])


def _solve(robot, rho, initial, jacobian, cables, max_iterations, tolerance) -> FKResult:
    if jacobian not in JACOBIANS:
        raise ValueError(f"unknown Jacobian {jacobian!r}; choose one of {JACOBIANS}")
    rho = np.atleast_2d(np.asarray(rho, float))
    target = (rho + robot.offsets)[:, cables]
    X = _initial_x(robot, len(rho), initial)
    r = _lengths_from_x(robot, X, cables) - target
    cost = np.einsum("ni,ni->n", r, r)
    mu = np.full(len(X), 1e-6)
    iterations = np.zeros(len(X), int)
    active = np.ones(len(X), bool)
    for _ in range(max_iterations):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        J = _jacobian(robot, X[idx], cables, jacobian)
        JtJ = np.einsum("nki,nkj->nij", J, J)
        Jtr = np.einsum("nki,nk->ni", J, r[idx])
        damped = JtJ + mu[idx, None, None] * np.eye(6) * (1 + np.einsum("nii->ni", JtJ)[:, :, None])
        step = -np.linalg.solve(damped, Jtr[..., None])[..., 0]
        X_new = X[idx] + step
        r_new = _lengths_from_x(robot, X_new, cables) - target[idx]
        cost_new = np.einsum("ni,ni->n", r_new, r_new)
        better = cost_new <= cost[idx]
        accept = idx[better]
        X[accept], r[accept], cost[accept] = X_new[better], r_new[better], cost_new[better]
        mu[accept] = np.maximum(mu[accept] / 10, 1e-12)
        mu[idx[~better]] *= 10
        iterations[idx] += 1
        done = (np.linalg.norm(step, axis=1) < tolerance) | (mu[idx] > 1e8)
        active[idx[done]] = False
    R = Rotation.from_rotvec(X[:, 3:]).as_matrix()
    return FKResult(
        positions=X[:, :3].copy(),
        rotations=R,
        residual_rms=np.sqrt(cost / len(cables)),
        iterations=iterations,
        converged=~active,
    )


def forward_kinematics(
    robot: Robot, rho, initial=None, jacobian: str = "exact", max_iterations: int = 100, tolerance: float = 1e-12
) -> FKResult:
    """FK_LS (§2.1.3): the pose minimising Σ_i (||P + R b_i − a_i|| − ρ_i − Δl_i)² per configuration.

    ``rho``: unwound lengths, shape (N, m). ``initial``: (P, R) to start from, else the home pose.
    ``jacobian``: one of JACOBIANS (§2.1.4). Levenberg–Marquardt, batched over configurations.
    """
    return _solve(robot, rho, initial, jacobian, np.arange(robot.m), max_iterations, tolerance)


def forward_kinematics_nr(
    robot: Robot, rho, cables, initial=None, jacobian: str = "exact", max_iterations: int = 100, tolerance: float = 1e-12
) -> FKResult:
    """FK_NR (§2.1.3): Newton–Raphson on a chosen subset of exactly 6 cables (0-based indices)."""
    cables = np.asarray(cables, int)
    if len(cables) != 6 or len(set(cables.tolist())) != 6 or cables.min() < 0 or cables.max() >= robot.m:
        raise ValueError(f"FK_NR needs 6 distinct cables among 0..{robot.m - 1}, got {cables.tolist()}")
    return _solve(robot, rho, initial, jacobian, cables, max_iterations, tolerance)

"""Held parameters keep their uncertainty: the consider covariance (issue 11 §3).

A parameter with a stated σ that the calibration does not estimate (the attachments b_i by default;
pulley radii and cable stiffness where the model has them) is held at its nominal value c₀ in the
solve. The solve is unchanged: held parameters are no GTSAM variables (as variables, the attachments'
per-cable CustomFactor would cost O(N²) inside the C++ optimiser, notes/gtsam.md). Their error
still moves the estimate: to first order at the solution x̂,

    x̂(c) − x̂(c₀) = S (c − c₀),        S = −Λxx⁻¹ Λxc,

with Λ the information of the data over (x the estimated parameters, c the held ones) with every
pose eliminated (the Schur complement of identifiability and experiment design, §3.1.4). The
reported covariance is the *consider covariance*

    P = P_x + S Σc Sᵀ,        P_x = Λxx⁻¹ (gtsam.Marginals, as reported without held parameters),

Σc = diag(σc²) from the robot file's [uncertainty]. The measurement noise and the held parameters'
errors are independent, so the two terms add. χ² priors on x and the gauge enter Λxx alone (P_x
carries them); Λxc comes from the cable factors only, so S = −P_x Λxc with P_x as reported: gauge
components held by a WLS self-calibration have zero rows in P_x and stay exactly 0. A held group
with σ = 0 adds nothing: the covariance is then P_x, bit for bit.

Λ is the information of the data with every pose eliminated, information.py (its eq 1, one
formula for every method, with tracker priors, targets, pulleys and elastic cables): Λxx and Λxc
are its blocks between the estimated groups and the held ones. A model that changes the cable
factors must change CABLE_PARAMETERS (the Jacobians) and cable_sigmas (the σ the factors weigh
with) with it; a test holds Λxx to GTSAM's parameter_information (1e-9) for every method.

Tracker targets: the targets a configuration saw add to Λ_k (target_point_information); estimated
targets are in no cable residual, but they share the pose with them, so eliminating it gives them
rows of Λxc of their own (target_information; against GTSAM in tests). An estimated tracker frame W
(tracker_frame.py) shares no factor with the poses or the held parameters: its rows of Λxc are 0
and the term is computed in the tracker's frame, where the graph is solved, on the joint covariance
of [W, parameters] (``lead`` = 6), then propagated to the base frame as that covariance is. In the
base frame the anchors W a_i carry W's uncertainty, which Λxc does not know of: S = −P_x Λxc there
is wrong (by far, with the frame tied by the anchors' priors).

Extending it (pulley radii, stiffness): a held group is a ParameterGroup (graph.py) with a
Jacobian provider and a σ provider, registered once with ``register(CableParameter(group,
jacobian, sigmas))``. ``jacobian(problem, robot, P, R)`` returns ∂f_{k,i}/∂(cable i's parameters of
the group) in user sign, shape (K, m, dim), f the cable residual of the graph at the poses (P, R)
of problem.measurements; ``sigmas(robot)`` the stated σ of the nominal values, shape (m, dim), or
None where the robot file states none or the model has no such parameter. Every registered group
not estimated with a σ > 0 somewhere is considered.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .covariance import Considered
from .graph import (ANCHORS, ATTACHMENTS, OFFSETS, RADII, STIFFNESS, TARGETS, ParameterGroup, Problem, elastic_sigmas, poses_from_values,
                    robot_from_values)
# the pose-eliminated information, here as before (consider.information etc. are these functions)
from .information import (cable_jacobian, information, names_index, pose_information, residual_information, target_information,
                          target_point_information, target_point_jacobian)
from .robot import Robot, catenary_sag, model_directions

CableJacobian = Callable[[Problem, Robot, np.ndarray, np.ndarray], np.ndarray]
"""(problem, robot at the solution, P (K, 3), R (K, 3, 3)) → ∂f_{k,i}/∂(cable i's parameters), (K, m, dim)."""
StatedSigmas = Callable[[Robot], "np.ndarray | None"]
"""robot → σ of its nominal values per cable and component (m, dim), or None: not stated."""


def anchor_jacobian(problem: Problem, robot: Robot, P, R) -> np.ndarray:
    """∂f_{k,i}/∂a_i = −u_iᵀ (with pulleys −t_iᵀ: ∂L/∂F; the catenary −(t_i + ∂c_i/∂D_i)ᵀ), shape (K, m, 3)."""
    return -model_directions(robot, P, R, problem.sag_tensions)


def offset_jacobian(problem: Problem, robot: Robot, P, R) -> np.ndarray:
    """∂f_{k,i}/∂Δl_i = −1, shape (K, m, 1); for elastic cables −(1 + τ_{k,i}/EA_i), the stretch factor
    (f = L − (ρ + Δl)(1 + τ/EA)). It must be the factors' own: the covariance P_x is nearly singular along
    each cable's anchor-plus-offset combination, so a 0.5 % mismatch there multiplies S many times over."""
    K = len(np.atleast_2d(P))
    meas = problem.measurements
    if meas is None or not problem.elastic:
        return -np.ones((K, robot.m, 1))
    return -np.broadcast_to(robot.stretch_factors(meas.tensions), (K, robot.m))[..., None].copy()


def attachment_jacobian(problem: Problem, robot: Robot, P, R) -> np.ndarray:
    """∂f_{k,i}/∂b_i = u_iᵀ R (with pulleys t_iᵀ R: ∂L/∂B, B = P + R b; the catenary (t_i + ∂c_i/∂D_i)ᵀ R), shape (K, m, 3)."""
    return model_directions(robot, P, R, problem.sag_tensions) @ np.reshape(R, (-1, 3, 3))


def stated_sigmas(group: ParameterGroup) -> StatedSigmas:
    """The σ provider of a group whose robot-file key (group.prior) holds one σ for every component."""
    def sigmas(robot: Robot):
        value = getattr(robot.uncertainty, group.prior, None)
        return None if value is None else np.full((robot.m, group.dim), float(value))
    return sigmas


@dataclass(frozen=True)
class CableParameter:
    """A kind of per-cable parameter the cable residuals depend on: its group, its Jacobian, its stated σ."""

    group: ParameterGroup
    """How its parameters are named (graph.py)."""
    jacobian: CableJacobian
    """∂f_{k,i}/∂(cable i's parameters of the group), user sign, shape (K, m, dim)."""
    sigmas: StatedSigmas
    """The stated σ of its nominal values (m, dim), or None: not stated, or not in this robot's model."""


CABLE_PARAMETERS: dict[str, CableParameter] = {}
"""Every kind of cable parameter, by group name, in registration order (the order held groups are considered in)."""


def register(parameter: CableParameter) -> None:
    """Add (or replace) a kind of cable parameter: estimated, its Jacobian enters J_x; held with a
    stated σ, its Jacobian enters J_c and its σ the consider term."""
    CABLE_PARAMETERS[parameter.group.name] = parameter


def radius_jacobian(problem: Problem, robot: Robot, P, R) -> np.ndarray:
    """∂f_{k,i}/∂r_i = ∂L_i/∂r_i = β_i − sin β_i over the pulley (pulleys.py), shape (K, m, 1); 0 without pulleys."""
    if not robot.has_pulleys:
        return np.zeros((len(np.atleast_2d(P)), robot.m, 1))
    return robot.pulley_geometry(np.atleast_2d(P), np.reshape(R, (-1, 3, 3))).radius_derivative.reshape(-1, robot.m, 1)


def radius_sigmas(robot: Robot):
    """[uncertainty] pulley_radius (m) for every cable with a pulley, 0 for one without; None: not stated."""
    sigma = robot.uncertainty.pulley_radius
    if sigma is None or not robot.has_pulleys:
        return None
    return np.where(np.asarray(robot.pulley_radius) > 0, float(sigma), 0.0).reshape(-1, 1)


def stiffness_jacobian(problem: Problem, robot: Robot, P, R) -> np.ndarray:
    """∂f_{k,i}/∂EA_i = (ρ_{k,i} + Δl_i) τ_{k,i} / EA_i² (f = L − (ρ + Δl)(1 + τ/EA), per N), shape (K, m, 1);
    0 without tensions (a design, or inextensible cables)."""
    K = len(np.atleast_2d(P))
    meas = problem.measurements
    if meas is None or meas.tensions is None or robot.stiffness is None:
        return np.zeros((K, robot.m, 1))
    d = (meas.rho + robot.offsets) * meas.tensions / np.asarray(robot.stiffness, float) ** 2
    if problem.catenary:  # f = L + c − (ρ + Δl)(1 + τ/EA)
        d = d + catenary_sag(robot, P, R, meas.tensions).d_stiffness
    return d[..., None]


def stiffness_sigmas(robot: Robot):
    """σ_EA = [uncertainty] stiffness (relative) × EA_i (N); None: not stated (or inextensible cables)."""
    if robot.stiffness is None:
        return None
    sigma = STIFFNESS.prior_sigmas(robot)
    return None if sigma is None else sigma.reshape(-1, 1)


for _p in (CableParameter(ANCHORS, anchor_jacobian, stated_sigmas(ANCHORS)),
           CableParameter(OFFSETS, offset_jacobian, stated_sigmas(OFFSETS)),
           CableParameter(ATTACHMENTS, attachment_jacobian, stated_sigmas(ATTACHMENTS)),
           CableParameter(RADII, radius_jacobian, radius_sigmas),
           CableParameter(STIFFNESS, stiffness_jacobian, stiffness_sigmas)):
    register(_p)


@dataclass(frozen=True)
class HeldGroup:
    """A group held at its nominal values whose stated σ enters the consider covariance."""

    parameter: CableParameter
    """Its group, Jacobian and σ providers."""
    sigmas: np.ndarray
    """σ of each held parameter, in the order of group.names(m) (m)."""

    @property
    def group(self) -> ParameterGroup:
        return self.parameter.group


def held_groups(problem: Problem) -> list[HeldGroup]:
    """The registered groups ``problem`` does not estimate that have a stated σ > 0 (σ = 0 or not
    stated: held exactly, nothing to consider)."""
    out = []
    for p in CABLE_PARAMETERS.values():
        if problem.layout.has(p.group.name):
            continue
        s = p.sigmas(problem.robot)
        if s is not None and np.any(np.asarray(s) > 0):
            out.append(HeldGroup(p, np.asarray(s, float).reshape(-1)))
    return out


def cable_sigmas(problem: Problem, K: int) -> np.ndarray:
    """σ of each configuration's cable residuals, as the factors weigh them, shape (K, m): σ_ρ, or for
    elastic cables graph.elastic_sigmas (the tension noise propagated, nominal Δl and EA)."""
    robot = problem.robot
    if problem.measurements is not None and problem.elastic:
        return elastic_sigmas(robot, problem.measurements.rho, problem.measurements.tensions, problem.sag_chords)
    return np.full((K, robot.m), robot.uncertainty.cable_length)


def solution_poses(problem: Problem, values):
    """(P, R) of the identification configurations at a solution: the tracker poses WLS holds, else the estimated ones."""
    if problem.poses_fixed:
        return problem.measurements.tracker_positions, problem.measurements.tracker_rotations
    return poses_from_values(values, len(problem.measurements))


def cross_information(problem: Problem, robot: Robot, P, R, held: list[HeldGroup]) -> np.ndarray:
    """Λxc: the information between the estimated parameters (rows: the layout's names) and the held
    parameters of ``held`` (columns: their names, group after group), with the poses eliminated, for
    the estimate ``robot`` at the poses (P, R) of problem.measurements, user signs."""
    missing = [g.name for g in problem.layout.groups if g.per_cable and g.name not in CABLE_PARAMETERS]
    if missing:  # a new estimated cable group needs its Jacobian here too (module docstring)
        raise NotImplementedError(f"no CableParameter registered for the estimated group(s) {', '.join(missing)} (consider.register)")
    columns = [h.parameter for h in held]
    index = problem.layout.indices()
    Lxc = np.zeros((len(problem.layout.names), sum(len(h.sigmas) for h in held)))
    estimated = [g for g in problem.layout.groups if g.per_cable]
    rows = np.concatenate([index[g.name] for g in estimated])
    Lxc[rows] = information(problem, robot, P, R, [CABLE_PARAMETERS[g.name] for g in estimated], columns)
    if problem.layout.has(TARGETS.name) and problem.uses_targets:  # in no cable residual, but they share the poses with them
        Lxc[index[TARGETS.name]] = target_information(problem, robot, P, R, columns)
    return Lxc


def sensitivity(problem: Problem, robot: Robot, P, R, covariance: np.ndarray, held: list[HeldGroup], lead: int = 0) -> np.ndarray:
    """S = ∂x̂/∂c = −P_x Λxc (cross_information): how the estimate ``robot`` (at the poses (P, R) of
    problem.measurements) moves with the held parameters of ``held`` (columns: their names, group
    after group); rows those of ``covariance``, user signs. ``covariance``: P_x (user signs, gauge
    rows zero, so S's gauge rows are 0) over ``lead`` variables that no cable residual and no pose
    shares (an estimated tracker frame W: its ties hold W and the anchors only, so its rows of Λxc
    are 0), then the layout's names."""
    return -covariance[:, lead:] @ cross_information(problem, robot, P, R, held)


def considered_covariance(problem: Problem, covariance: np.ndarray, Lxc: np.ndarray, held: list[HeldGroup],
                          lead: int = 0) -> tuple[np.ndarray, list[Considered]]:
    """(P_x + S Σc Sᵀ, S = −P_x Λxc, the groups considered) from P_x ``covariance`` (as consider_at's)
    and Λxc (cross_information, or the same computed elsewhere: pose_eliminated.covariance)."""
    Ss = -covariance[:, lead:] @ Lxc * np.concatenate([h.sigmas for h in held])
    out = covariance + Ss @ Ss.T
    gauge = [lead + i for i in problem.layout.held_indices]
    out[gauge, :] = 0.0  # S's gauge rows are 0 already: keep them exactly so
    out[:, gauge] = 0.0
    return out, [Considered(h.group.name, h.group.names(problem.robot.m), h.sigmas) for h in held]


def consider_at(problem: Problem, robot: Robot, P, R, covariance: np.ndarray, lead: int = 0) -> tuple[np.ndarray, list[Considered]]:
    """(P_x + S Σc Sᵀ, the groups considered) for the estimate ``robot`` at the poses (P, R) of
    problem.measurements. ``covariance``: P_x, the joint covariance of the estimated parameters
    from the data (layout names order, user signs, gauge components zero), after ``lead`` rows and
    columns of variables that share no factor with the held parameters or the poses (sensitivity).
    Without a held group with σ > 0 it is returned as it is (the same object)."""
    held = held_groups(problem)
    if not held:
        return covariance, []
    return considered_covariance(problem, covariance, cross_information(problem, robot, P, R, held), held, lead)


def consider_covariance(problem: Problem, values, covariance: np.ndarray, lead: int = 0) -> tuple[np.ndarray, list[Considered]]:
    """consider_at at the solution ``values`` of ``problem`` (its parameters and poses). With an
    estimated tracker frame: in the tracker's frame, where the graph was solved, on the joint
    covariance of [W, parameters] (``lead`` = 6), before it is taken to the base frame
    (tracker_frame.to_base_frame): there the anchors W a_i carry W's uncertainty, which the
    cable factors' Λxc, in either frame, knows nothing of."""
    if not held_groups(problem):
        return covariance, []
    P, R = solution_poses(problem, values)
    return consider_at(problem, robot_from_values(problem, values), P, R, covariance, lead)

"""Where to measure: a calibration plan (feasible candidate poses, the optimal ones, the order to
visit them, the σ they predict against random poses) and the next best poses during a session."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .design import DesignError, Designer, design_problem, information_factors, sigmas_of
from .feasibility import DEFAULT_CLEARANCE, check_poses, sample_poses
from .identifiability import analyse_information
from .measurements import IDENTIFICATION, Measurements
from .robot import Robot, unwound_lengths

DEFAULT_CANDIDATES = 5000
DEFAULT_WORKSPACE = (0.3, 0.3, 0.3)
DEFAULT_ROTATION_DEG = 5.0
RANDOM_DRAWS = 20
MEASURED_DISTANCE = 0.01  # m (position + platform radius × angle): a candidate this close to a measured pose counts as measured
TWO_OPT_ROUNDS = 20


def plan_centre(robot: Robot) -> np.ndarray:
    """The robot's home position when its file gives one, else the middle of the anchors' box."""
    home = getattr(robot, "home", None)
    return robot.home_position() if home is None else np.asarray(home, float).reshape(-1)[:3]


def pose_distances(P, R, P0, R0, radius: float) -> np.ndarray:
    """‖P − P0‖ + radius · angle(R0ᵀR) between every pose (K) and every reference pose (E), shape (K, E)."""
    if not len(P0):
        return np.full((len(P), 0), np.inf)
    dp = np.linalg.norm(P[:, None, :] - P0[None, :, :], axis=-1)
    cos = (np.einsum("eji,kji->ke", R0, R) - 1) / 2  # (trace(R0ᵀR) − 1) / 2
    return dp + radius * np.arccos(np.clip(cos, -1, 1))


def platform_radius(robot: Robot) -> float:
    """Largest distance of an attachment point from the platform origin (m): converts angles to metres."""
    return float(np.linalg.norm(robot.attachments, axis=1).max())


def visiting_order(P, R, radius: float, start) -> list[int]:
    """An open path through the poses, short in position + radius·angle: nearest neighbour from the
    pose closest to ``start``, then 2-opt."""
    n = len(P)
    if n <= 2:
        return list(range(n))
    D = pose_distances(P, R, P, R, radius)
    first = int(np.argmin(np.linalg.norm(P - start, axis=1)))
    path, left = [first], set(range(n)) - {first}
    while left:
        nxt = min(left, key=lambda j: D[path[-1], j])
        path.append(nxt)
        left.remove(nxt)
    path = np.array(path)
    for _ in range(TWO_OPT_ROUNDS):
        improved = False
        for i in range(1, n - 1):
            # reverse path[i:j+1]: edges (i−1, i) and (j, j+1) become (i−1, j) and (i, j+1); j = n−1 has no next edge
            a, b = path[i - 1], path[i]
            c = path[i + 1:]
            d = np.append(path[i + 2:], -1)
            old = D[a, b] + np.where(d >= 0, D[c, np.maximum(d, 0)], 0.0)
            new = D[a, c] + np.where(d >= 0, D[b, np.maximum(d, 0)], 0.0)
            gain = old - new
            j = int(np.argmax(gain))
            if gain[j] > 1e-12:
                path[i:i + j + 2] = path[i:i + j + 2][::-1]
                improved = True
        if not improved:
            break
    return path.tolist()


def existing_poses(robot: Robot, meas: Measurements):
    """(P, R) of measured configurations: the tracker pose where there is one, else FK_LS with ``robot``."""
    from .kinematics import forward_kinematics

    P, R = meas.tracker_positions.copy(), meas.tracker_rotations.copy()
    missing = ~meas.has_tracker
    if missing.any():
        fk = forward_kinematics(robot, meas.rho[missing])
        P[missing], R[missing] = fk.positions, fk.rotations
    return P, R


@dataclass
class Plan:
    """A calibration plan: the poses to measure and what they predict."""

    robot: Robot
    """The nominal robot the plan is for."""
    method: str
    """'wls', 'odr' or 'chi2'."""
    self_calibration: bool
    """Cable lengths only."""
    criterion: str
    """'d', 'a' or 'e'."""
    names: list[str]
    """Parameters (parameter_names order)."""
    held: list[str]
    """Gauge components held at nominal (σ 0)."""
    positions: np.ndarray
    """The poses to measure, in visiting order, (N, 3), m."""
    rotations: np.ndarray
    """Their rotations, (N, 3, 3)."""
    rho: np.ndarray
    """Cable lengths to command with the nominal parameters, (N, m), m."""
    selection_order: list[int]
    """Visiting-order indices (0-based) in the order the design added them."""
    sigma: np.ndarray
    """Predicted σ of every parameter after each added pose (selection order), (N, p); inf: undetermined."""
    sigma_random: np.ndarray
    """The same for random feasible poses, median over the draws, (N, p)."""
    covariance: np.ndarray
    """Predicted joint covariance of the whole plan (and existing data), (p, p)."""
    condition_number: float
    """Of the whole plan's information (identifiability's definition)."""
    condition_random: float
    """Median over the random draws, same size."""
    candidates: int
    """Candidate poses sampled."""
    feasible: int
    """Of them feasible (and not already measured)."""
    rejected: dict
    """Candidates failing each check: wrench, clearance, frame, measured."""
    existing: int
    """Identification configurations already measured (their information is the starting point)."""
    settings: dict = field(default_factory=dict)
    """centre, workspace, rotation_deg, clearance, seed."""
    seconds: float = 0.0
    """Wall time to make the plan."""

    def max_sigma(self, prefix: str = "a", random: bool = False) -> np.ndarray:
        """Largest σ among the parameters starting with ``prefix`` ('a': anchors, 'dl': offsets) after each pose."""
        cols = [j for j, n in enumerate(self.names) if n.startswith(prefix)]
        return (self.sigma_random if random else self.sigma)[:, cols].max(axis=1)


def candidate_poses(robot: Robot, count: int, centre=None, workspace=DEFAULT_WORKSPACE, rotation_deg=DEFAULT_ROTATION_DEG,
                    clearance=DEFAULT_CLEARANCE, seed: int = 0):
    """``count`` sampled poses and their checks (feasibility.Candidates)."""
    rng = np.random.default_rng(seed)
    P, R = sample_poses(plan_centre(robot) if centre is None else centre, workspace, rotation_deg, count, rng)
    return check_poses(robot, P, R, clearance)


def make_plan(robot: Robot, configs: int, method: str = "odr", self_calibration: bool = False, criterion: str = "d",
              centre=None, workspace=DEFAULT_WORKSPACE, rotation_deg: float = DEFAULT_ROTATION_DEG,
              candidates: int = DEFAULT_CANDIDATES, clearance: float = DEFAULT_CLEARANCE, existing: Measurements | None = None,
              seed: int = 0, progress: bool = False, draws: int = RANDOM_DRAWS, checked=None) -> Plan:
    """The ``configs`` feasible poses that make the parameters' information largest by ``criterion``
    for ``method`` (and its gauge), starting from the ``existing`` measurements' information.
    ``checked``: candidates already sampled and checked (candidate_poses), reused across methods."""
    t0 = time.perf_counter()
    if configs < 1:
        raise DesignError(f"--configs must be at least 1, got {configs}")
    if candidates < 1:
        raise DesignError(f"--candidates must be at least 1, got {candidates}")
    if np.any(np.asarray(workspace) < 0) or rotation_deg < 0 or clearance < 0:
        raise DesignError("--workspace, --rotation-deg and --clearance must not be negative")
    try:
        problem = design_problem(robot, method, self_calibration)
    except ValueError as exc:
        raise DesignError(str(exc)) from None
    centre = plan_centre(robot) if centre is None else np.asarray(centre, float)
    cand = checked if checked is not None else candidate_poses(robot, candidates, centre, workspace, rotation_deg, clearance, seed)
    available = cand.feasible.copy()
    rejected = {"wrench": int((~cand.wrench).sum()), "clearance": int((~cand.clearance).sum()), "frame": int((~cand.inside).sum())}
    G = information_factors(problem, cand.positions, cand.rotations)
    start, n_existing = None, 0
    if existing is not None and len(existing):
        Pe, Re = existing_poses(robot, existing)
        near = (pose_distances(cand.positions, cand.rotations, Pe, Re, platform_radius(robot)) < MEASURED_DISTANCE).any(axis=1)
        rejected["measured"] = int((near & available).sum())
        available &= ~near
        ident = existing.sets == IDENTIFICATION
        n_existing = int(ident.sum())
        Ge = information_factors(problem, Pe[ident], Re[ident])
        free_designer = Designer(problem, Ge, None, criterion)
        start = free_designer.start + np.einsum("krp,krq->pq", free_designer.G, free_designer.G)
    if not available.any():
        raise DesignError(f"no feasible pose among {len(cand)} candidates in ±{list(np.round(workspace, 4))} m, ±{rotation_deg:g}° "
                          f"around {np.round(centre, 3).tolist()} (failing: {rejected}): move the centre or shrink the workspace")
    designer = Designer(problem, G, start, criterion)
    selection = designer.select(configs, available, progress)
    chosen = selection.chosen
    covariances = designer.covariances(chosen)
    rng = np.random.default_rng(seed + 1)
    pool = np.flatnonzero(available)
    random_sigma, random_cond = [], []
    for _ in range(draws):
        draw = rng.choice(pool, size=min(configs, len(pool)), replace=False)
        random_sigma.append(sigmas_of(designer.covariances(draw)))
        random_cond.append(_condition(problem, designer, designer.start + sum(designer.contribution(k) for k in draw)))
    P, R = cand.positions[chosen], cand.rotations[chosen]
    order = visiting_order(P, R, platform_radius(robot), centre)
    rank = {k: v for v, k in enumerate(order)}
    return Plan(
        robot=robot, method=method, self_calibration=self_calibration, criterion=criterion,
        names=problem.parameter_names(), held=problem.held_names(),
        positions=P[order], rotations=R[order], rho=unwound_lengths(robot, P[order], R[order]).reshape(len(order), robot.m),
        selection_order=[rank[j] for j in range(len(chosen))],
        sigma=sigmas_of(covariances), sigma_random=np.median(np.array(random_sigma), axis=0),
        covariance=covariances[-1], condition_number=_condition(problem, designer, selection.information),
        condition_random=float(np.median(random_cond)), candidates=len(cand), feasible=int(available.sum()),
        rejected=rejected, existing=n_existing,
        settings={"centre": np.asarray(centre).tolist(), "workspace": list(map(float, workspace)), "rotation_deg": float(rotation_deg),
                  "clearance": float(clearance), "seed": int(seed)},
        seconds=time.perf_counter() - t0,
    )


def _condition(problem, designer: Designer, M_free: np.ndarray) -> float:
    """identifiability's condition number of information on the free parameters."""
    p = len(problem.parameter_names())
    H = np.zeros((p, p))
    H[np.ix_(designer.free, designer.free)] = M_free
    return float(analyse_information(problem, H).condition_number)

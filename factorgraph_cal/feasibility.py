"""Which poses the robot can reach and hold: candidate poses and their feasibility checks, vectorised.

A pose is feasible when
- it is wrench-feasible (eq 2): tensions τ with W τ + F = 0 and τ_min ≤ τ ≤ τ_max exist for the platform
  weight F (the same problem tension_distribution solves with one linprog per pose);
- no two cables come closer than a clearance (segment–segment distance of the straight cables, from
  where they leave their pulleys on a robot with pulleys);
- the platform (its attachment points) stays inside the frame (the anchors' bounding box).

Every check works on thousands of poses at once. Wrench feasibility uses the nullspace of W: with
τ = τ_p + N z (N an orthonormal basis of ker W, d = m − 6 columns) the bounds are 2m half-spaces in
z ∈ R^d, and a bounded polytope is non-empty exactly when one of its vertices (d of the bounds
active) satisfies all of them. For d ≤ MAX_VERTEX_DIMENSION the vertices are enumerated in numpy;
above, one scipy linprog per pose decides.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .robot import Robot, attachment_points, tension_distribution, NotWrenchFeasible, weight_wrench, wrench_matrix

DEFAULT_CLEARANCE = 0.005  # m: two cables closer than this may touch
TENSION_MARGIN = 1e-6  # N: the vertex test works on bounds tightened by this, so a pose it accepts passes linprog too
MAX_VERTEX_DIMENSION = 3  # nullspace dimension up to which vertices are enumerated (m ≤ 9)
SINGULAR = 1e-9  # W with σ_min/σ_max below this: a singular pose, rejected
CHUNK = 2000  # poses per vectorised block (memory: chunk × vertices × 2m)


@dataclass(frozen=True)
class Candidates:
    """Poses and which of them pass each feasibility check."""

    positions: np.ndarray
    """P, shape (K, 3), m."""
    rotations: np.ndarray
    """R, shape (K, 3, 3)."""
    wrench: np.ndarray
    """Per pose: tensions inside [tension_min, tension_max] balance the platform weight."""
    clearance: np.ndarray
    """Per pose: every pair of cables at least the clearance apart."""
    inside: np.ndarray
    """Per pose: every attachment point inside the anchors' bounding box."""

    @property
    def feasible(self) -> np.ndarray:
        """Per pose: all three checks pass."""
        return self.wrench & self.clearance & self.inside

    def __len__(self) -> int:
        return len(self.positions)

    def subset(self, mask) -> "Candidates":
        """The candidates selected by a boolean mask or index array, in order."""
        return Candidates(self.positions[mask], self.rotations[mask], self.wrench[mask], self.clearance[mask], self.inside[mask])


def sample_poses(centre, workspace, rotation_deg: float, count: int, rng: np.random.Generator):
    """``count`` poses uniform in the box centre ± workspace, rotations uniform in the ball of
    rotation vectors up to rotation_deg (as simulate's uniform sampling). Returns (P, R)."""
    P = np.asarray(centre, float) + rng.uniform(-1, 1, (count, 3)) * np.asarray(workspace, float)
    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.deg2rad(rotation_deg) * rng.uniform(size=count) ** (1 / 3)
    return P, Rotation.from_rotvec(axis * angle[:, None]).as_matrix()


def wrench_feasible(robot: Robot, P, R, external_wrench=None) -> np.ndarray:
    """Per pose: tensions in [tension_min, tension_max] with W τ + F = 0 exist (F: the platform
    weight by default), as tension_distribution decides, shape (K,)."""
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    F = weight_wrench(robot) if external_wrench is None else np.asarray(external_wrench, float)
    d = robot.m - 6
    if d > MAX_VERTEX_DIMENSION:
        return np.array([_linprog_feasible(robot, p, r, F) for p, r in zip(P, R)], bool)
    out = np.empty(len(P), bool)
    for start in range(0, len(P), CHUNK):
        s = slice(start, start + CHUNK)
        out[s] = _vertex_feasible(wrench_matrix(robot, P[s], R[s]).reshape(-1, 6, robot.m), F,
                                  robot.tension_min + TENSION_MARGIN, robot.tension_max - TENSION_MARGIN)
    return out


def _linprog_feasible(robot, p, r, F) -> bool:
    try:
        tension_distribution(robot, p, r, F)
        return True
    except NotWrenchFeasible:
        return False


def _vertex_feasible(W: np.ndarray, F: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """W (K, 6, m): is {τ : W τ = −F, lo ≤ τ ≤ hi} non-empty, per pose."""
    K, _, m = W.shape
    U, s, Vt = np.linalg.svd(W)
    regular = s[:, -1] > SINGULAR * s[:, 0]
    # least-norm particular solution τ_p = −W⁺ F and the nullspace basis N (K, m, d)
    tau = -np.einsum("kji,kj->ki", Vt[:, :6], np.einsum("kij,i->kj", U, F) / s)
    N = np.swapaxes(Vt[:, 6:], 1, 2)
    d = m - 6
    # bounds as A z ≤ c: N z ≤ hi − τ_p and −N z ≤ τ_p − lo
    A = np.concatenate([N, -N], axis=1)  # (K, 2m, d)
    c = np.concatenate([hi - tau, tau - lo], axis=1)  # (K, 2m)
    tol = 1e-9 * max(hi, 1.0)
    if d == 0:
        return regular & (c >= -tol).all(axis=1)
    rows = np.array(list(itertools.combinations(range(2 * m), d)))  # (V, d): the active bounds of each vertex
    As = A[:, rows]  # (K, V, d, d)
    cs = c[:, rows]  # (K, V, d)
    det = np.linalg.det(As)
    ok = np.abs(det) > 1e-12
    As = np.where(ok[..., None, None], As, np.eye(d))
    z = np.linalg.solve(As, cs[..., None])[..., 0]  # (K, V, d)
    slack = c[:, None, :] - np.einsum("kid,kvd->kvi", A, z)  # (K, V, 2m)
    return regular & ((slack >= -tol).all(axis=2) & ok).any(axis=1)


def segment_distances(p1, q1, p2, q2) -> np.ndarray:
    """Shortest distance between segments p1q1 and p2q2, batched over leading axes (Ericson,
    Real-Time Collision Detection §5.1.9; both segments of non-zero length)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    denom = a * e - b * b
    parallel = denom <= 1e-12 * a * e
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0, 1))
    t = (b * s + f) / e
    s = np.where(t < 0, np.clip(-c / a, 0, 1), np.where(t > 1, np.clip((b - c) / a, 0, 1), s))
    t = np.clip(t, 0, 1)
    return np.linalg.norm(p1 + d1 * s[..., None] - (p2 + d2 * t[..., None]), axis=-1)


def cable_pairs(robot: Robot) -> np.ndarray:
    """The (i, j) cable pairs whose clearance is checked: all, except cables sharing an anchor or an
    attachment point (they meet there by design)."""
    pairs = []
    for i, j in itertools.combinations(range(robot.m), 2):
        if np.linalg.norm(robot.anchors[i] - robot.anchors[j]) > 1e-9 and np.linalg.norm(robot.attachments[i] - robot.attachments[j]) > 1e-9:
            pairs.append((i, j))
    return np.array(pairs, int).reshape(-1, 2)


def cable_segments(robot: Robot, P, R):
    """The straight part of every cable at each pose, as (start, end) points in the base frame, each
    (K, m, 3): from the anchor a_i to the attachment point B_i = P + R b_i (eq 1), or with pulleys
    from the point A_i where the cable leaves its pulley (pulleys.py) to B_i."""
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    B = attachment_points(robot, P, R)
    A = robot.pulley_geometry(P, R).leaving_points if robot.has_pulleys else np.broadcast_to(robot.anchors, B.shape)
    return A, B


def cable_clearances(robot: Robot, P, R) -> np.ndarray:
    """Smallest distance between the straight parts of any two cables (of cable_pairs; with pulleys
    from where they leave their pulleys, cable_segments) per pose, shape (K,), m. The cable wrapped on
    a pulley stays within the pulley's radius of its entry point, on the frame."""
    pairs = cable_pairs(robot)
    if not len(pairs):
        return np.full(len(np.atleast_2d(P)), np.inf)
    A, B = cable_segments(robot, P, R)
    i, j = pairs[:, 0], pairs[:, 1]
    return segment_distances(A[:, i], B[:, i], A[:, j], B[:, j]).min(axis=1)


def inside_frame(robot: Robot, P, R) -> np.ndarray:
    """Per pose: every attachment point inside the anchors' bounding box (the pulleys' entry points
    with pulleys), shape (K,)."""
    B = attachment_points(robot, P, R)
    lo, hi = robot.anchors.min(axis=0), robot.anchors.max(axis=0)
    return ((B >= lo) & (B <= hi)).all(axis=(1, 2))


def check_poses(robot: Robot, P, R, clearance: float = DEFAULT_CLEARANCE) -> Candidates:
    """Every feasibility check on the poses (P, R)."""
    P, R = np.atleast_2d(np.asarray(P, float)), np.reshape(np.asarray(R, float), (-1, 3, 3))
    return Candidates(P, R, wrench_feasible(robot, P, R), cable_clearances(robot, P, R) >= clearance, inside_frame(robot, P, R))

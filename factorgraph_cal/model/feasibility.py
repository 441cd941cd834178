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

from .robot import (
    NotWrenchFeasible,
    Robot,
    _batch,
    attachment_points,
    tension_distribution,
    weight_wrench,
    wrench_matrix,
)
from .rotations import rotvec_to_matrix

DEFAULT_CLEARANCE = 0.005  # m: two cables closer than this may touch
TENSION_MARGIN = (
    1e-6  # N: the vertex test works on bounds tightened by this, so a pose it accepts passes linprog too
)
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

    def subset(self, mask) -> Candidates:
        """The candidates selected by a boolean mask or index array, in order."""
        return Candidates(
            self.positions[mask],
            self.rotations[mask],
            self.wrench[mask],
            self.clearance[mask],
            self.inside[mask],
        )


def sample_poses(centre, workspace, rotation_deg: float, count: int, rng: np.random.Generator):
    """``count`` poses uniform in the box centre ± workspace, rotations uniform in the ball of
    rotation vectors up to rotation_deg (as simulate's uniform sampling). Returns (P, R)."""
    P = np.asarray(centre, float) + rng.uniform(-1, 1, (count, 3)) * np.asarray(workspace, float)
    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.deg2rad(rotation_deg) * rng.uniform(size=count) ** (1 / 3)
    return P, rotvec_to_matrix(axis * angle[:, None])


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
        out[s] = _vertex_feasible(
            wrench_matrix(robot, P[s], R[s]).reshape(-1, 6, robot.m),
            F,
            robot.tension_min + TENSION_MARGIN,
            robot.tension_max - TENSION_MARGIN,
        )
    return out


def _linprog_feasible(robot, p, r, F) -> bool:
    try:
        tension_distribution(robot, p, r, F)
        return True
    except NotWrenchFeasible:
        return False


def _vertices(W: np.ndarray, F: np.ndarray, lo: float, hi: float):
    """The vertices of {τ : W τ = −F, lo ≤ τ ≤ hi} for W (K, 6, m): (τ (K, V, m) of every candidate
    vertex, which are vertices of the set (K, V), the poses whose W has full rank (K,)). τ = τ_p + N z
    with τ_p = −W⁺ F the least-norm solution and N (m, d) the nullspace basis; a vertex has d of the
    2m bounds active. d = m − 6 = 0: the one solution τ_p."""
    K, _, m = W.shape
    U, s, Vt = np.linalg.svd(W)
    regular = s[:, -1] > SINGULAR * s[:, 0]
    tau = -np.einsum("kji,kj->ki", Vt[:, :6], np.einsum("kij,i->kj", U, F) / s)
    N = np.swapaxes(Vt[:, 6:], 1, 2)
    d = m - 6
    # bounds as A z ≤ c: N z ≤ hi − τ_p and −N z ≤ τ_p − lo
    A = np.concatenate([N, -N], axis=1)  # (K, 2m, d)
    c = np.concatenate([hi - tau, tau - lo], axis=1)  # (K, 2m)
    tol = 1e-9 * max(hi, 1.0)
    if d == 0:
        return tau[:, None, :], (c >= -tol).all(axis=1)[:, None], regular
    rows = np.array(list(itertools.combinations(range(2 * m), d)))  # (V, d): the active bounds of each vertex
    As = A[:, rows]  # (K, V, d, d)
    cs = c[:, rows]  # (K, V, d)
    det = np.linalg.det(As)
    ok = np.abs(det) > 1e-12
    As = np.where(ok[..., None, None], As, np.eye(d))
    z = np.linalg.solve(As, cs[..., None])[..., 0]  # (K, V, d)
    slack = c[:, None, :] - np.einsum("kid,kvd->kvi", A, z)  # (K, V, 2m)
    return tau[:, None, :] + np.einsum("kmd,kvd->kvm", N, z), (slack >= -tol).all(axis=2) & ok, regular


def _vertex_feasible(W: np.ndarray, F: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """W (K, 6, m): is {τ : W τ = −F, lo ≤ τ ≤ hi} non-empty, per pose."""
    _, vertex, regular = _vertices(W, F, lo, hi)
    return regular & vertex.any(axis=1)


def least_total_tensions(robot: Robot, P, R) -> np.ndarray:
    """tension_distribution at many poses at once: the tensions of least total tension with W τ + F = 0
    (eq 2, F the platform weight) and tension_min ≤ τ ≤ tension_max, shape (K, m), NaN rows where
    there are none. A linear programme's optimum is a vertex of its feasible set, so it is the
    feasible vertex of least Σ τ of the enumeration wrench_feasible uses (one linprog per pose beyond
    MAX_VERTEX_DIMENSION). A plan's poses take these tensions, as the simulator and an elastic
    calibration without tau columns do."""
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    out = np.full((len(P), robot.m), np.nan)
    if robot.m - 6 > MAX_VERTEX_DIMENSION:
        for k, (p, r) in enumerate(zip(P, R)):
            try:
                out[k] = tension_distribution(robot, p, r).tensions
            except NotWrenchFeasible:
                pass
        return out
    F = weight_wrench(robot)
    for start in range(0, len(P), CHUNK):
        s = slice(start, start + CHUNK)
        tau, vertex, regular = _vertices(
            wrench_matrix(robot, P[s], R[s]).reshape(-1, 6, robot.m), F, robot.tension_min, robot.tension_max
        )
        total = np.where(vertex, tau.sum(axis=2), np.inf)
        best = np.argmin(total, axis=1)
        found = regular & np.isfinite(total[np.arange(len(best)), best])
        chosen = np.clip(
            tau[np.arange(len(best)), best], robot.tension_min, robot.tension_max
        )  # rounding at an active bound
        out[s] = np.where(found[:, None], chosen, np.nan)
    return out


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
        if (
            np.linalg.norm(robot.anchors[i] - robot.anchors[j]) > 1e-9
            and np.linalg.norm(robot.attachments[i] - robot.attachments[j]) > 1e-9
        ):
            pairs.append((i, j))
    return np.array(pairs, int).reshape(-1, 2)


def cable_segments(robot: Robot, P, R):
    """The straight part of every cable at each pose, as (start, end) points in the base frame, each
    (K, m, 3): from the anchor a_i to the attachment point B_i = P + R b_i (eq 1), or with pulleys
    from the point A_i where the cable leaves its pulley (pulleys.py) to B_i."""
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    B = attachment_points(robot, P, R)
    A = (
        robot.pulley_geometry(P, R).leaving_points
        if robot.has_pulleys
        else np.broadcast_to(robot.anchors, B.shape)
    )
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


SUSPENDED_FLATNESS = 0.1
"""Anchors whose heights span less than this fraction of their horizontal extent are on one level:
a suspended robot, whose platform hangs below them."""


def frame_box(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners of the volume the frame encloses: the anchors' bounding box (the pulleys'
    entry points with pulleys). A suspended robot's anchors lie on one level (SUSPENDED_FLATNESS), so
    their box has no height: its volume reaches down from them to the floor, the bottom of the robot
    file's [workspace] when it has one, else z = 0 of the base frame (where frames put the floor)
    when the anchors are above it, else by their larger horizontal extent (as FK's restarts,
    kinematics.restart_positions)."""
    low, high = robot.anchors.min(axis=0).copy(), robot.anchors.max(axis=0).copy()
    horizontal = float((high[:2] - low[:2]).max())
    if high[2] - low[2] < SUSPENDED_FLATNESS * horizontal:
        if robot.workspace is not None:
            low[2] = min(low[2], float(robot.workspace.min[2]))
        else:
            low[2] = 0.0 if low[2] > 0 else high[2] - horizontal
    return low, high


def inside_frame(robot: Robot, P, R) -> np.ndarray:
    """Per pose: every attachment point inside the frame's volume (frame_box), shape (K,)."""
    B = attachment_points(robot, P, R)
    lo, hi = frame_box(robot)
    return ((B >= lo) & (B <= hi)).all(axis=(1, 2))


def check_poses(robot: Robot, P, R, clearance: float = DEFAULT_CLEARANCE) -> Candidates:
    """Every feasibility check on the poses (P, R)."""
    P, R = np.atleast_2d(np.asarray(P, float)), np.reshape(np.asarray(R, float), (-1, 3, 3))
    return Candidates(
        P,
        R,
        wrench_feasible(robot, P, R),
        cable_clearances(robot, P, R) >= clearance,
        inside_frame(robot, P, R),
    )


def distributed_tensions(robot: Robot, P, R, ids=None) -> np.ndarray:
    """The tension distribution (least total tension under the platform weight) at each pose (N, m):
    the tensions an elastic model uses when none were measured, all poses at once
    (feasibility.least_total_tensions, tension_distribution's linear programme). Raises
    NotWrenchFeasible naming the first pose without tensions (by its configuration id in ``ids``)."""

    P, R, _ = _batch(P, R)
    tau = least_total_tensions(robot, P, R)
    bad = np.flatnonzero(np.isnan(tau[:, 0]))
    if len(bad):
        where = f"configuration {ids[bad[0]]}" if ids is not None else f"pose {bad[0] + 1} of {len(P)}"
        raise NotWrenchFeasible(
            f"not wrench-feasible at {where}: no tensions in "
            f"[{robot.tension_min:g}, {robot.tension_max:g}] N balance the platform weight"
        )
    return tau


def tension_spread(robot: Robot, P, R) -> np.ndarray:
    """How the tension distribution at the poses (P, R) (least_total_tensions, the tensions an elastic
    calibration takes without tau columns) moves with the uncertainty of the geometry it is computed
    from: per anchor and attachment coordinate j of ``robot`` with a stated σ_j > 0 (one per shared
    point), (τ(θ + σ_j e_j) − τ(θ − σ_j e_j)) / 2, shape (K, m, q), q those coordinates in names order
    (anchors, then attachments). These are the columns of G Σ_θ^½ (G = ∂τ/∂θ), a central difference
    over ±1σ, so that a vertex the linear programme switches to within 1σ is counted."""
    P, R = np.atleast_2d(P), np.reshape(R, (-1, 3, 3))
    columns = []
    for field, sigma in (
        ("anchors", robot.uncertainty.anchor),
        ("attachments", robot.uncertainty.attachment),
    ):
        if not sigma:
            continue
        of, base = robot.shared_of(field), getattr(robot, field)
        for j in robot.distinct(field):
            for a in range(3):
                step = np.zeros_like(base)
                step[of == j, a] = sigma
                plus = least_total_tensions(robot.with_parameters(**{field: base + step}), P, R)
                minus = least_total_tensions(robot.with_parameters(**{field: base - step}), P, R)
                columns.append(
                    np.nan_to_num(0.5 * (plus - minus))
                )  # no tensions one σ away: that pose's column is left out
    return np.stack(columns, axis=-1) if columns else np.zeros((len(P), robot.m, 0))

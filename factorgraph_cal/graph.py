"""The factor graph of a calibration problem (§3): one Pose3 per configuration, shared parameters.

A method is a choice of factor sets:
- cable lengths (eq 1), per cable, or per configuration with its pose held (WLS with tracker poses);
- tracker pose priors (ODR, §3.1.2); parameter priors around nominal values (χ², §3.1.3);
- the gauge (self-calibration with WLS, §4.4.1).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np
from scipy.stats import chi2

from factors import (
    attachment_transform, cable_length_attachment_factor, cable_length_factor, fixed_pose_configuration_factor, gauge_factor,
    offset_from_value, offset_prior, offset_value, point_prior, pulley_configuration_factor, tracker_pose_prior,
)

from .gauge import Gauge
from .measurements import Measurements
from .robot import Robot, jacobian_pose3

METHODS = ("wls", "odr", "chi2")
KERNELS = ("welsch", "huber", "cauchy", "tukey", "gemanmcclure", "none")
OUTLIER_WEIGHT = 0.03  # the paper's scaled Gaussian is forced to zero below 3 % (§4.2.2)
OUTLIER_TAIL = 1e-5  # an inlier's whitened residual exceeds the threshold with this probability
AXES = "xyz"


def pose_key(k: int) -> int:
    """Pose of configuration k (0-based)."""
    return gtsam.symbol("x", k)


def anchor_key(i: int) -> int:
    """Anchor a_{i+1} (i 0-based)."""
    return gtsam.symbol("a", i + 1)


def offset_key(i: int) -> int:
    """Offset Δl_{i+1}, stored as β = −Δl."""
    return gtsam.symbol("l", i + 1)


def attachment_key(i: int) -> int:
    """Attachment b_{i+1}."""
    return gtsam.symbol("b", i + 1)


@dataclass(frozen=True)
class Problem:
    """What to calibrate, from which data, by which criterion."""

    robot: Robot
    """The nominal robot: initial values and priors."""
    measurements: Measurements
    """The identification configurations."""
    method: str = "odr"
    """'wls' (§3.1.1), 'odr' (§3.1.2) or 'chi2' (§3.1.3)."""
    self_calibration: bool = False
    """No tracker factors: poses are unknowns found from the cable lengths alone (§3.2.2)."""
    estimate_attachments: bool = False
    """Estimate b_i as well as a_i and Δl_i."""
    gauge: Gauge | None = None
    """Anchor components held at nominal (self-calibration with WLS), else None."""
    attachment_gauge: Gauge | None = None
    """Attachment components held (self-calibration with WLS estimating attachments), else None."""

    @property
    def poses_fixed(self) -> bool:
        """WLS with tracker poses holds every pose at its measured value (§3.1.1)."""
        return self.method == "wls" and not self.self_calibration

    def parameter_names(self) -> list[str]:
        """Estimated parameters in results order: a1.x … am.z, dl1 … dlm, then b1.x … bm.z."""
        m = self.robot.m
        names = [f"a{i + 1}.{c}" for i in range(m) for c in AXES] + [f"dl{i + 1}" for i in range(m)]
        if self.estimate_attachments:
            names += [f"b{i + 1}.{c}" for i in range(m) for c in AXES]
        return names

    def parameter_keys(self) -> list[int]:
        """GTSAM keys of the estimated parameters, in the order of parameter_names (3, 1 or 3 each)."""
        m = self.robot.m
        keys = [anchor_key(i) for i in range(m)] + [offset_key(i) for i in range(m)]
        if self.estimate_attachments:
            keys += [attachment_key(i) for i in range(m)]
        return keys

    def parameter_signs(self) -> np.ndarray:
        """+1 per name, −1 for offsets: the graph stores β = −Δl."""
        return np.array([-1.0 if n.startswith("dl") else 1.0 for n in self.parameter_names()])

    @cached_property
    def attachment_transforms(self) -> list:
        """The built-in cable factor's body-to-attachment transforms, one Pose3 per cable, shared."""
        return [attachment_transform(b) for b in self.robot.attachments]

    def held_names(self) -> list[str]:
        """Parameter names held by the gauge."""
        names = self.gauge.names("a") if self.gauge else []
        return names + (self.attachment_gauge.names("b") if self.attachment_gauge else [])


def kernel_threshold(dim: int) -> float:
    """Whitened-residual norm above which a factor of this dimension is an outlier."""
    return float(np.sqrt(chi2.ppf(1 - OUTLIER_TAIL, dim)))


def robust_noise(base, kernel: str | None, dim: int):
    """``base`` wrapped in an M-estimator, tuned so that a factor of dimension ``dim`` is cut
    like the paper's scaled Gaussian: weight 3 % at kernel_threshold(dim)."""
    if kernel in (None, "none"):
        return base
    t = kernel_threshold(dim)
    scale = t / kernel_threshold(1)
    m = gtsam.noiseModel.mEstimator
    est = {
        "welsch": lambda: m.Welsch.Create(t / np.sqrt(np.log(1 / OUTLIER_WEIGHT))),
        "huber": lambda: m.Huber.Create(1.345 * scale),
        "cauchy": lambda: m.Cauchy.Create(2.3849 * scale),
        "tukey": lambda: m.Tukey.Create(4.6851 * scale),
        "gemanmcclure": lambda: m.GemanMcClure.Create(2.5 * scale),
    }
    if kernel not in est:
        raise ValueError(f"unknown robust kernel {kernel!r}; choose one of {', '.join(KERNELS)}")
    return gtsam.noiseModel.Robust.Create(est[kernel](), base)


def wls_covariance(robot: Robot, P, R) -> np.ndarray:
    """Σ_F = σ_ρ² I + J_M Σ_M J_Mᵀ (§3.1.1): the tracker pose noise carried into the m residuals."""
    u = robot.uncertainty
    J = jacobian_pose3(robot, P, R)
    sigma_m = np.diag([u.tracker_rotation**2] * 3 + [u.tracker_position**2] * 3)
    return u.cable_length**2 * np.eye(robot.m) + J @ sigma_m @ J.T


@dataclass
class CalibrationGraph:
    """A built graph and where its cable factors are."""

    graph: gtsam.NonlinearFactorGraph
    """All factors."""
    initial: gtsam.Values
    """Initial values of every variable."""
    cable_factors: list[tuple[int, int, int | None]] = field(default_factory=list)
    """(factor index, configuration index, cable index or None for a whole-configuration factor)."""
    gauge_factors: list[int] = field(default_factory=list)
    """Indices of the gauge factors."""
    _covariance: tuple | None = field(default=None, repr=False)
    """(values, covariance) of the last parameter_covariance call."""

    def parameter_covariance(self, problem: Problem, values: gtsam.Values) -> np.ndarray:
        """parameter_covariance of this graph at ``values``, computed once per solution."""
        if self._covariance is None or self._covariance[0] is not values:
            self._covariance = (values, parameter_covariance(problem, self.graph, values))
        return self._covariance[1]


def initial_values(problem: Problem, poses) -> gtsam.Values:
    """Nominal parameters and the given poses ((P, R) arrays, ignored when poses are held)."""
    robot = problem.robot
    v = gtsam.Values()
    for i in range(robot.m):
        v.insert(anchor_key(i), robot.anchors[i].copy())
        v.insert(offset_key(i), offset_value(robot.offsets[i]))
        if problem.estimate_attachments:
            v.insert(attachment_key(i), robot.attachments[i].copy())
    if not problem.poses_fixed:
        P, R = poses
        for k in range(len(P)):
            v.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(R[k]), P[k]))
    return v


def configuration_factors(problem: Problem, k: int, pose_index: int, kernel: str | None = None, fixed_pose=None) -> list:
    """The factors of configuration k of problem.measurements, its pose keyed pose_key(pose_index):
    [(factor, cable index or None for a whole-configuration factor, or 'tracker')].

    ``fixed_pose`` (P, R): hold the pose there with cable noise only (Algorithm 1's identification
    step); WLS with tracker poses holds the tracker pose with Σ_F (§3.1.1)."""
    robot, meas = problem.robot, problem.measurements
    u, m = robot.uncertainty, robot.m
    a_keys = [anchor_key(i) for i in range(m)]
    l_keys = [offset_key(i) for i in range(m)]
    b_keys = [attachment_key(i) for i in range(m)] if problem.estimate_attachments else None
    if problem.poses_fixed or fixed_pose is not None:
        P, R = (meas.tracker_positions[k], meas.tracker_rotations[k]) if fixed_pose is None else fixed_pose
        cov = wls_covariance(robot, P, R) if fixed_pose is None else u.cable_length**2 * np.eye(m)
        noise = robust_noise(gtsam.noiseModel.Gaussian.Covariance(cov), kernel, m)
        if robot.has_pulleys:
            return [(pulley_configuration_factor(None, a_keys, l_keys, b_keys, meas.rho[k], robot.attachments, robot.pulley_radius,
                                                 robot.pulley_axis, noise, fixed_pose=(P, R)), None)]
        return [(fixed_pose_configuration_factor(a_keys, l_keys, b_keys, P, R, meas.rho[k], robot.attachments, noise), None)]
    x = pose_key(pose_index)
    if robot.has_pulleys:  # swivelling pulleys: one factor for all the configuration's cables
        noise = robust_noise(gtsam.noiseModel.Isotropic.Sigma(m, u.cable_length), kernel, m)
        out = [(pulley_configuration_factor(x, a_keys, l_keys, b_keys, meas.rho[k], robot.attachments, robot.pulley_radius,
                                            robot.pulley_axis, noise), None)]
    else:
        noise = robust_noise(gtsam.noiseModel.Isotropic.Sigma(1, u.cable_length), kernel, 1)
        out = []
        for i in range(m):
            if b_keys is None:
                f = cable_length_factor(x, a_keys[i], l_keys[i], meas.rho[k, i], problem.attachment_transforms[i], noise)
            else:
                f = cable_length_attachment_factor(x, a_keys[i], l_keys[i], b_keys[i], meas.rho[k, i], noise)
            out.append((f, i))
    if not problem.self_calibration and meas.has_tracker[k]:
        out.append((tracker_pose_prior(x, meas.tracker_positions[k], meas.tracker_rotations[k], u.tracker_position, u.tracker_rotation), "tracker"))
    return out


def parameter_factors(problem: Problem) -> tuple[list, list]:
    """(χ² priors, gauge factors) of the shared parameters."""
    robot, m = problem.robot, problem.robot.m
    u = robot.uncertainty
    priors, gauges = [], []
    if problem.method == "chi2":
        for i in range(m):
            priors.append(point_prior(anchor_key(i), robot.anchors[i], u.anchor))
            priors.append(offset_prior(offset_key(i), robot.offsets[i], u.offset))
            if problem.estimate_attachments:
                priors.append(point_prior(attachment_key(i), robot.attachments[i], u.attachment))
    for gauge, key, points in ((problem.gauge, anchor_key, robot.anchors), (problem.attachment_gauge, attachment_key, robot.attachments)):
        if gauge is not None:
            mask = gauge.mask(m)
            gauges += [gauge_factor(key(i), points[i], mask[i]) for i in np.flatnonzero(mask.any(axis=1))]
    return priors, gauges


def build_graph(problem: Problem, initial: gtsam.Values, kernel: str | None = None, fixed_poses=None) -> CalibrationGraph:
    """The factor graph of ``problem``: every configuration's factors, then the parameter factors.
    ``fixed_poses`` (P, R): hold these poses (Algorithm 1's identification step)."""
    g = CalibrationGraph(gtsam.NonlinearFactorGraph(), initial)
    for k in range(len(problem.measurements)):
        fixed = None if fixed_poses is None else (fixed_poses[0][k], fixed_poses[1][k])
        for factor, cable in configuration_factors(problem, k, k, kernel, fixed):
            if cable != "tracker":
                g.cable_factors.append((g.graph.size(), k, cable))
            g.graph.add(factor)
    priors, gauges = parameter_factors(problem)
    for f in priors:
        g.graph.add(f)
    for f in gauges:
        g.gauge_factors.append(g.graph.size())
        g.graph.add(f)
    return g


def innovation_ratio(problem: Problem, k: int, parameters: gtsam.Values, covariance: np.ndarray, pose=None) -> float:
    """χ² innovation test of configuration k of ``problem`` against parameter estimates and their
    joint covariance (GTSAM's variables, in parameter_keys order): the ratio of ‖r‖_S to its
    threshold (≤ 1: consistent). Its pose, started at ``pose`` = (P, R), is eliminated; in whitened
    units S = I + J_θ Σ_θ J_θᵀ."""
    keys = problem.parameter_keys()
    values = gtsam.Values()
    for key in keys:
        values.insert(key, parameters.atDouble(key) if gtsam.Symbol(key).chr() == ord("l") else parameters.atPoint3(key))
    ordering = gtsam.Ordering()
    npose = 0 if problem.poses_fixed else 6
    if npose:
        values.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(pose[1]), pose[0]))
        ordering.push_back(pose_key(k))
    for key in keys:
        ordering.push_back(key)
    graph = gtsam.NonlinearFactorGraph()
    for factor, _ in configuration_factors(problem, k, k):
        graph.add(factor)
    A, b = graph.linearize(values).jacobian(ordering)
    At, Ax = A[:, npose:], A[:, :npose]
    W = np.linalg.inv(np.eye(len(b)) + At @ covariance @ At.T)
    if npose:
        WAx = W @ Ax
        W = W - WAx @ np.linalg.solve(Ax.T @ WAx, WAx.T)
    return float(np.sqrt(max(float(b @ W @ b), 0.0)) / kernel_threshold(len(b) - npose))


def elimination_ordering(values: gtsam.Values) -> gtsam.Ordering:
    """Poses first, shared parameters last: eliminating a pose touches only its configuration's
    factors, and what is left is the parameters' reduced system (the Schur complement). No COLAMD."""
    keys = list(values.keys())
    ordering = gtsam.Ordering()
    for key in sorted(keys, key=lambda k: gtsam.Symbol(k).chr() != ord("x")):
        ordering.push_back(key)
    return ordering


def parameter_information(problem: Problem, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
    """The graph linearised at ``values`` with every pose eliminated: the information on the shared
    parameters alone. Raises RuntimeError when a pose is not determined."""
    lin = graph.linearize(values)
    if problem.poses_fixed:
        return lin
    poses = gtsam.Ordering()
    for k in range(len(problem.measurements)):
        poses.push_back(pose_key(k))
    return lin.eliminatePartialSequential(poses)[1]


def parameter_covariance(problem: Problem, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> np.ndarray:
    """Joint marginal covariance of the parameters (parameter_keys order, GTSAM's variables), from
    gtsam.Marginals on their information with the poses eliminated: the same matrix as Marginals on
    the whole graph, at a fraction of the cost. Raises RuntimeError when it is singular."""
    keys = gtsam.KeyVector(problem.parameter_keys())
    reduced = parameter_information(problem, graph, values)
    return joint_parameter_covariance(gtsam.Marginals(reduced, values).jointMarginalCovariance(keys))


def joint_parameter_covariance(joint) -> np.ndarray:
    """The dense covariance of a gtsam JointMarginal, in the order of the keys it was asked for."""
    return np.array(joint.fullMatrix())


def robot_from_values(problem: Problem, values: gtsam.Values) -> Robot:
    """The nominal robot with the estimated parameters of ``values``."""
    m = problem.robot.m
    return problem.robot.with_parameters(
        anchors=np.array([values.atPoint3(anchor_key(i)) for i in range(m)]),
        offsets=np.array([offset_from_value(values.atDouble(offset_key(i))) for i in range(m)]),
        attachments=np.array([values.atPoint3(attachment_key(i)) for i in range(m)]) if problem.estimate_attachments else None,
    )


def poses_from_values(values: gtsam.Values, n: int):
    """(P, R) arrays of the n configuration poses."""
    poses = [values.atPose3(pose_key(k)) for k in range(n)]
    return np.array([p.translation() for p in poses]), np.array([p.rotation().matrix() for p in poses])

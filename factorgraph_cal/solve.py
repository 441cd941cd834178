"""Calibration (§3, §4.4): complete identification (Algorithm 2) or alternating (Algorithm 1),
covariances from gtsam.Marginals, identifiability, outliers, validation → Result."""
from __future__ import annotations

from dataclasses import dataclass, replace

import gtsam
import numpy as np
from scipy.stats import chi2 as chi2_distribution

from .gauge import PAPER_CHOICE, choose_gauge
from .graph import (
    KERNELS, METHODS, CalibrationGraph, Problem, anchor_key, attachment_key, build_graph, initial_values,
    elimination_ordering, innovation_ratio, kernel_threshold, offset_key, pose_key, poses_from_values,
    robot_from_values,
)
from . import levenberg_marquardt
from .identifiability import Identifiability, NotIdentifiable, analyse, analyse_information, weakest_as_unobserved
from .kinematics import forward_kinematics
from .measurements import IDENTIFICATION, VALIDATION, Measurements
from .robot import Robot, calibration_residuals
from .validation import DisplacementErrors, displacement_errors, equation_residuals, register_frame

SCHEMES = ("complete", "alternating")
ESTIMATES = ("anchors", "offsets", "attachments")
RELATIVE_TOLERANCE = 1e-10
CORRELATED_PAIRS = 10
LM_LAMBDA_MAX = 1e12
LM_LAMBDA_INITIAL = 1e-9
MAX_OUTLIER_FRACTION = 1 / 3  # more flagged configurations than this: the screening broke down
CHI2_WARNING_TAIL = 1e-3  # a χ² this far in the upper tail is reported
REDESCENDING = ("welsch", "tukey", "gemanmcclure")


class ProblemError(ValueError):
    """A calibration request that cannot be served as asked (bad option combination or data)."""


@dataclass(frozen=True)
class Stage:
    """One optimisation run."""

    name: str
    """'least squares', 'robust (welsch)', 'without outliers', …"""
    iterations: int
    """LM iterations (alternating: outer FK/identification rounds)."""
    initial_error: float
    """Graph error ½Σ‖whitened residual‖² before."""
    final_error: float
    """And after."""
    converged: bool
    """Stopped on the tolerance, not the iteration limit."""


@dataclass(frozen=True)
class Outlier:
    """A configuration whose cable lengths the robust solution rejects."""

    config: str
    """Configuration id."""
    cables: list[int]
    """1-based cables whose whitened residual exceeds the threshold (empty: the configuration as a whole)."""
    residual: float
    """Largest whitened residual (σ units)."""


@dataclass(frozen=True)
class Result:
    """A calibration: parameters with their certainty, residuals, outliers, validation."""

    method: str
    """'wls', 'odr' or 'chi2'."""
    self_calibration: bool
    """Cable lengths only."""
    scheme: str
    """'complete' (Algorithm 2) or 'alternating' (Algorithm 1)."""
    robust: str
    """The robust kernel used to flag outliers, or 'none'."""
    converged: bool
    """The final optimisation stopped on its tolerance."""
    iterations: int
    """Iterations of the final optimisation."""
    stages: list[Stage]
    """Every optimisation run, in order."""
    nominal: Robot
    """The robot calibrated from."""
    robot: Robot
    """The identified robot."""
    gauge: list[str] | None
    """Parameters held at nominal to fix the frame, or None."""
    gauge_note: str | None
    """Why this gauge (when the paper's choice was not taken)."""
    names: list[str]
    """Estimated parameters: a1.x … dl1 … (b1.x …)."""
    covariance: np.ndarray
    """Their joint covariance (m², from gtsam.Marginals); zero rows for held components."""
    identifiability: Identifiability
    """Rank, condition number, base parameters at the solution."""
    outliers: list[Outlier]
    """Configurations removed before the final solve."""
    identification_ids: list[str]
    """Configurations used in the final solve."""
    initial_residuals: np.ndarray
    """|f_{k,i}| with the nominal parameters at the initial poses, identification inliers, m."""
    final_residuals: np.ndarray
    """|f_{k,i}| with the identified parameters at the final poses, m."""
    initial_costs: np.ndarray
    """Per identification configuration: ½Σ_i (f_{k,i}/σ_ρ)² before."""
    final_costs: np.ndarray
    """And after."""
    validation_ids: list[str]
    """Held-out configurations."""
    validation_initial: np.ndarray | None
    """|f| of validation configurations with the nominal parameters (self-calibration: at FK_LS), m."""
    validation_final: np.ndarray | None
    """And with the identified parameters."""
    displacement_initial: DisplacementErrors | None
    """§4.4.4 errors with the nominal parameters (None without validation tracker poses)."""
    displacement_final: DisplacementErrors | None
    """And with the identified parameters."""
    registration: str | None
    """How a self-calibrated frame was registered to the tracker's for the displacement errors."""
    chi2: float
    """Σ‖whitened residual‖² of the final solution (gauge factors left out)."""
    dof: int
    """Its degrees of freedom: measurement rows (cables, tracker, priors) minus free unknowns."""
    pose_ids: list[str]
    """Every configuration of the input, in order."""
    positions: np.ndarray
    """Its pose after calibration: estimated (identification) or FK_LS with the identified robot."""
    rotations: np.ndarray
    """Rotation matrices of those poses."""
    pose_residual_rms: np.ndarray
    """RMS cable residual at each pose with the identified robot, m."""
    warnings: list[str]
    """Things the user should know."""

    @property
    def sigmas(self) -> np.ndarray:
        """Standard deviation of every estimated parameter."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    def sigma(self, name: str) -> float:
        """σ of one parameter by name ('a3.z', 'dl3', 'b1.x')."""
        return float(self.sigmas[self.names.index(name)])

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix (0 where a σ is 0)."""
        s = self.sigmas
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.covariance / np.outer(s, s)
        return np.nan_to_num(c)

    def correlated_pairs(self, n: int = CORRELATED_PAIRS) -> list[tuple[str, str, float]]:
        """The n most correlated parameter pairs."""
        c = self.correlation
        i, j = np.triu_indices(len(self.names), 1)
        order = np.argsort(-np.abs(c[i, j]))[:n]
        return [(self.names[i[k]], self.names[j[k]], float(c[i[k], j[k]])) for k in order]


def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int, name: str, python_driven: bool = False,
        batch=None):
    if python_driven:  # per-configuration CustomFactors (pulleys): O(N²) inside C++ LM, flat when Python drives it
        out = levenberg_marquardt.optimize(
            graph, values, elimination_ordering(values), max_iterations=max_iterations, relative_tolerance=RELATIVE_TOLERANCE,
            absolute_tolerance=1e-12, lambda_initial=LM_LAMBDA_INITIAL, lambda_max=LM_LAMBDA_MAX, batch=batch)
        converged = out.iterations < max_iterations and out.lambda_ < LM_LAMBDA_MAX
        return out.values, Stage(name, out.iterations, float(out.initial_error), out.error, bool(converged))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(RELATIVE_TOLERANCE)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(max_iterations)
    params.setDiagonalDamping(True)  # Marquardt's scaling: the whitened curvature spans many decades
    params.setUseFixedLambdaFactor(False)  # Nielsen's adaptive λ: fewest iterations in weakly observed problems
    params.setlambdaUpperBound(LM_LAMBDA_MAX)
    params.setlambdaInitial(LM_LAMBDA_INITIAL)  # relative to the diagonal: a Gauss–Newton first step
    params.setOrdering(elimination_ordering(values))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    before = graph.error(values)
    out = opt.optimize()
    converged = opt.iterations() < max_iterations and opt.lambda_() < params.getlambdaUpperBound()
    return out, Stage(name, int(opt.iterations()), float(before), float(graph.error(out)), bool(converged))


def _parameter_values(problem: Problem, values: gtsam.Values) -> gtsam.Values:
    out = gtsam.Values()
    for i in range(problem.robot.m):
        out.insert(anchor_key(i), values.atPoint3(anchor_key(i)))
        out.insert(offset_key(i), values.atDouble(offset_key(i)))
        if problem.estimate_attachments:
            out.insert(attachment_key(i), values.atPoint3(attachment_key(i)))
    return out


def _with_poses(problem: Problem, params: gtsam.Values, P, R) -> gtsam.Values:
    out = gtsam.Values(params)
    for k in range(len(P)):
        out.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(R[k]), P[k]))
    return out


def _optimise(problem: Problem, values: gtsam.Values, kernel, scheme: str, max_iterations: int, name: str, graph=None):
    """One solve of ``problem`` from ``values``: complete identification, or Algorithm 1.
    Returns the values, the Stage and the complete graph (``graph`` if given: it is reused)."""
    cg = graph or build_graph(problem, values, kernel)
    if scheme == "complete":
        batch = levenberg_marquardt.pulley_batch(problem, cg)
        return (*_lm(cg.graph, values, max_iterations, name, problem.robot.has_pulleys, batch), cg)
    n = len(problem.measurements)
    P, R = poses_from_values(values, n)
    params = _parameter_values(problem, values)
    before = cg.graph.error(values)
    previous = np.inf
    for rounds in range(1, max_iterations + 1):
        fk = forward_kinematics(robot_from_values(problem, params), problem.measurements.rho, initial=(P, R))
        P, R = fk.positions, fk.rotations
        params, stage = _lm(build_graph(problem, params, kernel, fixed_poses=(P, R)).graph, params, max_iterations, name,
                            problem.robot.has_pulleys)
        if abs(previous - stage.final_error) <= RELATIVE_TOLERANCE * max(stage.final_error, 1e-300):
            break
        previous = stage.final_error
    out = _with_poses(problem, params, P, R)
    return out, Stage(name, rounds, float(before), float(cg.graph.error(out)), rounds < max_iterations), cg


def _flag_outliers(problem: Problem, cg: CalibrationGraph, values: gtsam.Values) -> list[Outlier]:
    """Configurations with a whitened cable residual past the scaled Gaussian's 3 % point."""
    worst: dict[int, list] = {}
    for index, k, cable in cg.cable_factors:
        r = cg.graph.at(index).whitenedError(values)
        norm = float(np.linalg.norm(r))
        if norm > kernel_threshold(len(r)):
            entry = worst.setdefault(k, [[], 0.0])
            if cable is not None:
                entry[0].append(cable + 1)
            entry[1] = max(entry[1], norm)
    ids = problem.measurements.ids
    return [Outlier(ids[k], sorted(c), r) for k, (c, r) in sorted(worst.items())]


def _screen(problem: Problem, values, robust: str, scheme: str, max_iterations: int, stages: list):
    """The robust solution and the configurations it rejects. A redescending kernel is warm-started
    by the convex Huber kernel (least squares would be dragged far off by gross errors). WLS
    self-calibration screens with the χ² priors, which keep its weakly observed directions from
    wandering while outliers are present."""
    screen = replace(problem, method="chi2") if problem.self_calibration and problem.method == "wls" else problem
    label = " with χ² priors" if screen is not problem else ""
    for kernel in (["huber"] if robust in REDESCENDING else []) + [robust]:
        values, stage, _ = _optimise(screen, values, kernel, scheme, max_iterations, f"robust ({kernel}){label}")
        stages.append(stage)
    return values, _flag_outliers(screen, build_graph(screen, values), values)


def _consistent_suspects(problem: Problem, solved: Problem, values: gtsam.Values, cg: CalibrationGraph, suspects) -> set:
    """The flagged configurations that pass the innovation test against the solution without them."""
    try:
        covariance = cg.parameter_covariance(solved, values)
    except RuntimeError:  # the solution without them is not determined: keep them out, identifiability will say why
        return set()
    robot = robot_from_values(solved, values)
    ident = problem.measurements
    back = set()
    for c in suspects:
        k = ident.ids.index(c)
        pose = None
        if not problem.poses_fixed:
            if not problem.self_calibration and ident.has_tracker[k]:
                pose = (ident.tracker_positions[k], ident.tracker_rotations[k])
            else:
                fk = forward_kinematics(robot, ident.rho[k : k + 1])
                pose = (fk.positions[0], fk.rotations[0])
        if innovation_ratio(problem, k, values, covariance, pose) <= 1.0:
            back.add(c)
    return back


def _subset_poses(full: Measurements, part: Measurements, P, R):
    index = {c: k for k, c in enumerate(full.ids)}
    rows = [index[c] for c in part.ids]
    return P[rows], R[rows]


def _solve_without(problem: Problem, P0, R0, flagged: list[Outlier], scheme, max_iterations, stages, graph=None):
    """Least squares afresh from the nominal values without the flagged configurations; a flagged
    configuration consistent with that solution is put back and the solve repeated once.
    ``graph``: the complete graph of ``problem`` from its nominal values, reused when nothing is flagged."""
    ident = problem.measurements
    outliers = list(flagged)
    for attempt in range(2):
        kept = ident.without(o.config for o in outliers)
        if len(kept) == 0:
            raise ProblemError("every identification configuration was flagged as an outlier")
        current = replace(problem, measurements=kept)
        # the final solve starts from the nominal values: its result is that of the inliers alone
        reuse = graph is not None and not outliers
        values = graph.initial if reuse else initial_values(current, _subset_poses(ident, kept, P0, R0))
        name = "least squares" + (" without outliers" if outliers else "")
        values, stage, cg = _optimise(current, values, None, scheme, max_iterations, name, graph if reuse else None)
        stages.append(stage)
        if not outliers or attempt == 1:
            break
        back = _consistent_suspects(problem, current, values, cg, [o.config for o in outliers])
        if not back:
            break
        outliers = [o for o in outliers if o.config not in back]
    return current, values, outliers, cg


def check_options(robot: Robot, method, self_calibration, robust, estimate, scheme="complete"):
    """Raise ProblemError for an option combination that cannot be served."""
    if method not in METHODS:
        raise ProblemError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if robust not in KERNELS:
        raise ProblemError(f"unknown robust kernel {robust!r}; choose one of {', '.join(KERNELS)}")
    if scheme not in SCHEMES:
        raise ProblemError(f"unknown scheme {scheme!r}; choose one of {', '.join(SCHEMES)}")
    unknown = set(estimate) - set(ESTIMATES)
    if unknown or not {"anchors", "offsets"} <= set(estimate):
        raise ProblemError(f"--estimate takes anchors,offsets or anchors,offsets,attachments, not {','.join(estimate)}")
    if self_calibration and robot.m <= 6:
        raise ProblemError(
            f"self-calibration needs at least 7 cables, this robot has {robot.m}: with 6 cables the lengths "
            "fix the pose exactly and leave no redundant equation to identify parameters from (eq 9)")
    if self_calibration and method == "odr":
        raise ProblemError("odr weighs the tracker poses, which self-calibration does not use: choose wls or chi2")
    if scheme == "alternating" and not self_calibration:
        raise ProblemError("the alternating scheme is Algorithm 1 of self-calibration (§3.2.2): use it with --self")


def _check(robot: Robot, meas: Measurements, method, self_calibration, robust, estimate, scheme):
    check_options(robot, method, self_calibration, robust, estimate, scheme)
    ident = meas.of_set(IDENTIFICATION)
    if len(ident) == 0:
        raise ProblemError("no identification configurations (every row is set = validation)")
    if method == "wls" and not self_calibration and not ident.has_tracker.all():
        missing = ident.ids[int(np.flatnonzero(~ident.has_tracker)[0])]
        raise ProblemError(f"wls calibration holds every pose at its tracker measurement, but configuration {missing} has none (use odr, or --self)")
    return ident, meas.of_set(VALIDATION)


def _initial_poses(robot: Robot, ident: Measurements, self_calibration: bool, warnings: list):
    """Tracker poses where there are (calibration), FK_LS with the nominal parameters elsewhere."""
    use_tracker = ident.has_tracker if not self_calibration else np.zeros(len(ident), bool)
    P, R = ident.tracker_positions.copy(), ident.tracker_rotations.copy()
    bad = np.zeros(len(ident), bool)
    if (~use_tracker).any():
        fk = forward_kinematics(robot, ident.rho[~use_tracker])
        P[~use_tracker], R[~use_tracker] = fk.positions, fk.rotations
        bad[~use_tracker] = ~fk.converged
    if bad.any():
        warnings.append(f"FK_LS with the nominal parameters did not converge for {', '.join(np.array(ident.ids)[bad])}: "
                        "the nominal parameters may be too rough to start from (§4.4.3)")
    return P, R


def _gauges(robot: Robot, method: str, self_calibration: bool, attachments: bool):
    if not (self_calibration and method == "wls"):
        return None, None, None
    gauge = choose_gauge(robot.anchors)
    note = None
    if gauge.held != PAPER_CHOICE:
        note = (f"the paper's a1.x a1.y a1.z a2.y a2.z a3.z is {gauge.paper_choice_ratio:.1e} times as well conditioned "
                f"as the best choice here (a1, a2, a3 nearly aligned or sharing a post): held {' '.join(gauge.names())} instead")
    return gauge, (choose_gauge(robot.attachments) if attachments else None), note


def calibrate(
    robot: Robot,
    measurements: Measurements,
    method: str = "odr",
    self_calibration: bool = False,
    robust: str = "welsch",
    estimate=("anchors", "offsets"),
    scheme: str = "complete",
    max_iterations: int = 200,
) -> Result:
    """Identify the parameters of ``robot`` (nominal) from ``measurements``.

    Raises ProblemError for a request that cannot be served and NotIdentifiable when the data cannot
    separate some parameters (the message names them).
    """
    ident, val = _check(robot, measurements, method, self_calibration, robust, estimate, scheme)
    warnings: list[str] = []
    attachments = "attachments" in estimate
    gauge, b_gauge, gauge_note = _gauges(robot, method, self_calibration, attachments)
    problem = Problem(robot, ident, method, self_calibration, attachments, gauge, b_gauge)
    P0, R0 = _initial_poses(robot, ident, self_calibration, warnings)
    values0 = initial_values(problem, (P0, R0))
    graph0 = build_graph(problem, values0)
    ident_report = analyse(problem, graph0)
    if not ident_report.identifiable:
        raise NotIdentifiable(ident_report, ident_report.explain())

    stages: list[Stage] = []
    flagged = _screen(problem, values0, robust, scheme, max_iterations, stages)[1] if robust != "none" else []
    if len(flagged) > MAX_OUTLIER_FRACTION * len(ident):
        warnings.append(f"the robust screening ({robust}) flagged {len(flagged)} of the {len(ident)} identification configurations: "
                        "more than a third cannot all be outliers, so it broke down (the nominal parameters are probably too rough "
                        "for these outliers). None was removed; check the worst configurations by hand")
        flagged = []
    problem, values, outliers, final = _solve_without(problem, P0, R0, flagged, scheme, max_iterations, stages, graph0)
    P0, R0 = _subset_poses(ident, problem.measurements, P0, R0)
    covariance, report = _covariance(problem, final, values)
    chi2_value, dof = _chi2(problem, final, values)
    warnings += _chi2_warning(chi2_value, dof)
    identified = robot_from_values(problem, values)
    ident = problem.measurements
    Pf, Rf = (ident.tracker_positions, ident.tracker_rotations) if problem.poses_fixed else poses_from_values(values, len(ident))
    if problem.poses_fixed:
        P0, R0 = Pf, Rf
    sigma = robot.uncertainty.cable_length
    initial_res = calibration_residuals(robot, P0, R0, ident.rho)
    final_res = calibration_residuals(identified, Pf, Rf, ident.rho)

    use_tracker = not self_calibration
    v_init = equation_residuals(robot, val, use_tracker) if len(val) else None
    v_final = equation_residuals(identified, val, use_tracker) if len(val) else None
    pose_ids, positions, rotations, rms = _all_poses(identified, measurements, ident, Pf, Rf)
    frames, registration = (None, None), None
    if self_calibration and len(val) and ident.has_tracker.sum() >= 3:
        has = ident.has_tracker
        frames = (register_frame(P0[has], ident.tracker_positions[has]), register_frame(Pf[has], ident.tracker_positions[has]))
        registration = (f"the self-calibrated base frame was rotated onto the tracker's by a rigid fit of the "
                        f"{int(has.sum())} identification poses to their tracker positions (no validation data used)")
    return Result(
        method=method, self_calibration=self_calibration, scheme=scheme, robust=robust,
        converged=stages[-1].converged, iterations=stages[-1].iterations, stages=stages,
        nominal=robot, robot=identified, gauge=gauge.names() + (b_gauge.names("b") if b_gauge else []) if gauge else None,
        gauge_note=gauge_note, names=problem.parameter_names(), covariance=covariance, identifiability=report,
        outliers=outliers, identification_ids=list(ident.ids),
        initial_residuals=np.abs(initial_res), final_residuals=np.abs(final_res),
        initial_costs=0.5 * ((initial_res / sigma) ** 2).sum(axis=1), final_costs=0.5 * ((final_res / sigma) ** 2).sum(axis=1),
        validation_ids=list(val.ids), validation_initial=v_init, validation_final=v_final,
        displacement_initial=displacement_errors(robot, val, frames[0]) if len(val) else None,
        displacement_final=displacement_errors(identified, val, frames[1]) if len(val) else None,
        registration=registration, chi2=chi2_value, dof=dof,
        pose_ids=pose_ids, positions=positions, rotations=rotations, pose_residual_rms=rms, warnings=warnings,
    )


def _chi2(problem: Problem, cg: CalibrationGraph, values: gtsam.Values) -> tuple[float, int]:
    """χ² of the whitened residuals at the solution and its degrees of freedom."""
    value = 2 * (cg.graph.error(values) - sum(cg.graph.at(i).error(values) for i in cg.gauge_factors))
    return float(value), degrees_of_freedom(problem)


def _chi2_warning(value: float, dof: int) -> list[str]:
    """A solution whose χ² is far above its degrees of freedom is not to be trusted as it stands."""
    if dof <= 0 or chi2_distribution.sf(value, dof) >= CHI2_WARNING_TAIL:
        return []
    return [f"χ² = {value:.1f} for {dof} degrees of freedom (p = {chi2_distribution.sf(value, dof):.1g}): the solution does not fit the data "
            "to its stated σ. The σ in the robot file may be too small, some outliers may remain (--robust), or the solve "
            "stopped in a local minimum because the nominal parameters are too rough to start from (§4.4.3)"]


def degrees_of_freedom(problem: Problem) -> int:
    """Measurement rows (cables, tracker, priors) minus free unknowns (parameters not held, poses)."""
    meas, m = problem.measurements, problem.robot.m
    rows = len(meas) * m
    if not problem.poses_fixed and not problem.self_calibration:
        rows += 6 * int(meas.has_tracker.sum())
    if problem.method == "chi2":
        rows += 4 * m + (3 * m if problem.estimate_attachments else 0)
    unknowns = len(problem.parameter_names()) - len(problem.held_names()) + (0 if problem.poses_fixed else 6 * len(meas))
    return rows - unknowns


def _covariance(problem: Problem, cg: CalibrationGraph, values) -> tuple[np.ndarray, Identifiability]:
    """Joint marginal covariance of the parameters from gtsam.Marginals (user signs, held components
    exactly zero) and the identifiability at the solution, from its inverse on the free parameters."""
    try:
        C = cg.parameter_covariance(problem, values)
    except RuntimeError:
        report = weakest_as_unobserved(analyse(problem, cg, values))
        raise NotIdentifiable(report, report.explain()) from None
    s = problem.parameter_signs()
    C = C * np.outer(s, s)
    names = problem.parameter_names()
    held = [names.index(n) for n in problem.held_names()]
    free = np.setdiff1d(np.arange(len(names)), held)
    information = np.zeros_like(C)
    information[np.ix_(free, free)] = np.linalg.inv(C[np.ix_(free, free)])
    report = analyse_information(problem, information)
    if not report.identifiable:
        raise NotIdentifiable(report, report.explain())
    C[held, :] = 0.0
    C[:, held] = 0.0
    return C, report


def _all_poses(identified: Robot, measurements: Measurements, ident: Measurements, Pf, Rf):
    """Every input configuration's pose: estimated where identified, FK_LS with the identified robot elsewhere."""
    P, R = np.empty((len(measurements), 3)), np.empty((len(measurements), 3, 3))
    index = {c: k for k, c in enumerate(measurements.ids)}
    rows = [index[c] for c in ident.ids]
    P[rows], R[rows] = Pf, Rf
    other = np.setdiff1d(np.arange(len(measurements)), rows)
    if len(other):
        fk = forward_kinematics(identified, measurements.rho[other])
        P[other], R[other] = fk.positions, fk.rotations
    rms = np.sqrt(np.mean(calibration_residuals(identified, P, R, measurements.rho) ** 2, axis=1))
    return list(measurements.ids), P, R, rms

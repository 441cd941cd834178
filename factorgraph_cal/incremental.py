"""Incremental calibration with gtsam.ISAM2: configurations arrive one by one (or in batches).

The same problem, graph builder, methods and outlier logic as batch (solve.py):
- identification configurations are buffered until the buffer is identifiable; then the buffer is
  solved like batch (robust screening, least squares on the inliers) and iSAM2 starts from that graph;
- a new configuration's pose starts at its tracker pose, or at FK_LS with the current parameters;
  it joins the graph if it is consistent with the current estimate (the batch re-test), else it is
  kept as an outlier and tested again after every update;
- validation configurations are stored, never used for identification.
At the end of a stream the graph holds the same inlier factors as batch, so the estimate agrees.

A numerical failure of GTSAM (an indeterminate linear system, a solve that flags every
configuration) never escapes: every configuration given is kept, the session's ``state`` and
``warnings`` say what happened, and the engine re-bootstraps with one batch solve of every
configuration accepted so far, at once or when more data arrive.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from .graph import (
    indeterminate_key,
    TARGETS, Problem, build_graph, condition_on_gauge, configuration_factors, initial_values, innovation_ratio, joint_parameter_covariance,
    kernel_threshold, parameter_factors, pose_key, pose_rows, poses_from_values, robot_from_values,
)
from .consider import consider_at, held_groups
from .identifiability import NotIdentifiable, analyse, unseen_targets
from .kinematics import forward_kinematics
from .measurements import IDENTIFICATION, Measurements
from .robot import Robot
from .pipeline import (
    MAX_OUTLIER_FRACTION, ProblemError, calibration_problem, check_options, degrees_of_freedom, screen, solve_without,
)
from .tracker_frame import start_poses

RELINEARIZE_THRESHOLD = 1e-3  # streaming: fast updates; polish() relinearises everything when asked
REFINE_TOLERANCE = 1e-10  # m: settle() updates until no parameter moves more than this
POLISH_THRESHOLD = 0.0  # polish(): relinearise every variable at every update
REFINE_ROUNDS = 20
RETRY_GROWTH = 0.1  # after a failed bootstrap, try again once the buffer grew by this fraction (at least one row)

STEPS = {"_identification_added": "update", "_audit_and_polish": "refine", "covariance": "covariance",
         "_parameters_and_sigmas": "marginals", "_try_start": "bootstrap"}
MAX_WARNINGS = 20  # the most recent are kept

COLLECTING, TRACKING, DEGRADED = "collecting", "tracking", "degraded"
STATES = (COLLECTING, TRACKING, DEGRADED)
"""collecting: not identifiable yet (buffering); tracking: iSAM2 runs; degraded: a numerical failure
left no estimate, the engine retries from the accepted data when more arrive."""
NUMERICAL_FAILURES = (RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError, NotIdentifiable)
"""What GTSAM and the batch solver raise on data they cannot take (ProblemError is a ValueError)."""


def stack_measurements(parts: list[Measurements]) -> Measurements:
    """The configurations of ``parts`` one after another (tensions kept when every part has them;
    tracker target points kept when any part has them, NaN — not seen — in the parts without)."""
    targets = max((p.target_points.shape[1] for p in parts if p.target_points is not None), default=0)

    def points(p: Measurements) -> np.ndarray:
        out = np.full((len(p), targets, 3), np.nan)
        if p.target_points is not None:
            out[:, : p.target_points.shape[1]] = p.target_points
        return out

    return Measurements(
        ids=tuple(i for p in parts for i in p.ids),
        rho=np.vstack([p.rho for p in parts]),
        tracker_positions=np.vstack([p.tracker_positions for p in parts]),
        tracker_rotations=np.vstack([p.tracker_rotations for p in parts]),
        tensions=None if any(p.tensions is None for p in parts) else np.vstack([p.tensions for p in parts]),
        sets=np.concatenate([p.sets for p in parts]),
        target_points=np.vstack([points(p) for p in parts]) if targets else None,
    )


@dataclass(frozen=True)
class Estimate:
    """The session's state after an update."""

    configurations: int
    """Configurations received (identification and validation)."""
    identifiable: bool
    """The identification configurations so far determine every parameter."""
    free: list[str]
    """Parameters the data do not determine yet (empty once identifiable)."""
    robot: Robot | None
    """The current estimate (None before identifiable)."""
    names: list[str]
    """Estimated parameter names."""
    sigmas: np.ndarray | None
    """Their marginal σ (0 for held components)."""
    outliers: list[str]
    """Identification configurations kept out of the graph."""
    state: str = COLLECTING
    """collecting, tracking or degraded (STATES)."""
    warnings: list[str] = field(default_factory=list)
    """Numerical failures met and how the session recovered, oldest first; then, once identifiable, the
    parameters the data determine worse than their prior (results.prior_warnings, as batch says it)."""


class IncrementalCalibration:
    """An iSAM2 calibration session."""

    def __init__(self, robot: Robot, method: str = "odr", self_calibration: bool = False, robust: str = "welsch",
                 estimate=("anchors", "offsets"), target_sigma: float | None = None):
        check_options(robot, method, self_calibration, robust, estimate)
        if target_sigma is not None and not target_sigma > 0:
            raise ProblemError(f"target_sigma must be a positive σ in m, not {target_sigma!r}")
        self.robot, self.method, self.self_calibration, self.robust = robot, method, self_calibration, robust
        self.target_sigma = target_sigma
        """The σ (m) every estimated parameter should reach: the estimate says ``done`` then. None: no target."""
        self.factorization = "CHOLESKY"
        """iSAM2's factorisation: GTSAM's Cholesky, or QR once Cholesky has failed on this session (_use_qr)."""
        self.estimated = tuple(estimate)
        """The estimated groups (pipeline.ESTIMATES), as --estimate gives them."""
        self._template, self.gauge_note = calibration_problem(robot, None, method, self_calibration, estimate)
        self._parts: list[Measurements] = []
        self._ids: set[str] = set()
        self.ident: Measurements | None = None
        self.isam: gtsam.ISAM2 | None = None
        self._factors: dict[int, list[int]] = {}  # identification index → iSAM2 factor indices
        self._outliers: list[int] = []
        self._parameter_factors: list[int] = []
        self.history: list[tuple[int, np.ndarray]] = []
        self._free: list[str] = list(self._template.parameter_names())
        self.state = COLLECTING
        self.warnings: list[str] = []
        self._retry_at = 0  # identification rows needed before the next bootstrap attempt
        self._rebuild_at = 0  # identification rows needed before the next rebuild for too many outliers

    # ------------------------------------------------------------ data
    @property
    def names(self) -> list[str]:
        return self._template.parameter_names()

    @property
    def measurements(self) -> Measurements | None:
        """Every configuration received, in order."""
        return stack_measurements(self._parts) if self._parts else None

    def __len__(self) -> int:
        return sum(len(p) for p in self._parts)

    def add(self, meas: Measurements) -> None:
        """Take one or more configurations (validated rows with unique new ids), one update each.
        Raises ProblemError only for a duplicate id; a numerical failure becomes the session's state."""
        self._check_new(meas)
        meas = self._with_tensions(meas)
        for k in range(len(meas)):
            row = meas.subset([k])
            self._append(row)
            if row.sets[0] == IDENTIFICATION:
                self._guarded(self._identification_added)

    def load(self, meas: Measurements) -> None:
        """Take stored configurations at once (a restart): one batch solve of them all, not one
        update per configuration. The σ history then starts at this solve."""
        if self._parts:
            raise ProblemError("load() rebuilds a new session; use add() for further configurations")
        self._check_new(meas)
        meas = self._with_tensions(meas)
        for k in range(len(meas)):
            self._append(meas.subset([k]))
        if self.ident is not None:
            self._guarded(self._identification_added)

    def _check_new(self, meas: Measurements):
        dup = [c for c in meas.ids if c in self._ids]
        if dup or len(set(meas.ids)) != len(meas.ids):
            raise ProblemError(f"duplicate configuration id {(dup or [c for c in meas.ids if meas.ids.count(c) > 1])[0]!r}")

    def _with_tensions(self, meas: Measurements) -> Measurements:
        """Elastic cables without tau columns: the tensions of the tension distribution, as batch
        calibration takes them (solve.cable_tensions, said once in ``warnings``), so that every
        configuration of the session has tensions and the elastic model holds for all of them."""
        if not self.robot.elastic or meas.tensions is not None:
            return meas
        from .solve import cable_tensions

        said: list[str] = []
        out = cable_tensions(self.robot, meas, self.self_calibration, said)
        self.warnings.extend(w for w in said if w not in self.warnings)
        return out

    def _append(self, row: Measurements):
        self._parts.append(row)
        self._ids.add(row.ids[0])
        if row.sets[0] == IDENTIFICATION:
            self.ident = row if self.ident is None else stack_measurements([self.ident, row])

    # ------------------------------------------------------------ failures
    def _guarded(self, step, *args):
        """Run an engine step; a numerical failure resets the engine and re-bootstraps it from every
        accepted identification configuration (one batch solve). Returns the step's value or None."""
        try:
            return step(*args)
        except NUMERICAL_FAILURES as exc:
            self._use_qr(exc)  # the rebuild below then factorises with QR
            what = "bootstrap" if self.isam is None else STEPS.get(step.__name__, step.__name__)
            self._recover(f"{what}: {_short(exc)}")
            return None

    def _reset(self):
        self.isam = None
        self._factors, self._outliers, self._parameter_factors = {}, [], []

    def _recover(self, reason: str):
        was_tracking = self.isam is not None
        self._reset()
        if was_tracking:
            self.warnings.append(f"{reason}; rebuilt from the {len(self.ident)} identification configurations accepted")
            try:
                self._try_start()
            except NUMERICAL_FAILURES as exc:
                self.warnings.append(f"rebuild: {_short(exc)}")
            if self.isam is None:
                self.state = DEGRADED
        else:
            self.warnings.append(f"{reason} (at {len(self.ident)} identification configurations; retried when more arrive)")
        if self.isam is None:
            n = len(self.ident)
            self._retry_at = n + max(1, int(RETRY_GROWTH * n))
        del self.warnings[:-MAX_WARNINGS]

    def _failed_start(self, exc):
        """The names a failed bootstrap points at (GTSAM names the variable), else every parameter."""
        key = indeterminate_key(exc)
        self._free = (self._template.layout.names_of_key(key) if key is not None else []) or list(self.names)

    # ------------------------------------------------------------ engine
    def _problem(self, meas: Measurements) -> Problem:
        return replace(self._template, measurements=meas)

    def _identification_added(self):
        if self.isam is None:
            if len(self.ident) >= self._retry_at:
                self._try_start()
        else:
            self._add_if_consistent(len(self.ident) - 1)
            for k in list(self._outliers):
                self._add_if_consistent(k)
            if self._broke_down():
                n = len(self.ident)
                self._rebuild_at = n + max(1, int(RETRY_GROWTH * n))
                self._recover(f"{len(self._outliers)} of the {n} identification configurations failed the innovation test: more than "
                              "a third cannot all be outliers, so the estimate they were tested against was wrong")
                return
            self._record()

    def _broke_down(self) -> bool:
        """More than MAX_OUTLIER_FRACTION of the identification configurations are held out (batch's
        breakdown rule, pipeline.fit): the estimate they failed against, not they, is wrong. Checked
        again once the buffer grew by RETRY_GROWTH, so a rebuild that cannot do better is not redone
        on every row."""
        n = len(self.ident)
        return len(self._outliers) > MAX_OUTLIER_FRACTION * n and n >= self._rebuild_at

    def _identifiable(self, problem, graph) -> bool:
        if unseen_targets(problem):  # an estimated target no configuration has seen yet: nothing determines it
            never = np.flatnonzero(~problem.measurements.seen_targets.any(axis=0))
            self._free = [n for j in never for n in TARGETS.names_of(int(j))]
            return False
        report = analyse(problem, graph)
        if not report.identifiable:
            self._free = sorted({n for combo in report.combinations for n, _ in combo}, key=self.names.index)
        return report.identifiable

    def _try_start(self, force: bool = False):
        """Start iSAM2 once the buffer is identifiable with enough redundancy to screen outliers:
        at least as many redundant equations as parameters. A numerical failure on the way leaves
        the engine collecting (or degraded when it was tracking) and is raised to _guarded."""
        try:
            self._start()
        except NUMERICAL_FAILURES as exc:
            self._reset()
            self._failed_start(exc)
            raise

    def _start(self):
        problem = self._problem(self.ident)
        warnings: list = []
        _, P0, R0, _, _ = start_poses(problem, warnings)  # as batch starts (poses on seen targets too); no tracker frame here
        values0 = initial_values(problem, (P0, R0))
        graph0 = build_graph(problem, values0)
        if not self._identifiable(problem, graph0):
            return
        redundancy = degrees_of_freedom(replace(problem, method="odr" if problem.method == "chi2" else problem.method))
        if redundancy < len(self.names):  # every parameter determined, too few equations to screen outliers yet
            self._free = []
            return
        stages: list = []
        screened, flagged = screen(problem, values0, self.robust, "complete", 200, stages, graph0) if self.robust != "none" else (values0, [])
        solved, values, outliers, final = solve_without(problem, screened, flagged, "complete", 200, stages, graph0)
        if not self._identifiable(solved, final):
            return
        out_ids = {o.config for o in outliers}
        self._free = []
        self.isam = self._new_isam(RELINEARIZE_THRESHOLD)
        graph, theta = gtsam.NonlinearFactorGraph(), problem.layout.parameter_values(values)
        priors, gauges = parameter_factors(problem)
        for f in priors + gauges:
            graph.add(f)
        kept_poses = None if problem.poses_fixed else poses_from_values(values, len(solved.measurements))
        kept = {c: j for j, c in enumerate(solved.measurements.ids)}
        pending = []  # (configuration, its number of factors), in the order added
        for k, c in enumerate(self.ident.ids):
            if c in out_ids:
                self._outliers.append(k)
                continue
            start = None if kept_poses is None else (kept_poses[0][kept[c]], kept_poses[1][kept[c]])
            pending.append((k, self._append_configuration(graph, theta, k, start)))
        try:
            result = self.isam.update(graph, theta)
        except RuntimeError as exc:
            if not self._use_qr(exc):
                raise
            self.isam = self._new_isam(RELINEARIZE_THRESHOLD)
            result = self.isam.update(graph, theta)
        indices = list(result.getNewFactorsIndices())
        self._parameter_factors = indices[: len(priors) + len(gauges)]
        at = len(self._parameter_factors)
        for k, n in pending:
            self._factors[k] = indices[at : at + n]
            at += n
        self._record()
        self.state, self._retry_at = TRACKING, 0

    def _new_isam(self, threshold: float) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(threshold)
        params.relinearizeSkip = 1
        params.setFactorization(self.factorization)
        return gtsam.ISAM2(params)

    def _use_qr(self, exc: BaseException) -> bool:
        """After iSAM2's Cholesky called the system indeterminate, switch the session to QR (slower: 1.5–2.3×
        per update, bench_incremental), which factorises the ill-conditioned systems of µm sensors beside
        cm priors that Cholesky cannot (χ² self-calibration at σ_ρ = 1 µm, tests/test_precision.py); True
        when it switched."""
        if self.factorization == "QR" or indeterminate_key(exc) is None:  # not GTSAM's indeterminate system
            return False
        self.factorization = "QR"
        self.warnings.append("iSAM2's Cholesky factorisation called the system indeterminate (" + _short(exc) +
                             "): the session factorises with QR from now on")
        return True

    def polish(self) -> int:
        """The exact estimate of the current graph: an iSAM2 over the same factors that relinearises
        every variable, updated until the parameters settle; then a streaming iSAM2 starts from it.
        Returns the updates it took."""
        if self.isam is None:
            return 0
        graph, estimate = self.isam.getFactorsUnsafe(), self.isam.calculateEstimate()
        order = [("p", j) for j in self._parameter_factors] + [(k, j) for k, ids in sorted(self._factors.items()) for j in ids]
        factors = gtsam.NonlinearFactorGraph()
        for _, j in order:
            factors.add(graph.at(j))
        self.isam = self._new_isam(POLISH_THRESHOLD)
        self.isam.update(factors, estimate)
        rounds = self.settle()
        polished = self.isam.calculateEstimate()
        self.isam = self._new_isam(RELINEARIZE_THRESHOLD)
        new = list(self.isam.update(factors, polished).getNewFactorsIndices())
        self._parameter_factors = new[: len(self._parameter_factors)]
        self._factors = {}
        for (k, _), j in zip(order[len(self._parameter_factors):], new[len(self._parameter_factors):]):
            self._factors.setdefault(k, []).append(j)
        return rounds

    def _append_configuration(self, graph, theta, k, start=None) -> int:
        """Add configuration k's factors (and its pose) to ``graph`` and ``theta``; returns the factor count."""
        problem = self._problem(self.ident)
        factors = configuration_factors(problem, k, k)
        for factor, _ in factors:
            graph.add(factor)
        if not problem.poses_fixed:
            P, R = start if start is not None else self._initial_pose(k)
            theta.insert(pose_key(k), gtsam.Pose3(gtsam.Rot3(R), P))
        return len(factors)

    def _initial_pose(self, k):
        """Configuration k's start: its tracker pose, else FK_LS with the current estimate (closer, and
        consistent with its cables, than a pose on 1–3 seen targets: batch's start from nominal)."""
        if not self.self_calibration and self.ident.has_tracker[k]:
            return self.ident.tracker_positions[k], self.ident.tracker_rotations[k]
        fk = forward_kinematics(self.current_robot(), self.ident.rho[k : k + 1])
        return fk.positions[0], fk.rotations[0]

    def innovation_ratio(self, k: int, pose=None) -> float:
        """The batch innovation test of identification configuration k against the current estimate
        (``pose``: its starting pose, computed when not given)."""
        problem = self._problem(self.ident)
        keys = problem.parameter_keys()
        covariance = joint_parameter_covariance(self.isam.jointMarginalCovariance(gtsam.KeyVector(keys)))
        if pose is None and not problem.poses_fixed:
            pose = self._initial_pose(k)
        return innovation_ratio(problem, k, self.isam.calculateEstimate(), covariance, pose)

    def _add_if_consistent(self, k):
        pose = None if self._problem(self.ident).poses_fixed else self._initial_pose(k)
        ratio = self.innovation_ratio(k, pose)
        if ratio > 1.0:
            if k not in self._outliers:
                self._outliers.append(k)
            return
        if k in self._outliers:
            self._outliers.remove(k)
        graph, theta = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._append_configuration(graph, theta, k, pose)
        result = self.isam.update(graph, theta)
        self._factors[k] = list(result.getNewFactorsIndices())

    # ------------------------------------------------------------ results
    def current_robot(self) -> Robot:
        return robot_from_values(self._template, self.isam.calculateEstimate())

    def _marginal_sigmas(self, consider: bool = True) -> np.ndarray:
        """σ of every parameter (gauge components 0); with ``consider`` the held parameters' stated σ
        included (covariance()), else from the data alone. The marginal of each variable first:
        GTSAM raises there on a singular system (which the joint marginal of all the parameters
        let pass in a test), and the session recovers."""
        out = []
        for key in self._template.parameter_keys():
            out.extend(np.sqrt(np.clip(np.diag(np.atleast_2d(self.isam.marginalCovariance(key))), 0, None)))
        s = np.array(out)
        s[self._template.layout.held_mask] = 0.0
        if consider and held_groups(self._template):
            s = np.sqrt(np.clip(np.diag(self.covariance()), 0, None))
        return s

    def _parameters_and_sigmas(self):
        return self.current_robot(), self._marginal_sigmas()

    def _record(self):
        """The σ history, one entry per update, from the data alone: the held parameters' term costs
        O(N) per evaluation (20–45 ms at 2,000 configurations, about as much as the update itself), so it is computed
        when σ are asked for (estimate, covariance, session_json), not after every update."""
        self.history.append((len(self.ident) - len(self._outliers), self._marginal_sigmas(consider=False)))

    def audit(self) -> list[str]:
        """Take out of the graph the configurations whose whitened cable residual at the current estimate
        exceeds the outlier threshold (the batch flag), then re-test every outlier; returns those taken out."""
        problem = self._problem(self.ident)
        estimate = self.isam.calculateEstimate()
        graph = self.isam.getFactorsUnsafe()
        out = []
        for k, indices in list(self._factors.items()):
            for j, (factor, cable) in zip(indices, configuration_factors(problem, k, k)):
                if cable == "tracker":
                    continue
                r = graph.at(j).whitenedError(estimate)
                if np.linalg.norm(r) > kernel_threshold(len(r)):
                    out.append(k)
                    break
        if out:
            self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [j for k in out for j in self._factors.pop(k)])
            self._outliers.extend(out)
        for k in list(self._outliers):
            if k not in out:
                self._add_if_consistent(k)
        return [self.ident.ids[k] for k in out]

    def refine(self) -> int:
        """The best estimate of the data so far (end of a stream, or when asked): audit, then polish.
        A degraded or collecting session tries its bootstrap again first."""
        if self.isam is None:
            if self.ident is not None and self.state == DEGRADED:
                self._guarded(self._try_start)
            if self.isam is None:
                return 0
        return self._guarded(self._audit_and_polish) or 0

    def _audit_and_polish(self) -> int:
        self.audit()
        return self.polish()

    def settle(self) -> int:
        """Extra iSAM2 updates until the parameters settle (the last relinearisations); returns the count."""
        if self.isam is None:
            return 0
        before = np.concatenate([self.current_robot().anchors.ravel(), self.current_robot().offsets])
        for n in range(1, REFINE_ROUNDS + 1):
            self.isam.update()
            now = np.concatenate([self.current_robot().anchors.ravel(), self.current_robot().offsets])
            if np.abs(now - before).max() < REFINE_TOLERANCE:
                return n
            before = now
        return REFINE_ROUNDS

    def data_covariance(self) -> np.ndarray:
        """P_x: the joint covariance of the parameters from the data in the graph alone (user signs,
        gauge components zero), before the held parameters' term."""
        keys = self._template.parameter_keys()
        joint = joint_parameter_covariance(self.isam.jointMarginalCovariance(gtsam.KeyVector(keys)))
        return self._template.layout.user_covariance(condition_on_gauge(self._template, joint))  # the gauge held exactly, as batch

    def linearisation_point(self):
        """(problem, robot, P, R): the problem of the configurations in the graph, the current estimate
        and their poses (the tracker poses WLS holds, else the estimated ones): where covariance()
        computes the held parameters' term."""
        estimate = self.isam.calculateEstimate()
        kept = sorted(self._factors)
        problem = self._problem(self.ident.subset(kept))
        if problem.poses_fixed:
            P, R = problem.measurements.tracker_positions, problem.measurements.tracker_rotations
        else:
            P, R = pose_rows(estimate, kept)
        return problem, robot_from_values(problem, estimate), P, R

    def covariance(self) -> np.ndarray:
        """Joint covariance of the parameters (user signs, gauge components zero), the stated σ of
        the parameters held at nominal included: the consider covariance of batch (consider.py), at
        the current estimate and the poses of the configurations in the graph."""
        C = self.data_covariance()
        if not held_groups(self._template):
            return C
        return consider_at(*self.linearisation_point(), C)[0]

    def estimate_and_covariance(self) -> tuple[Estimate, np.ndarray | None]:
        """(Estimate, joint covariance or None): the current state and, once identifiable, covariance().
        A covariance that fails numerically makes the engine recover; the state after the recovery is
        returned, with the covariance of the recovered engine (None if that fails too)."""
        est = self.estimate()
        C = self._guarded(self.covariance) if est.identifiable else None
        if est.identifiable and C is None:
            est = self.estimate()  # the covariance failed: the engine recovered, report its new state
            C = self._guarded(self.covariance) if est.identifiable else None
            est = est if C is not None else self.estimate()
        return est, C

    def to_json(self, covariance: bool = False) -> dict:
        """session_json.estimate_json of this session (`stream` prints it)."""
        from .session_json import estimate_json

        return estimate_json(self, covariance)

    def next_best(self, k: int = 1, **options):
        """The k feasible poses that most reduce the current uncertainty, best first, with the cable
        lengths to command and the σ predicted after each (plan.next_best; ``options`` as there:
        criterion, centre, workspace, rotation_deg, candidates, clearance, seed)."""
        from .plan import next_best

        return next_best(self, k, target_sigma=self.target_sigma, **options)

    def estimate(self) -> Estimate:
        """The current state (parameters and σ once identifiable); never raises on numerical trouble."""
        for _ in range(2):  # a failure here re-bootstraps once; the fresh solve is then read
            if self.isam is None:
                break
            now = self._guarded(self._parameters_and_sigmas)
            if now is not None:
                from .results import prior_warnings  # σ above the robot file's prior: said as batch says it

                return Estimate(len(self), True, [], now[0], self.names, now[1], [self.ident.ids[k] for k in sorted(self._outliers)],
                                self.state, list(self.warnings) + prior_warnings(self.names, now[1], self.robot))
        return Estimate(len(self), False, self._free, None, self.names, None, [], self.state, list(self.warnings))


def _short(exc: BaseException) -> str:
    """One line for an exception (GTSAM's messages run over many lines)."""
    text = " ".join(str(exc).split("Thrown when")[0].split())
    if "Indeterminate linear system" in text:
        key = indeterminate_key(text)
        near = gtsam.Symbol(key).string() if key is not None and gtsam.Symbol(key).chr() else "a variable"
        return f"singular system (GTSAM: indeterminate linear system near {near})"
    return text or type(exc).__name__

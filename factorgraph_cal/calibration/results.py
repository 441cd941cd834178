"""results.json, robot.toml and poses.csv of a calibration (the documented output of `calibrate`)."""
from __future__ import annotations

import json
import types
import typing
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..uncertainty.covariance import Considered, Covariance
from .diagnostics import Outlier, Stage
from ..files.io import InputError, atomic_write, load_robot, save_measurements, save_poses, save_robot
from ..graph.layout import ANCHORS, ATTACHMENTS, OFFSETS, RADII, STIFFNESS, TARGETS, ParameterLayout, parameter_cable, parameter_group
from ..uncertainty.nonlinearity import GroupNonlinearity, Nonlinearity
from ..model.robot import Robot, Uncertainty
from ..model.units import KERNELS, METHODS, MM, SCHEMES

if TYPE_CHECKING:  # solve imports this module (fit_warnings): no import of solve at run time
    from .solve import Result

SCHEMA_VERSION = 1
"""Version of the results.json format written here (its top-level ``schema_version``); load_results
refuses a file without one or with a newer one. Raise it when a key changes meaning or goes away."""
RESULTS = "results.json"
ROBOT = "robot.toml"


def prior_sigma(name: str, uncertainty, nominal=None) -> float:
    """The prior σ of a parameter ('a3.z', 'dl3', 'b1.x', 'r3', 'ea3') from the robot file's [uncertainty];
    a relative σ (stiffness) times the nominal value of ``nominal`` (the robot calibrated from)."""
    group = parameter_group(name)
    sigma = float(getattr(uncertainty, group.prior))
    if group.relative_prior:
        sigma *= abs(float(getattr(nominal, group.robot_field)[parameter_cable(name)]))
    return sigma


def _in_unit(name: str, value: float) -> str:
    """A parameter value (or σ) in its reporting unit: mm for lengths, kN for a stiffness."""
    return f"{value / MM:.1f} mm" if parameter_group(name).unit == "m" else f"{value / 1e3:.2f} kN"


def fit_warnings(result: Result) -> list[str]:
    """Warnings with their evidence for a solution that the other checks let pass: parameters the data
    determine worse than their prior (σ above the prior σ: the nominal value is more certain than the
    estimate), and validation displacement errors above those of the nominal parameters (§4.4.4)."""
    out = prior_warnings(result.names, result.sigmas, result.estimate.nominal)
    di, df = result.validation.displacement_initial, result.validation.displacement_final
    if di is not None and df is not None:
        for label, a, b in (("positioning", di.positioning, df.positioning), ("orienting", di.orienting, df.orienting)):
            if b.mean() > a.mean():
                out.append(f"the validation {label} error is {b.mean():.3g} % with the identified parameters against "
                           f"{a.mean():.3g} % with the nominal ones (mean over {len(b)} pairs, §4.4.4): the calibration "
                           f"makes {label} worse on held-out configurations")
    return out


def prior_warnings(names, sigmas, nominal) -> list[str]:
    """The warning, with its evidence, for parameters the data determine worse than their prior in the
    robot file of ``nominal`` (σ above the prior σ: the nominal value is more certain than the
    estimate), or none: batch (fit_warnings) and incremental sessions (their estimate) give the same."""
    u = nominal.uncertainty
    above = [(n, s, p) for n, s in zip(names, sigmas) if s > (p := prior_sigma(n, u, nominal))]
    if not above:
        return []
    worst = sorted(above, key=lambda x: -x[1] / x[2])
    listed = ", ".join(f"{n} σ {_in_unit(n, s)} (prior {_in_unit(n, p)})" for n, s, p in worst[:6])
    return [f"{len(above)} parameter{'s' if len(above) > 1 else ''} determined worse by the data than by the prior "
            f"in the robot file: {listed}{' and more' if len(above) > 6 else ''}. There the identified values are less "
            "certain than the nominal ones: measure poses that separate the parameters better (larger rotations, "
            "nearer the workspace's borders, §4.3.1), or use chi2, which weighs the priors"]


def _pct(initial, final) -> dict | None:
    if initial is None or final is None:
        return None
    return {"initial_mean": float(initial.mean()), "initial_max": float(initial.max()),
            "final_mean": float(final.mean()), "final_max": float(final.max())}


def cables_table(robot, names: list[str], sigmas) -> list[dict]:
    """Per cable: anchor, offset, attachment and their σ (0 where not estimated or held); with
    pulleys the radius (m), with elastic cables the stiffness EA (N), each with its σ. A cable that
    shares another's point has ``anchor_of`` / ``attachment_of`` (1-based) and that point's σ: one variable."""
    sig = dict(zip(names, sigmas))
    a_of, b_of = robot.shared_of("anchors"), robot.shared_of("attachments")
    out = []
    for i in range(robot.m):
        row = {
            "anchor": robot.anchors[i].tolist(),
            "anchor_sigma": [float(sig.get(n, 0.0)) for n in ANCHORS.names_of(int(a_of[i]))],
            "offset": float(robot.offsets[i]),
            "offset_sigma": float(sig.get(OFFSETS.name_of(i), 0.0)),
            "attachment": robot.attachments[i].tolist(),
            "attachment_sigma": [float(sig.get(n, 0.0)) for n in ATTACHMENTS.names_of(int(b_of[i]))],
        }
        for key, of in (("anchor_of", a_of), ("attachment_of", b_of)):
            if of[i] != i:
                row[key] = int(of[i]) + 1
        if robot.pulley_radius is not None:
            row.update(pulley_radius=float(robot.pulley_radius[i]), pulley_radius_sigma=float(sig.get(RADII.name_of(i), 0.0)))
        if robot.stiffness is not None:
            row.update(stiffness=float(robot.stiffness[i]), stiffness_sigma=float(sig.get(STIFFNESS.name_of(i), 0.0)))
        out.append(row)
    return out


def to_json(result: Result) -> dict:
    """The results.json document (docs/calibration.md), with its ``schema_version``."""
    dg, v, cov = result.diagnostics, result.validation, result.covariance
    idf = dg.identifiability
    nominal = result.estimate.nominal
    dv_i, dv_f = v.displacement_initial, v.displacement_final
    return {
        "schema_version": SCHEMA_VERSION,
        "method": result.method,
        "self_calibration": result.self_calibration,
        "scheme": result.scheme,
        "robust": result.robust,
        "converged": dg.converged,
        "iterations": dg.iterations,
        "stages": [s.__dict__ for s in dg.stages],
        "gauge": result.estimate.gauge,
        "gauge_note": result.estimate.gauge_note,
        "cable_model": result.estimate.cable_model,
        "cables": cables_table(result.robot, cov.names, cov.sigmas),
        "targets": None if result.robot.targets is None else [
            {"position": p.tolist(), "position_sigma": [float(cov.sigma_of().get(n, 0.0)) for n in TARGETS.names_of(j)]}
            for j, p in enumerate(result.robot.targets)],
        "frame": "base" if result.tracker_frame is not None else "nominal" if result.self_calibration else "tracker",
        "tracker_frame": tracker_frame_json(result),
        "covariance": {"names": cov.names, "matrix": cov.matrix.tolist()},
        "considered": {c.group: {"names": c.names, "sigma": c.sigmas.tolist()} for c in cov.considered},
        "condition_number": idf.condition_number,
        "rank": idf.rank,
        "chi2": {"value": dg.chi2, "dof": dg.dof},
        "base_parameters": idf.base_parameters,
        "correlated_pairs": [list(p) for p in cov.correlated_pairs()],
        "outliers": [o.config for o in dg.outliers],
        "outlier_details": [o.__dict__ for o in dg.outliers],
        "residuals": {
            "identification": {
                "configurations": len(dg.identification_ids),
                "initial_mean": float(dg.initial_residuals.mean()), "initial_std": float(dg.initial_residuals.std()),
                "final_mean": float(dg.final_residuals.mean()), "final_std": float(dg.final_residuals.std()),
            },
            "validation": None if v.initial is None else {
                "configurations": len(v.ids), "initial_mean": float(v.initial.mean()), "final_mean": float(v.final.mean()),
                "fk_inconsistent_initial": v.fk_inconsistent_initial, "fk_inconsistent_final": v.fk_inconsistent_final,
            },
        },
        "validation": None if dv_f is None else {
            "pairs": len(dv_f.pairs),
            "positioning_error_pct": _pct(dv_i.positioning, dv_f.positioning),
            "orienting_error_pct": _pct(dv_i.orienting, dv_f.orienting),
            "registration": v.registration,
        },
        "configurations": [
            {"config": c, "initial_cost": float(a), "final_cost": float(b)}
            for c, a, b in zip(dg.identification_ids, dg.initial_costs, dg.final_costs)
        ],
        "warnings": dg.warnings,
        "nonlinearity": None if result.nonlinearity is None else result.nonlinearity.to_json(),
        "robot_name": result.robot.name,
        "estimate": [g.name for g in ParameterLayout.from_names(cov.names).groups],
        "nominal": _parameters(nominal),
        "uncertainty": {k: getattr(nominal.uncertainty, k) for k in nominal.uncertainty.FIELDS + nominal.uncertainty.OPTIONAL_FIELDS
                        if getattr(nominal.uncertainty, k) is not None},
        "identifiability": {
            "rank": idf.rank, "size": len(idf.names), "condition_number": idf.condition_number,
            "singular_values": idf.singular_values.tolist(), "base_parameters": idf.base_parameters, "held": idf.held,
        },
        "residual_details": {
            "identification": {"ids": dg.identification_ids, "initial": dg.initial_residuals.tolist(),
                               "final": dg.final_residuals.tolist()},
            "validation": None if v.initial is None else {
                "ids": v.ids, "initial": v.initial.tolist(), "final": v.final.tolist()},
        },
        "pair_errors": None if dv_f is None else [
            {"pair": list(p), "positioning_initial": float(a), "positioning_final": float(b),
             "orienting_initial": float(c), "orienting_final": float(d)}
            for p, a, b, c, d in zip(dv_f.pairs, dv_i.positioning, dv_f.positioning, dv_i.orienting, dv_f.orienting)
        ],
    }


def _parameters(robot) -> dict:
    out = {"anchors": robot.anchors.tolist(), "offsets": robot.offsets.tolist(), "attachments": robot.attachments.tolist()}
    if robot.targets is not None:
        out["targets"] = robot.targets.tolist()
    return out


@dataclass(frozen=True)
class TrackerFrameSummary:
    """results.json ``tracker_frame``: the tracker's frame W estimated in the base frame (--tracker-frame estimate)."""

    position: np.ndarray
    """Origin of the tracker's frame in the base frame (m)."""
    quaternion: np.ndarray
    """Its rotation to the base frame, scalar-first (qw, qx, qy, qz)."""
    covariance: np.ndarray
    """6×6 covariance in GTSAM's tangent order [ω (rad), v (m)] (right perturbation W Exp(ξ))."""
    sigma_rotation: np.ndarray
    """σ of the rotation about x, y, z (rad)."""
    sigma_position: np.ndarray
    """σ of the position (m), in the tracker's axes."""
    tie: str
    """What tied it to the base frame."""
    references: list | None = None
    """Names of the robot's [[references]] measured to tie it ([]: the anchors' priors; None: not recorded, a file before it)."""


def tracker_frame_json(result: Result) -> dict | None:
    """results.json ``tracker_frame`` (None: not estimated, the results are in the tracker's frame)."""
    f = result.tracker_frame
    if f is None:
        return None
    from scipy.spatial.transform import Rotation

    s = f.sigmas
    return {"position": f.position.tolist(), "quaternion": Rotation.from_matrix(f.rotation).as_quat(scalar_first=True).tolist(), "covariance": f.covariance.tolist(),
            "sigma_rotation": s[:3].tolist(), "sigma_position": s[3:].tolist(), "tie": f.tie,
            "references": list(f.references)}


def frame_sentence(self_calibration: bool, frame: TrackerFrameSummary | None) -> str:
    """Which frame the results are in, in words (summary and report)."""
    if self_calibration:
        return "the nominal base frame (self-calibration has no tracker: the gauge or the priors hold it)"
    if frame is None:
        return ("the tracker's frame (default): the tracker's poses and points define it, wherever the tracker stood; "
                "--tracker-frame estimate gives the results in the robot's base frame")
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_quat(frame.quaternion, scalar_first=True).as_rotvec()
    return (f"the robot's base frame: the tracker's frame was estimated, tied by {frame.tie}: origin "
            f"[{', '.join(f'{v:.4f}' for v in frame.position)}] m (σ {', '.join(f'{v / MM:.3f}' for v in frame.sigma_position)} mm), "
            f"rotation vector [{', '.join(f'{v * 1e3:.3f}' for v in rv)}] mrad (σ {', '.join(f'{v * 1e3:.3f}' for v in frame.sigma_rotation)} mrad)")


NOMINAL = "nominal.toml"
MEASUREMENTS = "measurements.csv"


def write_results(result: Result, directory, measurements=None) -> Path:
    """DIR/robot.toml (the identified robot), DIR/poses.csv and DIR/results.json, each written atomically;
    with ``measurements``, copies of the inputs (DIR/nominal.toml, DIR/measurements.csv) so that the
    folder alone serves `report` and `certify`."""
    d = Path(directory)
    if measurements is not None:
        save_robot(result.estimate.nominal, d / NOMINAL)
        save_measurements(measurements, d / MEASUREMENTS)
    save_robot(result.robot, d / ROBOT)
    p = result.poses
    save_poses(d / "poses.csv", p.ids, p.positions, p.rotations, p.residual_rms)
    atomic_write(d / RESULTS, json.dumps(to_json(result), indent=1, allow_nan=False, default=_finite))
    return d


def _finite(x):
    raise TypeError(f"not serialisable: {x!r}")


def summary(result: Result) -> str:
    """A short table for the terminal."""
    kind = "self-calibration" if result.self_calibration else "calibration"
    dg, v = result.diagnostics, result.validation
    lines = [
        f"{result.method.upper()} {kind} of {result.robot.name} ({result.robot.m} cables, {result.scheme} identification): "
        f"{'converged' if dg.converged else 'A LOCAL MINIMUM (χ² impossible)' if dg.stages and dg.stages[-1].converged else 'DID NOT CONVERGE'}"
        f" in {dg.iterations} iterations",
        f"  identification: {len(dg.identification_ids)} configurations, outliers removed: "
        f"{', '.join(o.config for o in dg.outliers) or 'none'}",
    ]
    if result.estimate.gauge:
        lines.append(f"  gauge held at nominal: {' '.join(result.estimate.gauge)}")
    frame = None if result.tracker_frame is None else TrackerFrameSummary(**{k: np.asarray(v) if k != "tie" else v
                                                                            for k, v in tracker_frame_json(result).items()})
    lines.append(f"  results in {frame_sentence(result.self_calibration, frame)}")
    idf = dg.identifiability
    lines.append(f"  identifiability: rank {idf.rank}/{len(idf.names)}, condition number {idf.condition_number:.3g}")
    if result.nonlinearity is not None:
        lines.append(f"  {result.nonlinearity.text()}")
    lines.append("")
    lines.append(f"  {'':34s}{'initial':>12s}{'final':>12s}")
    lines.append(f"  {'identification residual mean (std)':34s}{dg.initial_residuals.mean() / MM:9.3f} mm "
                 f"{dg.final_residuals.mean() / MM:9.3f} mm   (std {dg.initial_residuals.std() / MM:.3f} → {dg.final_residuals.std() / MM:.3f})")
    if v.initial is not None:
        lines.append(f"  {'validation residual mean':34s}{v.initial.mean() / MM:9.3f} mm {v.final.mean() / MM:9.3f} mm")
        lines.append(f"  {'validation FK inconsistent':34s}{len(v.fk_inconsistent_initial):9d}/{len(v.ids)} "
                     f"{len(v.fk_inconsistent_final):9d}/{len(v.ids)}   (FK_LS residual beyond σ_cable_length)")
    if v.displacement_final is not None:
        di, df = v.displacement_initial, v.displacement_final
        lines.append(f"  {'positioning error mean (max)':34s}{di.positioning.mean():10.2f} % {df.positioning.mean():10.2f} %   (max {di.positioning.max():.2f} → {df.positioning.max():.2f})")
        lines.append(f"  {'orienting error mean (max)':34s}{di.orienting.mean():10.2f} % {df.orienting.mean():10.2f} %   (max {di.orienting.max():.2f} → {df.orienting.max():.2f})")
    lines.append("")
    # fixed widths: coordinates to ±9999.9999 m, σ to 99999.99 mm, each value right-aligned under its header
    lines.append(f"  {'':6s}{'anchor (m)':^30s}  {'anchor σ (mm)':^27s}  {'offset':>10s}{'σ':>9s}")
    lines.append(f"  {'cable':<6s}{'x':>10s}{'y':>10s}{'z':>10s}  {'x':>9s}{'y':>9s}{'z':>9s}  {'(m)':>10s}{'(mm)':>9s}")
    for i, c in enumerate(cables_table(result.robot, result.names, result.sigmas)):
        a, s = c["anchor"], c["anchor_sigma"]
        shared = f"  (= a{c['anchor_of']}: one point)" if "anchor_of" in c else ""
        lines.append(f"  {i + 1:<6d}{a[0]:10.4f}{a[1]:10.4f}{a[2]:10.4f}  {s[0] / MM:9.2f}{s[1] / MM:9.2f}{s[2] / MM:9.2f}"
                     f"  {c['offset']:10.4f}{c['offset_sigma'] / MM:9.2f}{shared}")
    if result.covariance.considered:
        lines.append(f"  σ {result.covariance.considered_text()} (not estimated; consider covariance)")
    sig, layout = result.covariance.sigma_of(), ParameterLayout.from_names(result.covariance.names)
    for group, label, values, fmt in ((RADII, "pulley radius (mm)", result.robot.pulley_radius, lambda v: f"{v / MM:.3f}"),
                                      (STIFFNESS, "stiffness EA (kN)", result.robot.stiffness, lambda v: f"{v / 1e3:.2f}")):
        if layout.has(group.name):  # estimated: value ± σ per cable
            lines.append(f"  {label}: " + ", ".join(f"{group.name_of(i)} {fmt(v)} ± {fmt(sig[group.name_of(i)])}" for i, v in enumerate(values)))
    for w in dg.warnings:
        lines.append(f"  warning: {w}")
    return "\n".join(lines)



# ---------------------------------------------------------------- results.json read back

@dataclass(frozen=True)
class CableRow:
    """One cable of results.json ``cables`` (σ 0 where not estimated or held)."""

    anchor: np.ndarray
    """Identified anchor a_i (m)."""
    anchor_sigma: np.ndarray
    """Its σ per coordinate (m)."""
    offset: float
    """Identified cable length offset Δl_i (m)."""
    offset_sigma: float
    """Its σ (m)."""
    attachment: np.ndarray
    """Attachment b_i (m), identified or nominal."""
    attachment_sigma: np.ndarray
    """Its σ per coordinate (m)."""
    pulley_radius: float | None = None
    """Pulley radius r_i (m), identified or nominal; None without pulleys."""
    pulley_radius_sigma: float | None = None
    """Its σ (m), 0 where not estimated."""
    stiffness: float | None = None
    """Axial stiffness EA_i (N), identified or nominal; None for inextensible cables."""
    stiffness_sigma: float | None = None
    """Its σ (N), 0 where not estimated."""
    anchor_of: int | None = None
    """The cable (1-based) whose anchor this one shares: one variable, its σ that one's; None: its own."""
    attachment_of: int | None = None
    """The cable (1-based) whose attachment this one shares; None: its own."""


@dataclass(frozen=True)
class TargetRow:
    """One tracker target of results.json ``targets`` (σ 0 where not estimated)."""

    position: np.ndarray
    """Its position p_j on the platform (platform frame, m), identified or nominal, shape (3,)."""
    position_sigma: np.ndarray
    """Its σ per coordinate (m), shape (3,)."""


@dataclass(frozen=True)
class Chi2:
    """results.json ``chi2``."""

    value: float
    """Σ‖whitened residual‖² of the final solution (gauge factors left out)."""
    dof: int
    """Its degrees of freedom."""


@dataclass(frozen=True)
class IdentificationResiduals:
    """results.json ``residuals.identification``: absolute cable-length residuals (m)."""

    configurations: int
    """Configurations used in the final solve."""
    initial_mean: float
    """Mean |f| with the nominal parameters."""
    initial_std: float
    """Its standard deviation."""
    final_mean: float
    """Mean |f| with the identified parameters."""
    final_std: float
    """Its standard deviation."""


@dataclass(frozen=True)
class ValidationResiduals:
    """results.json ``residuals.validation``: absolute cable-length residuals of held-out configurations (m)."""

    configurations: int
    """Validation configurations."""
    initial_mean: float
    """Mean |f| with the nominal parameters."""
    final_mean: float
    """Mean |f| with the identified parameters."""
    fk_inconsistent_initial: list[str] = field(default_factory=list)
    """Configurations whose FK_LS with the nominal parameters converged to a residual inconsistent
    with σ_cable_length (counted apart; older files: none recorded)."""
    fk_inconsistent_final: list[str] = field(default_factory=list)
    """And with the identified parameters."""


@dataclass(frozen=True)
class Residuals:
    """results.json ``residuals``."""

    identification: IdentificationResiduals
    """Of the identification configurations."""
    validation: ValidationResiduals | None
    """Of the validation configurations (None without any)."""


@dataclass(frozen=True)
class ErrorSummary:
    """A displacement error over validation pairs (§4.4.4), %."""

    initial_mean: float
    """Mean with the nominal parameters."""
    initial_max: float
    """Largest with the nominal parameters."""
    final_mean: float
    """Mean with the identified parameters."""
    final_max: float
    """Largest with the identified parameters."""


@dataclass(frozen=True)
class ValidationSummary:
    """results.json ``validation``: displacement errors between validation configurations."""

    pairs: int
    """Validation pairs."""
    positioning_error_pct: ErrorSummary
    """100·|ΔP_λ − ΔP_meas| / |ΔP_meas|."""
    orienting_error_pct: ErrorSummary
    """The same for the rotation vector of the relative rotation."""
    registration: str | None
    """How a self-calibrated frame was registered to the tracker's (None: not needed)."""


@dataclass(frozen=True)
class ConfigurationCost:
    """results.json ``configurations``: ½Σ_i (f_{k,i}/σ_ρ)² of one identification configuration."""

    config: str
    """Configuration id."""
    initial_cost: float
    """With the nominal parameters."""
    final_cost: float
    """With the identified parameters."""


@dataclass(frozen=True)
class Parameters:
    """results.json ``nominal``: the parameters of the robot calibrated from (m)."""

    anchors: np.ndarray
    """m×3 anchors a_i."""
    offsets: np.ndarray
    """m cable length offsets Δl_i."""
    attachments: np.ndarray
    """m×3 attachments b_i."""
    targets: np.ndarray | None = None
    """J×3 tracker targets p_j (platform frame), or None without [[targets]]."""


@dataclass(frozen=True)
class IdentifiabilitySummary:
    """results.json ``identifiability``, at the solution."""

    rank: int
    """Numerical rank of the information of the estimated parameters."""
    size: int
    """How many free parameters were analysed, gauge components left out (full rank: rank == size)."""
    condition_number: float
    """Condition number of the scaled information."""
    singular_values: np.ndarray
    """Its singular values."""
    base_parameters: list
    """Base parameters (identifiable combinations)."""
    held: list
    """Components held by the gauge."""


@dataclass(frozen=True)
class ResidualTable:
    """|f| per configuration and cable (m), results.json ``residual_details.*``."""

    ids: list[str]
    """Configuration ids, one per row."""
    initial: np.ndarray
    """With the nominal parameters (configurations × cables)."""
    final: np.ndarray
    """With the identified parameters."""


@dataclass(frozen=True)
class ResidualDetails:
    """results.json ``residual_details``."""

    identification: ResidualTable
    """Of the identification configurations."""
    validation: ResidualTable | None
    """Of the validation configurations (None without any)."""


@dataclass(frozen=True)
class PairError:
    """results.json ``pair_errors``: one validation pair's displacement errors (%)."""

    pair: tuple[str, str]
    """The two configuration ids."""
    positioning_initial: float
    """Positioning error with the nominal parameters."""
    positioning_final: float
    """And with the identified parameters."""
    orienting_initial: float
    """Orienting error with the nominal parameters."""
    orienting_final: float
    """And with the identified parameters."""


@dataclass(frozen=True)
class ResultsFile:
    """DIR/results.json read back (docs/calibration.md, "Output"), with the folder it came from. The top-level
    ``condition_number``, ``rank`` and ``base_parameters`` are those of ``identifiability``, and
    ``outliers`` the configs of ``outlier_details``: read there."""

    directory: Path
    """The results folder (robot.toml, nominal.toml, measurements.csv, poses.csv beside results.json)."""
    schema_version: int
    """Format version of the file (SCHEMA_VERSION or older)."""
    method: str
    """'wls', 'odr' or 'chi2'."""
    self_calibration: bool
    """Cable lengths only."""
    scheme: str
    """'complete' or 'alternating'."""
    robust: str
    """Robust kernel of the screening, or 'none'."""
    converged: bool
    """The final optimisation stopped on its tolerance."""
    iterations: int
    """Iterations of the final optimisation."""
    stages: list[Stage]
    """Every optimisation run, in order."""
    gauge: list[str] | None
    """Components held at nominal to fix the frame, or None."""
    gauge_note: str | None
    """Why this gauge (when the paper's choice was not taken)."""
    cables: list[CableRow]
    """Per cable: identified parameters and their σ."""
    covariance: Covariance
    """Joint covariance with names, σ and correlations."""
    chi2: Chi2
    """χ² of the whitened residuals and its degrees of freedom."""
    correlated_pairs: list[tuple[str, str, float]]
    """The most correlated parameter pairs, strongest first."""
    outliers: list[Outlier]
    """Configurations removed before the final solve (outlier_details)."""
    residuals: Residuals
    """Mean cable-length residuals before and after."""
    validation: ValidationSummary | None
    """Displacement errors on validation pairs (None without validation poses)."""
    configurations: list[ConfigurationCost]
    """Cost per identification configuration before and after."""
    warnings: list[str]
    """Things the user should know."""
    robot_name: str
    """The robot's name."""
    estimate: list[str]
    """Parameter groups estimated: 'anchors', 'offsets'(, 'attachments')."""
    nominal: Parameters
    """The parameters calibrated from."""
    uncertainty: Uncertainty
    """The [uncertainty] of the robot file calibrated from."""
    identifiability: IdentifiabilitySummary
    """Rank, condition number, singular values, base parameters."""
    residual_details: ResidualDetails
    """|f| per configuration and cable."""
    pair_errors: list[PairError] | None
    """Displacement errors per validation pair (None without validation poses)."""
    tracker_frame: TrackerFrameSummary | None = None
    """The estimated tracker frame (None: not estimated, the results are in the tracker's frame)."""
    frame: str = "tracker"
    """Which frame the results are in: 'tracker', 'base' (tracker frame estimated) or 'nominal' (self-calibration)."""
    targets: list[TargetRow] | None = None
    """Per tracker target: its position (platform frame) and σ; None without [[targets]]."""
    cable_model: str = "inextensible"
    """The cable model calibrated with: 'inextensible' (eq 1), 'elastic' or 'catenary' (written since the elastic model; absent: inextensible)."""
    nonlinearity: Nonlinearity | None = None
    """The second-order error along the weakest directions (nonlinearity.py); None: a file written before it, or not computed."""

    def robot(self) -> Robot:
        """The identified robot (DIR/robot.toml)."""
        return load_robot(self.directory / ROBOT)

    def nominal_robot(self) -> Robot:
        """The robot calibrated from (DIR/nominal.toml, written beside results.json by `calibrate`)."""
        return load_robot(self.directory / NOMINAL)


class _Keys:
    """A JSON object of results.json whose missing keys, and values of the wrong type or shape, are an
    InputError naming the file and the key (dotted: residuals.identification.final_mean)."""

    def __init__(self, path: Path, doc, where: str = ""):
        if not isinstance(doc, dict):
            raise InputError(path, f"key {where}" if where else "top level", f"expected an object, found {_shown(doc)}")
        self.path, self.doc, self.where = path, doc, where

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str, reason: str) -> InputError:
        """The InputError of a bad value at ``key``."""
        return InputError(self.path, f"key {self._name(key)}", reason)

    def __getitem__(self, key: str):
        if key not in self.doc:
            raise self.error(key, "missing")
        return self.doc[key]

    def get(self, key: str, hint, shape: tuple | None = None, choices=None):
        """The value at ``key`` checked against the type ``hint`` (float: a number, int, bool, str,
        list[str], tuple[str, str], X | None; np.ndarray: numbers, of ``shape`` if given, returned as an
        array) and, for strings, ``choices``."""
        return self._checked(key, self[key], hint, shape, choices)

    def optional(self, key: str, hint, default, **check):
        """get for a key written only since a later version of the format (absent: ``default``)."""
        return self.get(key, hint, **check) if key in self.doc else default

    def _checked(self, key: str, value, hint, shape=None, choices=None):
        if not _fits(value, hint):
            item = _item_type(hint)
            if item is not None and isinstance(value, list):  # name the element that is wrong
                k = next(k for k, v in enumerate(value) if not _fits(v, item))
                raise self.error(f"{key}[{k}]", f"expected {_describe(item)}, found {_shown(value[k])}")
            raise self.error(key, f"expected {_describe(hint)}, found {_shown(value)}")
        if choices is not None and value is not None:
            bad = next((v for v in (value if isinstance(value, list) else [value]) if v not in choices), None)
            if bad is not None:
                raise self.error(key, f"{_shown(bad)} is not one of {', '.join(choices)}")
        if value is not None and _is_array(hint):
            try:
                value = np.asarray(value, dtype=float)
            except ValueError:  # rows of unequal length
                raise self.error(key, f"expected an array of numbers, found rows of unequal length: {_shown(value)}") from None
            if shape is not None and (len(shape) != value.ndim or any(n is not None and n != k for n, k in zip(shape, value.shape))):
                raise self.error(key, f"expected {_shape_text(shape)} numbers, found {_shape_text(value.shape)}")
        return value

    def sub(self, key: str) -> _Keys | None:
        """The object at ``key`` (None where the file has null)."""
        value = self[key]
        return None if value is None else _Keys(self.path, value, self._name(key))

    def items(self, key: str) -> list[_Keys] | None:
        """The objects of the list at ``key`` (None where the file has null)."""
        value = self[key]
        if value is None:
            return None
        if not isinstance(value, list):
            raise self.error(key, f"expected a list, found {_shown(value)}")
        return [_Keys(self.path, v, f"{self._name(key)}[{k}]") for k, v in enumerate(value)]

    def build(self, cls, shapes: dict | None = None, **convert):
        """``cls`` from the keys of its fields, each checked against the field's type (and its shape in
        ``shapes``: arrays come back as numpy arrays), then passed through ``convert[field]`` if given; a
        field with a default may be missing (an optional entry written only when set)."""
        out = {}
        for name, hint, optional in _fields(cls):
            if optional and name not in self.doc:
                continue
            value = self._checked(name, self[name], hint, shapes.get(name) if shapes else None)
            out[name] = convert[name](value) if name in convert and value is not None else value
        return cls(**out)


@lru_cache(maxsize=None)
def _fields(cls) -> tuple:
    """(name, type, has a default) of each field of a dataclass, its types resolved (its module uses
    postponed annotations)."""
    from dataclasses import MISSING, fields

    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name], f.default is not MISSING or f.default_factory is not MISSING) for f in fields(cls))


_NUMBER_TYPES = frozenset((int, float))  # what json.loads makes of a number (True is a bool, not one)


def _numbers(value) -> bool:
    """A number or a nested list of numbers (rows of unequal length are found when made an array)."""
    t = type(value)
    if t in _NUMBER_TYPES:
        return True
    if t is not list:
        return False
    return all(type(v) in _NUMBER_TYPES for v in value) or all(type(v) is list and _numbers(v) for v in value)


@lru_cache(maxsize=None)
def _union(hint) -> tuple | None:
    return typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else None


@lru_cache(maxsize=None)
def _item_type(hint):
    """X of a hint list[X] (or list[X] | None), else None."""
    for h in _union(hint) or (hint,):
        if typing.get_origin(h) is list and typing.get_args(h):
            return typing.get_args(h)[0]
    return None


@lru_cache(maxsize=None)
def _is_array(hint) -> bool:
    return hint is np.ndarray or np.ndarray in (_union(hint) or ())


def _fits(value, hint) -> bool:
    """Whether a JSON value is of the type ``hint`` (a field annotation)."""
    return _checker(hint)(value)


@lru_cache(maxsize=None)
def _checker(hint):
    """The test value → whether it is of the type ``hint``, made once per hint (a file holds thousands of values)."""
    if (options := _union(hint)) is not None:
        checks = tuple(map(_checker, options))
        return lambda v: any(c(v) for c in checks)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is type(None):
        return lambda v: v is None
    if hint is float:
        return lambda v: type(v) in _NUMBER_TYPES
    if hint in (int, bool, str):
        return lambda v: type(v) is hint
    if hint is np.ndarray:
        return _numbers
    if hint is list or origin is list:
        item = _checker(args[0]) if args else None
        return lambda v: type(v) is list and (item is None or all(map(item, v)))
    if origin is tuple:
        items = tuple(map(_checker, args))
        return lambda v: type(v) is list and len(v) == len(items) and all(c(x) for c, x in zip(items, v))
    if hint is dict or origin is dict:
        return lambda v: type(v) is dict
    return lambda v: True  # an object: built by its own _Keys


_PLURAL = {float: "numbers", int: "integers", str: "strings", bool: "booleans"}


def _describe(hint) -> str:
    """The type ``hint`` in words: 'a number', 'a list of strings', 'a string or null'."""
    if (options := _union(hint)) is not None:
        return " or ".join("null" if h is type(None) else _describe(h) for h in options)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is list or origin is list:
        return (f"a list of {_PLURAL[args[0]]}" if args[0] in _PLURAL else f"a list, each {_describe(args[0])}") if args else "a list"
    if origin is tuple:
        return f"a list [{', '.join(_describe(a).split(' ', 1)[1] for a in args)}]"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string", np.ndarray: "an array of numbers",
            dict: "an object"}.get(hint, "an object")


def _shown(value) -> str:
    """A JSON value as the message shows it (cut after 40 characters)."""
    text = json.dumps(value, ensure_ascii=False)
    return text if len(text) <= 40 else text[:39] + "…"


def _shape_text(shape) -> str:
    return "×".join("n" if n is None else str(n) for n in shape) if shape else "a single number"


def load_results(directory) -> ResultsFile:
    """DIR/results.json (written by `calibrate` or write_results) as a ResultsFile.

    Raises InputError (one line naming the file and the key, dotted) when the file is missing, is not
    JSON, has no ``schema_version`` or a newer one than this version reads, lacks a key, or holds a
    value of the wrong type (a string where a number belongs), shape (an anchor of 2 numbers, a
    residual table of another number of cables) or name (covariance names of other cables or groups
    than ``cables`` and ``estimate``)."""
    d = Path(directory)
    path = d / RESULTS
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "", "not found (a results folder written by `factorgraph-cal calibrate`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, "", f"not a results.json: {exc}") from None
    doc = _Keys(path, raw)
    version = raw.get("schema_version") if isinstance(raw, dict) else None
    if not isinstance(version, int) or isinstance(version, bool):
        raise InputError(path, "key schema_version", "missing or not an integer: written by a version of factorgraph-cal "
                         "before results.json had a schema_version; calibrate again")
    if version > SCHEMA_VERSION:
        raise InputError(path, "key schema_version", f"{version} is newer than this factorgraph-cal reads "
                         f"({SCHEMA_VERSION}): upgrade factorgraph-cal")
    try:
        return _results_file(d, doc, version)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, "", f"malformed results.json: {exc}") from None


def _considered(doc: _Keys) -> list[Considered]:
    """results.json ``considered``: the held groups whose σ the covariance includes (a file written
    before consider covariances has none: its covariance is the data's alone)."""
    groups = doc.sub("considered") if "considered" in doc.doc else None
    out = []
    for name in [] if groups is None else groups.doc:
        g = groups.sub(name)
        names = g.get("names", list[str])
        out.append(Considered(name, names, g.get("sigma", np.ndarray, shape=(len(names),))))
    return out


def _table(t: _Keys, m: int) -> ResidualTable:
    """results.json ``residual_details.*``: |f| of len(ids) configurations × m cables."""
    rows = (len(t.get("ids", list[str])), m)
    return t.build(ResidualTable, shapes={"initial": rows, "final": rows})


FRAMES = ("tracker", "base", "nominal")
"""results.json ``frame``: the frames the results can be in."""


def _results_file(d: Path, doc: _Keys, version: int) -> ResultsFile:
    """The ResultsFile of a results.json, every value checked against its field's type, every array
    against the m cables of ``cables`` (and the J targets of ``targets``), the covariance's names against
    both and ``estimate``."""
    from ..model.units import MODELS  # here: the cable check is not needed to import results

    res, det, idf, cov = doc.sub("residuals"), doc.sub("residual_details"), doc.sub("identifiability"), doc.sub("covariance")
    val, val_det = doc.sub("validation"), det.sub("validation")
    pairs = doc.items("pair_errors")
    m = len(doc.items("cables"))
    point = (3,)
    cables = [c.build(CableRow, shapes={"anchor": point, "anchor_sigma": point, "attachment": point, "attachment_sigma": point})
              for c in doc.items("cables")]
    targets = None if doc.doc.get("targets") is None else [
        t.build(TargetRow, shapes={"position": point, "position_sigma": point}) for t in doc.items("targets")]
    names = cov.get("names", list[str])
    try:
        layout = ParameterLayout.from_names(names)
    except ValueError as exc:
        raise cov.error("names", str(exc)) from None
    if layout.m != m:
        raise cov.error("names", f"parameters of {layout.m} cables, but the file has {m} in cables")
    for group, key in ((ANCHORS, "anchor_of"), (ATTACHMENTS, "attachment_of")):  # a shared point is named once, by its owner
        own = [i for i, c in enumerate(cables) if getattr(c, key) is None]
        if layout.has(group.name) and layout.cables(group) != own:
            raise cov.error("names", f"{group.name} of cables {', '.join(str(i + 1) for i in layout.cables(group))}, but cables "
                            f"has its own {group.name[:-1]} at {', '.join(str(i + 1) for i in own)} ({key})")
    if layout.targets > len(targets or []):
        raise cov.error("names", f"parameters of {layout.targets} targets, but the file has {len(targets or [])} in targets")
    estimate = doc.get("estimate", list[str])
    if estimate != [g.name for g in layout.groups]:
        raise doc.error("estimate", f"{_shown(estimate)} is not the groups of covariance.names ({', '.join(g.name for g in layout.groups)})")
    gauge = doc.get("gauge", list[str] | None)
    if any(n not in names for n in gauge or []):
        raise doc.error("gauge", f"{_shown(next(n for n in gauge if n not in names))} is not one of covariance.names")
    self_calibration = doc.get("self_calibration", bool)
    nominal_shapes = {"anchors": (m, 3), "offsets": (m,), "attachments": (m, 3), "targets": (None if targets is None else len(targets), 3)}
    return ResultsFile(
        directory=d, schema_version=version,
        method=doc.get("method", str, choices=METHODS), self_calibration=self_calibration,
        scheme=doc.get("scheme", str, choices=SCHEMES), robust=doc.get("robust", str, choices=KERNELS),
        converged=doc.get("converged", bool), iterations=doc.get("iterations", int),
        stages=[s.build(Stage) for s in doc.items("stages")],
        gauge=gauge, gauge_note=doc.get("gauge_note", str | None),
        cables=cables,
        covariance=Covariance(names=names, matrix=cov.get("matrix", np.ndarray, shape=(len(names), len(names))),
                              considered=_considered(doc)),
        chi2=doc.sub("chi2").build(Chi2),
        correlated_pairs=[(a, b, float(r)) for a, b, r in doc.get("correlated_pairs", list[tuple[str, str, float]])],
        outliers=[o.build(Outlier) for o in doc.items("outlier_details")],
        residuals=Residuals(res.sub("identification").build(IdentificationResiduals),
                            None if res.sub("validation") is None else res.sub("validation").build(ValidationResiduals)),
        validation=None if val is None else ValidationSummary(
            pairs=val.get("pairs", int), positioning_error_pct=val.sub("positioning_error_pct").build(ErrorSummary),
            orienting_error_pct=val.sub("orienting_error_pct").build(ErrorSummary), registration=val.get("registration", str | None)),
        configurations=[c.build(ConfigurationCost) for c in doc.items("configurations")],
        warnings=doc.get("warnings", list[str]), robot_name=doc.get("robot_name", str), estimate=estimate,
        nominal=doc.sub("nominal").build(Parameters, shapes=nominal_shapes),
        uncertainty=doc.sub("uncertainty").build(Uncertainty, **{k: float for k in Uncertainty.FIELDS + Uncertainty.OPTIONAL_FIELDS}),
        identifiability=idf.build(IdentifiabilitySummary, shapes={"singular_values": (None,)}),
        residual_details=ResidualDetails(_table(det.sub("identification"), m), None if val_det is None else _table(val_det, m)),
        pair_errors=None if pairs is None else [p.build(PairError, pair=tuple) for p in pairs],
        tracker_frame=None if doc.doc.get("tracker_frame") is None else doc.sub("tracker_frame").build(
            TrackerFrameSummary, shapes={"position": point, "quaternion": (4,), "covariance": (6, 6), "sigma_rotation": point, "sigma_position": point}),
        frame=doc.optional("frame", str, "nominal" if self_calibration else "tracker", choices=FRAMES),
        targets=targets,
        cable_model=doc.optional("cable_model", str, "inextensible", choices=MODELS),
        nonlinearity=_nonlinearity(doc),
    )


def _nonlinearity(doc: _Keys) -> Nonlinearity | None:
    """results.json ``nonlinearity`` (absent or null: a file written before it, or not computed)."""
    if doc.doc.get("nonlinearity") is None:
        return None
    n = doc.sub("nonlinearity")
    return Nonlinearity(n.get("figure", float), n.get("group", str), n.get("threshold", float),
                        [g.build(GroupNonlinearity) for g in n.items("groups")], n.get("sigmas", list[float]))

"""results.json, robot.toml and poses.csv of a calibration (the documented output of `calibrate`)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .graph import ParameterLayout
from .io import atomic_write, save_measurements, save_poses, save_robot

if TYPE_CHECKING:  # solve imports this module (fit_warnings): no import of solve at run time
    from .solve import Result

MM_PER_M = 1e3
"""Millimetres per metre: a length in m times MM_PER_M is in mm (printed and reported σ and residuals)."""


def prior_sigma(name: str, uncertainty) -> float:
    """The prior σ of a parameter ('a3.z', 'dl3', 'b1.x') from the robot file's [uncertainty]."""
    from .graph import parameter_group

    return float(getattr(uncertainty, parameter_group(name).prior))


def fit_warnings(result: Result) -> list[str]:
    """Warnings with their evidence for a solution that the other checks let pass: parameters the data
    determine worse than their prior (σ above the prior σ: the nominal value is more certain than the
    estimate), and validation displacement errors above those of the nominal parameters (§4.4.4)."""
    out = []
    u = result.nominal.uncertainty
    above = [(n, s, prior_sigma(n, u)) for n, s in zip(result.names, result.sigmas) if s > prior_sigma(n, u)]
    if above:
        worst = sorted(above, key=lambda x: -x[1] / x[2])
        listed = ", ".join(f"{n} σ {s * MM_PER_M:.1f} mm (prior {p * MM_PER_M:.1f} mm)" for n, s, p in worst[:6])
        out.append(f"{len(above)} parameter{'s' if len(above) > 1 else ''} determined worse by the data than by the prior "
                   f"in the robot file: {listed}{' and more' if len(above) > 6 else ''}. There the identified values are less "
                   "certain than the nominal ones: measure poses that separate the parameters better (larger rotations, "
                   "nearer the workspace's borders, §4.3.1), or use chi2, which weighs the priors")
    di, df = result.displacement_initial, result.displacement_final
    if di is not None and df is not None:
        for label, a, b in (("positioning", di.positioning, df.positioning), ("orienting", di.orienting, df.orienting)):
            if b.mean() > a.mean():
                out.append(f"the validation {label} error is {b.mean():.3g} % with the identified parameters against "
                           f"{a.mean():.3g} % with the nominal ones (mean over {len(b)} pairs, §4.4.4): the calibration "
                           f"makes {label} worse on held-out configurations")
    return out


def _pct(initial, final) -> dict | None:
    if initial is None or final is None:
        return None
    return {"initial_mean": float(initial.mean()), "initial_max": float(initial.max()),
            "final_mean": float(final.mean()), "final_max": float(final.max())}


def cables_table(robot, names: list[str], sigmas) -> list[dict]:
    """Per cable: anchor, offset, attachment and their σ (0 where not estimated or held)."""
    sig = dict(zip(names, sigmas))
    out = []
    for i in range(robot.m):
        n = i + 1
        out.append({
            "anchor": robot.anchors[i].tolist(),
            "anchor_sigma": [float(sig.get(f"a{n}.{c}", 0.0)) for c in "xyz"],
            "offset": float(robot.offsets[i]),
            "offset_sigma": float(sig.get(f"dl{n}", 0.0)),
            "attachment": robot.attachments[i].tolist(),
            "attachment_sigma": [float(sig.get(f"b{n}.{c}", 0.0)) for c in "xyz"],
        })
    return out


def to_json(result: Result) -> dict:
    """The results.json document (README)."""
    idf = result.identifiability
    return {
        "method": result.method,
        "self_calibration": result.self_calibration,
        "scheme": result.scheme,
        "robust": result.robust,
        "converged": result.converged,
        "iterations": result.iterations,
        "stages": [s.__dict__ for s in result.stages],
        "gauge": result.gauge,
        "gauge_note": result.gauge_note,
        "cables": cables_table(result.robot, result.names, result.sigmas),
        "covariance": {"names": result.names, "matrix": result.covariance.tolist()},
        "condition_number": idf.condition_number,
        "rank": idf.rank,
        "chi2": {"value": result.chi2, "dof": result.dof},
        "base_parameters": idf.base_parameters,
        "correlated_pairs": [list(p) for p in result.correlated_pairs()],
        "outliers": [o.config for o in result.outliers],
        "outlier_details": [o.__dict__ for o in result.outliers],
        "residuals": {
            "identification": {
                "configurations": len(result.identification_ids),
                "initial_mean": float(result.initial_residuals.mean()), "initial_std": float(result.initial_residuals.std()),
                "final_mean": float(result.final_residuals.mean()), "final_std": float(result.final_residuals.std()),
            },
            "validation": None if result.validation_initial is None else {
                "configurations": len(result.validation_ids),
                "initial_mean": float(result.validation_initial.mean()), "final_mean": float(result.validation_final.mean()),
            },
        },
        "validation": None if result.displacement_final is None else {
            "pairs": len(result.displacement_final.pairs),
            "positioning_error_pct": _pct(result.displacement_initial.positioning, result.displacement_final.positioning),
            "orienting_error_pct": _pct(result.displacement_initial.orienting, result.displacement_final.orienting),
            "registration": result.registration,
        },
        "configurations": [
            {"config": c, "initial_cost": float(a), "final_cost": float(b)}
            for c, a, b in zip(result.identification_ids, result.initial_costs, result.final_costs)
        ],
        "warnings": result.warnings,
        "robot_name": result.robot.name,
        "estimate": [g.name for g in ParameterLayout.from_names(result.names).groups],
        "nominal": _parameters(result.nominal),
        "uncertainty": {k: getattr(result.nominal.uncertainty, k) for k in result.nominal.uncertainty.FIELDS},
        "identifiability": {
            "rank": idf.rank, "size": len(idf.names), "condition_number": idf.condition_number,
            "singular_values": idf.singular_values.tolist(), "base_parameters": idf.base_parameters, "held": idf.held,
        },
        "residual_details": {
            "identification": {"ids": result.identification_ids, "initial": result.initial_residuals.tolist(),
                               "final": result.final_residuals.tolist()},
            "validation": None if result.validation_initial is None else {
                "ids": result.validation_ids, "initial": result.validation_initial.tolist(), "final": result.validation_final.tolist()},
        },
        "pair_errors": None if result.displacement_final is None else [
            {"pair": list(p), "positioning_initial": float(a), "positioning_final": float(b),
             "orienting_initial": float(c), "orienting_final": float(d)}
            for p, a, b, c, d in zip(result.displacement_final.pairs, result.displacement_initial.positioning,
                                     result.displacement_final.positioning, result.displacement_initial.orienting,
                                     result.displacement_final.orienting)
        ],
    }


def _parameters(robot) -> dict:
    return {"anchors": robot.anchors.tolist(), "offsets": robot.offsets.tolist(), "attachments": robot.attachments.tolist()}


NOMINAL = "nominal.toml"
MEASUREMENTS = "measurements.csv"


def write_results(result: Result, directory, measurements=None) -> Path:
    """DIR/robot.toml (the identified robot), DIR/poses.csv and DIR/results.json, each written atomically;
    with ``measurements``, copies of the inputs (DIR/nominal.toml, DIR/measurements.csv) so that the
    folder alone serves `report` and `certify`."""
    d = Path(directory)
    if measurements is not None:
        save_robot(result.nominal, d / NOMINAL)
        save_measurements(measurements, d / MEASUREMENTS)
    save_robot(result.robot, d / "robot.toml")
    save_poses(d / "poses.csv", result.pose_ids, result.positions, result.rotations, result.pose_residual_rms)
    atomic_write(d / "results.json", json.dumps(to_json(result), indent=1, allow_nan=False, default=_finite))
    return d


def _finite(x):
    raise TypeError(f"not serialisable: {x!r}")


def summary(result: Result) -> str:
    """A short table for the terminal."""
    mm = MM_PER_M
    kind = "self-calibration" if result.self_calibration else "calibration"
    lines = [
        f"{result.method.upper()} {kind} of {result.robot.name} ({result.robot.m} cables, {result.scheme} identification): "
        f"{'converged' if result.converged else 'DID NOT CONVERGE'} in {result.iterations} iterations",
        f"  identification: {len(result.identification_ids)} configurations, outliers removed: "
        f"{', '.join(o.config for o in result.outliers) or 'none'}",
    ]
    if result.gauge:
        lines.append(f"  gauge held at nominal: {' '.join(result.gauge)}")
    idf = result.identifiability
    lines.append(f"  identifiability: rank {idf.rank}/{len(idf.names)}, condition number {idf.condition_number:.3g}")
    lines.append("")
    lines.append(f"  {'':34s}{'initial':>12s}{'final':>12s}")
    lines.append(f"  {'identification residual mean (std)':34s}{result.initial_residuals.mean() * mm:9.3f} mm "
                 f"{result.final_residuals.mean() * mm:9.3f} mm   (std {result.initial_residuals.std() * mm:.3f} → {result.final_residuals.std() * mm:.3f})")
    if result.validation_initial is not None:
        lines.append(f"  {'validation residual mean':34s}{result.validation_initial.mean() * mm:9.3f} mm {result.validation_final.mean() * mm:9.3f} mm")
    if result.displacement_final is not None:
        di, df = result.displacement_initial, result.displacement_final
        lines.append(f"  {'positioning error mean (max)':34s}{di.positioning.mean():10.2f} % {df.positioning.mean():10.2f} %   (max {di.positioning.max():.2f} → {df.positioning.max():.2f})")
        lines.append(f"  {'orienting error mean (max)':34s}{di.orienting.mean():10.2f} % {df.orienting.mean():10.2f} %   (max {di.orienting.max():.2f} → {df.orienting.max():.2f})")
    lines.append("")
    # fixed widths: coordinates to ±9999.9999 m, σ to 99999.99 mm, each value right-aligned under its header
    lines.append(f"  {'':6s}{'anchor (m)':^30s}  {'anchor σ (mm)':^27s}  {'offset':>10s}{'σ':>9s}")
    lines.append(f"  {'cable':<6s}{'x':>10s}{'y':>10s}{'z':>10s}  {'x':>9s}{'y':>9s}{'z':>9s}  {'(m)':>10s}{'(mm)':>9s}")
    for i, c in enumerate(cables_table(result.robot, result.names, result.sigmas)):
        a, s = c["anchor"], c["anchor_sigma"]
        lines.append(f"  {i + 1:<6d}{a[0]:10.4f}{a[1]:10.4f}{a[2]:10.4f}  {s[0] * mm:9.2f}{s[1] * mm:9.2f}{s[2] * mm:9.2f}"
                     f"  {c['offset']:10.4f}{c['offset_sigma'] * mm:9.2f}")
    for w in result.warnings:
        lines.append(f"  warning: {w}")
    return "\n".join(lines)

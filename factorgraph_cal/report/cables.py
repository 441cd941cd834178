"""The cable-model check (§2.2, §4.2.1): is the massless, inextensible cable of eq 1 good enough?

Per cable and configuration: the elastic stretch τL/(EA), and the difference between the arc length
of Irvine's elastic catenary (the cable sagging under its own weight) and the chord ||A_iB_i||.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.feasibility import distributed_tensions
from ..model.measurements import Measurements
from ..model.robot import GRAVITY, Robot, cable_lengths, cable_vectors
from ..model.units import MM, MODELS

DEFAULT_DIAMETER = 0.0012  # m: the paper's 1.2 mm 1×19 galvanised steel strand (§4.1.1)
DEFAULT_YOUNGS_MODULUS = 1.0e11  # Pa on the nominal section: ≈130 GPa on the metallic area of a 1×19 strand
DEFAULT_LINEAR_MASS = 0.0070  # kg/m for a 1.2 mm 1×19 galvanised strand


@dataclass(frozen=True)
class CableProperties:
    """Mechanical properties of the cable."""

    diameter: float = DEFAULT_DIAMETER
    """Nominal diameter (m)."""
    youngs_modulus: float = DEFAULT_YOUNGS_MODULUS
    """Young's modulus on the nominal section π d²/4 (Pa)."""
    linear_mass: float = DEFAULT_LINEAR_MASS
    """Mass per unit of unstretched length (kg/m)."""

    @property
    def axial_stiffness(self) -> float:
        """EA (N)."""
        return self.youngs_modulus * np.pi * self.diameter**2 / 4

    @property
    def weight_per_length(self) -> float:
        """w = μ g (N/m)."""
        return self.linear_mass * GRAVITY


@dataclass(frozen=True)
class Catenary:
    """Irvine's elastic catenary between an anchor and an attachment."""

    chord: float
    """||B − A|| (m)."""
    unstretched_length: float
    """L0: the cable that spans A to B under this tension (m)."""
    arc_length: float
    """Stretched length along the sagging cable (m)."""
    horizontal_force: float
    """Horizontal tension component H, constant along the cable (N)."""
    vertical_force: float
    """Vertical tension component at B (N)."""


GAUSS_POINTS = 24


def arc_length(fx, fz, L0, w, EA):
    """The stretched length along the cable, L0 + (1/EA)∫|T| ds over the unstretched length (Gauss–Legendre),
    for the tension (fx, fz) at B and the weight w (N/m), elementwise (broadcast)."""
    s, weights = np.polynomial.legendre.leggauss(GAUSS_POINTS)
    fx, fz, L0, w = (np.asarray(v, float)[..., None] for v in (fx, fz, L0, w))
    tension = np.hypot(fx, fz - w * L0 * (1 - s) / 2)
    return L0[..., 0] + L0[..., 0] / 2 * (tension @ weights) / EA


def irvine_between(anchors, attachments, tensions, cable: CableProperties, where):
    """(catenary.solve_irvine of the cables from the anchors A to the attachments B (..., 3) under the
    tensions at B (...), their chords ||B − A|| (...)). Raises CatenaryError where there is none (a
    slack cable), naming it by ``where(index)`` (the index of the first one, a tuple)."""
    from factors.catenary import CatenaryError, solve_irvine

    d = np.asarray(attachments, float) - np.asarray(anchors, float)
    chord = np.linalg.norm(d, axis=-1)
    tensions = np.broadcast_to(np.asarray(tensions, float), chord.shape)
    w = cable.weight_per_length
    sol = solve_irvine(np.hypot(d[..., 0], d[..., 1]), d[..., 2], tensions, w, cable.axial_stiffness)
    if not np.all(sol.converged):
        index = tuple(np.argwhere(~np.asarray(sol.converged))[0]) if chord.ndim else ()
        raise CatenaryError(
            f"{where(index)}no elastic catenary spans {chord[index]:.4g} m under {tensions[index]:.4g} N "
            f"with {w:.4g} N/m of cable weight (the cable would be slack)"
        )
    return sol, chord


def elastic_catenary(anchor, attachment, tension: float, cable: CableProperties) -> Catenary:
    """The elastic catenary from the anchor A to the attachment B with tension ``tension`` at B
    (catenary.solve_irvine). Raises CatenaryError when there is none (a slack cable)."""
    sol, chord = irvine_between(anchor, attachment, tension, cable, lambda index: "")
    fx, fz, L0 = float(sol.horizontal_force), float(sol.vertical_force), float(sol.unstretched)
    return Catenary(
        float(chord),
        L0,
        float(arc_length(fx, fz, L0, cable.weight_per_length, cable.axial_stiffness)),
        fx,
        fz,
    )


def catenary_sags(anchors, attachments, tensions, cable: CableProperties, ids) -> np.ndarray:
    """Arc length minus chord of the elastic catenary (elastic_catenary) of every configuration k and
    cable i, anchors and attachments (K, m, 3), tensions (K, m) at B, all at once. Raises CatenaryError
    naming the first configuration (its id in ``ids``) and cable without one."""
    sol, chord = irvine_between(
        anchors,
        attachments,
        tensions,
        cable,
        lambda index: f"configuration {ids[index[0]]}, cable {index[1] + 1}: ",
    )
    return (
        arc_length(
            sol.horizontal_force,
            sol.vertical_force,
            sol.unstretched,
            cable.weight_per_length,
            cable.axial_stiffness,
        )
        - chord
    )


@dataclass(frozen=True)
class CableCheck:
    """The cable-model check over a dataset."""

    ids: list[str]
    """Configurations."""
    tensions: np.ndarray
    """τ per configuration and cable (N)."""
    tension_source: str
    """'measured (tau_i columns)' or 'tension distribution for the platform mass'."""
    stretch: np.ndarray
    """τ L / (EA) per configuration and cable (m)."""
    sag: np.ndarray
    """Elastic catenary arc length minus chord per configuration and cable (m)."""
    sigma: float
    """σ of the cable length measurement (m)."""
    cable: CableProperties
    """The properties used."""

    @property
    def holds(self) -> bool:
        """The massless, inextensible model is good to the measurement noise: both effects below σ."""
        return bool(self.stretch.max() < self.sigma and self.sag.max() < self.sigma)

    def prediction(self) -> str:
        """What the cable properties predict (not a verdict on the data: cable_verdict weighs both)."""
        st, sg = self.stretch.max(), self.sag.max()
        spread = (self.stretch.max(axis=0) - self.stretch.min(axis=0)).max()
        if self.holds:
            return (
                f"stretch ≤ {st / MM:.3f} mm and sag ≤ {sg / MM:.4f} mm, both below σ_cable_length ="
                f" {self.sigma / MM:.3f} mm"
            )
        worse = [
            f"stretch up to {st / MM:.3f} mm" if st >= self.sigma else "",
            f"sag up to {sg / MM:.4f} mm" if sg >= self.sigma else "",
        ]
        return (
            f"{' and '.join(w for w in worse if w)}, above σ_cable_length = {self.sigma / MM:.3f} mm (the"
            f" stretch varies by up to {spread / MM:.3f} mm per cable across configurations: only its"
            " constant part is absorbed by the offsets Δl)"
        )

    def verdict(self) -> str:
        """The verdict of the prediction alone, where the data cannot be compared (cable_verdict)."""
        return (
            f"the massless, inextensible cable model {'holds' if self.holds else 'does not hold'} by the"
            f" prediction (the data not compared): {self.prediction()}"
        )


def cable_verdict(check: CableCheck, choice: ModelChoice | None) -> str:
    """check-cables' one verdict: the data's (the models calibrated and compared, ``choice``) where
    they could be compared, with what the prediction said beside it; else the prediction's."""
    if choice is None:
        return check.verdict()
    inextensible = choice.recommended == "inextensible"
    predicted = (
        f"stretch up to {check.stretch.max() / MM:.3f} mm and sag up to {check.sag.max() / MM:.4f} mm"
        f" predicted against σ_cable_length = {check.sigma / MM:.3f} mm"
    )
    if inextensible == check.holds:
        agrees = f"as predicted ({predicted})"
    elif inextensible:
        agrees = (
            f"the prediction ({predicted}) is not borne out by the data (are the cable options those of this"
            " cable?)"
        )
    else:
        agrees = f"although the prediction has both below σ ({predicted})"
    return f"{choice.verdict()}; {agrees}"


def check_cables(
    robot: Robot, meas: Measurements, positions, rotations, cable: CableProperties = CableProperties()
) -> CableCheck:
    """Stretch and sag at the given poses, with measured tensions where the file has them, else the
    least-total-tension distribution for the platform mass."""
    if meas.tensions is not None:
        tau, source = meas.tensions, "measured (tau_i columns)"
    elif robot.platform_mass is not None:
        tau = distributed_tensions(robot, positions, rotations, meas.ids)
        source = f"tension distribution for the platform mass ({robot.platform_mass:g} kg)"
    else:
        raise ValueError(
            "check-cables needs tensions: tau_i columns in the measurements or platform_mass in the robot"
            " file"
        )
    v = cable_vectors(robot, positions, rotations)
    # the straight part starts at the anchor, or where the cable leaves its pulley
    leaving = (
        robot.pulley_geometry(positions, rotations).leaving_points
        if robot.has_pulleys
        else robot.anchors[None]
    )
    leaving = np.broadcast_to(leaving, v.shape)
    attachments = v + leaving
    L = cable_lengths(robot, positions, rotations).reshape(v.shape[:2])
    stretch = tau * L / cable.axial_stiffness
    sag = catenary_sags(leaving, attachments, np.maximum(tau, 1e-6), cable, meas.ids)
    return CableCheck(list(meas.ids), tau, source, stretch, sag, robot.uncertainty.cable_length, cable)


def figure_cables(check: CableCheck):
    """Stretch and sag per cable: the range over configurations against σ_cable_length."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = check.stretch.shape[1]
    x = np.arange(1, m + 1)
    fig, ax = plt.subplots(figsize=(9, 4))
    for data, label, dx, color in (
        (check.stretch, "elastic stretch τL/(EA)", -0.15, "tab:blue"),
        (check.sag, "catenary length − chord (sag)", 0.15, "tab:green"),
    ):
        mm = data / MM
        ax.errorbar(
            x + dx,
            np.median(mm, axis=0),
            yerr=[np.median(mm, axis=0) - mm.min(axis=0), mm.max(axis=0) - np.median(mm, axis=0)],
            fmt="o",
            capsize=3,
            color=color,
            label=label + " (median, min–max)",
        )
    ax.axhline(check.sigma / MM, color="tab:red", ls="--", label="σ of the cable length")
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xlabel("cable")
    ax.set_ylabel("length effect (mm)")
    ax.set_title("Cable model check: stretch and sag per cable over the configurations", fontsize=10)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=3, frameon=False)
    return fig


# ---------------------------------------------------------------- choosing a cable model from the data


@dataclass(frozen=True)
class ModelFit:
    """One cable model fitted to the data: its χ², likelihood, information criteria and validation."""

    name: str
    """'inextensible' (eq 1), 'elastic' (L = (ρ + Δl)(1 + τ/EA)) or
    'catenary' (L + c = (ρ + Δl)(1 + τ/EA), catenary.py)."""
    chi2: float
    """Σ‖whitened residual‖² at the least-squares solution."""
    dof: int
    """Its degrees of freedom."""
    log_p_value: float
    """log of the χ² upper tail probability."""
    parameters: int
    """Estimated parameters k (poses counted apart: the same for every model)."""
    observations: int
    """Cable-length residuals n."""
    neg2_log_likelihood: float
    """−2 log L = χ² + Σ log(2π σ_i²) over the cable residuals (σ_i: each model's own σ; the tracker
    terms are the same for both models and left out)."""
    validation_residual: float | None
    """Mean |f| of the validation configurations with the identified parameters (m), None without any."""
    validation_positioning: float | None
    """Mean positioning error over validation pairs (%), None without validation tracker poses."""
    warnings: list[str]
    """The calibration's warnings."""

    @property
    def aic(self) -> float:
        """Akaike's information criterion −2 log L + 2k."""
        return self.neg2_log_likelihood + 2 * self.parameters

    @property
    def bic(self) -> float:
        """Schwarz's criterion −2 log L + k ln n."""
        return self.neg2_log_likelihood + self.parameters * float(np.log(self.observations))


@dataclass(frozen=True)
class ModelChoice:
    """The cable models fitted to the same data and the one the data support."""

    fits: list[ModelFit]
    """One per model, in MODELS order."""
    criterion: str = "AIC"
    """The information criterion the choice is made by (the lowest wins)."""

    @property
    def recommended(self) -> str:
        """The model of lowest AIC."""
        return min(self.fits, key=lambda f: f.aic).name

    def fit(self, name: str) -> ModelFit:
        return next(f for f in self.fits if f.name == name)

    def verdict(self) -> str:
        best = self.fit(self.recommended)
        other = min((f for f in self.fits if f is not best), key=lambda f: f.aic)
        consistent = best.log_p_value >= np.log(1e-3)
        return (
            f"the data support the {best.name} cable model: AIC {best.aic:.1f} against {other.aic:.1f} for"
            f" the {other.name} model (ΔAIC = {other.aic - best.aic:.1f}; χ²/dof {best.chi2:.1f}/{best.dof}"
            f" against {other.chi2:.1f}/{other.dof})"
            + (
                ""
                if consistent
                else (
                    f"; but even its χ² fails the test (p = {np.exp(best.log_p_value):.1g}): some effect is"
                    " still unmodelled"
                )
            )
        )

    def to_json(self) -> dict:
        return {
            "criterion": (
                f"{self.criterion}: −2 log L + 2k, lowest wins (−2 log L = χ² + Σ log 2πσ² over the cable"
                " residuals)"
            ),
            "recommended": self.recommended,
            "verdict": self.verdict(),
            "models": [
                {
                    "name": f.name,
                    "chi2": f.chi2,
                    "dof": f.dof,
                    "log_p_value": f.log_p_value,
                    "parameters": f.parameters,
                    "observations": f.observations,
                    "neg2_log_likelihood": f.neg2_log_likelihood,
                    "aic": f.aic,
                    "bic": f.bic,
                    "validation_residual": f.validation_residual,
                    "validation_positioning_pct": f.validation_positioning,
                    "warnings": f.warnings,
                }
                for f in self.fits
            ],
        }


def compare_cable_models(robot: Robot, meas: Measurements, stiffness=None, linear_mass=None) -> ModelChoice:
    """Calibrate the same data with the inextensible, the elastic and (where a linear mass is known:
    the robot file's, else ``linear_mass`` kg/m) the catenary cable model and compare them by AIC
    (equal parameter counts: the likelihood ratio itself). Each model is first calibrated with
    the default robust screening; the configurations either flags are left out, and both are then
    fitted by least squares on the same remaining identification configurations (so that both see
    the same data): ODR when every configuration has a tracker pose, else χ² self-calibration.
    ``stiffness`` (N, per cable): the EA of the elastic model when the robot file states none.
    Tensions as calibrate takes them (tau columns, else the tension distribution). Raises
    ProblemError / NotIdentifiable as calibrate does."""
    from dataclasses import replace

    from ..calibration.solve import cable_tensions, calibrate
    from ..graph.factor_graph import Problem
    from ..uncertainty.information import cable_sigmas

    EA = (
        robot.stiffness
        if robot.stiffness is not None
        else np.broadcast_to(np.asarray(stiffness, float), (robot.m,)).copy()
    )
    elastic = replace(robot, stiffness=EA, linear_mass=None)
    mu = (
        robot.linear_mass
        if robot.linear_mass is not None
        else (
            None
            if linear_mass is None
            else np.broadcast_to(np.asarray(linear_mass, float), (robot.m,)).copy()
        )
    )
    self_calibration = not meas.has_tracker.all()
    method = "chi2" if self_calibration else "odr"
    notes: list[str] = []
    meas = cable_tensions(elastic, meas, self_calibration, notes)
    models = (("inextensible", replace(robot, stiffness=None, linear_mass=None)), ("elastic", elastic)) + (
        (("catenary", replace(elastic, linear_mass=mu)),) if mu is not None else ()
    )
    flagged = set()
    for _, model in models:
        flagged |= {
            o.config
            for o in calibrate(
                model, meas, method=method, self_calibration=self_calibration
            ).diagnostics.outliers
        }
    if flagged:
        notes.append(
            f"{len(flagged)} configurations flagged by the robust screening of either model left out of"
            " both: " + ", ".join(sorted(flagged))
        )
        meas = meas.without(flagged)
    fits = []
    for name, model in models:
        result = calibrate(model, meas, method=method, self_calibration=self_calibration, robust="none")
        dg, v = result.diagnostics, result.validation
        ident = meas.subset(np.isin(meas.ids, dg.identification_ids))
        sigma = cable_sigmas(
            Problem(model, ident, method, self_calibration), len(ident)
        )  # each model's own, as its factors weigh
        from scipy.stats import chi2 as chi2_distribution

        fits.append(
            ModelFit(
                name=name,
                chi2=dg.chi2,
                dof=dg.dof,
                log_p_value=float(chi2_distribution.logsf(dg.chi2, dg.dof)) if dg.dof > 0 else 0.0,
                parameters=len(result.names) - len(result.estimate.gauge or []),
                observations=int(sigma.size),
                neg2_log_likelihood=float(dg.chi2 + np.log(2 * np.pi * sigma**2).sum()),
                validation_residual=None if v.final is None else float(v.final.mean()),
                validation_positioning=(
                    None if v.displacement_final is None else float(v.displacement_final.positioning.mean())
                ),
                warnings=list(notes) + list(result.warnings),
            )
        )
    return ModelChoice(fits)


CHECK_FILE = "cables.json"
"""What `check-cables --out DIR` writes beside cables.png, and the report of that folder reads."""


@dataclass(frozen=True)
class CheckFile:
    """What a results folder's report reads of check-cables' cables.json (load_check_file)."""

    verdict: str
    """check-cables' one verdict (cable_verdict): the data's where
    the models were compared, else the prediction's."""
    recommended: str | None
    """The cable model the data support (cable_model.recommended, one of MODELS); None where the
    comparison could not run (cable_model null)."""
    model_verdict: str | None
    """The comparison's own verdict (cable_model.verdict); None with ``recommended``."""


def load_check_file(path) -> CheckFile:
    """A cables.json written by `check-cables --out`, validated: InputError (one line naming the file
    and the key) where it is not JSON, not an object, or lacks a key or has one of the wrong type."""
    import json

    from ..files.io import InputError

    def fail(where, reason):
        raise InputError(
            path, where, f"{reason} (written by `factorgraph-cal check-cables --out`: run it again)"
        )

    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        fail("", "no such file")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        fail("", f"not valid JSON: {exc}")
    if not isinstance(doc, dict):
        fail("top level", f"expected an object, found {type(doc).__name__}")

    def text(table, key, name):
        if key not in table:
            fail(f"key {name}", "missing")
        if not isinstance(table[key], str):
            fail(f"key {name}", f"expected text, found {type(table[key]).__name__}")
        return table[key]

    verdict = text(doc, "verdict", "verdict")
    model = doc.get("cable_model")
    if model is None:
        return CheckFile(verdict, None, None)
    if not isinstance(model, dict):
        fail("key cable_model", f"expected an object or null, found {type(model).__name__}")
    recommended = text(model, "recommended", "cable_model.recommended")
    if recommended not in MODELS:
        fail("key cable_model.recommended", f"{recommended!r} is not one of {', '.join(MODELS)}")
    return CheckFile(verdict, recommended, text(model, "verdict", "cable_model.verdict"))

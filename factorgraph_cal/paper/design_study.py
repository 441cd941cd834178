"""The paper's experiment with a designed experiment: the four methods of Tables 1 and 2 calibrated
from 30 designed poses and from 30 random ones, on the same validation set, over many seeds, in the
paper's workspace and in a wider one. Run by `factorgraph-cal reproduce-paper`; writes design.md and
design.png."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..design.plan import candidate_poses, make_plan
from ..graph.factor_graph import parameter_group
from ..graph.layout import ANCHORS
from ..model.measurements import IDENTIFICATION, VALIDATION, Measurements
from ..model.robot import Robot, unwound_lengths
from ..model.units import MM
from .tables import LABELS, PAPER, column_of

WORKSPACES = (((0.30, 0.30, 0.30), 5.0), ((0.45, 0.45, 0.45), 10.0))
POSES = 30
VALIDATION_POSES = 10


def measure(truth: Robot, P, R, rng, ids) -> Measurements:
    """Identification readings at the poses (P, R) of the true robot: cable lengths and tracker poses
    with the sensors' noise, as simulate makes them; elastic cables (a stiffness and a platform mass)
    are stretched by the tension distribution's tensions, read with their noise (tau columns)."""
    from ..files.simulate import tension_readings, tracker_readings
    from ..model.feasibility import least_total_tensions

    u = truth.uncertainty
    true_tensions = (
        least_total_tensions(truth, P, R) if truth.elastic and truth.platform_mass is not None else None
    )
    rho = unwound_lengths(truth, P, R, true_tensions).reshape(len(P), truth.m) + rng.normal(
        0, u.cable_length, (len(P), truth.m)
    )
    Pm, Rm = tracker_readings(P, R, u, rng)
    tensions = (
        None if true_tensions is None else tension_readings(true_tensions, u, rng)
    )  # drawn last: the other readings as without
    return Measurements(tuple(ids), rho, Pm, Rm, tensions, np.array([IDENTIFICATION] * len(P)))


def with_validation(ident: Measurements, validation: Measurements) -> Measurements:
    """Identification configurations followed by the validation set
    (tensions dropped: calibrate does not use them)."""
    return Measurements(
        ident.ids + validation.ids,
        np.vstack([ident.rho, validation.rho]),
        np.vstack([ident.tracker_positions, validation.tracker_positions]),
        np.vstack([ident.tracker_rotations, validation.tracker_rotations]),
        None,
        np.concatenate([ident.sets, validation.sets]),
    )


def max_anchor_sigma(result) -> float:
    """Largest σ of an anchor coordinate that calibrate reports (m)."""
    return float(max(result.sigma(n) for n in result.names if parameter_group(n) is ANCHORS))


def reported_covariances(truth: Robot, plan, seeds, offset_error: float = 0.05) -> np.ndarray:
    """The covariance calibrate reports (plan's method, robust none) on data measured at the plan's
    poses on ``truth``, one per seed, shape (len(seeds), p, p): per seed the readings with the
    sensors' noise (measure) and a nominal robot whose offsets are ±offset_error off (anchors at the
    truth), both drawn from default_rng(seed). Their mean against plan.covariance is what the
    prediction claims (benchmarks/bench_plan.py)."""
    from ..calibration.solve import calibrate

    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        nominal = truth.with_parameters(
            offsets=truth.offsets + rng.choice([-offset_error, offset_error], truth.m)
        )
        meas = measure(
            truth, plan.positions, plan.rotations, rng, [f"d{k}" for k in range(len(plan.positions))]
        )
        out.append(
            calibrate(
                nominal, meas, method=plan.method, self_calibration=plan.self_calibration, robust="none"
            ).covariance.matrix
        )
    return np.array(out)


def run_seed(truth: Robot, seed: int, workspace, rotation_deg: float, candidates: int = 5000) -> dict:
    """One dataset: simulate's nominal robot, random identification poses and validation set (as
    seed_study's datasets, without outliers), and a designed plan per method measured on the truth.
    Returns {method key: {"random": (σ, orienting, positioning), "designed": (…), "predicted": σ}}."""
    from ..calibration.solve import calibrate
    from ..files.simulate import simulate

    data = simulate(
        truth,
        configs=POSES + VALIDATION_POSES,
        validation=VALIDATION_POSES,
        outliers=0,
        seed=seed,
        workspace=workspace,
        rotation_deg=rotation_deg,
    )
    nominal = data.nominal_robot
    validation = data.measurements.of_set(VALIDATION)
    rng = np.random.default_rng(10_000 + seed)
    checked = candidate_poses(nominal, candidates, None, workspace, rotation_deg, seed=seed)
    out = {}
    for key in PAPER:
        method, self_calibration = key
        plan = make_plan(
            nominal,
            POSES,
            method,
            self_calibration,
            workspace=workspace,
            rotation_deg=rotation_deg,
            checked=checked,
            seed=seed,
            draws=0,
        )
        designed = with_validation(
            measure(truth, plan.positions, plan.rotations, rng, [f"d{k + 1:03d}" for k in range(POSES)]),
            validation,
        )
        curve = plan.max_sigma()
        row = {"predicted": float(curve[-1])}
        for arm, meas in (("random", data.measurements), ("designed", designed)):
            result = calibrate(nominal, meas, method=method, self_calibration=self_calibration)
            column = column_of(result)
            row[arm] = (max_anchor_sigma(result), column.orienting[1], column.positioning[1])
        # designed poses the plan predicts for the σ the random poses gave (POSES + 1: not within the plan)
        row["equivalent"] = (
            int(np.argmax(curve <= row["random"][0])) + 1 if (curve <= row["random"][0]).any() else POSES + 1
        )
        out[key] = row
    return out


def design_trial(truth: Robot, item) -> dict:
    """One dataset of the design study (a trial of run_trials): ``item`` = (workspace, rotation_deg,
    seed, candidates); run_seed's rows."""
    workspace, rotation_deg, seed, candidates = item
    return run_seed(truth, seed, workspace, rotation_deg, candidates)


def design_rows(
    truth: Robot,
    seeds,
    workspaces=WORKSPACES,
    candidates: int = 5000,
    step=lambda what: None,
    jobs: int = 1,
    scheduler: str | None = None,
    client=None,
) -> list[dict]:
    """run_seed for every workspace and seed, through trials.run_trials (``jobs``, ``scheduler``,
    ``client``: in this process by default; the same rows whatever the workers). Returns one
    {method key: [row per seed]} per workspace; ``step(what)`` as each dataset finishes."""
    from ..calibration.trials import run_trials

    seeds = list(seeds)
    items = [(tuple(w), float(deg), int(seed), candidates) for w, deg in workspaces for seed in seeds]
    done = run_trials(
        design_trial,
        items,
        shared=truth,
        jobs=jobs,
        scheduler=scheduler,
        client=client,
        on_done=lambda k: step(f"design study ±{items[k][0][0]:g} m, seed {items[k][2]}"),
    )
    out = []
    for w in range(len(workspaces)):
        rows = {key: [] for key in PAPER}
        for result in done[w * len(seeds) : (w + 1) * len(seeds)]:
            for key, row in result.items():
                rows[key].append(row)
        out.append(rows)
    return out


def figure_design(truth: Robot, seed: int = 1, client=None):
    """Predicted largest anchor σ against the number of poses, designed and random (median of 20),
    per method and workspace, for the nominal robot of one dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..files.simulate import perturb

    nominal = perturb(truth, np.random.default_rng(seed))
    fig, axes = plt.subplots(1, len(WORKSPACES), figsize=(12, 4.5), sharey=True)
    for ax, (workspace, deg) in zip(axes, WORKSPACES):
        checked = candidate_poses(nominal, 5000, None, workspace, deg, seed=seed)
        n = np.arange(1, POSES + 1)
        for c, key in enumerate(PAPER):
            plan = make_plan(
                nominal,
                POSES,
                *key,
                workspace=workspace,
                rotation_deg=deg,
                checked=checked,
                seed=seed,
                client=client,
            )
            marker = (
                dict(marker="o", markevery=5, ms=4) if key == ("wls", False) else {}
            )  # WLS lies on ODR: same information
            with np.errstate(invalid="ignore"):
                ax.plot(
                    n,
                    plan.max_sigma() / MM,
                    "-",
                    color=f"C{c}",
                    lw=2,
                    label=f"{LABELS[key]}, designed",
                    **marker,
                )
                ax.plot(
                    n,
                    plan.max_sigma(random=True) / MM,
                    "--",
                    color=f"C{c}",
                    lw=1.2,
                    label=f"{LABELS[key]}, random",
                    **marker,
                )
        ax.set_yscale("log")
        ax.set_xlabel("identification configurations")
        ax.set_title(f"±{workspace[0]:g} m, ±{deg:g}°", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("predicted largest anchor σ (mm)")
    axes[-1].legend(fontsize=7, ncol=2)
    fig.suptitle(
        "Predicted largest anchor σ: designed (D-optimal) poses against random ones (median of 20 draws)",
        fontsize=10,
    )
    return fig


ROWS_FILE = "design-rows.json"
"""Beside design.md: the per-seed rows its medians are taken from (design_rows), so that a test can
recompute a few seeds and check that design.md is what the code makes (rows_json, rows_from_json)."""


def rows_json(seeds, by_workspace) -> dict:
    """design_rows' output as JSON: per workspace, per method (its results folder name), a row per seed."""
    from .tables import FOLDERS

    return {
        "seeds": [int(s) for s in seeds],
        "workspaces": [
            {
                "workspace": list(w),
                "rotation_deg": deg,
                "rows": {FOLDERS[key]: [_row_json(r) for r in rows[key]] for key in PAPER},
            }
            for (w, deg), rows in zip(WORKSPACES, by_workspace)
        ],
    }


def _row_json(row: dict) -> dict:
    return {k: list(map(float, v)) if isinstance(v, tuple) else v for k, v in row.items()}


def rows_from_json(doc: dict) -> tuple[list[int], list[dict]]:
    """(seeds, by_workspace) of a rows_json document, as design_rows returns them."""
    from .tables import FOLDERS

    by_workspace = [
        {
            key: [
                {k: tuple(v) if isinstance(v, list) else v for k, v in r.items()}
                for r in w["rows"][FOLDERS[key]]
            ]
            for key in PAPER
        }
        for w in doc["workspaces"]
    ]
    return list(doc["seeds"]), by_workspace


def design_study(
    truth: Robot, seeds, step=lambda what: None, jobs: int = 1, scheduler: str | None = None, client=None
) -> str:
    """design.md's text: per workspace and method, medians over the seeds of the largest anchor σ
    calibrate reports and of the validation errors, for 30 designed and 30 random poses. The
    datasets run through design_rows (``step``, ``jobs``, ``scheduler``, ``client``: as there)."""
    seeds = list(seeds)
    return design_text(
        seeds, design_rows(truth, seeds, step=step, jobs=jobs, scheduler=scheduler, client=client)
    )


def design_text(seeds, by_workspace) -> str:
    """design.md's text from design_rows' output (``by_workspace``) for ``seeds``."""
    seeds = list(seeds)
    lines = [
        "# The paper's experiment with designed poses\n",
        (
            "Made by `factorgraph-cal reproduce-paper` (factorgraph_cal/paper/design_study.py). For each"
            f" seed, `simulate` makes a dataset like seed_study's ({POSES} uniform random wrench-feasible"
            f" identification poses, {VALIDATION_POSES} validation poses, no outliers) in the workspace of"
            f" the table; `plan` designs {POSES} D-optimal poses for each method from 5,000 candidates with"
            " that dataset's *nominal* robot; they are measured on the true robot with the same sensor"
            " noise. Both arms are calibrated by `calibrate` (default robust screening) and validated on the"
            " same validation set. σ: the largest anchor σ `calibrate` reports; orienting and positioning:"
            f" mean errors over the validation pairs (§4.4.4). Medians over {len(seeds)} seeds"
            f" ({seeds[0]}–{seeds[-1]}); ratio: median over seeds of designed / random; predicted: the plan's"
            f" σ at the nominal robot, before any measurement; designed poses for random's σ: {POSES} random"
            " poses against the number of designed ones (the first of the greedy order) whose predicted σ is"
            f" as small, median ({POSES + 1}: not within the plan).\n"
        ),
        (
            "The random poses are simulate's (wrench-feasible only); the designed ones also keep every pair"
            " of cables 5 mm apart and the platform inside the frame, which removes about 70 % of ReelAx8's"
            " candidates (its crossed cable pairs pass 9 mm apart at home). WLS and ODR calibration get the"
            " same information from a pose (Σ_F of §3.1.1 is the tracker pose eliminated, by Woodbury), so"
            " they have the same plan and σ.\n"
        ),
    ]
    summary = {}
    for (workspace, deg), rows in zip(WORKSPACES, by_workspace):
        lines += [
            f"## Workspace ±{workspace[0]:g} m, ±{deg:g}°\n",
            (
                "| method | σ max anchor, random | designed | ratio | predicted (designed) | designed poses"
                " for random's σ | orienting, random | designed | paper | positioning, random | designed |"
                " designed orienting below the paper |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for key, rs in rows.items():
            r = np.array([x["random"] for x in rs])
            d = np.array([x["designed"] for x in rs])
            ratio = float(np.median(d[:, 0] / r[:, 0]))
            below = int((d[:, 1] < PAPER[key].orienting[1]).sum())
            summary[workspace[0], key] = {"ratio": ratio, "orienting": float(np.median(d[:, 1]))}
            lines.append(
                f"| {LABELS[key]} | {np.median(r[:, 0]) / MM:.3g} mm | {np.median(d[:, 0]) / MM:.3g} mm |"
                f" {ratio:.2f} | {np.median([x['predicted'] for x in rs]) / MM:.3g} mm | {POSES} :"
                f" {np.median([x['equivalent'] for x in rs]):.0f} | {np.median(r[:, 1]):.2g} % |"
                f" {np.median(d[:, 1]):.2g} % | {PAPER[key].orienting[1]:.2g} % | {np.median(r[:, 2]):.2g} %"
                f" | {np.median(d[:, 2]):.2g} % | {below}/{len(rs)} |"
            )
        lines.append("")
    chi2 = summary[0.45, ("chi2", True)]["orienting"]
    odr = summary[0.30, ("odr", False)]["ratio"]
    wls = summary[0.30, ("wls", True)]["ratio"]
    lines += [
        "## The experiment design's targets\n",
        (
            f"- χ² self-calibration, 30 designed poses in ±0.45 m / ±10°: median orienting error {chi2:.2g} %"
            f" ({'below' if chi2 < PAPER[('chi2', True)].orienting[1] else 'NOT below'} the paper's 1.9 %)."
        ),
        (
            f"- Largest anchor σ, designed / random, ±0.30 m / ±5°: ODR {odr:.2f} (target ≤ 0.6:"
            f" {'met' if odr <= 0.6 else 'NOT met'}), WLS self-calibration {wls:.2f} (target ≤ 0.5:"
            f" {'met' if wls <= 0.5 else 'NOT met'})."
        ),
        (
            f"- The same in ±0.45 m / ±10°: ODR {summary[(0.45, ('odr', False))]['ratio']:.2f}, "
            f"WLS self-calibration {summary[(0.45, ('wls', True))]['ratio']:.2f}."
        ),
        "",
        "![Predicted largest anchor σ against the number of poses](design.png)",
        "",
        (
            "*Predicted largest anchor σ against the number of poses for one dataset's nominal robot (seed"
            " 1): designed (each prefix of the greedy order) and random (median of 20 draws of feasible"
            " candidates). WLS calibration (dots) lies on ODR.*"
        ),
        "",
    ]
    return "\n".join(lines)


def write_design_study(
    truth: Robot, seeds, out, step=lambda what: None, jobs: int = 1, scheduler: str | None = None, client=None
) -> Path:
    """design.md, design.png and the per-seed rows (ROWS_FILE) in ``out`` (``step``, ``jobs``,
    ``scheduler``, ``client``: as design_study's)."""
    from ..calibration.trials import trial_client
    from ..files.io import atomic_write
    from ..report.report import png_bytes

    if client is None and (jobs > 1 or scheduler):
        with trial_client(jobs, scheduler) as opened:
            return write_design_study(truth, seeds, out, step, client=opened)
    import json

    seeds = list(seeds)
    rows = design_rows(truth, seeds, step=step, client=client)
    png = png_bytes(figure_design(truth, client=client))
    atomic_write(Path(out) / "design.png", png)
    atomic_write(Path(out) / ROWS_FILE, json.dumps(rows_json(seeds, rows), indent=1))
    return atomic_write(Path(out) / "design.md", design_text(seeds, rows))

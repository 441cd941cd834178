"""The paper's Tables 1 and 2 (§4.4) and ours beside them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..calibration.solve import Result
from ..model.units import MM


@dataclass(frozen=True)
class TableColumn:
    """One column of Table 1 or 2: a method's errors (m and %)."""

    identification_initial: tuple[float, float]
    """Mean (std) of |f| with the nominal parameters."""
    identification_final: tuple[float, float]
    """And with the identified ones."""
    validation_initial: float
    """Mean |f| on the validation configurations, nominal."""
    validation_final: float
    """And identified."""
    positioning: tuple[float, float]
    """Positioning error %, initial and final."""
    orienting: tuple[float, float]
    """Orienting error %, initial and final."""


PAPER = {
    ("wls", False): TableColumn((20 * MM, 20 * MM), (3 * MM, 6 * MM), 40 * MM, 6 * MM, (37, 9), (40.2, 25)),
    ("odr", False): TableColumn((20 * MM, 20 * MM), (1 * MM, 4 * MM), 40 * MM, 9 * MM, (37, 10), (40.2, 21)),
    ("wls", True): TableColumn(
        (20 * MM, 30 * MM), (0.5 * MM, 0.5 * MM), 40 * MM, 1 * MM, (37, 1.2), (40.2, 12)
    ),
    ("chi2", True): TableColumn(
        (20 * MM, 30 * MM), (2 * MM, 4 * MM), 40 * MM, 0.7 * MM, (37, 0.3), (40.2, 1.9)
    ),
}
TABLES = {
    "Table 1: calibration": [("wls", False), ("odr", False)],
    "Table 2: self-calibration": [("wls", True), ("chi2", True)],
}


def column_of(result: Result) -> TableColumn:
    """Our result in the paper's terms (displacement errors as means over validation pairs)."""
    dg, v = result.diagnostics, result.validation
    di, df = v.displacement_initial, v.displacement_final
    return TableColumn(
        (float(dg.initial_residuals.mean()), float(dg.initial_residuals.std())),
        (float(dg.final_residuals.mean()), float(dg.final_residuals.std())),
        float(v.initial.mean()),
        float(v.final.mean()),
        (float(di.positioning.mean()), float(df.positioning.mean())),
        (float(di.orienting.mean()), float(df.orienting.mean())),
    )


def worse_than_paper(ours: TableColumn, paper: TableColumn) -> list[str]:
    """The final-error rows in which ours exceeds the paper's."""
    rows = {
        "identification final mean": (ours.identification_final[0], paper.identification_final[0]),
        "identification final std": (ours.identification_final[1], paper.identification_final[1]),
        "validation final": (ours.validation_final, paper.validation_final),
        "positioning final": (ours.positioning[1], paper.positioning[1]),
        "orienting final": (ours.orienting[1], paper.orienting[1]),
    }
    return [name for name, (a, b) in rows.items() if a > b]


def markdown_tables(results: dict) -> str:
    """Tables 1 and 2 with the paper's value beside ours; ``results`` maps (method, self) to a Result."""

    def mm(x):
        return f"{x / MM:.3g} mm"

    out = []
    for title, keys in TABLES.items():
        head = " | ".join(f"{m.upper() if m != 'chi2' else 'χ²'} paper | ours" for m, _ in keys)
        out.append(f"### {title}\n\n| | {head} |\n|---|" + "---|---|" * len(keys))
        cols = [(PAPER[k], column_of(results[k])) for k in keys]
        n_id = len(results[keys[0]].diagnostics.identification_ids)
        n_val = len(results[keys[0]].validation.ids)

        def row(label, fmt):
            out.append(f"| {label} | " + " | ".join(f"{fmt(p)} | {fmt(o)}" for p, o in cols) + " |")

        row(
            f"identification ({n_id} configurations), initial mean (std)",
            lambda c: f"{mm(c.identification_initial[0])} ({mm(c.identification_initial[1])})",
        )
        row(
            "identification, final mean (std)",
            lambda c: f"{mm(c.identification_final[0])} ({mm(c.identification_final[1])})",
        )
        row(
            f"validation ({n_val} configurations), calibration equation initial → final",
            lambda c: f"{mm(c.validation_initial)} → {mm(c.validation_final)}",
        )
        row(
            "positioning error, initial → final",
            lambda c: f"{c.positioning[0]:.3g} % → {c.positioning[1]:.2g} %",
        )
        row("orienting error, initial → final", lambda c: f"{c.orienting[0]:.3g} % → {c.orienting[1]:.2g} %")
        out.append("")
    return "\n".join(out)


LABELS = {
    ("wls", False): "WLS calibration",
    ("odr", False): "ODR calibration",
    ("wls", True): "WLS self-calibration",
    ("chi2", True): "χ² self-calibration",
}
FOLDERS = {
    ("wls", False): "wls",
    ("odr", False): "odr",
    ("wls", True): "wls-self",
    ("chi2", True): "chi2-self",
}


COINCIDE = (
    0.02  # two methods' curves within this relative difference at every pair are drawn so that both show
)


def figure_pairs(results: dict, key: str, ylabel: str, title: str):
    """Figure 4 (positioning) or 5 (orienting): the error of every validation pair, nominal and per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.5))
    first = next(iter(results.values()))
    k = np.arange(len(first.validation.displacement_initial.pairs))
    ax.plot(k, getattr(first.validation.displacement_initial, key), "k.-", lw=1, label="nominal parameters")
    curves = {
        method: getattr(result.validation.displacement_final, key) for method, result in results.items()
    }
    methods = list(curves)
    # a curve that coincides with one drawn after it would be hidden:
    # it gets large open circles around the other's dots
    hidden = {
        a: b
        for i, a in enumerate(methods)
        for b in methods[i + 1 :]
        if np.allclose(curves[a], curves[b], rtol=COINCIDE, atol=0)
    }
    for method in methods:
        style = dict(marker="o", ms=7, mfc="none", mew=1.2) if method in hidden else dict(marker=".")
        ax.plot(
            k,
            curves[method],
            "-",
            lw=1,
            label=LABELS[method] + (" (open circles)" if method in hidden else ""),
            **style,
        )
    ax.set_yscale("log")
    ax.set_xlabel("pair of validation configurations")
    ax.set_ylabel(ylabel)
    notes = [
        f"{LABELS[a]} coincides with {LABELS[b]} (within {COINCIDE:.0%}): drawn as open circles"
        for a, b in hidden.items()
    ]
    ax.set_title("\n".join([title] + notes), fontsize=10)
    ax.legend(fontsize=8, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    return fig


def predicted_orienting(result: Result, truth, validation, draws: int = 40, seed: int = 0) -> np.ndarray:
    """Mean orienting error % on ``validation`` of FK with parameters drawn around the truth by the
    result's covariance: what an estimate as uncertain as the covariance says scores on these data."""
    from ..calibration.validation import displacement_errors
    from ..graph.gauge import in_gauge_frame

    m = truth.m
    anchors = in_gauge_frame(truth.anchors, result.estimate.gauge, result.estimate.nominal.anchors)
    lam, V = np.linalg.eigh(result.covariance.matrix[: 4 * m, : 4 * m])
    root = V * np.sqrt(np.clip(lam, 0, None))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(draws):
        z = root @ rng.normal(size=4 * m)
        drawn = truth.with_parameters(
            anchors=anchors + z[: 3 * m].reshape(m, 3), offsets=truth.offsets + z[3 * m :]
        )
        out.append(displacement_errors(drawn, validation).orienting.mean())
    return np.array(out)


def seed_columns(truth, seed: int) -> dict:
    """One dataset of seed_study (a trial of run_trials): simulated like the bundled one with
    ``seed``, calibrated by the four methods; {method key: TableColumn}."""
    from ..calibration.solve import calibrate
    from ..files.simulate import simulate

    data = simulate(truth, seed=seed)
    return {
        key: column_of(
            calibrate(data.nominal_robot, data.measurements, method=key[0], self_calibration=key[1])
        )
        for key in PAPER
    }


def seed_study(
    truth, seeds, step=lambda what: None, jobs: int = 1, scheduler: str | None = None, client=None
) -> str:
    """The four methods on datasets simulated like the bundled one (simulate's defaults, as `make data`)
    with other seeds, and the orienting error each reaches: is the bundled dataset typical?
    ``step(what)`` is called for each calibration as its dataset finishes (a progress bar). The
    datasets run through trials.run_trials (``jobs``, ``scheduler``, ``client``), one trial per seed."""
    from ..calibration.trials import run_trials

    seeds = list(seeds)

    def finished(k: int) -> None:
        for key in PAPER:
            step(f"seed {seeds[k]}, {LABELS[key]}")

    columns = run_trials(
        seed_columns, seeds, shared=truth, jobs=jobs, scheduler=scheduler, client=client, on_done=finished
    )
    rows, final = [], {k: [] for k in PAPER}
    for seed, by_key in zip(seeds, columns):
        cells = []
        for key in PAPER:
            column = by_key[key]
            final[key].append(column.orienting[1])
            cells.append(
                f"{column.orienting[1]:.2g} %"
                + (" ✗" if column.orienting[1] > PAPER[key].orienting[1] else "")
            )
        rows.append(f"| {seed} | " + " | ".join(cells) + " |")
    head = " | ".join(f"{LABELS[k]} (paper {PAPER[k].orienting[1]:.2g} %)" for k in PAPER)
    summary = " | ".join(
        f"{np.median(v):.2g} % ({sum(x > PAPER[k].orienting[1] for x in v)}/{len(v)} ✗)"
        for k, v in final.items()
    )
    return (
        f"| seed | {head} |\n|---|"
        + "---|" * len(PAPER)
        + "\n"
        + "\n".join(rows)
        + f"\n| median (seeds above the paper) | {summary} |\n"
    )


def orienting_study(
    results: dict,
    truth,
    validation,
    seeds,
    step=lambda what: None,
    jobs: int = 1,
    scheduler: str | None = None,
    client=None,
) -> str:
    """Is the orienting row information-limited? The covariance's prediction for the bundled data, and
    the same experiment on datasets simulated like it with other seeds. ``step``, ``jobs``,
    ``scheduler``, ``client``: as seed_study's."""
    lines = [
        "# Orienting error: what the data allow\n",
        (
            "Made by `factorgraph-cal reproduce-paper`. Mean orienting error over the validation pairs"
            " (§4.4.4).\n"
        ),
        "## Predicted by the covariance, bundled data\n",
        "FK with parameters drawn around the true ones by each result's covariance (40 draws): what an",
        "estimate as uncertain as the covariance says scores on these validation configurations.\n",
        "| method | ours | predicted median (10–90 %) | paper |",
        "|---|---|---|---|",
    ]
    for key, result in results.items():
        p = predicted_orienting(result, truth, validation)
        step(f"prediction, {LABELS[key]}")
        lines.append(
            f"| {LABELS[key]} | {result.validation.displacement_final.orienting.mean():.2g} % |"
            f" {np.median(p):.2g} % ({np.percentile(p, 10):.2g}–{np.percentile(p, 90):.2g} %) |"
            f" {PAPER[key].orienting[1]:.2g} % |"
        )
    lines += [
        "",
        f"## Other datasets like the bundled one (seeds {seeds[0]}–{seeds[-1]})\n",
        "Simulated as `make data` does, with other seeds; ✗: above the paper's value.\n",
        seed_study(truth, seeds, step, jobs, scheduler, client),
    ]
    return "\n".join(lines)

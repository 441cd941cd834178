"""reproduce-paper: the paper's tables, figures and designed-experiment
study on the bundled data, in a folder."""

from __future__ import annotations

from ..model.measurements import VALIDATION
from .tables import (
    FOLDERS,
    LABELS,
    PAPER,
    column_of,
    figure_pairs,
    markdown_tables,
    orienting_study,
    worse_than_paper,
)


def reproduce(
    robot,
    measurements,
    out,
    truth=None,
    seeds=(),
    progress: bool = False,
    jobs: int = 1,
    scheduler: str | None = None,
    scheduler_timeout: float | None = None,
) -> str:
    """The paper's experiment (§4.4): the four methods of Tables 1 and 2, each with its results and
    report in ``out``/<method>/, the tables (tables.md) and Figures 4 and 5. Returns the tables.
    With the ``truth`` robot and ``seeds``: also orienting.md (orienting_study) and design.md
    (design_study), whose datasets run on a local Dask cluster of ``jobs`` workers or on the cluster
    at ``scheduler`` (trials.run_trials; the same tables whatever the workers), reached within
    ``scheduler_timeout`` s (default trials.SCHEDULER_TIMEOUT).
    ``progress``: a progress bar on stderr, one step per calibration, report, prediction and dataset."""
    from pathlib import Path

    from ..calibration.trials import SCHEDULER_TIMEOUT, trial_client

    out = Path(out)
    seeds = list(seeds) if truth is not None else []
    timeout = SCHEDULER_TIMEOUT if scheduler_timeout is None else scheduler_timeout
    with trial_client(
        jobs if seeds else 1, scheduler if seeds else None, timeout
    ) as client:  # an unreachable scheduler fails first
        return _reproduce(robot, measurements, out, truth, seeds, progress, client)


def _reproduce(robot, measurements, out, truth, seeds, progress, client) -> str:
    """reproduce's work, with the Dask ``client`` of its seed studies (None: in this process)."""
    from tqdm import tqdm

    from ..calibration.results import write_results
    from ..calibration.solve import calibrate
    from ..files.io import atomic_write
    from ..report.report import png_bytes, write_report
    from .design_study import WORKSPACES, write_design_study

    bar = tqdm(
        total=2 * len(PAPER)
        + (len(PAPER) * (len(seeds) + 1) + len(WORKSPACES) * len(seeds) + 1 if seeds else 0),
        desc="reproduce-paper",
        unit="step",
        disable=not progress,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n}/{total} [{elapsed}<{remaining}]{postfix}",
    )

    def step(what: str) -> None:
        bar.set_postfix_str(what, refresh=False)
        bar.update()

    results = {}
    for key in PAPER:
        results[key] = calibrate(robot, measurements, method=key[0], self_calibration=key[1])
        step(LABELS[key])
        write_results(results[key], out / FOLDERS[key], measurements)
        write_report(out / FOLDERS[key])
        step(f"report of {LABELS[key]}")
    tables = markdown_tables(results)
    gaps = {LABELS[k]: worse_than_paper(column_of(r), PAPER[k]) for k, r in results.items()}
    lines = [
        f"- {label}: final errors above the paper's in {', '.join(rows)}"
        for label, rows in gaps.items()
        if rows
    ]
    text = (
        "# The paper's experiment on the bundled data\n\nMade by `factorgraph-cal reproduce-paper`."
        " Displacement errors are means over the pairs of validation configurations; per-method reports in"
        " the folders beside this file.\n\n"
        + tables
        + "\n"
        + ("\n".join(lines) if lines else "Every final error is at or below the paper's.")
        + "\n"
    )
    atomic_write(out / "tables.md", text)
    for name, key, ylabel, title in (
        (
            "figure4",
            "positioning",
            "positioning error (%)",
            "Figure 4: error on positioning, per validation pair",
        ),
        ("figure5", "orienting", "orienting error (%)", "Figure 5: error on orienting, per validation pair"),
    ):
        atomic_write(out / f"{name}.png", png_bytes(figure_pairs(results, key, ylabel, title)))
    if seeds:
        validation = measurements.of_set(VALIDATION)
        atomic_write(
            out / "orienting.md", orienting_study(results, truth, validation, seeds, step, client=client)
        )
        write_design_study(truth, seeds, out, step, client=client)  # design.md, design.png
        step("designed experiment")
    bar.close()
    return text

"""The report renders, holds its tables and figures, and the committed paper reproduction is current."""

import base64
import re
from html.parser import HTMLParser
from io import BytesIO

import matplotlib.image
import pytest

from conftest import ROOT, run_cli
from factorgraph_cal.calibration.results import write_results
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.paper.reproduce import reproduce
from factorgraph_cal.report.report import write_report

DATA = ROOT / "data" / "reelax8"
SECTIONS = [
    "Summary",
    "Verdicts",
    "Warnings",
    "Errors",
    "Parameters",
    "Identifiability",
    "Figures",
    "How to read this report",
]


class Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.headings, self.rows, self._tag = [], [], 0, None

    def handle_starttag(self, tag, attrs):
        self._tag = tag
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag == "tr":
            self.rows += 1

    def handle_data(self, data):
        if self._tag == "h2" and data.strip():
            self.headings.append(data.strip())
        self._tag = None


def decoded_png(data: bytes):
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(BytesIO(data), format="png")
    assert image.shape[0] > 200 and image.shape[1] > 300
    return image


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    out = tmp_path_factory.mktemp("wls-self")
    write_results(calibrate(robot, meas, method="wls", self_calibration=True), out, meas)
    write_report(out)
    return out


def test_html_is_self_contained_with_every_figure(results_dir):
    page = Page()
    page.feed((results_dir / "report.html").read_text())
    assert page.headings == SECTIONS
    assert len(page.images) == 4
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        decoded_png(base64.b64decode(src.split(",", 1)[1]))
    assert page.rows >= 8 * 4 + 1  # the parameter table: 3 anchor coordinates and an offset per cable


def test_markdown_has_the_same_tables_and_png_figures(results_dir):
    md = (results_dir / "report.md").read_text()
    for section in SECTIONS:
        assert f"## {section}" in md
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(links) == 4
    for link in links:
        decoded_png((results_dir / link).read_bytes())
    assert "| a1.x | " in md and "held (gauge)" in md
    assert (
        "σ includes held attachments ±0.1 mm" in md.split("## Parameters")[1].split("## Identifiability")[0]
    )
    assert (
        "POORLY IDENTIFIED" in md and "Marked POORLY IDENTIFIED" in md
    )  # self-calibration leaves anchors near their prior σ
    assert "correlated at" in md
    assert "held by the gauge: 0)*" in md  # the correlation caption names the gauge
    assert "worse by the data than by the prior" in md.split("## Warnings")[1].split("## Errors")[0]
    assert "**gauge**" in md.split("## How to read this report")[1]


def test_a_calibration_without_gauge_or_poor_parameters_says_neither(tmp_path):
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    write_results(calibrate(robot, meas, method="odr"), tmp_path, meas)
    write_report(tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "POORLY IDENTIFIED" not in md.split("## Identifiability")[0]  # no parameter marked: no footnote
    assert "gauge" not in md.split("## Figures")[1].split("## How to read")[0]
    assert "## Warnings" not in md and "**validation improved**" in md
    assert "**cable model**" not in md  # no cables.json here: no such verdict, nothing to explain


def test_figures_4_and_5_show_a_curve_that_coincides_with_another():
    from types import SimpleNamespace

    import numpy as np

    from factorgraph_cal.paper.tables import figure_pairs

    def errors(v):
        return SimpleNamespace(positioning=np.array(v), pairs=[("c1", "c2"), ("c1", "c3"), ("c2", "c3")])

    def result(final):
        return SimpleNamespace(
            validation=SimpleNamespace(
                displacement_initial=errors([3, 4, 5]), displacement_final=errors(final)
            )
        )

    same, other = [0.1, 0.2, 0.05], [0.3, 0.1, 0.2]
    results = {
        ("wls", False): result(same),
        ("odr", False): result([x * 1.001 for x in same]),
        ("wls", True): result(other),
    }
    fig = figure_pairs(results, "positioning", "positioning error (%)", "Figure 4")
    ax = fig.axes[0]
    assert "WLS calibration coincides with ODR calibration" in ax.get_title()
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert lines["WLS calibration (open circles)"].get_markerfacecolor() == "none"
    assert "ODR calibration" in lines and "WLS self-calibration" in lines


def test_calibrate_writes_the_report_unless_told_not_to(tmp_path):
    run = run_cli("calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--out", tmp_path / "a")
    assert run.returncode == 0 and (tmp_path / "a" / "report.html").exists() and "report.html" in run.stdout
    run = run_cli(
        "calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", tmp_path / "b"
    )
    assert run.returncode == 0 and not (tmp_path / "b" / "report.html").exists()
    run = run_cli("report", tmp_path / "b")
    assert run.returncode == 0 and (tmp_path / "b" / "report.md").exists()


def test_calibrate_s_report_is_the_one_report_draws_and_a_failure_is_one_line(tmp_path, monkeypatch, capsys):
    """calibrate's report equals `factorgraph-cal report DIR`'s byte for byte; an exception while drawing
    it is one line saying how to draw it again (exit 1), an unreadable results.json is bad input."""
    from factorgraph_cal import cli
    from factorgraph_cal.files.io import InputError
    from factorgraph_cal.report import report

    def calibrate_cli(out):
        return cli.main(
            ["calibrate", str(DATA / "robot.toml"), str(DATA / "measurements.csv"), "--out", str(out)]
        )

    assert calibrate_cli(tmp_path / "a") == 0
    assert f"wrote the report: {tmp_path / 'a' / 'report.html'}" in capsys.readouterr().out
    names = ["report.md", "report.html"] + [
        f"report_files/{p.name}" for p in (tmp_path / "a" / "report_files").glob("*.png")
    ]
    assert len(names) == 6
    before = {name: (tmp_path / "a" / name).read_bytes() for name in names}
    assert cli.main(["report", str(tmp_path / "a")]) == 0
    assert {name: (tmp_path / "a" / name).read_bytes() for name in names} == before

    def boom(directory):
        raise RuntimeError("the figure could not be drawn")

    monkeypatch.setattr(report, "write_report", boom)
    assert calibrate_cli(tmp_path / "b") == 1
    err = capsys.readouterr().err
    assert "error: the report was not written (RuntimeError: the figure could not be drawn)" in err
    assert f"factorgraph-cal report {tmp_path / 'b'}" in err and "Traceback" not in err
    assert (tmp_path / "b" / "results.json").exists() and not (tmp_path / "b" / "report.html").exists()

    def bad(directory):
        raise InputError(
            str(tmp_path / "c" / "results.json"), "", "not a results file", [("line 3", "no method")]
        )

    monkeypatch.setattr(report, "write_report", bad)
    assert calibrate_cli(tmp_path / "c") == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"error: {tmp_path / 'c' / 'results.json'}: not a results file",
        f"error: {tmp_path / 'c' / 'results.json'}: line 3: no method",
    ]


def test_report_without_validation_has_three_figures(tmp_path):
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot).of_set("identification")
    write_results(calibrate(robot, meas, method="odr"), tmp_path, meas)
    write_report(tmp_path)
    page = Page()
    page.feed((tmp_path / "report.html").read_text())
    assert len(page.images) == 3


def test_report_of_a_folder_without_results(tmp_path):
    run = run_cli("report", tmp_path)
    assert run.returncode == 2 and "no results.json" in run.stderr


def test_committed_paper_reproduction_is_current(tmp_path, capsys):
    robot = load_robot(DATA / "robot.toml")
    text = reproduce(robot, load_measurements(DATA / "measurements.csv", robot), tmp_path, progress=True)
    bar = capsys.readouterr().err
    assert "reproduce-paper: 100%" in bar and "8/8" in bar  # a step per calibration and per report
    assert "### Table 1: calibration" in text and "### Table 2: self-calibration" in text
    assert text == (ROOT / "reports" / "paper" / "tables.md").read_text()
    for name in ("figure4.png", "figure5.png"):
        decoded_png((tmp_path / name).read_bytes())
    for method in ("wls", "odr", "wls-self", "chi2-self"):
        assert (tmp_path / method / "report.html").exists()


def test_report_and_certify_of_a_newer_results_json_exit_2_in_one_line(tmp_path):
    import json

    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    write_results(calibrate(robot, meas, method="odr", robust="none"), tmp_path, meas)
    path = tmp_path / "results.json"
    doc = json.loads(path.read_text())
    doc["schema_version"] = 99
    path.write_text(json.dumps(doc))
    for command in ("report", "certify"):
        run = run_cli(command, tmp_path)
        assert run.returncode == 2 and "Traceback" not in run.stderr
        assert run.stderr.strip().splitlines() == [
            f"error: {path}: key schema_version: 99 is newer than this factorgraph-cal reads (1): upgrade"
            " factorgraph-cal"
        ]
    assert not (tmp_path / "report.html").exists()


def test_the_3d_figure_draws_the_exit_pulleys_in_their_cable_planes(results_dir, tmp_path):
    """Issue 11: a robot with pulley_radius shows each pulley as a circle of radius r about C = F + r e,
    in the plane of F, the swivel axis v and the cable's attachment B (pulleys.py); without, none."""
    import shutil
    from dataclasses import replace

    import numpy as np

    from factorgraph_cal.calibration.results import load_results
    from factorgraph_cal.files.io import save_robot
    from factorgraph_cal.report.report import figure_robot, pulley_outlines

    folder = tmp_path / "pulleys"
    shutil.copytree(results_dir, folder)
    robot = load_robot(folder / "robot.toml")
    radii = np.where(np.arange(robot.m) == 2, 0.0, 0.04)  # cable 3 leaves from its anchor point
    axes = np.where(robot.anchors[:, 2:] > robot.anchors[:, 2].mean(), [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])
    save_robot(replace(robot, pulley_radius=radii, pulley_axis=axes), folder / "robot.toml")
    doc = load_results(folder)
    F = np.array([c.anchor for c in doc.cables])
    B = F.mean(axis=0) + np.array([c.attachment for c in doc.cables])
    circles, leaving, has = pulley_outlines(doc, F, B)
    assert has.tolist() == (radii > 0).tolist() and circles.shape[1] == robot.m - 1
    for j, i in enumerate(np.flatnonzero(has)):
        c = circles[:, j]
        normal = np.cross(axes[i], B[i] - F[i])
        assert np.abs((c - F[i]) @ normal).max() < 1e-12 * np.linalg.norm(normal)  # in the cable's plane
        centre = c[:-1].mean(axis=0)
        assert (
            np.allclose(np.linalg.norm(c - centre, axis=1), 0.04)
            and np.linalg.norm(c - F[i], axis=1).min() < 1e-12
        )
        assert abs(np.linalg.norm(leaving[i] - centre) - 0.04) < 1e-12  # the cable leaves from the wheel
    assert np.array_equal(leaving[2], F[2])
    assert "7 exit pulleys drawn" in figure_robot(doc).title
    assert "pulley" not in figure_robot(load_results(results_dir)).title


def test_the_sigma_history_of_a_session_that_estimates_radii_and_stiffness():
    """The session report's σ-history figure takes every group a session can estimate (it raised a
    KeyError for pulley radii), draws the lengths in mm and says the stiffness (N) is not drawn."""
    import numpy as np

    from factorgraph_cal.report.report import figure_sigma_history

    names = ["a1.x", "a1.y", "a1.z", "dl1", "r1", "ea1"]
    sigma = np.array([3e-3, 3e-3, 3e-3, 2e-3, 1e-3, 5e3])
    history = {
        "names": names,
        "history": [{"configurations": k, "sigma": list(sigma * (1 + 1 / k))} for k in range(10, 30)],
    }
    figure = figure_sigma_history(history)
    assert figure.title.endswith("(stiffness in N not drawn)")
    decoded_png(figure.png)

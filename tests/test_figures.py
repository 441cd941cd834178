"""What the report's and the plan's figures draw: the stated σ_ρ on the residuals, the removed
outliers marked where they would otherwise be missing, the colour bar of the plan's poses."""

import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.calibration.results import load_results, write_results
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot

DATA = ROOT / "data" / "reelax8"


@pytest.fixture(scope="module")
def odr_results(tmp_path_factory):
    robot = load_robot(DATA / "robot.toml")
    meas = load_measurements(DATA / "measurements.csv", robot)
    out = tmp_path_factory.mktemp("odr")
    write_results(calibrate(robot, meas), out, meas)
    return load_results(out)


def test_residuals_figure_draws_sigma_and_marks_the_removed_outliers(odr_results):
    from factorgraph_cal.report.report import residuals_axes

    doc = odr_results
    assert [o.config for o in doc.outliers] == [
        "c001",
        "c007",
        "c009",
        "c024",
    ]  # the bundled data's four gross errors
    fig = residuals_axes(doc)
    per_cable, per_config = fig.axes
    for ax in (per_cable, per_config):
        sigma = [line for line in ax.get_lines() if line.get_label() == "σ_ρ = 0.1 mm (stated)"]
        assert len(sigma) == 1 and np.allclose(sigma[0].get_ydata(), 0.1)  # the stated cable-length σ, in mm
        assert "σ_ρ = 0.1 mm (stated)" in [t.get_text() for t in ax.get_legend().get_texts()]
    marked = [
        line
        for line in per_config.get_lines()
        if line.get_label() == "removed outlier (largest whitened residual × σ_ρ)"
    ]
    assert len(marked) == 1
    shown = len(doc.residual_details.identification.ids) + len(doc.residual_details.validation.ids)
    np.testing.assert_array_equal(
        marked[0].get_xdata(), shown + np.arange(4)
    )  # after the others, not dropped
    np.testing.assert_allclose(marked[0].get_ydata(), [o.residual * 0.1 for o in doc.outliers])
    named = {
        t.get_position()[0]: t.get_text() for t in per_config.texts
    }  # the configuration names along the axis
    assert [named[x] for x in shown + np.arange(4)] == ["c001", "c007", "c009", "c024"]
    assert "removed outlier (largest whitened residual × σ_ρ)" in [
        t.get_text() for t in per_config.get_legend().get_texts()
    ]


def test_plan_poses_figure_has_a_colour_bar_of_the_visiting_order(reelax8):
    from factorgraph_cal.design.plan import figure_poses, make_plan

    plan = make_plan(reelax8, 6, candidates=300, draws=0)
    fig = figure_poses(plan)
    bars = [ax for ax in fig.axes if ax.get_ylabel() == "visiting order (pose number)"]
    assert len(bars) == 1 and len(fig.axes) == 3
    barred = [c for ax in fig.axes[:2] for c in ax.collections if getattr(c, "colorbar", None) is not None]
    assert len(barred) == 1 and barred[0].colorbar.ax is bars[0]  # the poses' colours are the bar's
    assert barred[0].get_clim() == (1, 6) and list(barred[0].get_array()) == [
        1,
        2,
        3,
        4,
        5,
        6,
    ]  # pose 1 … 6, as numbered beside them

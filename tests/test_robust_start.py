"""One gross configuration does not decide what is an outlier (pipeline.consensus_screen): a row whose
tracker pose is 2 m off (a cable length 0.5 m off in self-calibration), first in a batch file or the
first row of a session, is named as the outlier and the estimate is the one without it."""

import csv
import json
import subprocess
import sys

import httpx
import numpy as np
import pytest

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.graph.factor_graph import kernel_threshold
from servers import DATA, ROBOT_TEXT, ROWS, Server

GLITCHED = ROWS[10]


def tracker_glitch() -> dict:
    """A valid-looking row: c011's cable lengths with its tracker position 2 m off in x."""
    return {**GLITCHED, "config": "bad", "x": repr(float(GLITCHED["x"]) + 2.0)}


def cable_glitch() -> dict:
    """c011's row with one cable length 0.5 m off (self-calibration reads no tracker column)."""
    return {**GLITCHED, "config": "bad", "rho_6": repr(float(GLITCHED["rho_6"]) + 0.5)}


def write_rows(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ROWS[0]))
        w.writeheader()
        w.writerows(rows)


def test_batch_calibrate_names_a_first_row_2_m_off_as_the_outlier(tmp_path):
    """The CLI on the bundled rows with the glitched row first: exit 0, that row among the outliers
    with its cables and its whitened residual, the anchors those of the clean data."""
    path = tmp_path / "measurements.csv"
    write_rows(path, [tracker_glitch(), *ROWS])
    out = tmp_path / "out"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "factorgraph_cal.cli",
            "calibrate",
            str(DATA / "robot.toml"),
            str(path),
            "--out",
            str(out),
            "--no-report",
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    doc = json.loads((out / "results.json").read_text())
    details = {o["config"]: o for o in doc["outlier_details"]}
    assert (
        "bad" in details
        and details["bad"]["cables"]
        and details["bad"]["residual"] > 100 * kernel_threshold(1)
    )
    robot = load_robot(DATA / "robot.toml")
    clean = calibrate(robot, load_measurements(DATA / "measurements.csv", robot), method="odr")
    assert set(details) == {o.config for o in clean.diagnostics.outliers} | {"bad"}
    anchors = np.array([c["anchor"] for c in doc["cables"]])
    assert np.abs(anchors - clean.robot.anchors).max() < 1e-6


def _session(c, options, rows):
    r = c.post("/sessions", json={"robot": ROBOT_TEXT, **options})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    for part in rows:
        assert c.post(f"/sessions/{sid}/configurations", json={"configurations": part}).status_code == 200
    return sid


def _compare(glitched, clean):
    assert glitched["state"] == "tracking" and glitched["identifiable"], glitched["warnings"]
    assert sorted(glitched["outliers"]) == sorted(clean["outliers"] + ["bad"])
    for key in ("anchor", "offset"):
        a = np.array([x[key] for x in glitched["cables"]])
        b = np.array([x[key] for x in clean["cables"]])
        assert np.abs(a - b).max() < 1e-5, key  # the same inliers' solution (anchor σ are mm and more)


@pytest.mark.parametrize(
    "options, glitch",
    [
        ({"method": "odr"}, tracker_glitch),
        ({"method": "wls", "self_calibration": True}, cable_glitch),
        ({"method": "chi2", "self_calibration": True}, cable_glitch),
    ],
    ids=["odr", "wls-self", "chi2-self"],
)
def test_a_session_whose_first_row_is_glitched_tracks_and_holds_it_out(tmp_path, options, glitch):
    """A real server: the glitched row first, then the 44 bundled rows; the session tracks, holds that
    row out, and its estimate is the session's without the glitch; so again after a restart."""
    server = Server(tmp_path / "store.sqlite").start()
    try:
        with httpx.Client(base_url=server.url, timeout=300) as c:
            sid = _session(c, options, [[glitch()], ROWS])
            reference = _session(c, options, [ROWS])
            clean = c.get(f"/sessions/{reference}/estimate").json()
            _compare(c.get(f"/sessions/{sid}/estimate").json(), clean)
        server.stop()
        server.start()
        with httpx.Client(base_url=server.url, timeout=300) as c:
            _compare(c.get(f"/sessions/{sid}/estimate").json(), clean)
    finally:
        server.stop()

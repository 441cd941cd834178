"""factorgraph-cal stream: rows on stdin, an estimate per row on stdout."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd

from conftest import ROOT
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot

DATA = ROOT / "data" / "reelax8"


def stream(text, *args):
    return subprocess.run(
        [sys.executable, "-m", "factorgraph_cal.cli", "stream", str(DATA / "robot.toml"), *args],
        input=text,
        capture_output=True,
        text=True,
    )


def test_csv_stream_ends_at_the_batch_estimate():
    run = stream((DATA / "measurements.csv").read_text())
    assert run.returncode == 0, run.stderr
    lines = [json.loads(x) for x in run.stdout.splitlines()]
    assert len(lines) == 45 and lines[0]["identifiable"] is False and lines[0]["free"]
    final = lines[-1]
    assert final["final"] and final["configurations"] == 44
    robot = load_robot(DATA / "robot.toml")
    batch = calibrate(robot, load_measurements(DATA / "measurements.csv", robot))
    anchors = np.array([c["anchor"] for c in final["cables"]])
    assert np.abs(anchors - batch.robot.anchors).max() < 1e-6
    assert sorted(final["outliers"]) == sorted(o.config for o in batch.diagnostics.outliers)


def test_json_lines_and_a_bad_row():
    rows = pd.read_csv(DATA / "measurements.csv", dtype=str, keep_default_na=False).to_dict(orient="records")[
        :12
    ]
    rows[5]["rho_2"] = "abc"
    text = "\n".join(json.dumps(r) for r in rows) + "\n{broken\n"
    run = stream(text, "--method", "chi2")
    assert run.returncode == 2
    out = [json.loads(x) for x in run.stdout.splitlines()]
    errors = [o["error"] for o in out if "error" in o]
    assert errors == [
        "stdin line 6: column rho_2: 'abc' is not a number",
        "stdin line 13: malformed JSON: Expecting property name enclosed in double quotes",
    ]
    assert out[-1]["configurations"] == 11 and "Traceback" not in run.stderr


def test_the_service_door_checks_apply_to_stream_rows():
    """stream and the service share one row parser (factorgraph_cal.files.rows):
    the same refusals, naming row and column."""
    rows = pd.read_csv(DATA / "measurements.csv", dtype=str, keep_default_na=False).to_dict(orient="records")[
        :3
    ]
    bad = [{**rows[1], "x": "1e155"}, {**rows[2], "config": "c" * 129}]
    text = "\n".join(json.dumps(r) for r in [rows[0], *bad]) + "\n"
    run = stream(text)
    assert run.returncode == 2
    errors = [o["error"] for o in map(json.loads, run.stdout.splitlines()) if "error" in o]
    assert (
        errors[0].startswith("stdin line 2: column x: tracker position") and "10× its diagonal" in errors[0]
    )
    assert errors[1] == "stdin line 3: column config: configuration id of 129 characters (at most 128)"


def test_next_poses_and_target_on_every_line():
    """--next K: once identifiable, each line also proposes the K poses
    to measure next; --target-sigma: each says done."""
    text = "\n".join((DATA / "measurements.csv").read_text().splitlines()[:13]) + "\n"
    run = stream(text, "--next", "2", "--target-sigma", "0.5")
    assert run.returncode == 0, run.stderr
    lines = [json.loads(x) for x in run.stdout.splitlines()]
    assert all(line["target_sigma"] == 0.5 for line in lines)
    proposed = [line for line in lines if "next" in line]
    assert proposed and all(line["identifiable"] for line in proposed)
    assert all(
        len(line["next"]["poses"]) == 2 and len(line["next"]["poses"][0]["rho"]) == 8 for line in proposed
    )
    assert lines[-1]["done"] is True  # 0.5 m: reached as soon as identifiable


def test_next_poses_are_designed_every_n_rows_and_at_the_end(monkeypatch, capsys):
    """--next K designs the next poses on the first identifiable row, then every --next-every rows,
    and on the final line: the planner runs that many times, not once per row."""
    import io

    import factorgraph_cal.design.plan as plan
    from factorgraph_cal.cli import main

    calls = []
    design = plan.next_best

    def counted(*args, **kwargs):
        calls.append(1)
        return design(*args, **kwargs)

    monkeypatch.setattr(plan, "next_best", counted)
    text = "\n".join((DATA / "measurements.csv").read_text().splitlines()[:31]) + "\n"  # 30 rows
    monkeypatch.setattr("sys.stdin", io.StringIO(text))
    assert (
        main(["stream", str(DATA / "robot.toml"), "--method", "chi2", "--next", "1", "--next-every", "7"])
        == 0
    )
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    first = next(k for k, line in enumerate(lines) if line["identifiable"])
    proposed = [k for k, line in enumerate(lines) if "next" in line]
    assert proposed == [k for k in range(first, 30, 7)] + [30]  # the rows, then the final line
    assert len(calls) == len(proposed) and lines[-1]["final"] and len(lines[-1]["next"]["poses"]) == 1


def test_next_every_must_be_positive():
    run = stream("", "--next", "1", "--next-every", "0")
    assert run.returncode == 2 and run.stderr == "error: --next-every must be at least 1, got 0\n"

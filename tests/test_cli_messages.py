"""What the commands say: numbers as plain floats, a workspace outside the frame refused, the time
`plan` reports covering the whole command, a misspelt cable column named."""

import re
import subprocess
import sys
import time

from conftest import ROOT, run_cli
from factorgraph_cal.files.io import load_robot

DATA = ROOT / "data" / "reelax8"


def test_export_caspr_writes_offsets_as_plain_floats(tmp_path):
    run = run_cli("export-caspr", DATA / "robot.toml", "--out", tmp_path)
    assert run.returncode == 0, run.stderr
    text = (tmp_path / "ReelAx8_cables.xml").read_text()
    offsets = re.findall(r"<!-- offset (.*) m -->", text)
    assert offsets == [repr(float(v)) for v in load_robot(DATA / "robot.toml").offsets] and "np." not in text


def test_simulate_refuses_a_workspace_outside_the_frame(tmp_path):
    """ReelAx8's frame is about 4 × 3 × 2.8 m: ±5 m around home puts the platform below its lowest
    anchors (wrench-feasible there: the cables all pull up), so it is refused with the reason."""
    run = run_cli("simulate", DATA / "robot.toml", "--workspace", "5", "5", "5", "--out", tmp_path / "s")
    assert run.returncode == 2 and not (tmp_path / "s").exists()
    assert (
        run.stderr
        == "error: --workspace 5 5 5 puts the platform outside the frame: around the home position (0.00991,"
        " 0.000688, 1.53) its centre would reach x -4.99…5.01, y -5…5, z -3.47…6.53 m, the frame (anchors'"
        " box) spans x -2.01…2.03, y -1.53…1.53, z 0.144…2.92 m: give at most --workspace 2.02 1.53"
        " 1.386\n"
    )
    assert (
        run_cli(
            "simulate",
            DATA / "robot.toml",
            "--workspace",
            "2.02",
            "1.53",
            "1.386",
            "--configs",
            "3",
            "--validation",
            "0",
            "--outliers",
            "0",
            "--out",
            tmp_path / "t",
        ).returncode
        == 0
    )


def test_plan_reports_the_time_of_the_whole_command(tmp_path):
    started = time.perf_counter()
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "factorgraph_cal.cli",
            "plan",
            str(DATA / "robot.toml"),
            "--configs",
            "4",
            "--candidates",
            "300",
            "--out",
            str(tmp_path / "p"),
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - started
    assert run.returncode == 0, run.stderr
    said = re.search(
        r"^planned in (\d+\.\d) s \(the design (\d+\.\d) s of it; the rest loading the libraries, drawing the"
        r" figures "
        r"and writing the files\); wrote ",
        run.stdout,
        re.M,
    )
    assert said, run.stdout
    total, design = float(said[1]), float(said[2])
    assert (
        design <= total <= wall + 0.05 and total >= 0.6 * wall
    )  # the interpreter's own start is all it leaves out


def test_a_misspelt_cable_column_is_named(tmp_path):
    lines = (DATA / "measurements.csv").read_text().splitlines()
    (tmp_path / "m.csv").write_text("\n".join([lines[0].replace("rho_3", "rho3")] + lines[1:]) + "\n")
    run = run_cli(
        "calibrate", DATA / "robot.toml", tmp_path / "m.csv", "--out", tmp_path / "out", "--no-report"
    )
    assert run.returncode == 2
    assert (
        run.stderr
        == f"error: {tmp_path / 'm.csv'}: column rho_3: missing cable length column: the robot has 8 cables; "
        "column rho3 is not known (did you mean rho_3?)\n"
    )


def test_reproduce_paper_runs_its_seed_studies_on_every_cpu_by_default():
    """The seed studies are most of reproduce-paper's work: by default one Dask worker per CPU this
    process may use, and --help says so with what it depends on."""
    from factorgraph_cal import cli
    from factorgraph_cal.calibration.trials import cores

    parser = cli.build_parser("reproduce-paper")
    args = parser.parse_args(["reproduce-paper"])
    assert args.jobs == cores()
    text = " ".join(parser._subparsers._group_actions[0].choices["reproduce-paper"].format_help().split())
    assert f"(default: the CPUs this process may use, {cores()} here; 1: in this process)" in text


def test_simulate_refuses_a_home_outside_the_frame(tmp_path):
    (tmp_path / "r.toml").write_text("home = [0.0, 0.0, 5.0]\n" + (DATA / "robot.toml").read_text())
    run = run_cli("simulate", tmp_path / "r.toml", "--out", tmp_path / "s")
    assert (
        run.returncode == 2
        and run.stderr
        == "error: the home position (0, 0, 5) is outside the frame (anchors' box x -2.01…2.03, "
        "y -1.53…1.53, z 0.144…2.92 m): set home in the robot file\n"
    )

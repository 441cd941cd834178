"""The manual's "Bad input" example (docs/measurements.md) is what the command prints: its two commands are
run on the files it describes and their output compared line by line with the manual's."""

import csv
import re
import shutil

from conftest import ROOT, run_cli
from doc_pages import section


def readme_example() -> list[tuple[list[str], list[str]]]:
    """(command arguments, expected stderr lines) of each `$ factorgraph-cal ...` in the Bad input section."""
    block = section("### Bad input")
    runs = []
    for line in block.splitlines():
        line = line.strip()
        if line.startswith("$ factorgraph-cal "):
            runs.append((line.split()[2:], []))
        elif line.startswith("error: ") and runs:
            runs[-1][1].append(line)
    return runs


def test_readme_bad_input_lines_are_the_real_output(tmp_path):
    (tmp_path / "data" / "reelax8").mkdir(parents=True)
    for name in ("robot.toml", "measurements.csv"):
        shutil.copy(ROOT / "data" / "reelax8" / name, tmp_path / "data" / "reelax8" / name)
    rows = list(csv.reader(open(ROOT / "data" / "reelax8" / "measurements.csv", newline="")))
    header = rows[0]
    rows[3][header.index("rho_3")] = "abc"
    rows[5][header.index("rho_5")] = "-0.2"
    with open(tmp_path / "data" / "m.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    lines = (ROOT / "data" / "reelax8.toml").read_text().splitlines()
    assert lines[18].startswith("anchor = ") and lines[20].startswith("offset = ")  # cable 3
    lines[18] = re.sub(r", [-\d.]+\]$", "]", lines[18])
    lines[20] = lines[20].replace("offset", "ofset", 1)
    (tmp_path / "robot.toml").write_text("\n".join(lines) + "\n")
    runs = readme_example()
    assert len(runs) == 2 and all(expected for _, expected in runs)
    for args, expected in runs:
        run = run_cli(*args, cwd=tmp_path)
        assert run.returncode == 2
        assert run.stderr.splitlines() == expected, (args, run.stderr)

"""Where `calibrate` with its report spends its time on one CPU: the steps of cli._cmd_calibrate
timed inside a fresh interpreter pinned to one CPU, beside the floor `python -c "import gtsam, numpy"` of the same run.

    python benchmarks/bench_cli_phases.py [--repeats 9] [--section TITLE]

On one CPU the command's wall time is its CPU time, so this is what an 8× target against the floor
has to come out of. "start": from the parent's spawn to the child's first line (the interpreter
and site); "exit": from the child's last line to its end as seen by the parent, with every object
frozen first as the console script does (cli.run), and, for comparison, without.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "reelax8"

CHILD = r'''
import os, sys, time
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
marks = [("start", time.time(), time.process_time())]
def mark(name):
    marks.append((name, time.time(), time.process_time()))
data, out, freeze = sys.argv[1], sys.argv[2], sys.argv[3] == "freeze"
from factorgraph_cal.cli import build_parser
args = build_parser("calibrate").parse_args(["calibrate", f"{data}/robot.toml", f"{data}/measurements.csv", "--out", out])
mark("parse the command line")
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.calibration.results import summary, write_results
mark("import io, results (numpy)")
import gtsam
mark("import gtsam")
from factorgraph_cal.calibration.solve import calibrate
mark("import the solver's modules")
robot = load_robot(args.robot)
meas = load_measurements(args.measurements, robot)
mark("read the robot and measurements")
result = calibrate(robot, meas, method=args.method, self_calibration=args.self, robust=args.robust)
mark("calibrate()")
write_results(result, out, meas)
print(summary(result))
mark("write results, print the summary")
import matplotlib.figure, mpl_toolkits.mplot3d
from factorgraph_cal.report import report
mark("import matplotlib, report.py")
from factorgraph_cal.calibration.results import load_results
doc = load_results(out)
mark("read results.json (load_results)")
for name in report.FIGURES:
    getattr(report, name)(doc)
    mark(name)
report.write_report(out)
mark("write report.html, report.md (the figures drawn again)")
sys.stdout.flush()
if freeze:
    import gc
    gc.freeze()
print(" ".join(f"{n.replace(' ', '~')}:{w!r}:{c!r}" for n, w, c in marks), file=sys.stderr)
'''
FLOOR = ["-c", "import gtsam, numpy"]


def child(variant: str, out: Path) -> tuple[dict, float]:
    """(phase → (wall, CPU) s, the whole process's wall time) of one pinned run."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # bytecode cached, as in an installed package (bench_cli.py)
    spawned = time.time()
    run = subprocess.run([sys.executable, "-c", CHILD, str(DATA), str(out), variant], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, cwd=tempfile.gettempdir())
    ended = time.time()
    if run.returncode != 0:
        raise SystemExit(run.stderr[-2000:])
    marks = [(n.replace("~", " "), float(w), float(c)) for n, w, c in (m.rsplit(":", 2) for m in run.stderr.split()[-20:] if m.count(":") >= 2)]
    phases = {"start (interpreter, site)": (marks[0][1] - spawned, float("nan"))}
    for (_, w0, c0), (name, w1, c1) in zip(marks, marks[1:]):
        phases[name] = (w1 - w0, c1 - c0)
    phases["exit"] = (ended - marks[-1][1], float("nan"))
    return phases, ended - spawned


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--section", default="Commands: calibrate with its report on one CPU, by phase")
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {"freeze": [], "plain": []}
    whole: dict[str, list[float]] = {"freeze": [], "plain": []}
    floors: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-phases-") as tmp:
        child("freeze", Path(tmp) / "warm")  # untimed: bytecode written, files in the page cache
        for k in range(args.repeats):  # round robin with the floor
            t = time.perf_counter()
            subprocess.run([sys.executable, *FLOOR], check=True)
            floors.append(time.perf_counter() - t)
            for variant in runs:
                phases, total = child(variant, Path(tmp) / f"{variant}{k}")
                runs[variant].append(phases)
                whole[variant].append(total)
    floor = statistics.median(floors)
    names = list(runs["freeze"][0])
    rows = ["| phase | wall | CPU | in floors (wall) |", "|---|---|---|---|"]
    for name in names:
        w = statistics.median(r[name][0] for r in runs["freeze"])
        c = statistics.median(r[name][1] for r in runs["freeze"])
        rows.append(f"| {name} | {1e3 * w:.0f} ms | {'' if c != c else f'{1e3 * c:.0f} ms'} | {w / floor:.2f}× |")
    exit_plain = statistics.median(r["exit"][0] for r in runs["plain"])
    total, total_plain = statistics.median(whole["freeze"]), statistics.median(whole["plain"])
    body = f"""
Each run a fresh interpreter pinned to one CPU (`os.sched_setaffinity`), {args.repeats} runs, round robin
with the floor `python -c "import gtsam, numpy"` (not pinned, as the targets have it), whose median here
is {1e3 * floor:.0f} ms. The steps of `calibrate data/reelax8/robot.toml data/reelax8/measurements.csv`
with its report, as cli._cmd_calibrate runs them; medians
of each phase (wall, and CPU where the process measures it: on one CPU they are about equal).
"exit" is with every object frozen before the end, as the console script does (cli.run).

{chr(10).join(rows)}

Whole process: {1e3 * total:.0f} ms, {total / floor:.2f}× the floor (target 8×: {8 * 1e3 * floor:.0f} ms).
The same without freezing the objects at the end: exit {1e3 * exit_plain:.0f} ms, whole process
{1e3 * total_plain:.0f} ms, {total_plain / floor:.2f}× the floor.
"""
    write_section(args.section, body)
    print(body)


if __name__ == "__main__":
    main()

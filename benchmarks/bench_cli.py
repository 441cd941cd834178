"""Commands as a user waits for them (`factorgraph-cal ...`): the whole process, a fresh interpreter each
time, against the floor `python -c "import gtsam, numpy"` measured in the same run, round robin.

    python benchmarks/bench_cli.py [--repeats 7] [--smoke]

Each command runs as the console script does (`cli.run()`), on the bundled data/reelax8 (54
configurations, 8 cables; calibrate: ODR with the default robust screening), from a directory outside
the checkout. Bytecode is cached as in an installed package (an untimed first round writes it). Ratios
in wall time and, in brackets, in the child's CPU time (user + system); "modules": `len(sys.modules)`
when the command ends.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import section, smoke_parser, table, verdict

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "reelax8"
FLOOR = "import gtsam, numpy"
TARGETS = {"--help": 1.0, "calibrate": 8.0}
"""The revised targets, in units of the floor."""
COUNT = "import atexit, sys; atexit.register(lambda: print(len(sys.modules), file=sys.stderr)); "


def commands(out: Path) -> dict[str, list[str]]:
    robot, meas = str(DATA / "robot.toml"), str(DATA / "measurements.csv")
    return {
        "--help": ["--help"],
        "fk": ["fk", robot, meas, "--out", str(out / "poses.csv")],
        "calibrate --no-report": ["calibrate", robot, meas, "--no-report", "--out", str(out / "no-report")],
        "calibrate": ["calibrate", robot, meas, "--out", str(out / "report")],
    }


def timed(code: str) -> tuple[float, float, int]:
    """(wall, CPU, modules loaded) of a fresh interpreter running ``code`` (it must succeed)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    run = subprocess.run(
        [sys.executable, "-c", COUNT + code],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tempfile.gettempdir(),
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if run.returncode != 0:
        raise SystemExit(f"{code} failed ({run.returncode}): {run.stderr[-500:]}")
    return (
        wall,
        after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime,
        int(run.stderr.strip().splitlines()[-1]),
    )


def console_script(argv: list[str]) -> str:
    return f"sys.argv = ['factorgraph-cal', *{argv!r}]; from factorgraph_cal import cli; sys.exit(cli.run())"


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as tmp:
        cmds = {name: console_script(a) for name, a in commands(Path(tmp)).items()}
        if not args.smoke:  # untimed: bytecode written, files in the page cache
            for code in cmds.values():
                timed(code)
        runs = {name: [] for name in ["floor", *cmds]}
        for _ in range(1 if args.smoke else args.repeats):
            runs["floor"].append(timed(FLOOR))
            for name, code in cmds.items():
                runs[name].append(timed(code))
    med = {name: [statistics.median(r[i] for r in v) for i in range(3)] for name, v in runs.items()}
    floor, floor_cpu, _ = med["floor"]
    rows = []
    for name in cmds:
        wall, cpu, modules = med[name]
        ratio = (
            verdict(wall / floor, TARGETS[name], cpu / floor_cpu)
            if name in TARGETS
            else f"{wall / floor:.2f}× (CPU {cpu / floor_cpu:.2f}×)"
        )
        rows.append(
            [
                f"`factorgraph-cal {name}`",
                f"{wall:.2f} s",
                ratio,
                f"≤ {TARGETS[name]:g}×" if name in TARGETS else "–",
                modules,
            ]
        )
    body = f"""
{args.repeats if not args.smoke else 1} repeats, round robin with the floor `python -c "{FLOOR}"`: {floor:.2f} s ({floor_cpu:.2f} s CPU,
{med["floor"][2]} modules).

{table(["command", "wall (median)", "ratio to the floor", "target", "modules"], rows)}
"""
    return section(
        "Commands: whole process against the import floor",
        __file__,
        argv if argv is not None else sys.argv[1:],
        body,
    )


if __name__ == "__main__":
    print(main())

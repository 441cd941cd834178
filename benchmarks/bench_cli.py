"""Commands as a user waits for them: the whole process, a fresh interpreter each time, against the floor
`python -c "import gtsam, numpy"` measured in the same run (ratios; the machine is shared).

    python benchmarks/bench_cli.py [--repeats 7] [--baseline-tree DIR [--baseline-label TEXT]] [--section TITLE]

``--baseline-tree DIR``: also time the commands of another checkout of the project (for example the
commit before a change, unpacked with `git archive COMMIT | tar -x -C DIR`), run on the same interpreter
with DIR first on sys.path, interleaved with ours.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "reelax8"
ENTRY = "import sys; from factorgraph_cal import cli; sys.exit(getattr(cli, 'run', cli.main)())"
"""What the console script runs (cli.run; cli.main in a checkout from before cli.run)."""
FLOOR = ["-c", "import gtsam, numpy"]
TARGETS = {"--help": 1.0, "fk": 3.0, "calibrate --no-report": 3.0, "calibrate": 8.0}
IMPORTS = {  # cumulative: what the commands still import beyond the floor, and who imports it
    "threadpoolctl": "cli.py (numpy's BLAS on one thread for the command)",
    "threadpoolctl, scipy.stats": "+ the χ² quantiles and tails (scipy.stats.chi2: kernel thresholds, FK's bound, the χ² test)",
    "threadpoolctl, scipy.stats, matplotlib.figure, mpl_toolkits.mplot3d": "+ report.py (calibrate with its report; the Agg canvas, no pyplot)",
}
"""fk imports numpy, threadpoolctl and scipy.stats (not gtsam), calibrate --no-report gtsam too: no pandas
or matplotlib (tests/test_rotations.py holds them to it)."""


def commands(out: Path) -> list[tuple[str, list[str]]]:
    robot, meas = str(DATA / "robot.toml"), str(DATA / "measurements.csv")
    return [
        ("--help", ["--help"]),
        ("fk", ["fk", robot, meas, "--out", str(out / "poses.csv")]),
        ("calibrate --no-report", ["calibrate", robot, meas, "--no-report", "--out", str(out / "no-report")]),
        ("calibrate", ["calibrate", robot, meas, "--out", str(out / "report")]),
    ]


def wall(argv: list[str], tree: Path | None) -> float:
    """Wall time of a fresh interpreter running ``argv``; its CPU time (user + system) is kept in CPU.
    Bytecode is written and read as in an installed package (pip compiles it on install): without
    PYTHONDONTWRITEBYTECODE, which would have every run compile the project's modules again while the
    floor reads numpy's and gtsam's compiled files (main's untimed first round writes them)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    # cwd outside the checkout: `python -c` puts the working directory first on sys.path, ahead of PYTHONPATH
    run = subprocess.run([sys.executable, *argv], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         cwd=tempfile.gettempdir())
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    CPU.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    if run.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({run.returncode}): {run.stderr[-500:]}")
    return elapsed


CPU: list[float] = []
"""CPU time of each child run by wall(), in order."""


def as_console_script(argv: list[str], name: str = "") -> str:
    """Python code that runs `factorgraph-cal ARGV...` as the installed console script does."""
    return f"import sys; sys.argv = ['factorgraph-cal', *{argv!r}]; {ENTRY}"


def modules_imported(argv: list[str], name: str = "") -> int:
    """Modules a fresh interpreter has loaded when the command ends."""
    code = "import sys, atexit; atexit.register(lambda: print(len(sys.modules), file=sys.stderr)); " + as_console_script(argv, name)
    run = subprocess.run([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return int(run.stderr.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--baseline-tree", type=Path, help="another checkout to time beside ours (e.g. the previous commit)")
    ap.add_argument("--baseline-label", default="the checkout in `--baseline-tree`", help="what that checkout is, for RESULTS.md")
    ap.add_argument("--section", default="Commands: whole process against the import floor", help="RESULTS.md section to write")
    args = ap.parse_args()
    trees = {"ours": ROOT} | ({"baseline": args.baseline_tree.resolve()} if args.baseline_tree else {})
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as tmp:
        out = Path(tmp)
        cmds = commands(out)
        times: dict[tuple[str, str], list[float]] = {}
        cpu: dict[tuple[str, str], list[float]] = {}

        def run(key, argv, tree=None):
            times.setdefault(key, []).append(wall(argv, tree))
            cpu.setdefault(key, []).append(CPU[-1])

        for tree_name, tree in trees.items():  # untimed: each tree's bytecode written, the files in the page cache
            for name, argv in cmds:
                wall(["-c", as_console_script(argv, name)], tree)
        for _ in range(args.repeats):  # round robin: each repeat sees the same load on every command
            run(("floor", ""), FLOOR)
            for modules in IMPORTS:
                run(("import", modules), ["-c", f"import gtsam, numpy, {modules}"])
            for tree_name, tree in trees.items():
                for name, argv in cmds:
                    run((tree_name, name), ["-c", as_console_script(argv, name)], tree)
        counts = {name: modules_imported(argv, name) for name, argv in cmds}
    floor = statistics.median(times[("floor", "")])
    floor_cpu = statistics.median(cpu[("floor", "")])
    head = ("| command | ours: median | ratio to the floor (CPU) | target | met (wall, CPU) |"
            + (" before: median | ratio (CPU) |" if "baseline" in trees else "") + " modules loaded |")
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, argv in cmds:
        ours = statistics.median(times[("ours", name)])
        ours_cpu = statistics.median(cpu[("ours", name)]) / floor_cpu
        met = ", ".join("yes" if r <= TARGETS[name] else "NO" for r in (ours / floor, ours_cpu))
        label = f"`factorgraph-cal {name}`" if "," not in name else f"`factorgraph-cal {name.split(',')[0]}`{name[name.index(','):]}"
        row = f"| {label} | {ours:.2f} s | {ours / floor:.1f}× ({ours_cpu:.1f}×) | ≤ {TARGETS[name]:g}× | {met} |"
        if "baseline" in trees:
            before = statistics.median(times[("baseline", name)])
            row += f" {before:.2f} s | {before / floor:.1f}× ({statistics.median(cpu[('baseline', name)]) / floor_cpu:.1f}×) |"
        rows.append(row + f" {counts[name]} |")
    imports = ["| `python -c \"import gtsam, numpy, …\"` | median | ratio to the floor | beyond the row above | imported by |",
               "|---|---|---|---|---|"]
    above = floor
    for modules, who in IMPORTS.items():
        t = statistics.median(times[("import", modules)])
        imports.append(f"| {modules} | {t:.2f} s | {t / floor:.1f}× | {(t - above) / floor:+.1f}× | {who} |")
        above = t
    body = f"""
Each command run {args.repeats} times in a fresh interpreter (`python -c "from factorgraph_cal import cli; sys.exit(cli.run())"`,
what the console script runs; `cli.main` in a checkout without `cli.run`), round robin with the floor `python -c "import gtsam, numpy"`, whose median
here is {floor:.2f} s ({floor_cpu:.2f} s CPU); medians and their ratio to the floor, in wall time and (in brackets)
in the child's CPU time (user + system), which the other jobs of a shared machine disturb less. fk and calibrate on the bundled `data/reelax8`
(54 configurations, 8 cables; calibrate: ODR with the default robust screening).{f" Before: the same commands of {args.baseline_label}, interleaved." if "baseline" in trees else ""}
"Modules loaded": `len(sys.modules)` when the command ends. Bytecode cached as in an installed
package: every command run once, untimed, first, without PYTHONDONTWRITEBYTECODE.

""" + "\n".join(rows) + """

What the commands still wait for: the modules they import beyond gtsam and numpy, added row by row
(same run, round robin), and what each row adds in units of the floor.

""" + "\n".join(imports)
    write_section(args.section, body)
    print(body)


if __name__ == "__main__":
    main()

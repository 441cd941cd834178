"""Each benchmark owns one section of benchmarks/RESULTS.md and rewrites only that section."""
from __future__ import annotations

import platform
import re
import shlex
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).with_name("RESULTS.md")


def machine() -> str:
    import os

    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def write_section(name: str, body: str) -> None:
    """Replace the section headed ``## name`` (or append it), stamped with the command that made it."""
    command = " ".join(["python", f"benchmarks/{Path(sys.argv[0]).name}"] + [shlex.quote(a) for a in sys.argv[1:]])
    stamp = f"Made by `{command}` on {time.strftime('%Y-%m-%d')} ({machine()}).\n\n"
    section = f"## {name}\n{stamp}{body.strip()}\n"
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n\nMedians over repeats; the machine is shared, so compare ratios.\n"
    pattern = re.compile(rf"^## {re.escape(name)}\n.*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda _: section + "\n", text) if pattern.search(text) else text.rstrip() + "\n\n" + section
    RESULTS.write_text(text.rstrip() + "\n")


def median_time(fn, repeats: int = 1):
    """(median wall time over ``repeats`` calls of ``fn``, the last call's result)."""
    import statistics

    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out

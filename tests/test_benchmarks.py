"""Every benchmark runs (`--smoke`: tiny sizes, one repeat), so that a refactor cannot silently break
one; the runner writes RESULTS.md with a section per benchmark, and marks those not run."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import results  # noqa: E402  (benchmarks/results.py)


def test_the_runner_runs_every_benchmark_file():
    assert sorted(p.stem.removeprefix("bench_") for p in BENCHMARKS.glob("bench_*.py")) == sorted(
        results.BENCHMARKS
    )


@pytest.mark.parametrize("name", results.BENCHMARKS)
def test_benchmark_runs(name):
    text = importlib.import_module(f"bench_{name}").main(["--smoke"])
    assert (
        text.startswith("## ") and f"`python benchmarks/bench_{name}.py --smoke`" in text and "|---|" in text
    )
    assert "nan" not in text.replace("nanosec", "")


def test_the_runner_rewrites_the_results(tmp_path):
    out = tmp_path / "RESULTS.md"
    results.main(["--smoke", "--only", "fk", "--out", str(out)])
    text = out.read_text()
    assert (
        text.startswith("# Benchmark results")
        and "## Forward kinematics" in text
        and "Load average (1, 5, 15 min) before" in text
    )
    assert text.count("Not measured in this run.") == len(results.BENCHMARKS) - 1
    assert len(text) <= results.LIMIT

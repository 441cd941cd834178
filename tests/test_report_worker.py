"""`calibrate`'s report drawn by a forked worker (report_worker.py): the same files as drawn in the
process; a failure in the child is one clear message (bad input as before, anything else exit 1),
never a traceback or a hang; a child that dies or hangs leaves the report to the process; one core,
or a calibration that fails, leaves no worker behind."""
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT
from factorgraph_cal import cli
from factorgraph_cal.report import report, worker as report_worker
from factorgraph_cal.files.io import InputError

DATA = ROOT / "data" / "reelax8"
PARENT = os.getpid()


def calibrate(out, *extra):
    return cli.main(["calibrate", str(DATA / "robot.toml"), str(DATA / "measurements.csv"), "--out", str(out), *extra])


@pytest.fixture
def workers(monkeypatch):
    """Every worker started, to check what became of it."""
    started = []
    start = report_worker.ReportWorker.start.__func__

    def recording(cls):
        w = start(cls)
        started.append(w)
        return w

    monkeypatch.setattr(report_worker.ReportWorker, "start", classmethod(recording))
    monkeypatch.setattr(report_worker, "cores", lambda: 2)
    return started


def in_child(child, parent=None):
    """A write_report that runs ``child`` in the worker and the real one (or ``parent``) in this process."""
    real = report.write_report

    def write_report(directory, *a, **k):
        if os.getpid() != PARENT:
            return child(directory)
        return (parent or real)(directory, *a, **k)
    return write_report


def test_the_worker_writes_the_report_drawn_in_the_process(tmp_path, workers, monkeypatch, capsys):
    assert calibrate(tmp_path / "worker") == 0
    assert len(workers) == 1 and workers[0] is not None and workers[0]._reaped
    monkeypatch.setattr(report_worker, "cores", lambda: 1)  # one core: no worker, drawn here
    assert calibrate(tmp_path / "here") == 0
    assert workers[1] is None
    for name in ("report.md", "report.html", "report_files/robot.png", "report_files/correlation.png",
                 "report_files/residuals.png", "report_files/displacements.png"):
        assert (tmp_path / "worker" / name).read_bytes() == (tmp_path / "here" / name).read_bytes(), name
    assert f"wrote the report: {tmp_path / 'worker' / 'report.html'}" in capsys.readouterr().out


def test_an_exception_in_the_child_is_one_clear_line(tmp_path, workers, monkeypatch, capsys):
    def boom(directory):
        raise RuntimeError("the figure could not be drawn")

    monkeypatch.setattr(report, "write_report", in_child(boom))
    assert calibrate(tmp_path) == 1
    err = capsys.readouterr().err
    assert "error: the report was not written (RuntimeError: the figure could not be drawn)" in err
    assert f"factorgraph-cal report {tmp_path}" in err and "Traceback" not in err
    assert (tmp_path / "results.json").exists() and not (tmp_path / "report.html").exists()
    assert workers[0]._reaped


def test_bad_input_in_the_child_is_reported_as_in_the_process(tmp_path, workers, monkeypatch, capsys):
    def bad(directory):
        raise InputError(os.path.join(directory, "results.json"), "", "not a results file", [("line 3", "no method")])

    monkeypatch.setattr(report, "write_report", in_child(bad))
    assert calibrate(tmp_path) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err.splitlines()
    assert err == [f"error: {tmp_path / 'results.json'}: not a results file", f"error: {tmp_path / 'results.json'}: line 3: no method"]


def test_a_child_that_dies_leaves_the_report_to_the_process(tmp_path, workers, monkeypatch):
    monkeypatch.setattr(report, "write_report", in_child(lambda d: os.kill(os.getpid(), signal.SIGKILL)))
    assert calibrate(tmp_path) == 0
    assert (tmp_path / "report.html").exists() and workers[0]._reaped


def test_a_child_that_hangs_is_stopped(tmp_path, workers, monkeypatch):
    monkeypatch.setattr(report_worker, "TIMEOUT", 0.3)
    monkeypatch.setattr(report, "write_report", in_child(lambda d: time.sleep(60)))
    started = time.monotonic()
    assert calibrate(tmp_path) == 0
    assert time.monotonic() - started < 30 and (tmp_path / "report.html").exists() and workers[0]._reaped


def test_a_failed_calibration_stops_the_worker(tmp_path, workers, capsys):
    code = cli.main(["calibrate", str(DATA / "robot.toml"), str(tmp_path / "missing.csv"), "--out", str(tmp_path / "out")])
    assert code == cli.EXIT_BAD_INPUT and "missing.csv" in capsys.readouterr().err
    assert workers[0]._reaped
    with pytest.raises(ProcessLookupError):
        os.kill(workers[0].pid, 0)


def test_no_fork_draws_in_the_process(tmp_path, workers, monkeypatch):
    def no_fork():
        raise OSError("fork refused")

    monkeypatch.setattr(os, "fork", no_fork)
    assert calibrate(tmp_path) == 0
    assert workers == [None] and (tmp_path / "report.html").exists()


def test_a_drawing_child_that_dies_leaves_its_figures_to_the_worker(tmp_path, workers, monkeypatch):
    """A drawing child of the worker draws the heat map: killed, the worker draws it."""
    real = report.figure_correlation

    def figure_correlation(doc):
        if os.getpid() != PARENT and os.getppid() != PARENT:  # the worker's child
            os.kill(os.getpid(), signal.SIGKILL)
        return real(doc)

    monkeypatch.setattr(report, "figure_correlation", figure_correlation)
    assert calibrate(tmp_path / "worker") == 0
    monkeypatch.setattr(report_worker, "cores", lambda: 1)
    assert calibrate(tmp_path / "here") == 0
    assert (tmp_path / "worker" / "report.md").read_bytes() == (tmp_path / "here" / "report.md").read_bytes()
    assert ((tmp_path / "worker" / "report_files" / "correlation.png").read_bytes()
            == (tmp_path / "here" / "report_files" / "correlation.png").read_bytes())


DRAW = """import sys
from factorgraph_cal.report import worker as report_worker
if sys.argv[2] == "worker":
    report_worker.import_matplotlib()
from factorgraph_cal.report import report
from matplotlib.lines import Line2D
report.write_report(sys.argv[1])
print("Supported properties" in (Line2D.set.__doc__ or ""))
"""


def test_the_worker_s_lighter_matplotlib_import_draws_the_same_files(tmp_path):
    """import_matplotlib skips the docstrings matplotlib writes for its artists' set(): in fresh
    interpreters, the report drawn after it is byte for byte the one drawn after a plain import."""
    assert calibrate(tmp_path / "worker", "--no-report") == 0
    shutil.copytree(tmp_path / "worker", tmp_path / "plain")
    docs = {}
    for how in ("worker", "plain"):
        run = subprocess.run([sys.executable, "-c", DRAW, str(tmp_path / how), how], capture_output=True, text=True, cwd=tmp_path)
        assert run.returncode == 0, run.stderr
        docs[how] = run.stdout.split()[-1]
    assert docs == {"worker": "False", "plain": "True"}  # the import was the lighter one, and only there
    names = ["report.html", "report.md"] + sorted(f"report_files/{p.name}" for p in (tmp_path / "plain" / "report_files").glob("*.png"))
    assert len(names) == 6
    for name in names:
        assert (tmp_path / "worker" / name).read_bytes() == (tmp_path / "plain" / name).read_bytes(), name


def gone(pid: int, within: float = 10.0) -> bool:
    """The process has ended (a zombie counts: its parent, gone too, no longer reaps it) within seconds."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return True
        if state in ("Z", "X"):
            return True
        time.sleep(0.05)
    return False


def test_a_calibration_that_fails_once_the_drawing_children_wait_leaves_no_child(tmp_path, workers, monkeypatch, capsys):
    """The worker forks its drawing children before the results exist: when the calibration fails then,
    the worker is stopped and those children, reading EOF from it, end too."""
    started = tmp_path / "drawing-children"
    real = report_worker.draw_elsewhere

    def draw_elsewhere(part):
        run = real(part)

        def recording(request, answer):
            with open(started, "a") as f:
                f.write(f"{os.getpid()}\n")
            return run(request, answer)
        return recording

    monkeypatch.setattr(report_worker, "draw_elsewhere", draw_elsewhere)
    from factorgraph_cal.files import io

    def load_measurements(*a, **k):  # fails once the drawing child is waiting
        deadline = time.monotonic() + 60
        while len(started.read_text().split() if started.exists() else []) < len(report_worker.ELSEWHERE) and time.monotonic() < deadline:
            time.sleep(0.02)
        raise InputError(str(tmp_path / "m.csv"), "row 2", "not a number")

    monkeypatch.setattr(io, "load_measurements", load_measurements)
    assert calibrate(tmp_path / "out") == cli.EXIT_BAD_INPUT and "not a number" in capsys.readouterr().err
    pids = [int(p) for p in started.read_text().split()]
    assert workers[0]._reaped and len(pids) == len(report_worker.ELSEWHERE)
    assert all(gone(pid) for pid in pids)


def test_children_forked_one_after_another_each_read_their_request_to_the_end():
    """A child must not hold its siblings' request pipes open: the first would read no EOF until the
    later ones end, and they cannot while their answers (larger than a pipe holds, as figures are)
    wait to be read after the first's."""
    def echo(request, answer):
        report_worker._write_all(answer, report_worker._read_all(request) * 100_000)

    children = [report_worker.Child.fork(echo) for _ in range(3)]
    for i, child in enumerate(children):
        child.send(f"{i}".encode())
    assert [child.answer(timeout=20) for child in children] == [f"{i}".encode() * 100_000 for i in range(3)]
    assert not report_worker._TO_CHILDREN


CHILD_IMPORTS = """
import os, sys
parent, marks = os.getpid(), sys.argv[1]
def hook(event, args):  # inherited by the forked worker and its drawing child: what they import, and have
    if event == "import" and os.getpid() != parent and args[0].split(".")[0] in ("gtsam", "matplotlib"):
        for name in {args[0].split(".")[0]} | ({"gtsam"} if "gtsam" in sys.modules else set()):
            open(os.path.join(marks, name), "w").close()
sys.addaudithook(hook)
from factorgraph_cal.report import worker as report_worker
assert report_worker.cores() >= 2
from factorgraph_cal.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.skipif(report_worker.cores() < 2, reason="the worker runs with two CPUs or more")
def test_the_worker_is_forked_before_gtsam_and_never_imports_it(tmp_path):
    """calibrate forks its report worker once the command line is parsed, before GTSAM is imported, and
    the worker and its drawing child draw the report without importing it (they import matplotlib):
    the worker's import of matplotlib runs beside the parent's of GTSAM (issue 13 §1)."""
    marks = tmp_path / "marks"
    marks.mkdir()
    run = subprocess.run([sys.executable, "-c", CHILD_IMPORTS, str(marks), "calibrate", str(DATA / "robot.toml"),
                          str(DATA / "measurements.csv"), "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    assert (tmp_path / "out" / "report.html").exists()
    assert sorted(p.name for p in marks.iterdir()) == ["matplotlib"]  # a child drew; none imported gtsam, nor had it

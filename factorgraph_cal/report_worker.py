"""`calibrate`'s report drawn by a worker process that imports matplotlib while the calibration runs.

Importing matplotlib (Figure, the Agg canvas, mplot3d) takes about 2 import floors of
`python -c "import gtsam, numpy"`, longer than the calibration of the bundled data, and drawing the
four figures as long again; the user waited for one after the other (issue 13 §1). On a machine
with two CPUs or more, `calibrate` forks this worker before its own imports: the child imports
report.py (matplotlib first) while the parent imports gtsam and calibrates; sent the results
folder, it draws two of the figures while a child of its own (forked then: matplotlib is loaded)
draws the other two, and writes the report with report.write_report, whose files are written
atomically. The parent's wall time saves the import and half the drawing; the CPU time is about the
same (the child imports numpy and gtsam again, which results.py needs).

Failures are the parent's to tell, never a hang or a traceback:
- an InputError in the child (results.json unreadable) is raised again in the parent: the same
  message and exit code as drawing in the process;
- any other exception in the child is a ReportFailed with its type and message;
- a child that ends without an answer (killed, crashed) or gives none within TIMEOUT is stopped,
  and the report is drawn in the process as before (the figures of a drawing child that fails
  are drawn by the worker itself);
- a calibration that fails stops the child (``cancel``); a parent that dies closes the request
  pipe, and the child, reading EOF, exits.
One CPU (os.sched_getaffinity), no os.fork (Windows) or a fork that fails: no worker, and the
report is drawn in the process.
"""
from __future__ import annotations

import json
import os
import pickle
import select
import signal
import sys
import time
from pathlib import Path
from typing import Callable

TIMEOUT = 300.0
"""Seconds a parent waits for its child's answer (drawing the report takes about a second)."""
THERE = (1, 2)
"""Indices in report.FIGURES of the figures the drawing child draws (the heat map and the residuals:
about half the drawing time); the worker draws the others."""


class ReportFailed(Exception):
    """The worker could not write the report (an exception other than bad input)."""


def cores() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


_TO_PARENT: list[int] = []
"""In a forked child: its ends of the pipes to its parent (closed in any child it forks in turn)."""


class Child:
    """A forked child running ``run(request, answer)`` on two pipes: it reads its request (until EOF)
    and writes its answer; the parent sends, reads the answer, and waits for it."""

    def __init__(self, pid: int, request: int, answer: int):
        self.pid = pid
        """The child's process id."""
        self._request = request
        """Write end of the pipe the request is sent on (-1: closed)."""
        self._answer = answer
        """Read end of the pipe the child answers on (-1: closed)."""
        self._reaped = False
        """The child has ended and been waited for (its pid may be reused: never signal it again)."""

    @classmethod
    def fork(cls, run: Callable[[int, int], None]) -> "Child | None":
        """Fork a child running ``run``; None when the fork fails (or the system has none)."""
        if not hasattr(os, "fork"):
            return None
        request_r, request_w = os.pipe()
        answer_r, answer_w = os.pipe()
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            pid = os.fork()
        except OSError:
            for fd in (request_r, request_w, answer_r, answer_w):
                os.close(fd)
            return None
        if pid == 0:  # the child: never returns into the caller's code
            code = 0
            try:
                os.close(request_w)
                os.close(answer_r)
                for fd in _TO_PARENT:  # the pipes of this process's own parent are not the child's to hold open
                    os.close(fd)
                _TO_PARENT[:] = [request_r, answer_w]
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the child
                run(request_r, answer_w)
            except BaseException:  # noqa: BLE001 (no answer written: the parent reads EOF and does the work itself)
                code = 1
            finally:
                os._exit(code)
        os.close(request_r)
        os.close(answer_w)
        return cls(pid, request_w, answer_r)

    def send(self, data: bytes) -> None:
        """Send the request and close the pipe (the child reads to EOF)."""
        try:
            os.write(self._request, data)
        except OSError:  # the child is gone: its answer will be empty
            pass
        os.close(self._request)
        self._request = -1

    def answer(self, timeout: float | None = None) -> bytes:
        """The child's answer (b"": it ended without one, or gave none within ``timeout`` (default
        TIMEOUT) seconds and was killed); the child is waited for."""
        chunks, deadline = [], time.monotonic() + (TIMEOUT if timeout is None else timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._answer], [], [], left)[0]:
                os.kill(self.pid, signal.SIGKILL)  # not reaped yet: the pid is still this child's
                chunks = []
                break
            chunk = os.read(self._answer, 65536)
            if not chunk:
                break
            chunks.append(chunk)
        self._reap()
        return b"".join(chunks)

    def cancel(self) -> None:
        """Stop the child, unless it has ended already."""
        if self._reaped:
            return
        if self._request >= 0:
            os.close(self._request)
            self._request = -1
        os.kill(self.pid, signal.SIGTERM)  # not reaped yet: the pid is still this child's
        self._reap()

    def _reap(self) -> None:
        if self._answer >= 0:
            os.close(self._answer)
            self._answer = -1
        if self._request >= 0:
            os.close(self._request)
            self._request = -1
        try:
            os.waitpid(self.pid, 0)
        except ChildProcessError:
            pass
        self._reaped = True


class ReportWorker(Child):
    """The forked child that imports report.py and, sent a results folder, writes its report."""

    @classmethod
    def start(cls) -> "ReportWorker | None":
        """Fork the worker; None where it would not help (one CPU) or cannot run (no fork)."""
        if cores() < 2:
            return None
        return cls.fork(_serve)

    def write(self, directory) -> tuple[Path, Path] | None:
        """Have the child write DIR/report.html and DIR/report.md: their paths, or None when the child
        gave no answer (it was stopped: draw in the process). Raises the child's InputError, or
        ReportFailed for another exception in it."""
        from .io import InputError

        self.send(os.fsencode(str(directory)))
        data = self.answer()
        if not data:
            return None
        answer = json.loads(data.decode())
        if "html" in answer:
            return Path(answer["html"]), Path(answer["markdown"])
        if answer["kind"] == "InputError":
            (where, reason), *more = answer["problems"]
            raise InputError(answer["path"], where, reason, [tuple(p) for p in more])
        raise ReportFailed(f"{answer['kind']}: {answer['message']}")


def _read_all(fd: int) -> bytes:
    chunks = []
    while chunk := os.read(fd, 65536):
        chunks.append(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    while data:
        data = data[os.write(fd, data):]


def draw_figures(doc) -> list:
    """report.FIGURES drawn for ``doc``, in order: THERE by a forked child, the rest here (all here
    with one CPU, or when that child fails)."""
    from . import report

    def draw(indices):
        return [getattr(report, report.FIGURES[i])(doc) for i in indices]

    here = [i for i in range(len(report.FIGURES)) if i not in THERE]
    other = Child.fork(lambda request, answer: _write_all(answer, pickle.dumps(draw(THERE)))) if cores() >= 2 else None
    out = dict(zip(here, draw(here)))
    data = other.answer(TIMEOUT / 3) if other is not None else b""  # well within the parent's wait for the report
    out.update(zip(THERE, pickle.loads(data) if data else draw(THERE)))
    return [out[i] for i in range(len(report.FIGURES))]


def _serve(request: int, answer: int) -> None:
    """The worker: import the report's modules (matplotlib first: the parent imports gtsam meanwhile),
    wait for a folder (EOF: nothing to do), write its report, answer with the files' paths or the
    exception's kind and message."""
    try:
        import matplotlib.figure  # noqa: F401
        from . import report
        from .results import load_results

        folder = os.fsdecode(_read_all(request))
        if not folder:
            return
        html, markdown = report.write_report(folder, drawn=draw_figures(load_results(folder)))
        reply = {"html": str(html), "markdown": str(markdown)}
    except Exception as exc:  # noqa: BLE001 (every failure becomes the parent's message)
        reply = {"kind": type(exc).__name__, "message": str(exc)}
        if hasattr(exc, "problems") and hasattr(exc, "path"):  # an InputError: raised again in the parent as it is
            reply.update(kind="InputError", path=exc.path, problems=[list(p) for p in exc.problems])
    _write_all(answer, json.dumps(reply).encode())

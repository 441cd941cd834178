"""`calibrate`'s report drawn by a worker process that imports matplotlib while the calibration runs.

Importing matplotlib (Figure, the Agg canvas, mplot3d) takes about 2 import floors of
`python -c "import gtsam, numpy"`, as long as the calibration of the bundled data; the user waited
for one after the other (issue 13 §1). On a machine with two cores or more, `calibrate` forks this
worker once its own imports are done: the child imports report.py (matplotlib) while the parent
calibrates, then draws the report of the results folder it is sent, with report.write_report, whose
files are written atomically. The parent's wall time saves the matplotlib import; its CPU time does
not change (the child's is the parent's import moved).

Failures are the parent's to tell, never a hang or a traceback:
- an InputError in the child (results.json unreadable) is raised again in the parent: the same
  message and exit code as drawing in the process;
- any other exception in the child is a ReportFailed with its type and message;
- a child that ends without an answer (killed, crashed) or answers nothing within TIMEOUT is
  stopped, and the report is drawn in the process as before;
- a calibration that fails stops the child (``cancel``); a parent that dies closes the request pipe,
  and the child, reading EOF, exits.
One core (os.sched_getaffinity), no os.fork (Windows) or a fork that fails: no worker, and the
report is drawn in the process.
"""
from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from pathlib import Path

TIMEOUT = 300.0
"""Seconds the parent waits for the child's answer after sending it the folder (drawing takes < 1 s)."""


class ReportFailed(Exception):
    """The worker could not write the report (an exception other than bad input)."""


def cores() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class ReportWorker:
    """A forked child that has imported report.py (or is importing it) and waits for a results folder."""

    def __init__(self, pid: int, request: int, answer: int):
        self.pid = pid
        """The child's process id."""
        self._request = request
        """Write end of the pipe the folder is sent on."""
        self._answer = answer
        """Read end of the pipe the child answers on."""
        self._reaped = False
        """The child has ended and been waited for (its pid may be reused: never signal it again)."""

    @classmethod
    def start(cls) -> "ReportWorker | None":
        """Fork the worker; None where it would not help (one core) or cannot run (no fork)."""
        if cores() < 2 or not hasattr(os, "fork"):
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
                _serve(request_r, answer_w)
            except BaseException:  # noqa: BLE001 (an answer could not be written: the parent reads EOF)
                code = 1
            finally:
                os._exit(code)
        os.close(request_r)
        os.close(answer_w)
        return cls(pid, request_w, answer_r)

    def write(self, directory) -> tuple[Path, Path] | None:
        """Have the child write DIR/report.html and DIR/report.md: their paths, or None when the child
        gave no answer (it was stopped: draw in the process). Raises the child's InputError, or
        ReportFailed for another exception in it."""
        from .io import InputError

        try:
            os.write(self._request, os.fsencode(str(directory)))
        except OSError:  # the child is gone
            pass
        os.close(self._request)
        self._request = -1
        data = self._read_answer()
        self._reap()
        if not data:
            return None
        answer = json.loads(data.decode())
        if "html" in answer:
            return Path(answer["html"]), Path(answer["markdown"])
        if answer["kind"] == "InputError":
            (where, reason), *more = answer["problems"]
            raise InputError(answer["path"], where, reason, [tuple(p) for p in more])
        raise ReportFailed(f"{answer['kind']}: {answer['message']}")

    def cancel(self) -> None:
        """Stop the child (the calibration failed: no report to draw)."""
        if self._reaped:
            return
        if self._request >= 0:
            os.close(self._request)
            self._request = -1
        os.kill(self.pid, signal.SIGTERM)  # not reaped yet: the pid is still this child's
        self._reap()

    def _read_answer(self) -> bytes:
        chunks, deadline = [], time.monotonic() + TIMEOUT
        while True:
            left = deadline - time.monotonic()
            ready = select.select([self._answer], [], [], max(left, 0.0))[0] if left > 0 else []
            if not ready:  # no answer in time: stop it, draw in the process
                os.kill(self.pid, signal.SIGKILL)  # not reaped yet: the pid is still this child's
                chunks = []
                break
            chunk = os.read(self._answer, 65536)
            if not chunk:
                break
            chunks.append(chunk)
        os.close(self._answer)
        self._answer = -1
        return b"".join(chunks)

    def _reap(self) -> None:
        if self._answer >= 0:
            os.close(self._answer)
            self._answer = -1
        try:
            os.waitpid(self.pid, 0)
        except ChildProcessError:
            pass
        self._reaped = True


def _serve(request: int, answer: int) -> None:
    """The child: import the report's modules, wait for a folder (EOF: nothing to do), draw its report,
    answer with the files' paths or the exception's kind and message."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the child
    try:
        from . import report

        chunks = []
        while chunk := os.read(request, 65536):
            chunks.append(chunk)
        if not chunks:
            return
        html, markdown = report.write_report(os.fsdecode(b"".join(chunks)))
        reply = {"html": str(html), "markdown": str(markdown)}
    except Exception as exc:  # noqa: BLE001 (every failure becomes the parent's message)
        reply = {"kind": type(exc).__name__, "message": str(exc)}
        if hasattr(exc, "problems") and hasattr(exc, "path"):  # an InputError: raised again in the parent as it is
            reply.update(kind="InputError", path=exc.path, problems=[list(p) for p in exc.problems])
    data = json.dumps(reply).encode()
    while data:
        data = data[os.write(answer, data):]

"""`calibrate`'s report drawn by a worker process that imports matplotlib while the calibration runs.

Importing matplotlib (Figure, the Agg canvas, mplot3d) takes about 2 import floors of
`python -c "import gtsam, numpy"`, longer than the calibration of the bundled data, and drawing the
four figures as long again; the user waited for one after the other (issue 13 §1). On a machine
with two CPUs or more, `calibrate` forks this worker once its command line is parsed, before GTSAM is
imported: parsing imports numpy and the choices of units.py, not GTSAM, and the path from results.json
to the figures (results.py, layout.py, diagnostics.py, report.py) never imports it (tests/test_cli.py),
so the child never does. The child imports matplotlib (import_matplotlib: without the docstrings
matplotlib writes for its artists' set(), a third of the import) and report.py while the parent
imports GTSAM and calibrates, then forks a drawing child of its own and both wait for the results folder. Sent it, the worker
draws two of the figures while the drawing child draws the other two (ELSEWHERE), and writes the report
with report.write_report, whose files are written atomically. The parent's wall time saves the
import and half the drawing; the CPU time is about the same.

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

import gc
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
ELSEWHERE = ((0, 1),)
"""Indices in report.FIGURES of the figures each drawing child draws: one child, the frame in 3-D and
the heat map (about half the drawing time on the bundled data); the worker draws the rest, then
writes the report. One child per figure (((0,), (1,), (3,))) was measured too: no faster with two
CPUs, and more CPU time (benchmarks/RESULTS.md, helper "report")."""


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
_TO_CHILDREN: set[int] = set()
"""This process's open ends of the pipes to its children (closed in any child it forks: a sibling
holding a child's request pipe open would keep it from ever reading EOF)."""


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
                for fd in [*_TO_PARENT, *_TO_CHILDREN]:  # the pipes of its parent and of its siblings are not the child's to hold open
                    os.close(fd)
                _TO_PARENT[:] = [request_r, answer_w]
                _TO_CHILDREN.clear()
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the child
                run(request_r, answer_w)
            except BaseException:  # noqa: BLE001 (no answer written: the parent reads EOF and does the work itself)
                code = 1
            finally:
                os._exit(code)
        os.close(request_r)
        os.close(answer_w)
        _TO_CHILDREN.update((request_w, answer_r))
        return cls(pid, request_w, answer_r)

    def send(self, data: bytes) -> None:
        """Send the request and close the pipe (the child reads to EOF)."""
        try:
            os.write(self._request, data)
        except OSError:  # the child is gone: its answer will be empty
            pass
        self._request = _close(self._request)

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
        self._request = _close(self._request)
        os.kill(self.pid, signal.SIGTERM)  # not reaped yet: the pid is still this child's
        self._reap()

    def _reap(self) -> None:
        self._answer = _close(self._answer)
        self._request = _close(self._request)
        try:
            os.waitpid(self.pid, 0)
        except ChildProcessError:
            pass
        self._reaped = True


def _close(fd: int) -> int:
    """Close this process's end ``fd`` of a pipe to a child (-1: closed already); -1."""
    if fd >= 0:
        os.close(fd)
        _TO_CHILDREN.discard(fd)
    return -1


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
        from ..files.io import InputError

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


def draw_figures(doc, others: "list[Child | None] | None" = None) -> list:
    """report.FIGURES drawn for ``doc``, in order: those of each part of ELSEWHERE by the child of
    ``others`` at its place (running draw_elsewhere, forked before the results existed; it is sent
    ``doc``'s folder), or by children forked now when none are given; the rest here. Here with one
    CPU, or where a child is None (its fork failed) or fails."""
    from . import report

    here = [i for i in range(len(report.FIGURES)) if not any(i in part for part in ELSEWHERE)]
    if others:
        for child in others:
            if child is not None:
                child.send(os.fsencode(str(doc.directory)))
    elif cores() >= 2:
        others = [Child.fork(lambda request, answer, part=part: _write_all(answer, pickle.dumps(_draw(doc, part))))
                  for part in ELSEWHERE]
    out = dict(zip(here, _draw(doc, here)))
    deadline = time.monotonic() + TIMEOUT / 3  # well within the parent's wait for the report
    for part, child in zip(ELSEWHERE, others or [None] * len(ELSEWHERE)):
        data = child.answer(max(deadline - time.monotonic(), 0.0)) if child is not None else b""
        out.update(zip(part, pickle.loads(data) if data else _draw(doc, part)))
    return [out[i] for i in range(len(report.FIGURES))]


def _draw(doc, indices) -> list:
    """The figures report.FIGURES[i] of ``doc`` for i in ``indices``."""
    from . import report

    return [getattr(report, report.FIGURES[i])(doc) for i in indices]


def draw_elsewhere(part: tuple[int, ...]) -> Callable[[int, int], None]:
    """What a drawing child runs (Child.fork), forked by the worker once matplotlib is loaded and
    before the results exist: sent a results folder (EOF: nothing to do), it answers with the pickled
    figures report.FIGURES[i], i in ``part``."""
    def run(request: int, answer: int) -> None:
        from ..calibration.results import load_results

        folder = os.fsdecode(_read_all(request))
        if folder:
            _write_all(answer, pickle.dumps(_draw(load_results(folder), part)))
    return run


def import_matplotlib() -> None:
    """Import what the report draws with (matplotlib.figure, the Agg canvas, mplot3d), in a process
    that only draws the report and ends: without the docstring and signature matplotlib builds at
    import for the ``set`` method of each of its ~100 Artist classes (Artist.__init_subclass__ calls
    Artist._update_set_signature_and_docstring, whose kwdoc inspects every setter's docstring: about
    0.1 s, a third of the import). ``set`` itself is unchanged (Artist.set, which reads neither), so
    are the figures (the worker's PNGs equal the in-process ones byte for byte:
    tests/test_report_worker.py); only help() on those methods is poorer. Nothing is patched when
    matplotlib's artists are loaded already or the private hook is not there (another matplotlib)."""
    if "matplotlib.figure" not in sys.modules:
        import matplotlib.artist

        artist = matplotlib.artist.Artist
        if hasattr(artist, "_update_set_signature_and_docstring") and hasattr(artist.set, "_autogenerated_signature"):
            def mark_only(cls):  # what __init_subclass__ looks for in a parent's set(): the flag
                cls.set._autogenerated_signature = True

            artist._update_set_signature_and_docstring = classmethod(mark_only)
    import matplotlib.figure  # noqa: F401
    import mpl_toolkits.mplot3d  # noqa: F401


def _serve(request: int, answer: int) -> None:
    """The worker: import the report's modules (matplotlib first: the parent calibrates meanwhile),
    fork the drawing child, wait for a folder (EOF: nothing to do), write its report, answer with the
    files' paths or the exception's kind and message."""
    others: list[Child | None] = []
    try:
        import_matplotlib()
        from . import report
        from ..calibration.results import load_results

        gc.freeze()  # what is loaded stays: the collector no longer walks it while drawing, nor does the child copy it
        if cores() >= 2:
            others = [Child.fork(draw_elsewhere(part)) for part in ELSEWHERE]  # None: that fork failed
        folder = os.fsdecode(_read_all(request))
        if not folder:
            return
        html, markdown = report.write_report(folder, drawn=draw_figures(load_results(folder), others))
        reply = {"html": str(html), "markdown": str(markdown)}
    except Exception as exc:  # noqa: BLE001 (every failure becomes the parent's message)
        reply = {"kind": type(exc).__name__, "message": str(exc)}
        if hasattr(exc, "problems") and hasattr(exc, "path"):  # an InputError: raised again in the parent as it is
            reply.update(kind="InputError", path=exc.path, problems=[list(p) for p in exc.problems])
    finally:
        for child in others:
            if child is not None:
                child.cancel()  # a no-op once it has answered
    _write_all(answer, json.dumps(reply).encode())

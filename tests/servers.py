"""A service process on 127.0.0.1 for the tests, and the bundled data as rows."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pandas as pd

from conftest import ROOT

DATA = ROOT / "data" / "reelax8"
ROBOT_TEXT = (DATA / "robot.toml").read_text()
ROWS = pd.read_csv(DATA / "measurements.csv", dtype=str, keep_default_na=False).to_dict(orient="records")


LISTENING = re.compile(r"service on http://[^\s]+:(\d+) ")
"""serve's first line, with the port it bound (``--port 0``: a free one, bound by the server itself)."""


class Server:
    """``serve --port 0`` in a process of its own on 127.0.0.1: the server binds a free port itself and
    prints it (no port picked here and released, which another process could take first); each start
    listens on a port of its own, so read ``url`` after ``start``. Its output goes to a log file beside
    the store (a pipe nobody reads would block the server once full)."""

    def __init__(self, db, *args, env=None):
        self.db, self.args, self.env = db, list(args), env
        self.port, self.url = None, None
        self.log = Path(db).with_suffix(".log")

    def start(self, headers=None):
        offset = self.log.stat().st_size if self.log.exists() else 0  # the log of earlier starts is kept
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "factorgraph_cal.cli",
                    "serve",
                    "--port",
                    "0",
                    "--db",
                    str(self.db),
                    *self.args,
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=None if self.env is None else {**os.environ, **self.env},
            )
        self.port = self.url = None
        deadline = time.time() + 60
        while time.time() < deadline:
            if self.url is None:
                found = LISTENING.search(self.log.read_bytes()[offset:].decode(errors="replace"))
                if found:
                    self.port = int(found.group(1))
                    self.url = f"http://127.0.0.1:{self.port}"
            if self.url is not None:  # it listens from its first line on; up once it answers
                try:
                    if httpx.get(self.url + "/openapi.json", headers=headers, timeout=1).status_code == 200:
                        return self
                except httpx.HTTPError:
                    pass
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"the service did not start: {self.log.read_text()}")

    def kill(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)

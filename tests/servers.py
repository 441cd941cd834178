"""A service process on 127.0.0.1 for the tests, and the bundled data as rows."""
import os
import signal
import socket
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``serve`` in a process of its own on 127.0.0.1; its output goes to a log file beside the store
    (a pipe nobody reads would block the server once full)."""

    def __init__(self, db, *args, env=None):
        self.db, self.port, self.args, self.env = db, free_port(), list(args), env
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = Path(db).with_suffix(".log")

    def start(self, headers=None):
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", str(self.port),
                                          "--db", str(self.db), *self.args], stdout=log, stderr=subprocess.STDOUT,
                                         env=None if self.env is None else {**os.environ, **self.env})
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if httpx.get(self.url + "/openapi.json", headers=headers, timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.05)
            if self.proc.poll() is not None:
                break
        raise RuntimeError(f"the service did not start: {self.log.read_text()}")

    def kill(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)



"""The service as a real server process on localhost, with a real HTTP client."""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pandas as pd
import pytest

from conftest import ROOT
from factorgraph_cal.io import load_measurements, load_robot
from factorgraph_cal.solve import calibrate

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


@pytest.fixture()
def server(tmp_path):
    s = Server(tmp_path / "store.sqlite").start()
    yield s
    s.stop()


def new_session(client, **options):
    r = client.post("/sessions", json={"robot": ROBOT_TEXT, **options})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def post(client, sid, rows):
    return client.post(f"/sessions/{sid}/configurations", json={"configurations": rows})


def batch_result():
    robot = load_robot(DATA / "robot.toml")
    return calibrate(robot, load_measurements(DATA / "measurements.csv", robot.m), method="odr")


def assert_matches_batch(estimate, batch):
    anchors = np.array([c["anchor"] for c in estimate["cables"]])
    offsets = np.array([c["offset"] for c in estimate["cables"]])
    assert np.abs(anchors - batch.robot.anchors).max() < 1e-6 and np.abs(offsets - batch.robot.offsets).max() < 1e-6
    sig = np.array([c["anchor_sigma"] for c in estimate["cables"]]).ravel()
    np.testing.assert_allclose(sig, batch.sigmas[:24], rtol=0.01)
    assert sorted(estimate["outliers"]) == sorted(o.config for o in batch.outliers)


def test_full_stream_matches_batch_and_report(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
        for row in ROWS[:3]:
            assert post(c, sid, [row]).json()["total"] >= 1
        early = c.get(f"/sessions/{sid}/estimate").json()
        assert early["identifiable"] is False and early["free"] and early["cables"] is None and early["state"] == "collecting"
        assert post(c, sid, ROWS[3:]).json() == {"accepted": 41, "total": 44, "state": "tracking"}
        estimate = c.get(f"/sessions/{sid}/estimate").json()
        assert estimate["identifiable"] and estimate["configurations"] == 44 and len(estimate["covariance"]["names"]) == 32
        assert_matches_batch(estimate, batch_result())
        listed = c.get("/sessions").json()
        assert [s["id"] for s in listed] == [sid] and listed[0]["configurations"] == 44
        history = c.get(f"/sessions/{sid}/history").json()
        assert history["names"][0] == "a1.x" and len(history["history"]) >= 10
        report = c.get(f"/sessions/{sid}/report")
        assert report.status_code == 200 and "σ of every parameter against the number of configurations" in report.text
        assert report.text.count("data:image/png;base64,") == 5
        spec = c.get("/openapi.json").json()
        assert {"/sessions", "/sessions/{sid}/configurations", "/sessions/{sid}/estimate"} <= set(spec["paths"])


def test_sigkill_mid_stream_loses_nothing(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
        for row in ROWS[:25]:
            assert post(c, sid, [row]).status_code == 200
        before = c.get(f"/sessions/{sid}/estimate").json()
    server.kill()
    server.start()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        after = c.get(f"/sessions/{sid}/estimate").json()
        assert after["configurations"] == 25
        a0 = np.array([x["anchor"] for x in before["cables"]])
        a1 = np.array([x["anchor"] for x in after["cables"]])
        assert np.abs(a0 - a1).max() < 1e-9 and after["outliers"] == before["outliers"]
        for row in ROWS[25:]:
            assert post(c, sid, [row]).status_code == 200
        assert_matches_batch(c.get(f"/sessions/{sid}/estimate").json(), batch_result())


def test_eight_concurrent_clients_store_each_configuration_once(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
    statuses = []

    def client(j):
        with httpx.Client(base_url=server.url, timeout=120) as c:
            for k in range(j, len(ROWS), 4):  # every row is posted by two of the eight clients
                statuses.append(post(c, sid, [ROWS[k]]).status_code)

    threads = [threading.Thread(target=client, args=(j % 4,)) for j in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert statuses.count(200) == 44 and statuses.count(409) == 44
    with httpx.Client(base_url=server.url, timeout=120) as c:
        assert c.get("/sessions").json()[0]["configurations"] == 44
    import sqlite3

    db = sqlite3.connect(server.db)
    assert db.execute("SELECT COUNT(*), COUNT(DISTINCT config) FROM configurations").fetchone() == (44, 44)


def test_bad_requests_leave_the_store_unchanged(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        sid = new_session(c)
        assert post(c, sid, ROWS[:2]).status_code == 200
        json_header = {"content-type": "application/json"}
        nan_row = {**ROWS[2], "rho_3": float("nan")}
        short_row = {k: v for k, v in ROWS[2].items() if k != "rho_8"}
        extra_row = {**ROWS[2], "rho_9": "1.0"}
        cases = [
            (c.post("/sessions/nope/configurations", json={"configurations": [ROWS[2]]}), 404, "unknown session 'nope'"),
            (post(c, sid, [short_row]), 400, "column rho_8: missing cable length column: the robot has 8 cables"),
            (post(c, sid, [extra_row]), 400, "column rho_9: extra cable column"),
            (c.post(f"/sessions/{sid}/configurations", content=json.dumps({"configurations": [nan_row]}), headers=json_header), 400, "is not finite"),
            (post(c, sid, [ROWS[0]]), 409, "duplicate configuration id 'c001'"),
            (post(c, sid, [ROWS[2], ROWS[2]]), 400, "duplicate configuration id 'c003'"),
            (post(c, sid, [ROWS[3], short_row]), 400, "request: row 2, column rho_8: empty value"),  # nothing of the batch is stored
            (c.post(f"/sessions/{sid}/configurations", content=b'{"configurations": [', headers=json_header), 400, "malformed JSON"),
            (c.post(f"/sessions/{sid}/configurations", content=b"x" * (5 * 1024 * 1024), headers=json_header), 413, "larger than"),
            (post(c, sid, []), 400, "no configurations given"),
            (c.post("/sessions", json={"robot": "not toml [", "method": "odr"}), 400, "not valid TOML"),
            (c.post("/sessions", json={"robot": ROBOT_TEXT, "method": "lsq"}), 400, "unknown method 'lsq'"),
            (c.get("/sessions/nope/estimate"), 404, "unknown session"),
        ]
        for response, status, message in cases:
            assert response.status_code == status, (message, response.text)
            assert message in response.json()["error"], response.json()
        assert c.get("/sessions").json()[0]["configurations"] == 2
        assert len(c.get("/sessions").json()) == 1

"""The service's store across restarts, as users run it: real server processes on loopback, real
clients. A restart rebuilds exactly what was served; a damaged, foreign or read-only store is refused
at start in one line; a session is never seen half-built."""
import json
import os
import sqlite3
import stat
import subprocess
import sys
import threading

import httpx
import numpy as np
import pytest

from servers import ROBOT_TEXT, ROWS, Server

ELASTIC = ROBOT_TEXT.replace("tension_max = 300.0", "tension_max = 300.0\nstiffness = 9.0e4")
OPTIONS = {"method": "odr", "self_calibration": False, "robust": "welsch", "estimate": ["anchors", "offsets"]}


def without_tensions(row):
    return {k: v for k, v in row.items() if not k.startswith("tau_")}


def new_session(c, robot=ELASTIC):
    r = c.post("/sessions", json={"robot": robot})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def post(c, sid, rows):
    r = c.post(f"/sessions/{sid}/configurations", json={"configurations": rows})
    assert r.status_code == 200, r.text
    return r.json()


def estimate(c, sid):
    r = c.get(f"/sessions/{sid}/estimate")
    assert r.status_code == 200, r.text
    return r.json()


def assert_same(after, before):
    """The same estimate (to 1e-6 m, σ to 1e-6 relative), the same outliers, state and warnings."""
    for key in ("anchor", "offset"):
        a = np.array([c[key] for c in after["cables"]])
        b = np.array([c[key] for c in before["cables"]])
        assert np.abs(a - b).max() < 1e-6, (key, np.abs(a - b).max())
    np.testing.assert_allclose(np.array(after["covariance"]["matrix"]), np.array(before["covariance"]["matrix"]), rtol=1e-6, atol=1e-16)
    assert after["outliers"] == before["outliers"] and after["state"] == before["state"]
    assert after["warnings"] == before["warnings"] and after["configurations"] == before["configurations"]


def test_a_restart_rebuilds_exactly_what_was_served(tmp_path):
    """Elastic cables (EA = 9e4 N) on the bundled rows: every row with tensions, none with them,
    22 with then 22 without, posted in requests of 1–4 rows with an estimate read midway. The
    estimate after a restart is the one served before it, its outliers the same; a session with
    rows posted after its last estimate, restarted, gives what its twin gave without a restart.
    On these rows the elastic model fits badly (half the configurations held out, the screening
    breaking down and recovering): the path matters, which a batch rebuild does not retrace."""
    mixes = {"all": ROWS, "none": [without_tensions(r) for r in ROWS], "half": ROWS[:22] + [without_tensions(r) for r in ROWS[22:]]}
    server = Server(tmp_path / "store.sqlite").start()
    before, sids = {}, {}
    try:
        with httpx.Client(base_url=server.url, timeout=300) as c:
            for name, rows in [*mixes.items(), ("twin", mixes["half"])]:
                sid = sids[name] = new_session(c)
                size = 1 + len(name) % 4
                for k in range(0, 30, size):
                    post(c, sid, rows[k:min(k + size, 30)])
                estimate(c, sid)  # a checkpoint midway
                for k in range(30, len(rows), size):
                    post(c, sid, rows[k:k + size])
                if name != "twin":  # the twin's last rows come after its last estimate
                    before[name] = estimate(c, sid)
            assert len(before["all"]["outliers"]) > 5  # the case where a rebuild by one batch solve differs
    finally:
        server.stop()
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=300) as c:
            for name in mixes:
                assert_same(estimate(c, sids[name]), before[name])
            assert_same(estimate(c, sids["twin"]), before["half"])
    finally:
        server.stop()

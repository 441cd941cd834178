"""The service as a real server process on localhost, with a real HTTP client."""

import json
import os
import sqlite3
import stat
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest

from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot
from servers import DATA, ROBOT_TEXT, ROWS, Server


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
    return calibrate(robot, load_measurements(DATA / "measurements.csv", robot), method="odr")


def assert_matches_batch(estimate, batch):
    anchors = np.array([c["anchor"] for c in estimate["cables"]])
    offsets = np.array([c["offset"] for c in estimate["cables"]])
    assert (
        np.abs(anchors - batch.robot.anchors).max() < 1e-6
        and np.abs(offsets - batch.robot.offsets).max() < 1e-6
    )
    sig = np.array([c["anchor_sigma"] for c in estimate["cables"]]).ravel()
    np.testing.assert_allclose(sig, batch.sigmas[:24], rtol=0.01)
    assert sorted(estimate["outliers"]) == sorted(o.config for o in batch.diagnostics.outliers)


def test_full_stream_matches_batch_and_report(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
        for row in ROWS[:3]:
            assert post(c, sid, [row]).json()["total"] >= 1
        early = c.get(f"/sessions/{sid}/estimate").json()
        assert (
            early["identifiable"] is False
            and early["free"]
            and early["cables"] is None
            and early["state"] == "collecting"
        )
        assert post(c, sid, ROWS[3:]).json() == {
            "accepted": 41,
            "already_stored": 0,
            "total": 44,
            "state": "tracking",
        }
        estimate = c.get(f"/sessions/{sid}/estimate").json()
        assert (
            estimate["identifiable"]
            and estimate["configurations"] == 44
            and len(estimate["covariance"]["names"]) == 32
        )
        assert_matches_batch(estimate, batch_result())
        listed = c.get("/sessions").json()
        assert [s["id"] for s in listed] == [sid] and listed[0]["configurations"] == 44
        history = c.get(f"/sessions/{sid}/history").json()
        assert history["names"][0] == "a1.x" and len(history["history"]) >= 10
        report = c.get(f"/sessions/{sid}/report")
        assert (
            report.status_code == 200
            and "σ of every parameter against the number of configurations" in report.text
        )
        assert report.text.count("data:image/png;base64,") == 5
        spec = c.get("/openapi.json").json()
        assert {"/sessions", "/sessions/{sid}/configurations", "/sessions/{sid}/estimate"} <= set(
            spec["paths"]
        )


def test_sigkill_mid_stream_loses_nothing(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
        for row in ROWS[:25]:
            assert post(c, sid, [row]).status_code == 200
        before = c.get(f"/sessions/{sid}/estimate").json()
    acknowledged = []

    def stream():  # keeps posting until the server dies under it
        with httpx.Client(base_url=server.url, timeout=120) as c:
            for row in ROWS[25:]:
                try:
                    if post(c, sid, [row]).status_code == 200:
                        acknowledged.append(row["config"])
                except httpx.HTTPError:
                    return

    t = threading.Thread(target=stream)
    t.start()
    for _ in range(1000):  # kill once a few rows are acknowledged
        if len(acknowledged) >= 5:
            break
        time.sleep(0.005)
    server.kill()
    t.join()
    assert len(acknowledged) < len(ROWS) - 25  # killed mid-stream
    server.start()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        after = c.get(f"/sessions/{sid}/estimate").json()
        stored = {r for (r,) in sqlite3.connect(server.db).execute("SELECT config FROM configurations")}
        assert set(acknowledged) <= stored and after["configurations"] == len(stored) >= 25 + len(
            acknowledged
        )
        if len(stored) == 25:
            a0 = np.array([x["anchor"] for x in before["cables"]])
            a1 = np.array([x["anchor"] for x in after["cables"]])
            assert np.abs(a0 - a1).max() < 1e-9 and after["outliers"] == before["outliers"]
        for row in ROWS[25:]:  # the client resends what it has no reply for: a retry of stored values is 200
            assert post(c, sid, [row]).status_code == 200
        assert_matches_batch(c.get(f"/sessions/{sid}/estimate").json(), batch_result())


def test_eight_concurrent_clients_store_each_configuration_once(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
    statuses = []

    def client(j):
        with httpx.Client(base_url=server.url, timeout=120) as c:
            for k in range(j, len(ROWS), 4):  # every row is posted by two of the eight clients
                try:
                    statuses.append(post(c, sid, [ROWS[k]]).status_code)
                except httpx.HTTPError as exc:  # recorded, so that the assertion below shows it
                    statuses.append(repr(exc))

    threads = [threading.Thread(target=client, args=(j % 4,)) for j in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert statuses.count(200) == 88, [
        x for x in statuses if x != 200
    ]  # the second of two identical posts: already stored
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
            (
                c.post("/sessions/nope/configurations", json={"configurations": [ROWS[2]]}),
                404,
                "unknown session 'nope'",
            ),
            (
                post(c, sid, [short_row]),
                409,
                "column rho_8: missing cable length column: the robot has 8 cables",
            ),
            (post(c, sid, [extra_row]), 409, "column rho_9: extra cable column"),
            (
                c.post(
                    f"/sessions/{sid}/configurations",
                    content=json.dumps({"configurations": [nan_row]}),
                    headers=json_header,
                ),
                400,
                "is not finite",
            ),
            (
                post(c, sid, [{**ROWS[0], "rho_2": "1.5"}]),
                409,
                "conflict: configuration 'c001' is already stored",
            ),
            (post(c, sid, [ROWS[2], ROWS[2]]), 409, "duplicate configuration id 'c003'"),
            (
                post(c, sid, [ROWS[3], short_row]),
                409,
                "request: row 2, column rho_8: empty value",
            ),  # nothing of the batch is stored
            (
                c.post(
                    f"/sessions/{sid}/configurations", content=b'{"configurations": [', headers=json_header
                ),
                400,
                "malformed JSON",
            ),
            (
                c.post(
                    f"/sessions/{sid}/configurations", content=b"x" * (5 * 1024 * 1024), headers=json_header
                ),
                413,
                "larger than",
            ),
            (post(c, sid, []), 400, "configurations: List should have at least 1 item"),
            (c.post("/sessions", json={"robot": "not toml [", "method": "odr"}), 400, "not valid TOML"),
            (
                c.post("/sessions", json={"robot": ROBOT_TEXT, "method": "lsq"}),
                400,
                "method: Input should be 'wls', 'odr' or 'chi2'",
            ),
            (c.get("/sessions/nope/estimate"), 404, "unknown session"),
        ]
        for response, status, message in cases:
            assert response.status_code == status, (message, response.text)
            assert message in response.json()["error"], response.json()
        assert c.get("/sessions").json()[0]["configurations"] == 2
        assert len(c.get("/sessions").json()) == 1


def healthy(c, sid):
    """Every read of a session answers 2xx and its state is not degraded; returns the estimate."""
    estimate = c.get(f"/sessions/{sid}/estimate")
    assert estimate.status_code == 200, estimate.text
    assert c.get(f"/sessions/{sid}/history").status_code == 200
    doc = estimate.json()
    assert doc["state"] in ("collecting", "tracking"), doc
    return doc


def test_rows_the_solver_cannot_take_leave_every_session_healthy_and_replayable(server):
    """c017–c026 in one batch (the screening of their first 8 broke down and left a singular first
    solve; the consensus of subsets screens them, c024 held out), and the file streamed from every
    starting row."""
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
        r = post(c, sid, ROWS[16:26])
        assert r.status_code == 200 and r.json()["total"] == 10, r.text
        doc = healthy(c, sid)
        assert doc["identifiable"] and doc["state"] == "tracking" and doc["outliers"] == ["c024"], doc[
            "warnings"
        ]
        assert c.get("/sessions").json()[0]["configurations"] == 10
        assert post(c, sid, ROWS[26:]).status_code == 200
        assert healthy(c, sid)["identifiable"]
        assert c.get(f"/sessions/{sid}/report").status_code == 200
        streams = {}
        for start in range(len(ROWS)):
            streams[start] = new_session(c)
            for row in ROWS[start:]:
                r = post(c, streams[start], [row])
                assert r.status_code == 200, (start, row["config"], r.text)
        estimates = {start: healthy(c, s) for start, s in streams.items()}
        assert all(estimates[start]["identifiable"] for start in range(30))
    server.stop()
    server.start()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        listed = {x["id"]: x for x in c.get("/sessions").json()}
        assert len(listed) == len(ROWS) + 1
        for start, s in streams.items():
            doc = healthy(c, s)
            assert doc["configurations"] == len(ROWS) - start == listed[s]["configurations"]
            assert doc["identifiable"] == estimates[start]["identifiable"]
            if doc["identifiable"]:
                a0 = np.array([x["anchor"] for x in estimates[start]["cables"]])
                a1 = np.array([x["anchor"] for x in doc["cables"]])
                assert np.abs(a0 - a1).max() < 1e-6 and sorted(doc["outliers"]) == sorted(
                    estimates[start]["outliers"]
                )


def test_impossible_values_and_the_two_500_inputs_answer_4xx(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        sid = new_session(c)
        padded = {(k.replace("rho_", "rho_0") if k.startswith("rho_") else k): v for k, v in ROWS[0].items()}
        json_header = {"content-type": "application/json"}
        surrogate = (
            b'{"configurations": ['
            + json.dumps({**ROWS[0], "config": "X"}).encode().replace(b'"X"', b'"\\ud800"')
            + b"]}"
        )
        cases = [
            (
                post(c, sid, [padded]),
                400,
                "column rho_01: cable and target columns are numbered from 1 without leading zeros",
            ),
            (
                c.post(f"/sessions/{sid}/configurations", content=surrogate, headers=json_header),
                400,
                "row 1, column config",
            ),
            (post(c, sid, [{**ROWS[0], "x": "1e155"}]), 409, "row 1, column x: tracker position"),
            (
                post(c, sid, [ROWS[1], {**ROWS[0], "rho_3": "0"}]),
                409,
                "row 2, column rho_3: cable length 0 m must be positive",
            ),
            (
                post(c, sid, [{**ROWS[0], "rho_5": "1e3"}]),
                409,
                "row 1, column rho_5: cable length 1000 m is longer than 10×",
            ),
            (post(c, sid, [{**ROWS[0], "tau_2": "-1"}]), 409, "row 1, column tau_2: negative value"),
            (
                post(c, sid, [{**ROWS[0], "config": "c" * 129}]),
                400,
                "configuration id of 129 characters (at most 128)",
            ),
            (post(c, sid, [{**ROWS[0], "config": "a\tb"}]), 400, "control or format characters"),
            (c.post("/sessions", json={"robot": many_cables(65)}), 400, "65 cables (at most 64)"),
            (
                c.post("/sessions", content=b'{"robot": "\\ud800"}', headers=json_header),
                400,
                "robot: Input should be a valid string, unable to parse raw data as a unicode string",
            ),
        ]
        for response, status, message in cases:
            assert response.status_code == status, (message, response.text)
            assert response.headers["content-type"] == "application/json"
            assert message in response.json().get("error", ""), response.json()
        assert c.get(f"/sessions/{sid}/estimate").json()["configurations"] == 0
        assert sqlite3.connect(server.db).execute("SELECT COUNT(*) FROM configurations").fetchone() == (0,)


def many_cables(m: int) -> str:
    cables = "".join(
        f"[[cables]]\nanchor = [{np.cos(k):.6f}, {np.sin(k):.6f}, {k % 2}]\nattachment = [0, 0, 0]\noffset ="
        " 0.5\n\n"
        for k in range(m)
    )
    return f'name = "big"\n{cables}[uncertainty]\n' + ROBOT_TEXT.split("[uncertainty]")[1]


def test_a_database_written_before_these_checks_is_served(tmp_path):
    """Rows the old service stored and then failed on, a tracker x of 1e155, an unreadable robot:
    the restart serves every session, the broken ones degraded and saying why."""
    db = tmp_path / "old.sqlite"
    con = sqlite3.connect(db)
    con.executescript("""
        CREATE TABLE sessions (id TEXT PRIMARY KEY, created REAL, robot TEXT, options TEXT);
        CREATE TABLE configurations (session TEXT REFERENCES sessions(id), seq INTEGER, config TEXT, row TEXT,
            PRIMARY KEY (session, seq), UNIQUE (session, config));""")
    options = json.dumps(
        {"method": "odr", "self_calibration": False, "robust": "welsch", "estimate": ["anchors", "offsets"]}
    )
    for k, (sid, robot, rows) in enumerate(
        [
            ("failed", ROBOT_TEXT, ROWS[16:26]),
            ("huge", ROBOT_TEXT, [{**ROWS[0], "x": "1e155"}, *ROWS[1:]]),
            ("broken", "not toml [", ROWS[:3]),
            ("good", ROBOT_TEXT, ROWS),
            (
                "mixed",
                ROBOT_TEXT,
                [{k: v for k, v in r.items() if not k.startswith("tau_")} for r in ROWS[:3]] + ROWS[3:],
            ),
        ]
    ):
        con.execute("INSERT INTO sessions VALUES (?, ?, ?, ?)", (sid, k, robot, options))
        con.executemany(
            "INSERT INTO configurations VALUES (?, ?, ?, ?)",
            [(sid, j, r["config"], json.dumps(r)) for j, r in enumerate(rows)],
        )
    con.commit()
    con.close()
    server = Server(db).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            assert [x["id"] for x in c.get("/sessions").json()] == [
                "failed",
                "huge",
                "broken",
                "good",
                "mixed",
            ]
            failed = healthy(c, "failed")
            assert (
                failed["configurations"] == 10 and failed["identifiable"]
            )  # c017–c026: the consensus of subsets screens them now
            assert post(c, "failed", ROWS[26:]).status_code == 200 and healthy(c, "failed")["identifiable"]
            huge = c.get("/sessions/huge/estimate").json()
            assert (
                huge["state"] == "degraded"
                and huge["identifiable"]
                and "'c001' left out" in huge["warnings"][0]
            )
            broken = c.get("/sessions/broken/estimate")
            assert (
                broken.status_code == 200
                and broken.json()["state"] == "degraded"
                and "robot" in broken.json()["warnings"][0]
            )
            assert post(c, "broken", ROWS[3:4]).status_code == 409
            assert c.get("/sessions/broken/history").status_code == 200
            assert_matches_batch(healthy(c, "good"), batch_result())
            mixed = healthy(c, "mixed")  # requests with and without tension columns
            assert mixed["configurations"] == 44 and mixed["warnings"] == [] and mixed["identifiable"]
    finally:
        server.stop()


LOAD_ROWS = 12
"""Rows each of the 32 load-test clients posts."""


def test_thirty_two_clients_on_thirty_two_sessions(server):
    """32 clients, each on its own session (created concurrently), each posting LOAD_ROWS rows (a
    count, not a clock: the same work on any machine) and reading its estimate and the list every 10:
    no error, and every acknowledged configuration stored exactly once."""
    errors, acknowledged = [], {}

    def client(j):
        with httpx.Client(base_url=server.url, timeout=120) as c:
            try:
                sid = new_session(c)
                acknowledged[sid] = []
                for n in range(LOAD_ROWS):
                    row = {
                        **ROWS[n % len(ROWS)],
                        "config": f"r{n // len(ROWS)}-{ROWS[n % len(ROWS)]['config']}",
                    }
                    r = post(c, sid, [row])
                    if r.status_code != 200:
                        errors.append((r.status_code, r.text))
                        continue
                    acknowledged[sid].append(row["config"])
                    if n % 10 == 9:
                        for path in (f"/sessions/{sid}/estimate", "/sessions"):
                            r = c.get(path)
                            if r.status_code != 200:
                                errors.append((r.status_code, r.text))
            except httpx.HTTPError as exc:
                errors.append(repr(exc))

    threads = [threading.Thread(target=client, args=(j,)) for j in range(32)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(acknowledged) == 32
    db = sqlite3.connect(server.db)
    for sid, ids in acknowledged.items():
        stored = [
            c
            for (c,) in db.execute("SELECT config FROM configurations WHERE session = ? ORDER BY seq", (sid,))
        ]
        assert stored == ids and len(ids) == LOAD_ROWS
    with httpx.Client(base_url=server.url, timeout=120) as c:
        listed = {x["id"]: x["configurations"] for x in c.get("/sessions").json()}
    assert listed == {sid: len(ids) for sid, ids in acknowledged.items()}


def test_serve_binds_port_0_itself_and_says_which(tmp_path):
    """`serve --port 0` binds a free port itself and prints it in its first line (the tests' servers
    use it: a port picked by the client and released could be taken before the server binds it); a
    port already taken is one line and exit 2, before any banner."""
    import socket

    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        run = subprocess.run(
            [
                sys.executable,
                "-m",
                "factorgraph_cal.cli",
                "serve",
                "--port",
                str(port),
                "--db",
                str(tmp_path / "x.sqlite"),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert run.returncode == 2 and run.stdout == "", run.stdout + run.stderr
    assert run.stderr.strip() == f"error: cannot listen on 127.0.0.1 port {port}: Address already in use", (
        run.stderr
    )
    server = Server(tmp_path / "store.sqlite").start()
    try:
        first = server.log.read_text().splitlines()[0]
        assert server.port > 0 and first.startswith(
            f"factorgraph-cal service on http://127.0.0.1:{server.port} (store "
        ), first
        assert httpx.get(server.url + "/sessions", timeout=10).json() == []
    finally:
        server.stop()


def test_a_non_loopback_address_needs_a_token(tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "factorgraph_cal.cli",
            "serve",
            "--host",
            "0.0.0.0",
            "--db",
            str(tmp_path / "x.sqlite"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env={k: v for k, v in os.environ.items() if k != "FACTORGRAPH_CAL_TOKEN"},
    )
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1
    assert (
        "FACTORGRAPH_CAL_TOKEN" in run.stderr
        and "--token-file" in run.stderr
        and not (tmp_path / "x.sqlite").exists()
    )


def test_an_unusable_store_path_is_one_line_and_exit_2(tmp_path):
    """`serve --db` on a folder, under a file, in a folder that cannot be written and on a file that is
    not SQLite: real processes on loopback, each one line naming the path and the problem, exit 2, no
    traceback and no banner (nothing listens)."""
    (tmp_path / "plain").write_text("config,rho_1\n")
    (tmp_path / "notes.sqlite").write_text("not a database\n")
    if os.geteuid() == 0:  # root writes any folder whatever its mode: sysfs takes no new file, even from root
        unwritable = "/sys/factorgraph-cal-store.sqlite"
    else:
        (tmp_path / "locked").mkdir(mode=0o555)
        unwritable = str(tmp_path / "locked" / "store.sqlite")
    cases = {
        str(tmp_path): "it is a folder",
        str(tmp_path / "plain" / "store.sqlite"): f"{tmp_path / 'plain'} is a file, not a folder",
        unwritable: "cannot create the file: Permission denied",
        str(tmp_path / "notes.sqlite"): "SQLite: file is not a database",
    }
    procs = {
        db: subprocess.Popen(
            [sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", "0", "--db", db],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for db in cases
    }
    for db, problem in cases.items():
        out, err = procs[db].communicate(timeout=60)
        assert procs[db].returncode == 2 and out == "" and len(err.strip().splitlines()) == 1, (db, out, err)
        assert err.startswith(f"error: {db}: cannot be used as the service's store: ") and problem in err, err
    assert not (tmp_path / "plain").is_dir() and (tmp_path / "notes.sqlite").read_text() == "not a database\n"


def test_token_host_check_and_private_store(tmp_path):
    token = "s3cret-" + "x" * 20
    (tmp_path / "token").write_text(token + "\n")
    data = tmp_path / "data"
    server = Server(
        tmp_path / "store.sqlite", "--token-file", tmp_path / "token", "--allowed-host", "cal.lab"
    )
    auth = {"Authorization": f"Bearer {token}"}
    server.start(headers=auth)
    try:
        assert httpx.get(server.url + "/sessions", timeout=10).status_code == 401
        wrong = httpx.get(
            server.url + "/sessions", headers={"Authorization": "Bearer " + "y" * 27}, timeout=10
        )
        assert (
            wrong.status_code == 401
            and wrong.headers["www-authenticate"] == "Bearer"
            and "token" in wrong.json()["error"]
        )
        assert httpx.get(server.url + "/sessions", headers=auth, timeout=10).status_code == 200
        assert (
            httpx.get(
                server.url + "/sessions", headers={**auth, "Host": f"cal.lab:{server.port}"}, timeout=10
            ).status_code
            == 200
        )
        rebinding = httpx.get(server.url + "/sessions", headers={**auth, "Host": "evil.example"}, timeout=10)
        assert rebinding.status_code == 400 and "Host header" in rebinding.json()["error"]
        assert stat.S_IMODE(os.stat(server.db).st_mode) == 0o600
    finally:
        server.stop()
    env = {**os.environ, "XDG_DATA_HOME": str(data)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", "0"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        first = proc.stdout.readline()
        expected = data / "factorgraph-cal" / "service.sqlite"
        assert str(expected) in first
        for _ in range(100):
            if expected.exists():
                break
            time.sleep(0.1)
        assert stat.S_IMODE(os.stat(expected).st_mode) == 0o600
    finally:
        proc.terminate()
        proc.wait(10)


def test_a_session_still_rebuilding_answers_503_with_retry_after(tmp_path, monkeypatch):
    """In process (the rebuild held deterministically): a stored session is rebuilt by its first
    request when no background rebuild runs; a request that cannot get the session in time is 503."""
    from fastapi.testclient import TestClient

    from factorgraph_cal.service import app as service
    from factorgraph_cal.service.store import Store

    store = Store(tmp_path / "store.sqlite")
    store.add_session(
        "s1",
        ROBOT_TEXT,
        {"method": "odr", "self_calibration": False, "robust": "welsch", "estimate": ["anchors", "offsets"]},
        10,
    )
    store.add_configurations("s1", ROWS, 100)
    app = service.create_app(tmp_path / "store.sqlite", rebuild=False)
    monkeypatch.setattr(service, "LOCK_WAIT", 0.2)
    with TestClient(service.application(app), base_url="http://127.0.0.1") as c:
        assert c.get("/sessions").json()[0]["state"] == "rebuilding"
        session = app.state.sessions["s1"]
        with session.lock:  # as the background rebuild holds it
            busy = c.get("/sessions/s1/estimate")
        assert (
            busy.status_code == 503
            and busy.headers["retry-after"] == "2"
            and "being rebuilt" in busy.json()["error"]
        )
        first = c.get("/sessions/s1/estimate")
        assert (
            first.status_code == 200
            and first.json()["configurations"] == 44
            and first.json()["state"] == "tracking"
        )
        assert c.get("/sessions").json()[0]["state"] == "tracking"


def test_listing_sessions_while_others_create_them(server):
    created, listed, errors = [], [], []

    def creator():
        with httpx.Client(base_url=server.url, timeout=60) as c:
            for _ in range(10):
                r = c.post("/sessions", json={"robot": ROBOT_TEXT})
                created.append(r.json()["id"]) if r.status_code == 201 else errors.append(r.text)

    def lister():
        with httpx.Client(base_url=server.url, timeout=60) as c:
            for _ in range(2000):  # bounded; stops once every creator is done
                r = c.get("/sessions")
                listed.append(len(r.json())) if r.status_code == 200 else errors.append(r.text)
                if not any(t.is_alive() for t in creators):
                    return

    creators = [threading.Thread(target=creator) for _ in range(4)]
    listers = [threading.Thread(target=lister) for _ in range(2)]
    for t in creators + listers:
        t.start()
    for t in creators + listers:
        t.join()
    assert errors == [] and len(created) == 40 and listed and all(0 <= n <= 40 for n in listed)
    with httpx.Client(base_url=server.url, timeout=60) as c:
        assert sorted(x["id"] for x in c.get("/sessions").json()) == sorted(created)


def test_session_and_configuration_limits_answer_409_and_store_nothing_more(tmp_path, monkeypatch):
    """In process, with the limits lowered (the defaults, 1,000 sessions and 100,000 configurations,
    are the same code path): the request past a limit gets 409 naming it, and the store is unchanged."""
    from fastapi.testclient import TestClient

    from factorgraph_cal.service import app as service

    monkeypatch.setattr(service, "MAX_SESSIONS", 2)
    monkeypatch.setattr(service, "MAX_CONFIGURATIONS", 3)
    app = service.create_app(tmp_path / "store.sqlite", rebuild=False)
    with TestClient(service.application(app), base_url="http://127.0.0.1") as c:
        ids = [c.post("/sessions", json={"robot": ROBOT_TEXT}).json()["id"] for _ in range(2)]
        third = c.post("/sessions", json={"robot": ROBOT_TEXT})
        assert third.status_code == 409 and "2 sessions" in third.json()["error"], third.text
        assert len(c.get("/sessions").json()) == 2
        assert post(c, ids[0], ROWS[:3]).status_code == 200
        over = post(c, ids[0], ROWS[3:4])
        assert over.status_code == 409 and "3 configurations" in over.json()["error"], over.text
        assert c.get("/sessions").json()[0]["configurations"] == 3
        assert post(c, ids[1], ROWS[:4]).status_code == 409  # a batch past the limit is refused whole
        assert [s["configurations"] for s in c.get("/sessions").json()] == [3, 0]


def test_a_robot_the_planner_fails_on_answers_json_and_keeps_the_connection(server):
    """GET /next on a robot whose heavy cables cannot span the planner's poses (a catenary error): a
    JSON 409 with the reason, on a connection that stays open for the next request. A σ of 1e-300 m is
    no instrument's: refused at creation, naming the field."""
    import http.client

    heavy = ROBOT_TEXT.replace("[[cables]]", "stiffness = 9e4\nlinear_mass = 0.5\n\n[[cables]]", 1)
    tiny = ROBOT_TEXT.replace("cable_length = 0.0001", "cable_length = 1e-300")
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = c.post("/sessions", json={"robot": heavy}).json()["id"]
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=120)
    try:
        conn.request("GET", f"/sessions/{sid}/next")
        r = conn.getresponse()
        body = json.loads(r.read())
        assert r.status == 409 and r.getheader("content-type") == "application/json", body
        assert "no poses can be planned" in body["error"] and "no elastic catenary spans" in body["error"]
        conn.request("GET", "/sessions")  # the same connection: kept alive
        again = conn.getresponse()
        assert again.status == 200 and len(json.loads(again.read())) == 1
    finally:
        conn.close()
    with httpx.Client(base_url=server.url, timeout=120) as c:
        refused = c.post("/sessions", json={"robot": tiny})
        assert (
            refused.status_code == 400
            and "uncertainty.cable_length: 1e-300 is below 1e-09" in refused.json()["error"]
        )


def test_a_full_disk_answers_507_stores_nothing_and_takes_the_retry_once_space_is_back(tmp_path):
    """A real server process with its store on a 2 MiB tmpfs, which a filler file then fills: every
    write answers a JSON 507 with the reason and nothing is stored; the same request succeeds once the
    filler is removed. (Mounting needs root with CAP_SYS_ADMIN; elsewhere the test is skipped and the
    in-process test below still covers the mapping.)"""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], capture_output=True, text=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    server = None
    try:
        server = Server(disk / "store.sqlite").start()
        with httpx.Client(base_url=server.url, timeout=120) as c:
            sid = new_session(c)
            assert post(c, sid, ROWS[:2]).status_code == 200
            fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
            with pytest.raises(OSError):
                while True:
                    os.write(fd, bytes(512))
            os.close(fd)
            for request in (
                lambda: post(c, sid, ROWS[2:]),
                lambda: c.post("/sessions", json={"robot": ROBOT_TEXT}),
            ):
                r = request()
                assert r.status_code == 507 and r.headers["content-type"] == "application/json", r.text
                assert (
                    r.json()["error"]
                    == "the store's disk is full (database or disk is full): nothing of this request was "
                    "stored; free space and retry"
                )
            assert [x["configurations"] for x in c.get("/sessions").json()] == [2]
            os.remove(disk / "filler")
            assert post(c, sid, ROWS[2:]).json() == {
                "accepted": 42,
                "already_stored": 0,
                "total": 44,
                "state": "tracking",
            }
    finally:
        if server is not None:
            server.stop()
        subprocess.run(["umount", str(disk)], check=True)


def test_an_unexpected_exception_is_a_json_500_and_the_store_failures_507_and_503(tmp_path, monkeypatch):
    """In process: a real SQLite store made full (its connection's max_page_count pinned at the pages
    it has) and then read-only (query_only): the writes answer 507 and 503 with the reason and store
    nothing, and once space is back the same write is stored (nothing left half-done). A defect
    (an exception no handler knows) is a JSON 500 declared in the OpenAPI. (A store file turning
    read-only under a running server cannot be made deterministically: the server's open descriptor
    keeps writing, and a remount read-only is refused while it is open; so 503 is tested here.)"""
    from fastapi.testclient import TestClient

    from factorgraph_cal.service import app as service

    app = service.create_app(tmp_path / "store.sqlite", rebuild=False)
    store = app.state.store
    with TestClient(
        service.application(app), base_url="http://127.0.0.1", raise_server_exceptions=False
    ) as c:
        sid = new_session(c)
        (pages,) = store.db.execute("PRAGMA page_count").fetchone()
        store.db.execute(f"PRAGMA max_page_count = {pages}")
        full = post(c, sid, ROWS)
        assert (
            full.status_code == 507
            and "disk is full" in full.json()["error"]
            and "nothing of this request was stored" in full.json()["error"]
        )
        assert c.post("/sessions", json={"robot": ROBOT_TEXT}).status_code in (
            201,
            507,
        )  # a session row may still fit a page
        store.db.execute("PRAGMA max_page_count = 1073741823")
        store.db.execute("PRAGMA query_only = 1")
        read_only = post(c, sid, ROWS[:3])
        assert (
            read_only.status_code == 503
            and "cannot be written" in read_only.json()["error"]
            and read_only.headers["retry-after"]
        )
        store.db.execute("PRAGMA query_only = 0")
        assert post(c, sid, ROWS[:3]).json() == {
            "accepted": 3,
            "already_stored": 0,
            "total": 3,
            "state": "collecting",
        }
        monkeypatch.setattr(service.Session, "estimate", lambda self, *args, **kwargs: 1 / 0)
        broken = c.get(f"/sessions/{sid}/estimate")
        assert broken.status_code == 500 and broken.json() == {
            "error": "internal error: ZeroDivisionError: division by zero"
        }
        spec = c.get("/openapi.json").json()
        add = spec["paths"]["/sessions/{sid}/configurations"]["post"]["responses"]
        assert {"405", "500", "503", "507"} <= set(add) and all(
            {"405", "500"} <= set(op["responses"]) for path in spec["paths"].values() for op in path.values()
        )


def test_a_retry_of_stored_values_is_200_and_other_values_under_a_stored_id_a_conflict(server):
    """Ids are read as a CSV cell is, without their surrounding spaces. The same values again (as
    numbers or as text, with spaces or not) are a retry: 200, not stored twice; other values under a
    stored id are 409 "conflict: … differs in rho_3", and nothing of that request is stored."""
    with httpx.Client(base_url=server.url, timeout=120) as c:
        sid = new_session(c)
        assert post(c, sid, ROWS[:2]).json() == {
            "accepted": 2,
            "already_stored": 0,
            "total": 2,
            "state": "collecting",
        }
        assert post(c, sid, ROWS[:1]).json() == {
            "accepted": 0,
            "already_stored": 1,
            "total": 2,
            "state": "collecting",
        }
        as_numbers = {**ROWS[0], "config": "  c001 ", "rho_1": float(ROWS[0]["rho_1"])}
        assert post(c, sid, [as_numbers]).json()["already_stored"] == 1
        assert post(c, sid, [ROWS[1], ROWS[2]]).json() == {
            "accepted": 1,
            "already_stored": 1,
            "total": 3,
            "state": "collecting",
        }
        moved = {**ROWS[0], "config": " c001", "rho_3": str(float(ROWS[0]["rho_3"]) + 0.001)}
        conflict = post(c, sid, [ROWS[3], moved])
        assert conflict.status_code == 409, conflict.text
        assert conflict.json()["error"].startswith(
            "conflict: configuration 'c001' is already stored in session"
        )
        assert (
            "differs in rho_3 (stored" in conflict.json()["error"]
            and "nothing of this request was stored" in conflict.json()["error"]
        )
        assert c.get("/sessions").json()[0]["configurations"] == 3
    stored = [
        r for (r,) in sqlite3.connect(server.db).execute("SELECT config FROM configurations ORDER BY seq")
    ]
    assert stored == ["c001", "c002", "c003"]


def test_unknown_options_loose_booleans_and_numbers_that_are_not_plain_decimals_are_refused(server):
    """POST /sessions refuses unknown keys (naming them), a boolean given as text and an infinite
    target σ; a row's cell is a JSON number or plain decimal text: '1_9' and full-width digits are
    refused by the schema (400), 5e-324 m is no cable length (409: the session's physical range)."""
    with httpx.Client(base_url=server.url, timeout=60) as c:
        json_header = {"content-type": "application/json"}
        robot = json.dumps(ROBOT_TEXT)
        cases = [
            (
                c.post("/sessions", json={"robot": ROBOT_TEXT, "robus": "none"}),
                400,
                "unknown key 'robus': the body takes robot, method",
            ),
            (
                c.post("/sessions", json={"robot": ROBOT_TEXT, "self_calibration": "yes"}),
                400,
                "self_calibration: Input should be a valid boolean",
            ),
            (
                c.post(
                    "/sessions",
                    content=f'{{"robot": {robot}, "target_sigma": Infinity}}',
                    headers=json_header,
                ),
                400,
                "target_sigma",
            ),
            (
                c.post("/sessions", json={"robot": ROBOT_TEXT, "estimate": ["anchors"]}),
                400,
                "anchors and offsets are always estimated",
            ),
            (c.post("/sessions", json={"robot": ""}), 400, "robot: String should have at least 1 character"),
        ]
        sid = new_session(c)
        cases += [
            (post(c, sid, [{**ROWS[0], "rho_3": "1_9"}]), 400, "row 1, column rho_3: '1_9' is not a number"),
            (
                post(c, sid, [{**ROWS[0], "rho_3": "１９"}]),
                400,
                "row 1, column rho_3: '１９' is not a number",
            ),
            (
                post(c, sid, [{**ROWS[0], "rho_3": 5e-324}]),
                409,
                "row 1, column rho_3: cable length 4.94066e-324 m is shorter than 1e-09 m",
            ),
            (post(c, sid, [{**ROWS[0], "rho_3": True}]), 400, "row 1, column rho_3: True is not a number"),
            (post(c, sid, [{**ROWS[0], "colour": "red"}]), 400, "row 1, column colour: unknown column"),
            (post(c, sid, [{}]), 400, "row 1, column config: missing"),
        ]
        for response, status, message in cases:
            assert response.status_code == status, (message, response.text)
            assert message in response.json()["error"], (message, response.json())
        assert [s["configurations"] for s in c.get("/sessions").json()] == [0]


def test_a_csv_file_reads_numbers_as_the_service_does(tmp_path):
    """The one number parser: a measurements file's '1_9', full-width digits and 5e-324 are refused,
    each naming the file, row, line and column."""
    from factorgraph_cal.files.io import InputError

    robot = load_robot(DATA / "robot.toml")
    lines = (DATA / "measurements.csv").read_text().splitlines()
    header = lines[0].split(",")
    k = header.index("rho_3")
    for cell, message in [
        ("1_9", "'1_9' is not a number"),
        ("１９", "'１９' is not a number"),
        ("5e-324", "is shorter than 1e-09 m"),
    ]:
        cells = lines[1].split(",")
        cells[k] = cell
        (tmp_path / "m.csv").write_text(
            "\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n", encoding="utf-8"
        )
        with pytest.raises(InputError) as caught:
            load_measurements(tmp_path / "m.csv", robot)
        assert "m.csv: row 1 (line 2), column rho_3: " in str(caught.value) and message in str(
            caught.value
        ), str(caught.value)


def test_docs_are_served_from_the_package_and_the_version_is_the_package_version(server):
    """/docs loads Swagger UI from the service itself (no CDN: it works without internet); the
    OpenAPI version is the package's, as `factorgraph-cal --version` prints it."""
    import re
    from importlib.metadata import version

    with httpx.Client(base_url=server.url, timeout=60) as c:
        page = c.get("/docs")
        assert page.status_code == 200
        assets = re.findall(r'(?:src|href)="([^"]+)"', page.text) + re.findall(r"url: '([^']+)'", page.text)
        assert assets and all(a.startswith("/") for a in assets), assets
        for asset in assets:
            served = c.get(asset)
            assert served.status_code == 200 and len(served.content) > 0, asset
        assert c.get("/openapi.json").json()["info"]["version"] == version("factorgraph-cal")
    run = subprocess.run(
        [sys.executable, "-m", "factorgraph_cal.cli", "--version"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0 and run.stdout == f"factorgraph-cal {version('factorgraph-cal')}\n"


def test_a_token_of_spaces_is_refused_and_the_host_check_reads_the_port(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "factorgraph_cal.cli", "serve", "--db", str(tmp_path / "x.sqlite")],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "FACTORGRAPH_CAL_TOKEN": " " * 20},
    )
    assert (
        run.returncode == 2
        and run.stderr
        == "error: FACTORGRAPH_CAL_TOKEN: the token is empty (or only spaces): give one "
        "of at least 16 characters, e.g. `openssl rand -hex 32`\n"
    )
    server = Server(tmp_path / "store.sqlite").start()
    try:
        ok = httpx.get(server.url + "/sessions", headers={"Host": f"localhost:{server.port}"}, timeout=10)
        other = httpx.get(
            server.url + "/sessions", headers={"Host": f"localhost:{server.port + 1}"}, timeout=10
        )
        assert (
            ok.status_code == 200
            and other.status_code == 400
            and f"this service listens on {server.port}" in other.json()["error"]
        )
    finally:
        server.stop()


def test_a_wildcard_bind_with_a_token_answers_to_this_machines_addresses(tmp_path):
    """`serve --host 0.0.0.0` with a token: a client reaching it by one of this machine's own
    addresses (as `ip addr` lists them: here read from /proc, as the kernel gives them) is served; a
    foreign name and another port are still refused."""
    import ipaddress
    import socket

    from factorgraph_cal.service.app import allowed_hosts

    lines = (
        open("/proc/net/fib_trie").read().splitlines()
    )  # the kernel's local IPv4 addresses, independent of the service's ioctl
    own = {lines[k - 1].split()[-1] for k, line in enumerate(lines) if line.strip() == "/32 host LOCAL"}
    own = {a for a in own if not ipaddress.ip_address(a).is_loopback}
    names = allowed_hosts("0.0.0.0")
    assert own and own <= names and socket.gethostname().lower() in names and "evil.example" not in names
    assert not own & allowed_hosts("127.0.0.1")
    token = "w" * 24
    (tmp_path / "token").write_text(token)
    server = Server(tmp_path / "store.sqlite", "--host", "0.0.0.0", "--token-file", tmp_path / "token")
    auth = {"Authorization": f"Bearer {token}"}
    server.start(headers=auth)
    try:
        addresses = sorted(own)
        for address in addresses:
            r = httpx.get(
                server.url + "/sessions", headers={**auth, "Host": f"{address}:{server.port}"}, timeout=10
            )
            assert r.status_code == 200, (address, r.text)
        for host in ("evil.example", f"{addresses[0]}:{server.port + 1}"):
            assert (
                httpx.get(server.url + "/sessions", headers={**auth, "Host": host}, timeout=10).status_code
                == 400
            )
    finally:
        server.stop()


def test_the_service_s_process_runs_numpy_s_blas_on_one_thread(tmp_path):
    """create_app limits numpy's BLAS to one thread for its process (blas.py), as the CLI does per command."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from factorgraph_cal.service import app as service

    with threadpool_limits(limits=None):  # this test process's limits restored afterwards
        service.create_app(tmp_path / "store.sqlite", rebuild=False)
        threads = {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}
    assert threads == {1}

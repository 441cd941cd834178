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

from factorgraph_cal.io import load_measurements, load_robot
from factorgraph_cal.solve import calibrate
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
    return calibrate(robot, load_measurements(DATA / "measurements.csv", robot.m), method="odr")


def assert_matches_batch(estimate, batch):
    anchors = np.array([c["anchor"] for c in estimate["cables"]])
    offsets = np.array([c["offset"] for c in estimate["cables"]])
    assert np.abs(anchors - batch.robot.anchors).max() < 1e-6 and np.abs(offsets - batch.robot.offsets).max() < 1e-6
    sig = np.array([c["anchor_sigma"] for c in estimate["cables"]]).ravel()
    np.testing.assert_allclose(sig, batch.sigmas[:24], rtol=0.01)
    assert sorted(estimate["outliers"]) == sorted(o.config for o in batch.diagnostics.outliers)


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
        assert set(acknowledged) <= stored and after["configurations"] == len(stored) >= 25 + len(acknowledged)
        if len(stored) == 25:
            a0 = np.array([x["anchor"] for x in before["cables"]])
            a1 = np.array([x["anchor"] for x in after["cables"]])
            assert np.abs(a0 - a1).max() < 1e-9 and after["outliers"] == before["outliers"]
        for row in ROWS[25:]:  # the client resends what it has no reply for: 409 "already stored" is success
            assert post(c, sid, [row]).status_code in (200, 409)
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
    assert statuses.count(200) == 44 and statuses.count(409) == 44, [x for x in statuses if x not in (200, 409)]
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
        assert doc["identifiable"] and doc["state"] == "tracking" and doc["outliers"] == ["c024"], doc["warnings"]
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
                assert np.abs(a0 - a1).max() < 1e-6 and sorted(doc["outliers"]) == sorted(estimates[start]["outliers"])


def test_impossible_values_and_the_two_500_inputs_answer_4xx(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        sid = new_session(c)
        padded = {(k.replace("rho_", "rho_0") if k.startswith("rho_") else k): v for k, v in ROWS[0].items()}
        json_header = {"content-type": "application/json"}
        surrogate = b'{"configurations": [' + json.dumps({**ROWS[0], "config": "X"}).encode().replace(b'"X"', b'"\\ud800"') + b"]}"
        cases = [
            (post(c, sid, [padded]), 400, "column rho_01: cable columns are numbered from 1 without leading zeros"),
            (c.post(f"/sessions/{sid}/configurations", content=surrogate, headers=json_header), 400, "row 1, column config"),
            (post(c, sid, [{**ROWS[0], "x": "1e155"}]), 400, "row 1, column x: tracker position"),
            (post(c, sid, [ROWS[1], {**ROWS[0], "rho_3": "0"}]), 400, "row 2, column rho_3: cable length 0 m must be positive"),
            (post(c, sid, [{**ROWS[0], "rho_5": "1e3"}]), 400, "row 1, column rho_5: cable length 1000 m is longer than 10×"),
            (post(c, sid, [{**ROWS[0], "tau_2": "-1"}]), 400, "row 1, column tau_2: negative value"),
            (post(c, sid, [{**ROWS[0], "config": "c" * 129}]), 400, "configuration id of 129 characters (at most 128)"),
            (post(c, sid, [{**ROWS[0], "config": "a\tb"}]), 400, "not printable"),
            (c.post("/sessions", json={"robot": many_cables(65)}), 400, "65 cables (at most 64)"),
            (c.post("/sessions", content=b'{"robot": "\\ud800"}', headers=json_header), 400, "lone surrogate"),
        ]
        for response, status, message in cases:
            assert response.status_code == status, (message, response.text)
            assert response.headers["content-type"] == "application/json"
            assert message in response.json().get("error", ""), response.json()
        assert c.get(f"/sessions/{sid}/estimate").json()["configurations"] == 0
        assert sqlite3.connect(server.db).execute("SELECT COUNT(*) FROM configurations").fetchone() == (0,)


def many_cables(m: int) -> str:
    cables = "".join(f"[[cables]]\nanchor = [{np.cos(k):.6f}, {np.sin(k):.6f}, {k % 2}]\nattachment = [0, 0, 0]\noffset = 0.5\n\n"
                     for k in range(m))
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
    options = json.dumps({"method": "odr", "self_calibration": False, "robust": "welsch", "estimate": ["anchors", "offsets"]})
    for k, (sid, robot, rows) in enumerate([("failed", ROBOT_TEXT, ROWS[16:26]), ("huge", ROBOT_TEXT, [{**ROWS[0], "x": "1e155"}, *ROWS[1:]]),
                                            ("broken", "not toml [", ROWS[:3]), ("good", ROBOT_TEXT, ROWS),
                                            ("mixed", ROBOT_TEXT, [{k: v for k, v in r.items() if not k.startswith("tau_")} for r in ROWS[:3]] + ROWS[3:])]):
        con.execute("INSERT INTO sessions VALUES (?, ?, ?, ?)", (sid, k, robot, options))
        con.executemany("INSERT INTO configurations VALUES (?, ?, ?, ?)", [(sid, j, r["config"], json.dumps(r)) for j, r in enumerate(rows)])
    con.commit()
    con.close()
    server = Server(db).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            assert [x["id"] for x in c.get("/sessions").json()] == ["failed", "huge", "broken", "good", "mixed"]
            failed = healthy(c, "failed")
            assert failed["configurations"] == 10 and failed["identifiable"]  # c017–c026: the consensus of subsets screens them now
            assert post(c, "failed", ROWS[26:]).status_code == 200 and healthy(c, "failed")["identifiable"]
            huge = c.get("/sessions/huge/estimate").json()
            assert huge["state"] == "degraded" and huge["identifiable"] and "'c001' left out" in huge["warnings"][0]
            broken = c.get("/sessions/broken/estimate")
            assert broken.status_code == 200 and broken.json()["state"] == "degraded" and "robot" in broken.json()["warnings"][0]
            assert post(c, "broken", ROWS[3:4]).status_code == 409
            assert c.get("/sessions/broken/history").status_code == 200
            assert_matches_batch(healthy(c, "good"), batch_result())
            mixed = healthy(c, "mixed")  # requests with and without tension columns
            assert mixed["configurations"] == 44 and mixed["warnings"] == [] and mixed["identifiable"]
    finally:
        server.stop()


def test_thirty_two_clients_on_thirty_two_sessions(server):
    """32 clients, each on its own session (created concurrently), for 30 s: no error, and every
    acknowledged configuration stored exactly once."""
    errors, acknowledged = [], {}
    deadline = time.time() + 30

    def client(j):
        with httpx.Client(base_url=server.url, timeout=120) as c:
            try:
                sid = new_session(c)
                acknowledged[sid] = []
                for n in range(100_000):  # bounded by the deadline
                    if time.time() > deadline:
                        return
                    row = {**ROWS[n % len(ROWS)], "config": f"r{n // len(ROWS)}-{ROWS[n % len(ROWS)]['config']}"}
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
        stored = [c for (c,) in db.execute("SELECT config FROM configurations WHERE session = ? ORDER BY seq", (sid,))]
        assert stored == ids and len(ids) > 0
    with httpx.Client(base_url=server.url, timeout=120) as c:
        listed = {x["id"]: x["configurations"] for x in c.get("/sessions").json()}
    assert listed == {sid: len(ids) for sid, ids in acknowledged.items()}


def test_a_non_loopback_address_needs_a_token(tmp_path):
    run = subprocess.run([sys.executable, "-m", "factorgraph_cal.cli", "serve", "--host", "0.0.0.0", "--db", str(tmp_path / "x.sqlite")],
                         capture_output=True, text=True, timeout=60, env={k: v for k, v in os.environ.items() if k != "FACTORGRAPH_CAL_TOKEN"})
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1
    assert "FACTORGRAPH_CAL_TOKEN" in run.stderr and "--token-file" in run.stderr and not (tmp_path / "x.sqlite").exists()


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
    cases = {str(tmp_path): "it is a folder", str(tmp_path / "plain" / "store.sqlite"): f"{tmp_path / 'plain'} is a file, not a folder",
             unwritable: "cannot create the file: Permission denied", str(tmp_path / "notes.sqlite"): "SQLite: file is not a database"}
    port = Server(tmp_path / "unused").port
    procs = {db: subprocess.Popen([sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", str(port), "--db", db],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for db in cases}
    for db, problem in cases.items():
        out, err = procs[db].communicate(timeout=60)
        assert procs[db].returncode == 2 and out == "" and len(err.strip().splitlines()) == 1, (db, out, err)
        assert err.startswith(f"error: {db}: cannot be used as the service's store: ") and problem in err, err
    assert not (tmp_path / "plain").is_dir() and (tmp_path / "notes.sqlite").read_text() == "not a database\n"


def test_token_host_check_and_private_store(tmp_path):
    token = "s3cret-" + "x" * 20
    (tmp_path / "token").write_text(token + "\n")
    data = tmp_path / "data"
    server = Server(tmp_path / "store.sqlite", "--token-file", tmp_path / "token", "--allowed-host", "cal.lab")
    auth = {"Authorization": f"Bearer {token}"}
    server.start(headers=auth)
    try:
        assert httpx.get(server.url + "/sessions", timeout=10).status_code == 401
        wrong = httpx.get(server.url + "/sessions", headers={"Authorization": "Bearer " + "y" * 27}, timeout=10)
        assert wrong.status_code == 401 and wrong.headers["www-authenticate"] == "Bearer" and "token" in wrong.json()["error"]
        assert httpx.get(server.url + "/sessions", headers=auth, timeout=10).status_code == 200
        assert httpx.get(server.url + "/sessions", headers={**auth, "Host": "cal.lab:8750"}, timeout=10).status_code == 200
        rebinding = httpx.get(server.url + "/sessions", headers={**auth, "Host": "evil.example"}, timeout=10)
        assert rebinding.status_code == 400 and "Host header" in rebinding.json()["error"]
        assert stat.S_IMODE(os.stat(server.db).st_mode) == 0o600
    finally:
        server.stop()
    env = {**os.environ, "XDG_DATA_HOME": str(data)}
    port = Server(tmp_path / "unused").port
    proc = subprocess.Popen([sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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

    from factorgraph_cal import service
    from factorgraph_cal.store import Store

    store = Store(tmp_path / "store.sqlite")
    store.add_session("s1", ROBOT_TEXT, {"method": "odr", "self_calibration": False, "robust": "welsch",
                                         "estimate": ["anchors", "offsets"]}, 10)
    store.add_configurations("s1", ROWS, 100)
    app = service.create_app(tmp_path / "store.sqlite", rebuild=False)
    monkeypatch.setattr(service, "LOCK_WAIT", 0.2)
    with TestClient(service.application(app), base_url="http://127.0.0.1") as c:
        assert c.get("/sessions").json()[0]["state"] == "rebuilding"
        session = app.state.sessions["s1"]
        with session.lock:  # as the background rebuild holds it
            busy = c.get("/sessions/s1/estimate")
        assert busy.status_code == 503 and busy.headers["retry-after"] == "2" and "being rebuilt" in busy.json()["error"]
        first = c.get("/sessions/s1/estimate")
        assert first.status_code == 200 and first.json()["configurations"] == 44 and first.json()["state"] == "tracking"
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

    from factorgraph_cal import service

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

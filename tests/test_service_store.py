"""The service's store across restarts, as users run it: real server processes on loopback, real
clients. A restart rebuilds exactly what was served; a damaged, foreign or read-only store is refused
at start in one line; a session is never seen half-built."""

import os
import sqlite3
import stat
import subprocess
import sys

import httpx
import numpy as np
import pytest

from servers import ROBOT_TEXT, ROWS, Server

ELASTIC = ROBOT_TEXT.replace("tension_max = 300.0", "tension_max = 300.0\nstiffness = 3.0e5")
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
    np.testing.assert_allclose(
        np.array(after["covariance"]["matrix"]),
        np.array(before["covariance"]["matrix"]),
        rtol=1e-6,
        atol=1e-16,
    )
    assert after["outliers"] == before["outliers"] and after["state"] == before["state"]
    assert after["warnings"] == before["warnings"] and after["configurations"] == before["configurations"]


def test_a_restart_rebuilds_exactly_what_was_served(tmp_path):
    """Elastic cables (EA = 3e5 N) on the bundled rows: every row with tensions, none with them,
    22 with then 22 without, posted in requests of 1–4 rows with an estimate read midway. The
    estimate after a restart is the one served before it, its outliers the same; a session with
    rows posted after its last estimate, restarted, gives what its twin gave without a restart.
    On these rows (simulated inextensible) the elastic model fits loosely: configurations are held
    out as they arrive and the bootstrap is retried, so the path matters, which a batch rebuild
    does not retrace. (At EA = 9e4 N the model does not fit at all: the session keeps collecting
    and says why.)"""
    mixes = {
        "all": ROWS,
        "none": [without_tensions(r) for r in ROWS],
        "half": ROWS[:22] + [without_tensions(r) for r in ROWS[22:]],
    }
    server = Server(tmp_path / "store.sqlite").start()
    before, sids = {}, {}
    try:
        with httpx.Client(base_url=server.url, timeout=300) as c:
            for name, rows in [*mixes.items(), ("twin", mixes["half"])]:
                sid = sids[name] = new_session(c)
                size = 1 + len(name) % 4
                for k in range(0, 30, size):
                    post(c, sid, rows[k : min(k + size, 30)])
                estimate(c, sid)  # a checkpoint midway
                for k in range(30, len(rows), size):
                    post(c, sid, rows[k : k + size])
                if name != "twin":  # the twin's last rows come after its last estimate
                    before[name] = estimate(c, sid)
            assert all(
                b["state"] == "tracking" and len(b["outliers"]) > 3 for b in before.values()
            )  # a path a batch rebuild would not retrace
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


def serve_refused(*dbs):
    """`serve` on each store at once (real processes): {db: (exit code, stdout, stderr)}."""
    procs = {
        db: subprocess.Popen(
            [sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", "0", "--db", str(db)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for db in dbs
    }
    return {
        db: (p.returncode, *p.communicate(timeout=120)) if p.wait(120) is not None else None
        for db, p in procs.items()
    }


def written_store(path, rows=ROWS):
    """A store as the service writes it, its WAL checkpointed into the file (as at a clean stop)."""
    from factorgraph_cal.service.store import Store

    store = Store(path)
    store.add_session("s1", ROBOT_TEXT, OPTIONS, 10)
    store.add_configurations("s1", rows, 1000)
    store.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    store.db.close()
    return path


def test_a_damaged_or_foreign_store_is_refused_at_start_in_one_line(tmp_path):
    """8 KiB of garbage in the middle of a store, a garbled page 2, another program's SQLite file,
    a table of the service's name with other columns: `serve` exits 2 with one line naming the file
    and what to do, no traceback, nothing listening, and the file is not written."""
    middle = written_store(tmp_path / "middle.sqlite", ROWS * 1)
    data = bytearray(middle.read_bytes())
    assert len(data) > 24 * 1024
    at = len(data) // 2 // 4096 * 4096
    data[at : at + 8192] = np.random.default_rng(0).integers(0, 256, 8192, dtype=np.uint8).tobytes()
    middle.write_bytes(bytes(data))
    page2 = written_store(tmp_path / "page2.sqlite")
    data = bytearray(page2.read_bytes())
    data[4096 + 8 : 4096 + 4096] = b"\x5a" * (4096 - 8)
    page2.write_bytes(bytes(data))
    foreign = tmp_path / "foreign.sqlite"
    con = sqlite3.connect(foreign)
    con.executescript("CREATE TABLE users (name TEXT); INSERT INTO users VALUES ('ada');")
    con.close()
    renamed = tmp_path / "columns.sqlite"
    con = sqlite3.connect(renamed)
    con.executescript(
        "CREATE TABLE sessions (id TEXT, robot TEXT); CREATE TABLE configurations (session TEXT, row TEXT);"
    )
    con.close()
    before = {db: db.read_bytes() for db in (middle, page2, foreign, renamed)}
    expected = {
        middle: "the store is damaged",
        page2: "the store is damaged",
        foreign: "an SQLite file of another program (its tables: users)",
        renamed: "its table configurations has the columns session, row, not the service's",
    }
    for db, (code, out, err) in serve_refused(*expected).items():
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, (db, code, out, err)
        assert (
            err.startswith(f"error: {db}: cannot be used as the service's store: ") and expected[db] in err
        ), err
        if "damaged" in expected[db]:
            assert "factorgraph-cal backup" in err and "move it aside" in err, err
        assert db.read_bytes() == before[db] and not db.with_name(db.name + "-wal").exists()


def read_only(path):
    """Make ``path`` unwritable for this process: its mode without write bits, and for root (whom the
    mode does not stop) the immutable attribute. Returns the undo."""
    os.chmod(path, stat.S_IMODE(os.stat(path).st_mode) & ~0o222)
    if os.geteuid() != 0:
        return lambda: os.chmod(path, 0o700 if path.is_dir() else 0o600)
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode != 0:
        pytest.skip("root, and no immutable attribute on this file system")
    return lambda: (
        subprocess.run(["chattr", "-i", str(path)], check=True),
        os.chmod(path, 0o700 if path.is_dir() else 0o600),
    )


def test_a_read_only_store_or_folder_is_refused_at_start(tmp_path):
    """A store file that cannot be written, or one in a folder that cannot be (SQLite writes its
    -wal and -shm there): refused at start, exit 2, one line; every write would have failed."""
    (tmp_path / "ro").mkdir()
    (tmp_path / "locked").mkdir()
    ro = written_store(tmp_path / "ro" / "store.sqlite")
    locked = written_store(tmp_path / "locked" / "store.sqlite")
    undo = [read_only(ro), read_only(tmp_path / "locked")]
    try:
        expected = {
            ro: "the file is read-only",
            locked: f"its folder {tmp_path / 'locked'} cannot be written",
        }
        for db, (code, out, err) in serve_refused(*expected).items():
            assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, (db, code, out, err)
            assert (
                err.startswith(f"error: {db}: cannot be used as the service's store: ")
                and expected[db] in err
            ), err
    finally:
        for u in undo:
            u()


def test_a_session_reads_rebuilding_until_it_is_rebuilt_whole(tmp_path):
    """A store of 12 sessions of 44 configurations: the service answers GET /sessions while they are
    being rebuilt (listening does not wait on the rebuild), and each session reads `rebuilding` until
    its rebuild is complete, then `tracking`: never `degraded` or `collecting` on the way."""
    from factorgraph_cal.service.store import Store

    store = Store(tmp_path / "store.sqlite")
    for k in range(12):
        store.add_session(f"s{k:02d}", ROBOT_TEXT, OPTIONS, 100)
        store.add_configurations(f"s{k:02d}", ROWS, 1000)
    store.db.close()
    server = Server(tmp_path / "store.sqlite").start()
    seen = {f"s{k:02d}": [] for k in range(12)}
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            for _ in range(100_000):  # bounded: ends once every session is rebuilt
                listed = c.get("/sessions").json()
                for s in listed:
                    if not seen[s["id"]] or seen[s["id"]][-1] != s["state"]:
                        seen[s["id"]].append(s["state"])
                if all(s["state"] != "rebuilding" for s in listed):
                    break
    finally:
        server.stop()
    assert seen["s11"][0] == "rebuilding"  # listening before the rebuild ends
    assert all(states in (["rebuilding", "tracking"], ["tracking"]) for states in seen.values()), seen


def test_a_degraded_session_says_why_in_the_list(tmp_path):
    """GET /sessions gives a degraded session's reason: an unreadable stored robot; and a session
    whose rows are a third off by 5 cm, when it ends degraded, the failure that left it so."""
    from factorgraph_cal.service.store import Store

    store = Store(tmp_path / "store.sqlite")
    store.add_session("broken", "not toml [", OPTIONS, 10)
    store.add_configurations("broken", ROWS[:3], 100)
    store.db.close()
    rows = [{**r, "x": str(float(r["x"]) + 0.05)} if k % 3 == 1 else r for k, r in enumerate(ROWS)]
    server = Server(tmp_path / "store.sqlite").start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            sid = new_session(c, ROBOT_TEXT)
            post(c, sid, rows)
            est = estimate(c, sid)
            listed = {s["id"]: s for s in c.get("/sessions").json()}
    finally:
        server.stop()
    assert (
        listed["broken"]["state"] == "degraded"
        and "stored robot cannot be used" in listed["broken"]["reason"]
    )
    assert listed[sid]["state"] == est["state"]
    if est["state"] == "degraded":
        assert listed[sid]["reason"] == est["warnings"][-1] and "outlier" in listed[sid]["reason"]
    else:
        assert listed[sid]["reason"] is None


def test_rows_that_cannot_be_read_leave_the_session_degraded_and_the_store_unwritten(tmp_path, monkeypatch):
    """In process (a read failing after the start-up check passed cannot be made on purpose): a
    session whose stored rows cannot be read is degraded with the reason and keeps its count, never
    an empty session; the store takes no write from then on."""
    from fastapi.testclient import TestClient

    from factorgraph_cal.service import app as service

    written_store(tmp_path / "store.sqlite")
    app = service.create_app(tmp_path / "store.sqlite", rebuild=False)

    def malformed(sid):
        raise sqlite3.DatabaseError("database disk image is malformed")

    monkeypatch.setattr(app.state.store, "rows", malformed)
    with TestClient(service.application(app), base_url="http://127.0.0.1") as c:
        est = estimate(c, "s1")
        assert est["state"] == "degraded" and est["configurations"] == 44 and est["cables"] is None
        assert (
            "its 44 stored configurations cannot be read" in est["warnings"][0]
            and "malformed" in est["warnings"][0]
        )
        listed = c.get("/sessions").json()
        assert (
            listed[0]["state"] == "degraded"
            and "malformed" in listed[0]["reason"]
            and listed[0]["configurations"] == 44
        )
        refused = c.post("/sessions/s1/configurations", json={"configurations": ROWS[:1]})
        assert refused.status_code == 409 and "cannot be read" in refused.json()["error"]
        new = c.post("/sessions", json={"robot": ROBOT_TEXT})
        assert new.status_code == 503 and "factorgraph-cal backup" in new.json()["error"]
    con = sqlite3.connect(tmp_path / "store.sqlite")
    assert con.execute("SELECT COUNT(*) FROM sessions").fetchone() == (1,)


def cli(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "factorgraph_cal.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        **kw,
    )


def test_a_backup_of_a_live_wal_store_opens_with_every_session(tmp_path):
    """While the service runs (its data still in the -wal file, which a copy of the store file alone
    misses), `factorgraph-cal backup DB OUT` writes one self-contained file, mode 0600, that a new
    service serves with every session, its configurations and its estimate."""
    db = tmp_path / "live.sqlite"
    server = Server(db).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            sids = [new_session(c, ROBOT_TEXT) for _ in range(3)]
            for k, sid in enumerate(sids):
                post(c, sid, ROWS[: 20 + 12 * k])
            served = estimate(c, sids[2])
            assert (tmp_path / "live.sqlite-wal").stat().st_size > 0
            plain = tmp_path / "plain-copy.sqlite"
            plain.write_bytes(db.read_bytes())
            tables = (
                sqlite3.connect(plain)
                .execute("SELECT name FROM sqlite_master WHERE type = 'table'")
                .fetchall()
            )
            in_plain = (
                sqlite3.connect(plain).execute("SELECT COUNT(*) FROM configurations").fetchone()[0]
                if ("configurations",) in tables
                else 0
            )
            run = cli("backup", db, tmp_path / "copy.sqlite")
            assert run.returncode == 0 and run.stderr == "", run.stderr
            assert (
                run.stdout.strip()
                == f"{tmp_path / 'copy.sqlite'}: 3 sessions, 96 configurations (a consistent copy of {db})"
            )
    finally:
        server.stop()
    copy = tmp_path / "copy.sqlite"
    assert in_plain < 96  # the file alone is not the store
    assert stat.S_IMODE(os.stat(copy).st_mode) == 0o600 and not (tmp_path / "copy.sqlite-wal").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    restored = Server(copy).start()
    try:
        with httpx.Client(base_url=restored.url, timeout=120) as c:
            assert {s["id"]: s["configurations"] for s in c.get("/sessions").json()} == dict(
                zip(sids, (20, 32, 44))
            )
            assert_same(estimate(c, sids[2]), served)
    finally:
        restored.stop()
    missing = cli("backup", tmp_path / "nothing.sqlite", tmp_path / "out.sqlite")
    assert (
        missing.returncode == 2
        and missing.stderr.strip()
        == f"error: {tmp_path / 'nothing.sqlite'}: cannot be used as the service's store: no such file"
    )
    folder = cli("backup", copy, tmp_path)
    assert (
        folder.returncode == 2
        and len(folder.stderr.strip().splitlines()) == 1
        and "it is a folder" in folder.stderr
    )


def test_the_data_directory_is_created_owner_only_whatever_the_umask(tmp_path):
    """`serve` with its default store under umask 000: the folders it creates are 0700, the store 0600."""
    data = tmp_path / "xdg"
    proc = subprocess.Popen(
        [sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", "0"],
        env={**os.environ, "XDG_DATA_HOME": str(data)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: os.umask(0),
    )
    try:
        first = proc.stdout.readline()  # the banner, printed once the store is open
        store = data / "factorgraph-cal" / "service.sqlite"
        assert str(store) in first, first
        assert (
            stat.S_IMODE(os.stat(data).st_mode) == 0o700
            and stat.S_IMODE(os.stat(store.parent).st_mode) == 0o700
        )
        assert stat.S_IMODE(os.stat(store).st_mode) == 0o600
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("method", ["wls", "chi2"])
def test_a_rebuilt_self_calibration_session_is_the_one_served(tmp_path, method):
    """In process, self-calibration (poses from FK, no tracker): an estimate read at 26 rows, 18 more
    rows, the estimate read again; a rebuild from the store (its checkpoint) gives that estimate and
    the same outliers and warnings, and so does a rebuild whose last rows came after the checkpoint."""
    from factorgraph_cal.files.rows import measurements_from_rows
    from factorgraph_cal.service.app import Session
    from factorgraph_cal.service.store import Store

    options = {**OPTIONS, "method": method, "self_calibration": True, "target_sigma": None}
    store = Store(tmp_path / "store.sqlite")
    live = Session("s", ROBOT_TEXT, options, 0)
    live.new_engine()
    live.built = True
    store.add_session("s", ROBOT_TEXT, options, 10, checkpoint=live.engine.checkpoint())
    for k, row in enumerate(ROWS):
        store.add_configurations("s", [row], 100)
        live.engine.add(measurements_from_rows([row], live.robot))
        live.version += 1
        if k == 25:
            at_26 = live.estimate(store)
    last_checkpoint = store.checkpoint("s")
    served = live.estimate(store)
    rebuilt = Session("s", ROBOT_TEXT, options, 44)
    rebuilt.build(store)
    assert rebuilt.restored == rebuilt.version and rebuilt.problems == []
    assert_same(rebuilt.estimate(), served)
    store.set_checkpoint("s", *last_checkpoint)  # as if the process had stopped before the last estimate
    replayed = Session("s", ROBOT_TEXT, options, 44)
    replayed.build(store)
    assert replayed.restored is None and at_26["configurations"] == 26
    assert_same(replayed.estimate(), served)


def test_a_model_that_does_not_fit_keeps_collecting_and_says_why_once(tmp_path):
    """Elastic cables of EA = 9e4 N on rows simulated inextensible: no start finds two thirds of the
    configurations consistent, so the session keeps collecting (never tracking on a third of its
    data) and says why, once: the latest failed start, not one warning per retry."""
    server = Server(tmp_path / "store.sqlite").start()
    try:
        with httpx.Client(base_url=server.url, timeout=300) as c:
            sid = new_session(
                c, ROBOT_TEXT.replace("tension_max = 300.0", "tension_max = 300.0\nstiffness = 9.0e4")
            )
            for k in range(0, len(ROWS), 4):
                post(c, sid, ROWS[k : k + 4])
            e = estimate(c, sid)
    finally:
        server.stop()
    assert e["state"] == "collecting" and e["outliers"] == [] and not e["identifiable"]
    said = [w for w in e["warnings"] if w.startswith("bootstrap: the robust screening flagged")]
    assert len(said) == 1 and said[0].endswith("retried when more arrive)"), e["warnings"]

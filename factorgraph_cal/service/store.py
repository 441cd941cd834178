"""The service's store: SQLite, one file, sessions and their configurations in arrival order.

The schema is the one every version of the service wrote (sessions; configurations keyed by
session and sequence number, config ids unique per session), so any database it ever wrote opens;
``checkpoints`` (added since, ignored by older versions) holds each session's engine state at its
last estimate, from which a restart rebuilds exactly what was served (service.Session.build).
A new file is created with mode 0600 (owner only), its missing folders 0700; SQLite gives its -wal
and -shm files the same mode. One connection, used under a lock held only for the SQL
(milliseconds): sessions never wait on each other's solves, only on each other's commits.

At start the file is checked before anything is written to it: SQLite's quick_check, the schema
(the service's tables, or none), and that the file and its folder can be written. A store failing
one is refused in one line (StoreUnusable): a damaged store is never served as empty, nor written.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from pathlib import Path


class StoreError(Exception):
    """A write the store refuses: a duplicate id or a limit; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, message: str):
        self.status = status
        super().__init__(message)


def default_path() -> Path:
    """The per-user data directory's store (platformdirs), e.g.
    ~/.local/share/factorgraph-cal/service.sqlite."""
    from platformdirs import user_data_path

    return user_data_path("factorgraph-cal", appauthor=False) / "service.sqlite"


class BackupFailed(Exception):
    """A backup that could not be made: "path: why", one line."""


class StoreUnusable(Exception):
    """A path that cannot hold the store (a folder, a file SQLite cannot read, a place that cannot be
    written, a damaged store): "path: cannot be used as the service's store: why", one line."""

    def __init__(self, path, why: str):
        super().__init__(f"{path}: cannot be used as the service's store: {why}")


SCHEMA = {
    "sessions": ("id", "created", "robot", "options"),
    "configurations": ("session", "seq", "config", "row"),
    "checkpoints": ("session", "configurations", "state"),
}
"""The service's tables and their columns."""
DAMAGED = (
    "restore it from a copy made with `factorgraph-cal backup DB OUT` while it was healthy, "
    "or move it aside (the service then starts with an empty store)"
)
"""What to do with a store that failed its check."""


def make_folders(folder: Path) -> None:
    """Create ``folder`` and its missing parents with mode 0700 whatever the umask (they hold the
    sessions' data); folders that exist are left as they are."""
    missing = [p for p in (folder, *folder.parents) if not p.exists()]
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise NotADirectoryError(existing)
    for p in reversed(missing):
        try:
            os.mkdir(p, 0o700)
        except FileExistsError:
            if not p.is_dir():
                raise
            continue
        os.chmod(p, 0o700)


def check_schema(db: sqlite3.Connection, path) -> bool:
    """The file holds the service's tables (True) or no table at all (False, a new store); anything
    else (another program's tables, a table of ours with other columns) is StoreUnusable."""
    tables = {
        name
        for (name,) in db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
        )
    }
    if not tables:
        return False
    foreign = sorted(tables - set(SCHEMA))
    if foreign or not {"sessions", "configurations"} <= tables:
        listed = ", ".join(sorted(tables)[:5]) + (" …" if len(tables) > 5 else "")
        raise StoreUnusable(
            path,
            f"it is an SQLite file of another program (its tables: {listed}), not a store of the service",
        )
    for table in sorted(tables):
        columns = tuple(row[1] for row in db.execute(f"PRAGMA table_info({table})"))
        if columns != SCHEMA[table]:
            raise StoreUnusable(
                path,
                f"its table {table} has the columns {', '.join(columns)}, not the service's "
                f"({', '.join(SCHEMA[table])}): it is not a store of the service",
            )
    return True


def check_integrity(db: sqlite3.Connection, path) -> None:
    """SQLite's quick_check (every page and index readable and consistent; O(size), no write):
    a damaged store is StoreUnusable saying what to do."""
    problems = [" ".join(str(row[0]).split()) for row in db.execute("PRAGMA quick_check(1)")]
    if problems != ["ok"]:
        raise StoreUnusable(path, f"the store is damaged (SQLite quick_check: {problems[0]}): {DAMAGED}")


def check_permissions(path: Path) -> None:
    """The file and its folder (where SQLite writes the -wal and -shm files) may be written by this
    process (root passes whatever the mode, not an immutable file)."""
    if not os.access(path, os.W_OK):
        raise StoreUnusable(path, "the file is read-only: make it writable (chmod u+w), or serve a copy")
    if not os.access(path.parent, os.W_OK | os.X_OK):
        raise StoreUnusable(
            path,
            f"its folder {path.parent} cannot be written (SQLite writes the -wal and -shm files beside the "
            "store): make it writable, or serve a copy elsewhere",
        )


def check_writable(db: sqlite3.Connection, path: Path) -> None:
    """The file and its folder (where SQLite writes the -wal and -shm files) can be written: a
    store that cannot be would fail every request that adds data. Checked by a write that is rolled
    back, after the permissions (check_permissions)."""
    try:
        db.execute("BEGIN IMMEDIATE")
        db.execute("CREATE TABLE write_probe (x)")
    except sqlite3.OperationalError as exc:
        raise StoreUnusable(path, f"it cannot be written (SQLite: {exc})") from None
    finally:
        if db.in_transaction:
            db.execute("ROLLBACK")


def open_checked(path: Path) -> sqlite3.Connection:
    """A connection to the store at ``path`` once it passed every check (integrity, schema, writable),
    its tables created if it is new."""
    check_permissions(path)
    db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
    try:
        check_integrity(db, path)
        check_schema(db, path)
        check_writable(db, path)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.executescript("""
            CREATE TABLE IF NOT EXISTS sessions (id TEXT PRIMARY KEY, created REAL, robot TEXT, options TEXT);
            CREATE TABLE IF NOT EXISTS configurations (
                session TEXT REFERENCES sessions(id), seq INTEGER, config TEXT, row TEXT,
                PRIMARY KEY (session, seq), UNIQUE (session, config));
            CREATE TABLE IF NOT EXISTS checkpoints (
                session TEXT PRIMARY KEY REFERENCES sessions(id), configurations INTEGER, state TEXT);
        """)
    except StoreUnusable:
        db.close()
        raise
    except sqlite3.DatabaseError as exc:  # not an SQLite file, a damaged one, or one that cannot be written
        db.close()
        text = " ".join(str(exc).split())
        raise StoreUnusable(
            path,
            f"the store is damaged (SQLite: {text}): {DAMAGED}" if "malformed" in text else f"SQLite: {text}",
        ) from None
    return db


class Store:
    """Sessions (id, creation time, robot TOML, options JSON), configurations (session, seq, config
    id, row JSON) and checkpoints (session, configurations at the checkpoint, engine state JSON)."""

    def __init__(self, path):
        path = Path(path)
        if path.is_dir():
            raise StoreUnusable(path, "it is a folder (give a file name, e.g. service.sqlite)")
        try:
            make_folders(path.parent)
        except (FileExistsError, NotADirectoryError):
            file = next((p for p in path.parents if p.exists() and not p.is_dir()), path.parent)
            raise StoreUnusable(path, f"{file} is a file, not a folder") from None
        except OSError as exc:
            raise StoreUnusable(path, f"cannot create its folder: {exc.strerror}") from None
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        except FileExistsError:
            pass
        except OSError as exc:
            raise StoreUnusable(path, f"cannot create the file: {exc.strerror}") from None
        self.path = path
        self.lock = threading.Lock()
        self.damaged: str | None = None
        """Why the store stopped taking writes: a read found it damaged while serving (None: healthy)."""
        self.db = open_checked(path)

    def read_failed(self, exc: sqlite3.DatabaseError) -> str:
        """A read that met a damaged file: no write goes into it from now on. Returns the reason."""
        self.damaged = f"the store {self.path} cannot be read (SQLite: {exc}): {DAMAGED}"
        return self.damaged

    def _writable(self):
        if self.damaged:
            raise StoreError(503, self.damaged)

    def add_session(
        self, sid: str, robot: str, options: dict, limit: int, checkpoint: dict | None = None
    ) -> None:
        """Store a new session (and its first checkpoint, in the same transaction), unless the store
        already holds ``limit`` sessions (StoreError 409)."""
        with self.lock:
            self._writable()
            self.db.execute("BEGIN IMMEDIATE")
            try:
                (n,) = self.db.execute("SELECT COUNT(*) FROM sessions").fetchone()
                if n >= limit:
                    raise StoreError(
                        409, f"limit reached: this database holds {n} sessions (at most {limit})"
                    )
                self.db.execute(
                    "INSERT INTO sessions VALUES (?, ?, ?, ?)", (sid, time.time(), robot, json.dumps(options))
                )
                if checkpoint is not None:
                    self.db.execute(
                        "INSERT INTO checkpoints VALUES (?, ?, ?)", (sid, 0, json.dumps(checkpoint))
                    )
                self.db.execute("COMMIT")
            except BaseException as exc:
                self._rollback(exc)
                raise

    def _rollback(self, exc: BaseException):
        """Roll the transaction back; a write that met a damaged file (SQLite's corrupt error, not a
        full disk or a lock) is StoreError 503 and the store takes no further write."""
        if self.db.in_transaction:
            self.db.execute("ROLLBACK")
        if type(exc) is sqlite3.DatabaseError:
            raise StoreError(503, self.read_failed(exc)) from None

    def add_configurations(self, sid: str, rows: list[dict], limit: int) -> int:
        """Append ``rows`` (each with its "config" id) in one transaction, committed before returning;
        StoreError 409 for an id already stored or beyond ``limit`` configurations. Returns the new total."""
        ids = [str(r["config"]) for r in rows]
        with self.lock:
            self._writable()
            self.db.execute("BEGIN IMMEDIATE")
            try:
                stored = {
                    c
                    for (c,) in self.db.execute(
                        "SELECT config FROM configurations WHERE session = ? AND config IN"
                        f" ({','.join('?' * len(ids))})",
                        (sid, *ids),
                    )
                }
                if stored:
                    first = next(c for c in ids if c in stored)
                    raise StoreError(
                        409, f"duplicate configuration id {first!r}: already stored in session {sid}"
                    )
                n, top = self.db.execute(
                    "SELECT COUNT(*), MAX(seq) FROM configurations WHERE session = ?", (sid,)
                ).fetchone()
                if n + len(rows) > limit:
                    raise StoreError(
                        409, f"limit reached: session {sid} holds {n} configurations (at most {limit})"
                    )
                start = 0 if top is None else top + 1
                self.db.executemany(
                    "INSERT INTO configurations VALUES (?, ?, ?, ?)",
                    [(sid, start + j, c, json.dumps(r)) for j, (c, r) in enumerate(zip(ids, rows))],
                )
                self.db.execute("COMMIT")
            except BaseException as exc:
                self._rollback(exc)
                raise
            return n + len(rows)

    def set_checkpoint(self, sid: str, configurations: int, state: dict) -> None:
        """Replace the session's checkpoint: its engine ``state`` after its first ``configurations``."""
        with self.lock:
            self._writable()
            self.db.execute(
                "INSERT OR REPLACE INTO checkpoints VALUES (?, ?, ?)",
                (sid, configurations, json.dumps(state)),
            )

    def checkpoint(self, sid: str) -> tuple[int, dict] | None:
        """(configurations, engine state) of the session's checkpoint, or None (a session stored by an
        older version). sqlite3.DatabaseError when the file cannot be read."""
        with self.lock:
            row = self.db.execute(
                "SELECT configurations, state FROM checkpoints WHERE session = ?", (sid,)
            ).fetchone()
        return None if row is None else (row[0], json.loads(row[1]))

    def sessions(self) -> list[tuple[str, str, str, int]]:
        """(id, robot TOML, options JSON, configurations stored) in creation order."""
        with self.lock:
            return self.db.execute("""
                SELECT s.id, s.robot, s.options,
                    (SELECT COUNT(*) FROM configurations c WHERE c.session = s.id)
                FROM sessions s ORDER BY s.created""").fetchall()

    def rows(self, sid: str) -> list[tuple[str, str]]:
        """(config id, row JSON) of a session in arrival order.
        sqlite3.DatabaseError when the file cannot be read."""
        with self.lock:
            return self.db.execute(
                "SELECT config, row FROM configurations WHERE session = ? ORDER BY seq", (sid,)
            ).fetchall()


def backup(source, out) -> tuple[int, int]:
    """A consistent copy of the store ``source`` (live or not: SQLite's online backup, which reads the
    WAL too) as one self-contained file ``out`` (rollback journal, mode 0600), written under a
    temporary name and renamed; returns (sessions, configurations) of the copy. StoreUnusable for a
    source that is missing, not a store, or damaged (the copy is checked too); BackupFailed when
    the copy cannot be made or written."""
    source, out = Path(source), Path(out)
    if not source.is_file():
        raise StoreUnusable(source, "no such file" if not source.exists() else "it is not a file")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    src = sqlite3.connect(str(source), isolation_level=None)
    try:
        try:
            check_integrity(src, source)
            if not check_schema(src, source):
                raise StoreUnusable(source, "it holds no table: not a store of the service")
            tmp.unlink(missing_ok=True)
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
            dst = sqlite3.connect(str(tmp), isolation_level=None)
            try:
                src.backup(dst)
                dst.execute("PRAGMA journal_mode=DELETE")  # one file, nothing in a -wal beside it
                check_integrity(dst, out)
                (n,) = dst.execute("SELECT COUNT(*) FROM sessions").fetchone()
                (m,) = dst.execute("SELECT COUNT(*) FROM configurations").fetchone()
            finally:
                dst.close()
            os.replace(tmp, out)
        except sqlite3.DatabaseError as exc:
            raise BackupFailed(f"{source}: cannot be copied (SQLite: {exc})") from None
        except OSError as exc:
            raise BackupFailed(f"{out}: cannot write the copy: {exc.strerror or exc}") from None
    finally:
        src.close()
        tmp.unlink(missing_ok=True)
    return n, m

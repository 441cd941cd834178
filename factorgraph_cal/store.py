"""The service's store: SQLite, one file, sessions and their configurations in arrival order.

The schema is the one every version of the service wrote (sessions; configurations keyed by
session and sequence number, config ids unique per session), so any database it ever wrote opens.
A new file is created with mode 0600 (owner only); SQLite gives its -wal and -shm files the same mode.
One connection, used under a lock held only for the SQL (milliseconds): sessions never wait on each
other's solves, only on each other's commits.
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
    """The per-user data directory's store (platformdirs), e.g. ~/.local/share/factorgraph-cal/service.sqlite."""
    from platformdirs import user_data_path

    return user_data_path("factorgraph-cal", appauthor=False) / "service.sqlite"


class StoreUnusable(Exception):
    """A path that cannot hold the store (a folder, a file SQLite cannot read, a place that cannot be
    written): "path: cannot be used as the service's store: why", one line."""

    def __init__(self, path, why: str):
        super().__init__(f"{path}: cannot be used as the service's store: {why}")


class Store:
    """Sessions (id, creation time, robot TOML, options JSON) and configurations (session, seq, config id, row JSON)."""

    def __init__(self, path):
        path = Path(path)
        if path.is_dir():
            raise StoreUnusable(path, "it is a folder (give a file name, e.g. service.sqlite)")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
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
        self.db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        try:
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.db.executescript("""
                CREATE TABLE IF NOT EXISTS sessions (id TEXT PRIMARY KEY, created REAL, robot TEXT, options TEXT);
                CREATE TABLE IF NOT EXISTS configurations (
                    session TEXT REFERENCES sessions(id), seq INTEGER, config TEXT, row TEXT,
                    PRIMARY KEY (session, seq), UNIQUE (session, config));
            """)
        except sqlite3.DatabaseError as exc:  # not an SQLite file, or one that cannot be written
            self.db.close()
            raise StoreUnusable(path, f"SQLite: {exc}") from None

    def add_session(self, sid: str, robot: str, options: dict, limit: int) -> None:
        """Store a new session, unless the store already holds ``limit`` sessions (StoreError 409)."""
        with self.lock:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                (n,) = self.db.execute("SELECT COUNT(*) FROM sessions").fetchone()
                if n >= limit:
                    raise StoreError(409, f"limit reached: this database holds {n} sessions (at most {limit})")
                self.db.execute("INSERT INTO sessions VALUES (?, ?, ?, ?)", (sid, time.time(), robot, json.dumps(options)))
                self.db.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise

    def add_configurations(self, sid: str, rows: list[dict], limit: int) -> int:
        """Append ``rows`` (each with its "config" id) in one transaction, committed before returning;
        StoreError 409 for an id already stored or beyond ``limit`` configurations. Returns the new total."""
        ids = [str(r["config"]) for r in rows]
        with self.lock:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                stored = {c for (c,) in self.db.execute(
                    f"SELECT config FROM configurations WHERE session = ? AND config IN ({','.join('?' * len(ids))})", (sid, *ids))}
                if stored:
                    first = next(c for c in ids if c in stored)
                    raise StoreError(409, f"duplicate configuration id {first!r}: already stored in session {sid}")
                n, top = self.db.execute("SELECT COUNT(*), MAX(seq) FROM configurations WHERE session = ?", (sid,)).fetchone()
                if n + len(rows) > limit:
                    raise StoreError(409, f"limit reached: session {sid} holds {n} configurations (at most {limit})")
                start = 0 if top is None else top + 1
                self.db.executemany("INSERT INTO configurations VALUES (?, ?, ?, ?)",
                                    [(sid, start + j, c, json.dumps(r)) for j, (c, r) in enumerate(zip(ids, rows))])
                self.db.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise
            return n + len(rows)

    def _rollback(self) -> None:
        """Undo the open transaction, if SQLite has not already (it rolls back itself on a full disk):
        the error that stopped the write is the one raised, and the next write starts clean."""
        if self.db.in_transaction:
            self.db.execute("ROLLBACK")

    def sessions(self) -> list[tuple[str, str, str, int]]:
        """(id, robot TOML, options JSON, configurations stored) in creation order."""
        with self.lock:
            return self.db.execute("""
                SELECT s.id, s.robot, s.options, (SELECT COUNT(*) FROM configurations c WHERE c.session = s.id)
                FROM sessions s ORDER BY s.created""").fetchall()

    def rows(self, sid: str) -> list[tuple[str, str]]:
        """(config id, row JSON) of a session in arrival order."""
        with self.lock:
            return self.db.execute("SELECT config, row FROM configurations WHERE session = ? ORDER BY seq", (sid,)).fetchall()

"""The calibration service: an HTTP JSON API (FastAPI) over incremental sessions, stored in SQLite.

Every accepted configuration is committed to the store before the reply; a restarted service
rebuilds each session by replaying its configurations in their original order. Requests are
validated in full before anything is stored, so a bad request leaves the store unchanged.
"""
from __future__ import annotations

import json
import sqlite3
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pandas as pd
from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException

from .incremental import IncrementalCalibration
from .io import InputError, measurements_from_frame, robot_from_toml
from .solve import ProblemError

MAX_BODY = 4 * 1024 * 1024  # bytes


class NewSession(BaseModel):
    robot: str = Field(description="The robot file (TOML text, the README's format)")
    method: str = Field("odr", description="wls, odr or chi2")
    self_calibration: bool = Field(False, description="cable lengths only (§3.2.2)")
    robust: str = Field("welsch", description="welsch, huber, cauchy, tukey, gemanmcclure or none")
    estimate: list[str] = Field(["anchors", "offsets"], description="anchors, offsets and optionally attachments")


class Configurations(BaseModel):
    configurations: list[dict[str, Any]] = Field(description="rows with the measurements CSV's columns as keys")


class Store:
    """SQLite: sessions and their configurations, in arrival order."""

    def __init__(self, path):
        self.db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.executescript("""
            CREATE TABLE IF NOT EXISTS sessions (id TEXT PRIMARY KEY, created REAL, robot TEXT, options TEXT);
            CREATE TABLE IF NOT EXISTS configurations (
                session TEXT REFERENCES sessions(id), seq INTEGER, config TEXT, row TEXT,
                PRIMARY KEY (session, seq), UNIQUE (session, config));
        """)

    def add_session(self, sid: str, robot: str, options: dict):
        self.db.execute("INSERT INTO sessions VALUES (?, ?, ?, ?)", (sid, time.time(), robot, json.dumps(options)))

    def add_configurations(self, sid: str, start: int, rows: list[dict]):
        """All rows in one transaction, committed before returning."""
        with self.db:
            self.db.execute("BEGIN IMMEDIATE")
            self.db.executemany("INSERT INTO configurations VALUES (?, ?, ?, ?)",
                                [(sid, start + j, str(r["config"]), json.dumps(r)) for j, r in enumerate(rows)])

    def sessions(self):
        return self.db.execute("SELECT id, robot, options FROM sessions ORDER BY created").fetchall()

    def rows(self, sid: str) -> list[dict]:
        return [json.loads(r) for (r,) in self.db.execute("SELECT row FROM configurations WHERE session = ? ORDER BY seq", (sid,))]

    def count(self, sid: str) -> int:
        return self.db.execute("SELECT COUNT(*) FROM configurations WHERE session = ?", (sid,)).fetchone()[0]


class Session:
    """A live session: its options, the engine and the rows it was given."""

    def __init__(self, sid: str, robot_text: str, options: dict):
        self.id, self.robot_text, self.options = sid, robot_text, options
        self.robot = robot_from_toml(robot_text, "robot")
        self.engine = IncrementalCalibration(self.robot, method=options["method"], self_calibration=options["self_calibration"],
                                             robust=options["robust"], estimate=tuple(options["estimate"]))
        self.rows: list[dict] = []

    def parse(self, rows: list[dict], where: str = "request"):
        """Validated Measurements for ``rows`` (InputError naming row and column otherwise)."""
        if not rows:
            raise InputError(where, "configurations", "no configurations given")
        columns = list(dict.fromkeys(k for r in rows for k in r))
        cells = [{c: _cell(r.get(c)) for c in columns} for r in rows]
        return measurements_from_frame(pd.DataFrame(cells, columns=columns, dtype=str), self.robot.m, where, lines=False)

    def add(self, rows: list[dict], meas):
        self.engine.add(meas)
        self.rows.extend(rows)


def _cell(value) -> str:
    return "" if value is None else str(value)


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


class BodyLimit:
    """Refuse bodies over ``limit`` bytes (declared or streamed) with 413, before any handler runs."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and int(declared) > self.limit:
            return await _error(413, f"request body larger than {self.limit} bytes")(scope, receive, send)
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.limit:
                raise HTTPException(413, f"request body larger than {self.limit} bytes")
            return message

        return await self.app(scope, counted, send)


def create_app(db_path, max_body: int = MAX_BODY) -> FastAPI:
    """The service over the SQLite file ``db_path``; sessions found there are rebuilt by replay."""
    app = FastAPI(title="factorgraph-cal", version="0.1.0",
                  description="Incremental calibration of cable-driven parallel robots (iSAM2), one session per robot.")
    store = Store(db_path)
    lock = threading.Lock()
    sessions: dict[str, Session] = {}
    for sid, robot, options in store.sessions():
        s = Session(sid, robot, json.loads(options))
        rows = store.rows(sid)
        if rows:
            s.add(rows, s.parse(rows, f"stored session {sid}"))
        sessions[sid] = s

    @app.exception_handler(RequestValidationError)
    async def bad_request(_, exc: RequestValidationError):
        first = exc.errors()[0]
        if first.get("type") == "json_invalid":
            return _error(400, f"malformed JSON: {first.get('ctx', {}).get('error', first.get('msg'))}")
        if tuple(first.get("loc", ())) == ("body",):
            return _error(400, "malformed JSON: the body must be a JSON object")
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        return _error(400, f"{where}: {first.get('msg')}" if where else first.get("msg"))

    @app.exception_handler(HTTPException)
    async def http_error(_, exc: HTTPException):
        return _error(exc.status_code, str(exc.detail))

    def session(sid: str) -> Session:
        if sid not in sessions:
            raise HTTPException(404, f"unknown session {sid!r}")
        return sessions[sid]

    @app.post("/sessions", status_code=201, summary="Create a calibration session")
    def create(body: NewSession):
        options = body.model_dump(exclude={"robot"})
        sid = uuid.uuid4().hex[:12]
        try:
            s = Session(sid, body.robot, options)
        except (InputError, ProblemError) as exc:
            raise HTTPException(400, str(exc)) from None
        with lock:
            store.add_session(sid, body.robot, options)
            sessions[sid] = s
        return {"id": sid}

    @app.get("/sessions", summary="List the sessions")
    def list_sessions():
        return [{"id": s.id, "robot": s.robot.name, "method": s.options["method"], "self_calibration": s.options["self_calibration"],
                 "configurations": len(s.rows)} for s in sessions.values()]

    @app.post("/sessions/{sid}/configurations", summary="Add configurations (stored before the reply)")
    def add(sid: str, body: Configurations):
        s = session(sid)
        with lock:
            try:
                meas = s.parse(body.configurations)
            except InputError as exc:
                raise HTTPException(400, str(exc)) from None
            known = {r["config"] for r in s.rows}
            dup = [str(c) for c in meas.ids if c in known]
            if dup:
                raise HTTPException(409, f"duplicate configuration id {dup[0]!r}: already in session {sid}")
            rows = [{**r, "config": c} for r, c in zip(body.configurations, meas.ids)]
            store.add_configurations(sid, len(s.rows), rows)
            s.add(rows, meas)
            return {"accepted": len(rows), "total": len(s.rows)}

    @app.get("/sessions/{sid}/estimate", summary="Parameters, certainty and outliers now")
    def estimate(sid: str):
        s = session(sid)
        with lock:
            s.engine.refine()
            return s.engine.to_json(covariance=True)

    @app.get("/sessions/{sid}/history", summary="σ of every parameter after each configuration")
    def history(sid: str):
        s = session(sid)
        with lock:
            return s.engine.history_json()

    @app.get("/sessions/{sid}/report", response_class=HTMLResponse, summary="The batch report of the session's data")
    def report(sid: str):
        s = session(sid)
        with lock:
            if not s.engine.estimate().identifiable:
                raise HTTPException(409, "not identifiable yet: free " + ", ".join(s.engine.estimate().free))
            return HTMLResponse(session_report(s))

    return app


def session_report(s: Session) -> str:
    """The batch report (calibrate on the session's data) with the σ-history figure."""
    from .report import figure_sigma_history, write_report
    from .results import write_results
    from .solve import calibrate

    meas = s.engine.measurements
    result = calibrate(s.robot, meas, method=s.options["method"], self_calibration=s.options["self_calibration"],
                       robust=s.options["robust"], estimate=tuple(s.options["estimate"]))
    with tempfile.TemporaryDirectory() as d:
        write_results(result, d, meas)
        html, _ = write_report(d, extra_figures=[figure_sigma_history(s.engine.history_json())])
        return Path(html).read_text()


def serve(host: str, port: int, db: str):
    import uvicorn

    app = BodyLimit(create_app(db), MAX_BODY)
    uvicorn.run(app, host=host, port=port, log_level="warning")

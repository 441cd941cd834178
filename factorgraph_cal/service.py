"""The calibration service: an HTTP JSON API (FastAPI) over incremental sessions, stored in SQLite.

Integrity: a configuration is validated in full at the door (rows.measurements_from_rows: format,
printable id, physical bounds), then committed to the store, then given to the engine, which never
fails on it (a numerical failure is the session's ``state`` and ``warnings``). So every stored
configuration is accepted and every accepted one is stored; a refused one is a 4xx saying why.

Restart: the service listens at once; each session is rebuilt from its stored configurations with
one batch solve (IncrementalCalibration.load), by a background thread or by the first request that
needs it, whichever comes first. A request that waits longer than LOCK_WAIT for its session gets 503
with Retry-After. A session whose replay meets a problem (its robot or a row unreadable) is served
degraded and says so.

Concurrency: one lock per session (work on one never blocks another); the store's lock is held
only for the SQL. Security: loopback by default; a bearer token (compared in constant time) and a
Host check in front of every request (Guard).
"""
from __future__ import annotations

import hmac
import json
import logging
import os
import tempfile
import threading
import time
import tomllib
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Query
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException

from .limits import MAX_BODY, MAX_CABLES, MAX_CONFIG_ID, MAX_CONFIGURATIONS, MAX_NEXT, MAX_SESSIONS
from .session_json import estimate_json, history_json
from .store import Store, StoreError

# The engine (gtsam, numpy, pandas) is imported where it is first used, so that a restarted service
# listens before any session is rebuilt.

LOCK_WAIT = 30.0  # s a request waits for its session (rebuilding, or busy) before 503
RETRY_AFTER = 2  # s, the Retry-After of a 503
REBUILDING = "rebuilding"
ENGINE_SLOTS = max(1, os.cpu_count() or 1)
"""Engine computations (updates, rebuilds, refines, reports) running at once, across sessions. The
interpreter runs one thread at a time: 32 solves time-sliced together each take 32 times longer,
whereas queued (FIFO) each waits only for those before it. Reads of a cached estimate, lists and
refusals never wait for a slot."""

log = logging.getLogger("factorgraph_cal.service")


class NewSession(BaseModel):
    robot: str = Field(description="The robot file (TOML text, the README's format)")
    method: str = Field("odr", description="wls, odr or chi2")
    self_calibration: bool = Field(False, description="cable lengths only (§3.2.2)")
    robust: str = Field("welsch", description="welsch, huber, cauchy, tukey, gemanmcclure or none")
    estimate: list[str] = Field(["anchors", "offsets"], description="anchors, offsets and optionally attachments, pulleys (the radii), stiffness (EA), targets")
    target_sigma: float | None = Field(None, gt=0, description="m: the estimate says done once every estimated parameter's σ is at or below it")


class Configurations(BaseModel):
    configurations: list[dict[str, Any]] = Field(
        description=f"rows with the measurements CSV's columns as keys (config: a printable id of at most {MAX_CONFIG_ID} characters)")


class Error(BaseModel):
    error: str = Field(description="what was wrong, naming the row and column of a refused configuration")


class Created(BaseModel):
    id: str = Field(description="the new session's id")


class SessionInfo(BaseModel):
    id: str
    robot: str | None = Field(description="the robot's name (None when its stored file cannot be read)")
    method: str | None
    self_calibration: bool | None
    configurations: int = Field(description="configurations stored")
    state: str = Field(description="rebuilding, collecting, tracking or degraded")


class Accepted(BaseModel):
    accepted: int = Field(description="configurations of this request, stored and given to the engine")
    total: int = Field(description="configurations of the session")
    state: str = Field(description="collecting (not identifiable yet), tracking or degraded")


class EstimateDoc(BaseModel):
    model_config = ConfigDict(extra="allow")
    configurations: int
    identifiable: bool
    free: list[str] = Field(description="parameters the data do not determine yet")
    cables: list[dict[str, Any]] | None = Field(description="per cable: anchor, offset, attachment and their σ (as in results.json)")
    outliers: list[str]
    state: str = Field(description="collecting, tracking or degraded")
    warnings: list[str] = Field(description="numerical failures met, problems of a replay, and parameters the data determine worse than their prior")
    covariance: dict[str, Any] | None = Field(description="{names, matrix}: the joint covariance of the parameters")
    target_sigma: float | None = Field(None, description="the session's target σ (m), or None")
    done: bool = Field(False, description="every estimated parameter's σ is at or below target_sigma")


class NextPose(BaseModel):
    position: list[float] = Field(description="x, y, z (m), base frame")
    quaternion: list[float] = Field(description="qw, qx, qy, qz")
    rho: list[float] = Field(description="cable lengths to command with the current estimate (m)")
    sigma: list[float | None] = Field(description="σ of every parameter predicted after this pose and those before it (None: undetermined)")
    max_sigma: float | None = Field(description="the largest of them")


class NextDoc(BaseModel):
    names: list[str]
    done: bool = Field(description="the target σ is reached now")
    target_sigma: float | None
    reached_after: int | None = Field(description="how many of the poses are predicted to reach the target (None: not within them)")
    current_sigma: list[float | None]
    poses: list[NextPose] = Field(description="best first")


class History(BaseModel):
    names: list[str]
    history: list[dict[str, Any]]


def _error(status: int, message: str, headers: dict | None = None) -> JSONResponse:
    # A message may quote user text: lone surrogates are escaped so that the reply is always UTF-8.
    text = message.encode("utf-8", "backslashreplace").decode("utf-8")
    return JSONResponse({"error": text}, status_code=status, headers=headers)


def _unavailable(message: str) -> HTTPException:
    return HTTPException(503, message, headers={"Retry-After": str(RETRY_AFTER)})


class Session:
    """A session: its options, and once built, its robot and engine. ``lock`` guards the engine."""

    def __init__(self, sid: str, robot_text: str, options: dict, stored: int):
        self.id, self.robot_text, self.options, self.stored = sid, robot_text, options, stored
        self.lock = threading.Lock()
        self.built = False
        self.robot = None
        self.engine = None  # IncrementalCalibration once built
        self.problems: list[str] = []  # why the session is degraded (replay)
        self.version = 0  # data changes; the cached estimate is of _cached[0]
        self._cached: tuple[int, dict] | None = None
        try:
            self.name = str(tomllib.loads(robot_text).get("name", "robot"))
        except (tomllib.TOMLDecodeError, TypeError):
            self.name = None

    def new_engine(self):
        from .incremental import IncrementalCalibration
        from .io import InputError, robot_from_toml

        self.robot = robot_from_toml(self.robot_text, "robot")
        if self.robot.m > MAX_CABLES:
            raise InputError("robot", "cables", f"{self.robot.m} cables (at most {MAX_CABLES})")
        o = self.options
        self.engine = IncrementalCalibration(self.robot, method=o["method"], self_calibration=o["self_calibration"],
                                             robust=o["robust"], estimate=tuple(o["estimate"]), target_sigma=o.get("target_sigma"))

    def build(self, store: Store):
        """Rebuild from the store with one batch solve. Nothing here may fail: a stored robot or row
        this version cannot read leaves the session degraded, saying so, and the process serving."""
        from .session_data import stack_measurements
        from .rows import measurements_from_rows

        self.built, self.problems, self._cached = True, [], None
        try:
            self.new_engine()
        except Exception as exc:  # e.g. a robot file or options an older version accepted
            self.engine = None
            self.problems.append(f"stored robot cannot be used: {exc}")
            return
        rows = store.rows(self.id)
        self.stored = len(rows)
        if not rows:
            return
        where = f"stored session {self.id}"
        try:
            meas = measurements_from_rows([json.loads(text) for _, text in rows], self.robot, where)
        except Exception:  # row by row (requests may have had different columns): keep those this version reads
            good = []
            for c, text in rows:
                try:
                    good.append(measurements_from_rows([json.loads(text)], self.robot, where))
                except Exception as exc:
                    self.problems.append(f"stored configuration {c!r} left out: {exc}")
            meas = stack_measurements(good) if good else None
        try:
            if meas is not None:
                self.engine.load(meas)
        except Exception as exc:  # the engine contains numerical failures; this is the last net
            log.exception("replay of session %s", self.id)
            self.problems.append(f"replay failed: {type(exc).__name__}: {exc}")
            self.new_engine()

    @property
    def state(self) -> str:
        if not self.built:
            return REBUILDING
        from .session_lifecycle import DEGRADED

        return DEGRADED if self.engine is None or self.problems else self.engine.state

    def fresh(self) -> bool:
        """The cached estimate is of the data now."""
        return self._cached is not None and self._cached[0] == self.version

    def estimate(self) -> dict:
        """The refined estimate, computed once per data change."""
        from .session_lifecycle import DEGRADED

        if self.fresh():
            return self._cached[1]
        if self.engine is None:
            doc = {"configurations": self.stored, "identifiable": False, "free": [], "cables": None, "outliers": [],
                   "state": DEGRADED, "warnings": list(self.problems), "covariance": None}
        else:
            self.engine.refine()
            doc = estimate_json(self.engine, covariance=True)
            doc["warnings"] = self.problems + doc["warnings"]
            if self.problems and doc["state"] != DEGRADED:
                doc["state"] = DEGRADED
        self._cached = (self.version, doc)
        return doc


class BodyLimit:
    """Refuse bodies over ``limit`` bytes (declared or streamed) with 413, before any handler runs."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.limit):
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


class Guard:
    """In front of every request: the Host header must name this service (against DNS rebinding),
    400 otherwise; with a token, ``Authorization: Bearer <token>`` is required (constant-time
    comparison), 401 otherwise."""

    def __init__(self, app, allowed_hosts, token: str | None = None):
        self.app, self.allowed = app, {h.lower() for h in allowed_hosts}
        self.expected = f"Bearer {token}".encode() if token else None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        host = _host_name(headers.get(b"host", b"").decode("latin-1"))
        if host not in self.allowed:
            return await _error(400, f"Host header {host!r} is not a name of this service (serve --allowed-host NAME adds one)")(
                scope, receive, send)
        if self.expected is not None and not hmac.compare_digest(headers.get(b"authorization", b""), self.expected):
            return await _error(401, "missing or wrong token: send 'Authorization: Bearer <token>'",
                                {"WWW-Authenticate": "Bearer"})(scope, receive, send)
        return await self.app(scope, receive, send)


def _host_name(host: str) -> str:
    """The name of a Host header without its port ('[::1]:80' → '::1')."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")


def is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def allowed_hosts(host: str, extra=()) -> set[str]:
    """Host header names the service answers to when bound to ``host``: the address itself, the
    loopback names when it is a loopback or wildcard address (and this machine's names for a
    wildcard), and ``extra`` (--allowed-host)."""
    import socket

    names = {host.lower(), *(e.lower() for e in extra)}
    if is_loopback(host) or host in ("0.0.0.0", "::", ""):
        names.update(LOOPBACK_NAMES)
    if host in ("0.0.0.0", "::", ""):
        names.update({socket.gethostname().lower(), socket.getfqdn().lower()})
    return names


ERRORS = {
    400: "bad request: the reason names the row and column of a refused configuration (nothing of the request is stored), "
         "or the Host header is not a name of this service",
    401: "a token is required (the service runs with one): send 'Authorization: Bearer <token>'",
    404: "unknown session",
    409: "a configuration id already stored (a client retrying after a lost reply may treat it as success), "
         "a limit reached, a session that cannot take data, or a report of a session not yet identifiable",
    413: f"request body larger than {MAX_BODY} bytes",
    503: "the session is being rebuilt after a restart (or busy): retry after the Retry-After seconds",
}


def create_app(db_path, max_body: int = MAX_BODY, token: str | None = None, rebuild: bool = True) -> FastAPI:
    """The service over the SQLite file ``db_path``; stored sessions are rebuilt in the background
    (``rebuild``) or on first use, each with one batch solve."""
    app = FastAPI(title="factorgraph-cal", version="0.2.0",
                  description="Incremental calibration of cable-driven parallel robots (iSAM2), one session per robot. "
                              "Limits: " f"{MAX_SESSIONS} sessions per database, {MAX_CONFIGURATIONS} configurations per "
                              f"session, {MAX_CABLES} cables per robot, config ids of at most {MAX_CONFIG_ID} printable "
                              f"characters, bodies of at most {max_body} bytes.")
    store = Store(db_path)
    registry_lock = threading.Lock()
    engine_slots = threading.BoundedSemaphore(ENGINE_SLOTS)
    sessions: dict[str, Session] = {}
    for sid, robot, options, n in store.sessions():
        try:
            opts = json.loads(options)
        except ValueError:
            opts = {}
        sessions[sid] = Session(sid, robot, opts, n)
    app.state.store, app.state.sessions = store, sessions

    def rebuild_all():
        for s in list(sessions.values()):
            with s.lock:
                if not s.built:
                    with engine_slots:
                        s.build(store)

    def start_rebuild():
        """Rebuild every stored session in a background thread (the first request to one rebuilds it at once)."""
        if sessions:
            threading.Thread(target=rebuild_all, name="rebuild", daemon=True).start()

    app.state.start_rebuild = start_rebuild
    if rebuild:
        start_rebuild()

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
    async def http_error(request, exc: HTTPException):
        headers = getattr(exc, "headers", None)
        if exc.status_code == 405:  # every method of the path (Starlette names only the first route's)
            methods = sorted({m for r in app.routes if getattr(r, "methods", None) and r.path_regex.match(request.url.path)
                              for m in r.methods})
            headers = {**(headers or {}), "Allow": ", ".join(methods)}
        return _error(exc.status_code, str(exc.detail), headers)

    def find(sid: str) -> Session:
        with registry_lock:
            s = sessions.get(sid)
        if s is None:
            raise HTTPException(404, f"unknown session {sid!r}")
        return s

    @contextmanager
    def use(sid: str):
        """The session, locked and built (rebuilt here on first use after a restart)."""
        s = find(sid)
        if not s.lock.acquire(timeout=LOCK_WAIT):
            raise _unavailable(f"session {sid} is {'being rebuilt' if not s.built else 'busy'}: retry later")
        try:
            if not s.built:
                with engine_slots:
                    s.build(store)
            yield s
        finally:
            s.lock.release()

    responses = {k: {"model": Error, "description": v} for k, v in ERRORS.items()}

    def declared(*codes):
        return {k: responses[k] for k in (400, 401, *codes)}

    @app.post("/sessions", status_code=201, response_model=Created, responses=declared(409, 413),
              summary="Create a calibration session")
    def create(body: NewSession):
        from .io import InputError
        from .solve import ProblemError

        options = body.model_dump(exclude={"robot"})
        sid = uuid.uuid4().hex[:12]
        s = Session(sid, body.robot, options, 0)
        try:
            body.robot.encode("utf-8")
            s.new_engine()
        except UnicodeEncodeError:
            raise HTTPException(400, "robot: not valid Unicode text (a lone surrogate)") from None
        except (InputError, ProblemError) as exc:
            raise HTTPException(400, str(exc)) from None
        s.built = True
        try:
            store.add_session(sid, body.robot, options, MAX_SESSIONS)
        except StoreError as exc:
            raise HTTPException(exc.status, str(exc)) from None
        with registry_lock:
            sessions[sid] = s
        return {"id": sid}

    @app.get("/sessions", response_model=list[SessionInfo], responses=declared(), summary="List the sessions")
    def list_sessions():
        with registry_lock:
            listed = list(sessions.values())
        return [{"id": s.id, "robot": s.name, "method": s.options.get("method"), "self_calibration": s.options.get("self_calibration"),
                 "configurations": s.stored, "state": s.state} for s in listed]

    @app.post("/sessions/{sid}/configurations", response_model=Accepted, responses=declared(404, 409, 413, 503),
              summary="Add configurations (validated in full, stored before the reply)")
    def add(sid: str, body: Configurations):
        from .io import InputError
        from .rows import measurements_from_rows

        with use(sid) as s:
            if s.engine is None:
                raise HTTPException(409, f"session {sid} cannot take configurations: " + "; ".join(s.problems))
            try:
                meas = measurements_from_rows(body.configurations, s.robot)
            except InputError as exc:
                raise HTTPException(400, str(exc)) from None
            rows = [{**r, "config": c} for r, c in zip(body.configurations, meas.ids)]
            try:
                s.stored = store.add_configurations(sid, rows, MAX_CONFIGURATIONS)
            except StoreError as exc:
                raise HTTPException(exc.status, str(exc)) from None
            s.version += 1
            try:
                with engine_slots:
                    s.engine.add(meas)
            except Exception as exc:  # stored, so accepted: the session is rebuilt from the store on next use
                log.exception("session %s: engine failed on stored configurations", sid)
                s.built = False
                return {"accepted": len(rows), "total": s.stored, "state": REBUILDING}
            return {"accepted": len(rows), "total": s.stored, "state": s.state}

    @app.get("/sessions/{sid}/estimate", response_model=EstimateDoc, responses=declared(404, 503),
             summary="Parameters, certainty, outliers and state now (cached until new data arrive)")
    def estimate(sid: str):
        with use(sid) as s:
            if not s.fresh():
                with engine_slots:
                    return s.estimate()
            return s.estimate()

    @app.get("/sessions/{sid}/next", response_model=NextDoc, responses=declared(404, 409, 503),
             summary="The feasible poses that most reduce the current uncertainty, with the cable lengths to command")
    def next_poses(sid: str, count: int = Query(1, ge=1, le=MAX_NEXT, description=f"poses to propose (1 to {MAX_NEXT})")):
        from .design import DesignError

        with use(sid) as s:
            if s.engine is None:
                raise HTTPException(409, f"session {sid} has no engine: " + "; ".join(s.problems))
            try:
                with engine_slots:
                    return s.engine.next_best(count).to_json()
            except DesignError as exc:
                raise HTTPException(409, str(exc)) from None

    @app.get("/sessions/{sid}/history", response_model=History, responses=declared(404, 503),
             summary="σ of every parameter after each configuration (since the last rebuild)")
    def history(sid: str):
        with use(sid) as s:
            if s.engine is None:
                return {"names": [], "history": []}
            return history_json(s.engine)

    @app.get("/sessions/{sid}/report", response_class=HTMLResponse, responses=declared(404, 409, 503),
             summary="The batch report of the session's data")
    def report(sid: str):
        with use(sid) as s:
            if s.engine is None or not s.engine.estimate().identifiable:
                free = s.engine.estimate().free if s.engine is not None else []
                raise HTTPException(409, "not identifiable yet: free " + ", ".join(free) if free else
                                    f"no estimate yet (state {s.state})")
            meas, hist, robot, options = s.engine.measurements, history_json(s.engine), s.robot, dict(s.options)
        try:
            with engine_slots:
                return HTMLResponse(session_report(robot, options, meas, hist))
        except Exception as exc:  # the batch solve of these data failed: say so, the session is unaffected
            log.exception("report of session %s", sid)
            raise HTTPException(409, f"the batch solve of the session's data failed: {exc}") from None

    def openapi():
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            error = {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
            for path in doc["paths"].values():
                for operation in path.values():
                    operation["responses"].pop("422", None)
                    for status, response in operation["responses"].items():
                        if status[0] in "45":
                            response["content"] = error
                            if status == "503":
                                response["headers"] = {"Retry-After": {"description": "seconds", "schema": {"type": "integer"}}}
                            if status == "401" and token:
                                response["headers"] = {"WWW-Authenticate": {"schema": {"type": "string"}}}
            for name in ("HTTPValidationError", "ValidationError"):
                doc.get("components", {}).get("schemas", {}).pop(name, None)
            if token:
                doc.setdefault("components", {})["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                doc["security"] = [{"bearer": []}]
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi
    return app


def session_report(robot, options: dict, meas, history: dict) -> str:
    """The batch report (calibrate on the session's data) with the σ-history figure."""
    from .report import figure_sigma_history, write_report
    from .results import write_results
    from .solve import calibrate

    result = calibrate(robot, meas, method=options["method"], self_calibration=options["self_calibration"],
                       robust=options["robust"], estimate=tuple(options["estimate"]))
    with tempfile.TemporaryDirectory() as d:
        write_results(result, d, meas)
        html, _ = write_report(d, extra_figures=[figure_sigma_history(history)])
        return Path(html).read_text()


def application(app: FastAPI, host: str = "127.0.0.1", token: str | None = None, extra_hosts=(), max_body: int = MAX_BODY):
    """The ASGI application as served: Guard (Host, token) → BodyLimit → ``app``."""
    return Guard(BodyLimit(app, max_body), allowed_hosts(host, extra_hosts), token)


class CannotListen(Exception):
    """serve could not bind its address (the port taken, or the address not this machine's)."""


def serve(host: str, port: int, db: str, token: str | None = None, extra_hosts=(), banner=None):
    """Serve until stopped. Stored sessions are rebuilt in the background once the socket listens
    (a rebuild holds the interpreter: started earlier, it would delay listening). The socket is bound
    here and handed to uvicorn, so ``port`` 0 takes a free port with no window in which another
    process could take it; ``banner(port)`` (the port bound) is printed once the store opened and
    the socket listens (an unusable store raises store.StoreUnusable before, an address that cannot
    be bound CannotListen)."""
    import socket

    import uvicorn

    app = create_app(db, MAX_BODY, token, rebuild=False)
    try:
        sock = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
    except OSError as exc:
        raise CannotListen(f"cannot listen on {host} port {port}: {os.strerror(exc.errno) if exc.errno else exc}") from None
    if banner:
        print(banner(sock.getsockname()[1]), flush=True)
    server = uvicorn.Server(uvicorn.Config(application(app, host, token, extra_hosts), host=host, port=port, log_level="warning"))

    def when_listening():
        while not server.started and not server.should_exit:
            time.sleep(0.01)
        if server.started:
            app.state.start_rebuild()

    threading.Thread(target=when_listening, name="rebuild-start", daemon=True).start()
    server.run(sockets=[sock])

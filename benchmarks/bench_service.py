"""The service as users run it (`factorgraph-cal serve` in its own process, an HTTP client on 127.0.0.1):
restart to listening with a full store against an empty store, the first estimate after a restart, POST
latency against the same update in process, and GET estimate.

    python benchmarks/bench_service.py [--repeats 5] [--stored 2000] [--smoke]

Simulated ReelAx8 data (odr, default robust screening). Restart: a store written as the service writes
it, holding --stored configurations in 10 sessions, and an empty store, the two starts alternated; from
starting the process to its first answer (GET /sessions), and to the first estimate of a stored session
(its rebuild). POST: clients each on their own new session, one configuration per POST; the baseline is
`IncrementalCalibration.add` of the same configurations in this process. GET estimate: the first after
new data (refine) and the median of 5 with nothing new.
"""

from __future__ import annotations

import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import tomli_w

from factorgraph_cal.files.io import load_robot, measurements_to_frame, robot_to_dict
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.service.store import Store
from factorgraph_cal.session.incremental import IncrementalCalibration
from results import section, smoke_parser, table

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = {"method": "odr", "self_calibration": False, "robust": "welsch", "estimate": ["anchors", "offsets"]}
LISTEN = (1.2, 1.5)
"""Target: restart to listening with the store at most 1.2× the empty store's and under 1.5 s."""


def dataset(n, seed=5):
    """(robot TOML, rows as the service receives them, the Measurements, the nominal robot)."""
    robot = replace(load_robot(ROOT / "data" / "reelax8.toml"), platform_mass=None)
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=seed)
    frame = measurements_to_frame(data.measurements)
    rows = [
        {k: f"{v:.15g}" if isinstance(v, float) else str(v) for k, v in r.items()}
        for r in frame.to_dict(orient="records")
    ]
    return tomli_w.dumps(robot_to_dict(data.nominal_robot)), rows, data.measurements, data.nominal_robot


class Service:
    """A `serve` process of this checkout on a free port."""

    def __init__(self, db):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.db, self.url = db, f"http://127.0.0.1:{self.port}"

    def start(self) -> float:
        """Start; the seconds until the first answer."""
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "factorgraph_cal.cli",
                "serve",
                "--port",
                str(self.port),
                "--db",
                str(self.db),
            ],
            cwd=ROOT,
            env=dict(os.environ, PYTHONPATH=str(ROOT)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        while self.proc.poll() is None and time.perf_counter() - self.t0 < 300:
            try:
                if httpx.get(self.url + "/sessions", timeout=0.5).status_code == 200:
                    return time.perf_counter() - self.t0
            except httpx.HTTPError:
                time.sleep(0.01)
        raise RuntimeError("the service did not start")

    def stop(self):
        self.proc.terminate()
        self.proc.wait(30)


def stored(path, robot, rows, sessions=10):
    store = Store(path)
    per = len(rows) // sessions
    for k in range(sessions):
        store.add_session(f"s{k}", robot, OPTIONS, 1000)
        store.add_configurations(
            f"s{k}", [{**r, "config": f"s{k}-{r['config']}"} for r in rows[per * k : per * (k + 1)]], 100_000
        )
    store.db.close()


def restart(robot, rows, repeats, base: Path):
    stored(base / "full.sqlite", robot, rows)
    full, empty, first = [], [], []
    for k in range(repeats):
        s = Service(base / "full.sqlite")
        full.append(s.start())
        sid = httpx.get(s.url + "/sessions", timeout=60).json()[0]["id"]
        assert httpx.get(f"{s.url}/sessions/{sid}/estimate", timeout=300).status_code == 200
        first.append(time.perf_counter() - s.t0)
        s.stop()
        s = Service(base / f"empty{k}.sqlite")
        empty.append(s.start())
        s.stop()
    return statistics.median(full), statistics.median(empty), statistics.median(first)


def post_latency(s: Service, robot, rows, clients, n):
    latencies = []

    def client():
        with httpx.Client(base_url=s.url, timeout=300) as c:
            sid = c.post("/sessions", json={"robot": robot, **OPTIONS}).json()["id"]
            for row in rows[:n]:
                t = time.perf_counter()
                assert (
                    c.post(f"/sessions/{sid}/configurations", json={"configurations": [row]}).status_code
                    == 200
                )
                latencies.append(time.perf_counter() - t)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return np.percentile(latencies, 50), np.percentile(latencies, 95)


def in_process(nominal, meas, n):
    session, times = IncrementalCalibration(nominal, method="odr"), []
    for k in range(n):
        t = time.perf_counter()
        session.add(meas.subset([k]))
        times.append(time.perf_counter() - t)
    return np.percentile(times, 50), np.percentile(times, 95)


def estimates(s: Service, robot, rows, sizes):
    out = []
    with httpx.Client(base_url=s.url, timeout=600) as c:
        sid, done = c.post("/sessions", json={"robot": robot, **OPTIONS}).json()["id"], 0
        for n in sizes:
            while done < n:
                step = min(100, n - done)
                assert (
                    c.post(
                        f"/sessions/{sid}/configurations", json={"configurations": rows[done : done + step]}
                    ).status_code
                    == 200
                )
                done += step
            times = []
            for _ in range(6):
                t = time.perf_counter()
                assert c.get(f"/sessions/{sid}/estimate").status_code == 200
                times.append(time.perf_counter() - t)
            out.append([n, f"{times[0]:.3f} s", f"{statistics.median(times[1:]) * 1e3:.1f} ms"])
    return out


def main(argv=None) -> str:
    ap = smoke_parser(__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--stored", type=int, default=2000)
    ap.add_argument("--posts", type=int, default=40, help="POSTs per client")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--estimate-sizes", type=int, nargs="+", default=[40, 500])
    args = ap.parse_args(argv)
    if args.smoke:
        args.repeats, args.stored, args.posts, args.clients, args.estimate_sizes = 1, 20, 3, [1], [10]
    robot, rows, meas, nominal = dataset(max(args.stored, *args.estimate_sizes))
    base = Path(tempfile.mkdtemp(prefix="bench-service-"))
    try:
        full, empty, first = restart(robot, rows[: args.stored], args.repeats, base)
        i50, i95 = in_process(nominal, meas, args.posts)
        post = [
            [
                "in process: `IncrementalCalibration.add` (baseline)",
                f"{i50 * 1e3:.0f} ms",
                f"{i95 * 1e3:.0f} ms",
            ]
        ]
        service = Service(base / "sessions.sqlite")
        service.start()
        try:
            for clients in args.clients:
                p50, p95 = post_latency(service, robot, rows, clients, args.posts)
                post.append(
                    [
                        f"{clients} client{'s' * (clients > 1)}, each on its own session",
                        f"{p50 * 1e3:.0f} ms",
                        f"{p95 * 1e3:.0f} ms",
                    ]
                )
            gets = estimates(service, robot, rows, args.estimate_sizes)
        finally:
            service.stop()
    finally:
        shutil.rmtree(base, ignore_errors=True)
    met = "met" if full / empty <= LISTEN[0] and full < LISTEN[1] else "NOT met"
    body = f"""
Restart to listening, median of {args.repeats} alternated starts: {args.stored} configurations stored (10 sessions) {full:.2f} s, empty
store {empty:.2f} s: **{full / empty:.2f}×**, {met} (target ≤ {LISTEN[0]:g}× and under {LISTEN[1]:g} s). First estimate of a stored
session after the restart (its rebuild): {first:.2f} s from the start.

POST of one configuration, {args.posts} per client:

{table(["", "p50", "p95"], post)}

GET estimate of one session:

{table(["configurations", "first GET after new data", "nothing new (median of 5)"], gets)}
"""
    return section(
        "Service: restart, POST, GET estimate", __file__, argv if argv is not None else sys.argv[1:], body
    )


if __name__ == "__main__":
    print(main())

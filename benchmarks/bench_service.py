"""The service as users run it: `factorgraph-cal serve` in its own process, a real HTTP client on 127.0.0.1.

    python benchmarks/bench_service.py [--baseline COMMIT] [--repeats 3]
    python benchmarks/bench_service.py --listen [--repeats 7] [--tree DIR]

- Restart: a store written by the service with 2,000 configurations in 10 sessions (simulated
  ReelAx8 data); the time from starting the process to its first answer (listening), and to the
  first estimate of a session (its rebuild: one batch solve). Also the interpreter's
  `import factorgraph_cal` alone, which the listening time includes.
- Restart to listen (--listen alone): the same store against an empty one, starts alternated in
  the same run.
- POST latency: 1, 8 and 32 clients, each on its own new session, posting 40 configurations one
  at a time; p50 and p95 over every POST.
- GET estimate at 40, 500 and 2,000 configurations of one session: the first GET after new data
  (refine: audit and polish) and the GETs after it with nothing new (median of 5).
The baseline is the service at COMMIT (default: the commit before this work), extracted with
`git archive` and run in the same way in the same run.
"""
from __future__ import annotations

import argparse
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

from results import write_section

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "5e25916"  # the service before issue 12
OPTIONS = {"method": "odr", "self_calibration": False, "robust": "welsch", "estimate": ["anchors", "offsets"]}


def dataset(n, seed):
    robot = replace(load_robot(ROOT / "data" / "reelax8.toml"), platform_mass=None)
    data = simulate(robot, configs=n, validation=0, outliers=0, seed=seed)
    frame = measurements_to_frame(data.measurements)
    rows = [{k: (f"{v:.15g}" if isinstance(v, float) else str(v)) for k, v in r.items()} for r in frame.to_dict(orient="records")]
    return tomli_w.dumps(robot_to_dict(data.nominal_robot)), rows


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """A serve process of this checkout, or of ``tree`` (an extracted older version)."""

    def __init__(self, db, tree: Path | None = None):
        self.db, self.tree, self.port = db, tree, free_port()
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self) -> float:
        """Start; returns the seconds until the first answer."""
        env = dict(os.environ)
        if self.tree is not None:
            env["PYTHONPATH"] = str(self.tree)
        t0 = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-m", "factorgraph_cal.cli", "serve", "--port", str(self.port), "--db", str(self.db)],
                                     cwd=self.tree or ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.t0 = t0
        for _ in range(30_000):  # 300 s at most
            try:
                if httpx.get(self.url + "/sessions", timeout=0.5).status_code == 200:
                    return time.perf_counter() - t0
            except httpx.HTTPError:
                time.sleep(0.01)
            if self.proc.poll() is not None:
                raise RuntimeError("the service exited")
        raise RuntimeError("the service did not start")

    def stop(self):
        self.proc.terminate()
        self.proc.wait(30)


def restart(db, tree, repeats, estimate=True):
    """Median (listening, first estimate) over ``repeats`` starts on the same store."""
    listen, first = [], []
    for _ in range(repeats):
        s = Service(db, tree)
        listen.append(s.start())
        if not estimate:
            s.stop()
            continue
        sid = httpx.get(s.url + "/sessions", timeout=60).json()[0]["id"]
        r = httpx.get(f"{s.url}/sessions/{sid}/estimate", timeout=300)
        assert r.status_code == 200 and r.json()["identifiable"], r.text
        first.append(time.perf_counter() - s.t0)
        s.stop()
    return statistics.median(listen), statistics.median(first) if first else None


def post_latency(tree, clients, robot, rows, n=40):
    with tempfile.TemporaryDirectory() as d:
        s = Service(Path(d) / "store.sqlite", tree)
        s.start()
        latencies, errors = [], []

        def client():
            with httpx.Client(base_url=s.url, timeout=300) as c:
                sid = c.post("/sessions", json={"robot": robot, **OPTIONS}).json()["id"]
                for row in rows[:n]:
                    t = time.perf_counter()
                    r = c.post(f"/sessions/{sid}/configurations", json={"configurations": [row]})
                    latencies.append(time.perf_counter() - t)
                    if r.status_code != 200:
                        errors.append(r.status_code)

        threads = [threading.Thread(target=client) for _ in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        s.stop()
    return np.percentile(latencies, 50), np.percentile(latencies, 95), len(errors)


def estimate_times(tree, robot, rows, sizes=(40, 500, 2000)):
    out = {}
    with tempfile.TemporaryDirectory() as d:
        s = Service(Path(d) / "store.sqlite", tree)
        s.start()
        with httpx.Client(base_url=s.url, timeout=600) as c:
            sid = c.post("/sessions", json={"robot": robot, **OPTIONS}).json()["id"]
            done = 0
            for n in sizes:
                while done < n:
                    step = min(100, n - done)
                    assert c.post(f"/sessions/{sid}/configurations", json={"configurations": rows[done:done + step]}).status_code == 200
                    done += step
                times = []
                for _ in range(6):
                    t = time.perf_counter()
                    assert c.get(f"/sessions/{sid}/estimate").status_code == 200
                    times.append(time.perf_counter() - t)
                out[n] = (times[0], statistics.median(times[1:]))
        s.stop()
    return out


def import_time(repeats=3):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import factorgraph_cal"], check=True)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def stored(path, robot, rows, sessions=10):
    """A store of ``rows`` in ``sessions`` sessions, as the service writes it."""
    store = Store(path)
    per = len(rows) // sessions
    for k in range(sessions):
        sid = f"s{k}"
        store.add_session(sid, robot, OPTIONS, 1000)
        store.add_configurations(sid, [{**r, "config": f"{sid}-{r['config']}"} for r in rows[per * k:per * (k + 1)]], 100_000)
    store.db.close()


def restart_to_listen(repeats: int, tree: Path | None = None) -> None:
    """From starting `serve` to its first answer (GET /sessions), on a store of 2,000 configurations
    in 10 sessions and on an empty store, the two starts alternated in the same run (the machine's
    load shared alike); the stored sessions' rebuild runs in the background after listening.
    Target: with the store at most 1.2× the empty store's, and under 1.5 s."""
    robot, rows = dataset(2000, seed=5)
    base = Path(tempfile.mkdtemp(prefix="bench-listen-"))
    try:
        stored(base / "full.sqlite", robot, rows)
        full, empty = [], []
        for k in range(repeats):
            for db, out in ((base / "full.sqlite", full), (base / f"empty{k}.sqlite", empty)):
                s = Service(db, tree)
                out.append(s.start())
                s.stop()
            print(f"start {k + 1}: 2,000 stored {full[-1]:.3f} s, empty {empty[-1]:.3f} s", flush=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    f, e = statistics.median(full), statistics.median(empty)
    print(f"restart to listen, median of {repeats}: 2,000 stored {f:.3f} s, empty store {e:.3f} s, ratio {f / e:.2f} "
          f"(target ≤ 1.2 and < 1.5 s: {'met' if f / e <= 1.2 and f < 1.5 else 'not met'})")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--baseline", default=BASELINE)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--listen", action="store_true", help="only the restart-to-listen measure (2,000 stored against an empty store, "
                                                              "alternated in the same run); prints, writes nothing")
    parser.add_argument("--tree", type=Path, help="with --listen: the checkout to run (default: this one)")
    args = parser.parse_args()
    if args.listen:
        return restart_to_listen(args.repeats, args.tree)
    robot, rows = dataset(2000, seed=5)
    base = Path(tempfile.mkdtemp(prefix="bench-service-"))
    try:
        tree = base / "baseline"
        tree.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)

        db = base / "restart.sqlite"
        stored(db, robot, rows)
        imp = import_time()
        print(f"import factorgraph_cal: {imp:.2f} s", flush=True)
        new_restart = restart(db, None, args.repeats)
        print("restart", new_restart, flush=True)
        empty = restart(base / "empty.sqlite", None, args.repeats, estimate=False)[0]
        print("empty store", empty, flush=True)
        old_restart = restart(db, tree, 1)
        print("baseline restart", old_restart, flush=True)

        latency = {}
        for n in (1, 8, 32):
            latency[n] = (post_latency(None, n, robot, rows), post_latency(tree, n, robot, rows))
            print("POST", n, latency[n], flush=True)
        estimates = estimate_times(None, robot, rows), estimate_times(tree, robot, rows)
        print("estimate", estimates, flush=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)

    lines = [
        "Restart on a store of 2,000 configurations in 10 sessions (simulated ReelAx8, odr), from starting the process:",
        "",
        "| | this version | baseline |",
        "|---|---|---|",
        f"| listening (first answer) | {new_restart[0]:.2f} s | {old_restart[0]:.2f} s |",
        f"| first estimate of a session | {new_restart[1]:.2f} s | {old_restart[1]:.2f} s |",
        f"| listening on an empty store | {empty:.2f} s | |",
        "",
        f"Of the listening time, a bare `python -c 'import factorgraph_cal'` takes {imp:.2f} s (its public API is "
        "imported on first use); the service imports FastAPI at start and the engine only when a session is "
        "rebuilt, which starts once the socket listens, so the stored configurations add nothing to the listening time. "
        f"Medians of {args.repeats} starts (baseline: 1). Target: listening under 1 s, "
        f"{'met' if new_restart[0] < 1 else 'not met as a whole process'}.",
        "",
        "POST of one configuration, each client on its own session (40 POSTs per client):",
        "",
        "| clients | p50 | p95 | errors | baseline p50 | baseline p95 | baseline errors |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, ((p50, p95, e), (b50, b95, be)) in latency.items():
        lines.append(f"| {n} | {p50 * 1e3:.0f} ms | {p95 * 1e3:.0f} ms | {e} | {b50 * 1e3:.0f} ms | {b95 * 1e3:.0f} ms | {be} |")
    lines += [
        "",
        "GET estimate of one session (first GET after new data; then the median of 5 GETs with nothing new):",
        "",
        "| configurations | first | nothing new | baseline first | baseline nothing new |",
        "|---|---|---|---|---|",
    ]
    for n in estimates[0]:
        (f, c), (bf, bc) = estimates[0][n], estimates[1][n]
        lines.append(f"| {n} | {f:.3f} s | {c:.4f} s | {bf:.3f} s | {bc:.3f} s |")
    lines += ["", f"Baseline: the service at commit {args.baseline}, run from `git archive` in the same run."]
    write_section("Service: restart, POST latency, GET estimate", "\n".join(lines))


if __name__ == "__main__":
    main()

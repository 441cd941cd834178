"""The next best configuration during a session (issue 9 §2): the session's method, its target σ and
`done`, through the engine and through a real server process."""

import httpx
import numpy as np
import pytest

from factorgraph_cal.design.plan import next_best
from factorgraph_cal.files.io import load_measurements, load_robot
from factorgraph_cal.model.robot import is_wrench_feasible, unwound_lengths
from factorgraph_cal.session.incremental import IncrementalCalibration
from factorgraph_cal.session.json_doc import estimate_json
from servers import DATA, ROBOT_TEXT, ROWS, Server

CANDIDATES = 800


@pytest.fixture(scope="module")
def session():
    robot = load_robot(DATA / "robot.toml")
    s = IncrementalCalibration(robot, method="odr", target_sigma=1e-3)
    s.add(load_measurements(DATA / "measurements.csv", robot))
    return s


def test_next_poses_reduce_the_uncertainty_and_are_feasible(session):
    best = next_best(session, 3, target_sigma=session.target_sigma, candidates=CANDIDATES)
    assert best.positions.shape == (3, 3) and best.rho.shape == (3, session.robot.m)
    robot = session.current_robot()
    np.testing.assert_allclose(best.rho, unwound_lengths(robot, best.positions, best.rotations), atol=1e-12)
    assert all(is_wrench_feasible(robot, P, R) for P, R in zip(best.positions, best.rotations))
    largest = best.sigma.max(axis=1)
    assert np.all(np.diff(largest) <= 1e-15) and largest[0] < np.nanmax(
        best.current_sigma[np.isfinite(best.current_sigma)]
    )


def test_target_sigma_says_done(session):
    sigmas = session.estimate().sigmas
    worst = sigmas[sigmas > 0].max()
    assert estimate_json(session)["done"] is bool(worst <= 1e-3)
    session.target_sigma = 2 * worst
    try:
        doc = estimate_json(session)
        assert doc["done"] is True and doc["target_sigma"] == 2 * worst
        assert next_best(session, 1, target_sigma=session.target_sigma, candidates=CANDIDATES).done is True
    finally:
        session.target_sigma = 1e-3


def test_service_next_and_done(tmp_path):
    server = Server(tmp_path / "store.sqlite").start()
    try:
        with httpx.Client(base_url=server.url, timeout=120) as c:
            sid = c.post("/sessions", json={"robot": ROBOT_TEXT, "target_sigma": 1e-6}).json()["id"]
            early = c.get(f"/sessions/{sid}/next", params={"count": 2})
            assert (
                early.status_code == 200 and len(early.json()["poses"]) == 2
            )  # before identifiable: from the rows received (none)
            assert c.post(f"/sessions/{sid}/configurations", json={"configurations": ROWS}).status_code == 200
            estimate = c.get(f"/sessions/{sid}/estimate").json()
            assert estimate["target_sigma"] == 1e-6 and estimate["done"] is False
            r = c.get(f"/sessions/{sid}/next", params={"count": 3})
            assert r.status_code == 200, r.text
            doc = r.json()
            assert len(doc["poses"]) == 3 and doc["done"] is False
            assert all(len(p["rho"]) == 8 and len(p["quaternion"]) == 4 for p in doc["poses"])
            for bad in ({"count": 0}, {"count": 51}, {"count": "x"}):
                assert c.get(f"/sessions/{sid}/next", params=bad).status_code == 400
            assert c.get("/sessions/nope/next").status_code == 404
            assert c.post("/sessions", json={"robot": ROBOT_TEXT, "target_sigma": -1}).status_code == 400
    finally:
        server.stop()

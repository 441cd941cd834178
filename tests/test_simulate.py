import filecmp

import numpy as np
import pytest

from conftest import REELAX8, ring_robot, run_cli
from factorgraph_cal.files.io import load_measurements, load_robot, load_truth
from factorgraph_cal.files.simulate import simulate
from factorgraph_cal.model.robot import is_wrench_feasible, unwound_lengths


def test_simulate_load_round_trip(tmp_path):
    run = run_cli(
        "simulate",
        REELAX8,
        "--out",
        tmp_path,
        "--configs",
        20,
        "--validation",
        5,
        "--outliers",
        2,
        "--seed",
        3,
    )
    assert run.returncode == 0, run.stderr
    nominal = load_robot(tmp_path / "robot.toml")
    meas = load_measurements(tmp_path / "measurements.csv", nominal)
    truth, poses, outliers = load_truth(tmp_path / "truth.toml")
    assert len(meas) == 20 and (meas.sets == "validation").sum() == 5 and len(outliers) == 2
    assert set(poses) == set(meas.ids)
    # the measured lengths are the true ones up to the stated noise, except the outlier cables
    P = np.array([poses[c][0] for c in meas.ids])
    R = np.array([poses[c][1] for c in meas.ids])
    err = meas.rho - unwound_lengths(truth, P, R)
    for o in outliers:
        k = meas.ids.index(o["config"])
        assert err[k, o["cable"] - 1] == pytest.approx(o["error"], abs=5 * truth.uncertainty.cable_length)
        err[k, o["cable"] - 1] = 0
    assert np.abs(err).max() < 5 * truth.uncertainty.cable_length
    assert np.abs(meas.tracker_positions - P).max() < 5 * truth.uncertainty.tracker_position * 1.8
    # the nominal robot is the truth perturbed by its uncertainty
    assert 0 < np.abs(nominal.anchors - truth.anchors).max() < 5 * truth.uncertainty.anchor
    for p, r in zip(P, R):
        assert is_wrench_feasible(truth, p, r)


def test_same_seed_same_files(tmp_path):
    for d in ("a", "b"):
        assert (
            run_cli(
                "simulate",
                REELAX8,
                "--out",
                tmp_path / d,
                "--configs",
                8,
                "--validation",
                2,
                "--outliers",
                1,
                "--seed",
                5,
            ).returncode
            == 0
        )
    for f in ("robot.toml", "measurements.csv", "truth.toml"):
        assert filecmp.cmp(tmp_path / "a" / f, tmp_path / "b" / f, shallow=False)


def test_no_tracker_option(tmp_path):
    assert (
        run_cli(
            "simulate",
            REELAX8,
            "--out",
            tmp_path,
            "--configs",
            5,
            "--validation",
            0,
            "--outliers",
            0,
            "--no-tracker",
        ).returncode
        == 0
    )
    assert not load_measurements(
        tmp_path / "measurements.csv", load_robot(tmp_path / "robot.toml")
    ).has_tracker.any()


@pytest.mark.parametrize(
    "args,message", [(["--validation", "50"], "--validation 50"), (["--outliers", "40"], "--outliers 40")]
)
def test_bad_simulate_options(tmp_path, args, message):
    run = run_cli("simulate", REELAX8, "--out", tmp_path, *args)
    assert run.returncode == 2 and message in run.stderr and "Traceback" not in run.stderr


@pytest.mark.parametrize("m", [6, 7, 12])
def test_simulate_any_cable_count(m):
    data = simulate(ring_robot(m), configs=10, validation=2, outliers=1, seed=m, workspace=(0.2, 0.2, 0.2))
    assert data.measurements.rho.shape == (10, m) and data.measurements.tensions.shape == (10, m)

"""Monte Carlo on Dask: the same certificate in process, on a local cluster of 2 workers and on an
existing cluster reached by its scheduler address."""

import logging

import numpy as np
import pytest

from conftest import ROOT, run_cli
from factorgraph_cal.report.certify import certify

DATA = ROOT / "data" / "reelax8"
TRIALS = 10


@pytest.fixture(scope="module")
def odr_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("odr")
    assert (
        run_cli(
            "calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", out
        ).returncode
        == 0
    )
    return out


@pytest.fixture(scope="module")
def in_process(odr_dir):
    return certify(odr_dir, trials=TRIALS, jobs=1, progress=False)


def nees(cert):
    return {group: np.array(v["values"]) for group, v in cert.nees.items()}


def test_local_cluster_of_two_workers_gives_the_same_certificate(odr_dir, in_process):
    on_cluster = certify(odr_dir, trials=TRIALS, jobs=2, progress=False)
    for group, values in nees(in_process).items():
        np.testing.assert_array_equal(
            nees(on_cluster)[group], values
        )  # same seeds, same order: bit-identical
    assert [c.passed for c in on_cluster.checks] == [c.passed for c in in_process.checks]


def test_existing_cluster_by_scheduler_address(odr_dir, in_process):
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        host="127.0.0.1",
        silence_logs=logging.ERROR,
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = certify(odr_dir, trials=TRIALS, progress=False, scheduler=cluster.scheduler_address)
    for group, values in nees(in_process).items():
        np.testing.assert_array_equal(nees(remote)[group], values)


def test_unreachable_scheduler_is_one_line(odr_dir):
    run = run_cli(
        "certify",
        odr_dir,
        "--trials",
        TRIALS,
        "--quiet",
        "--scheduler",
        "tcp://127.0.0.1:9",
        "--scheduler-timeout",
        0.5,
    )
    assert (
        run.returncode == 2
        and "Traceback" not in run.stderr
        and "tcp://127.0.0.1:9 within 0.5 s" in run.stderr
    ), run.stderr


# ----------------------------------------------------------------
# plan's baselines and reproduce-paper's seed studies


@pytest.fixture(scope="module")
def two_workers():
    """A real local cluster of 2 worker processes, reached by its scheduler address."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        host="127.0.0.1",
        silence_logs=logging.ERROR,
    ) as cluster:
        yield cluster.scheduler_address


def test_run_trials_reports_every_trial_as_it_finishes(two_workers):
    from factorgraph_cal.calibration.trials import run_trials, trial_client

    finished = []
    with trial_client(scheduler=two_workers) as client:
        out = run_trials(divmod, [7, 9, 11, 13], shared=2, client=client, on_done=finished.append)
        again = run_trials(
            divmod, [7, 9], shared=2, client=client
        )  # the same shared value again, on the same client
    assert (
        out == [divmod(2, k) for k in (7, 9, 11, 13)]
        and sorted(finished) == [0, 1, 2, 3]
        and again == out[:2]
    )
    with trial_client() as client:
        assert client is None  # in process: no cluster


def test_plan_random_baselines_are_the_same_on_two_workers(reelax8, two_workers, capsys):
    from factorgraph_cal.design.plan import make_plan

    kwargs = dict(candidates=400, seed=3, draws=6)
    here = make_plan(reelax8, 10, "wls", True, **kwargs)
    there = make_plan(reelax8, 10, "wls", True, scheduler=two_workers, progress=True, **kwargs)
    np.testing.assert_array_equal(there.sigma_random, here.sigma_random)
    assert there.condition_random == here.condition_random
    np.testing.assert_array_equal(there.positions, here.positions)
    assert "random baselines" in capsys.readouterr().err  # the progress bar counts the draws on the cluster


def test_seed_study_is_the_same_on_two_workers(reelax8, two_workers):
    from factorgraph_cal.paper.tables import PAPER, seed_study

    steps_here, steps_there = [], []
    here = seed_study(reelax8, [1, 2], steps_here.append)
    there = seed_study(reelax8, [1, 2], steps_there.append, scheduler=two_workers)
    assert there == here and "| 2 |" in here
    assert (
        len(steps_there) == len(steps_here) == 2 * len(PAPER)
    )  # reproduce-paper's bar steps once per calibration


def test_design_study_dataset_is_the_same_on_a_cluster(reelax8, two_workers):
    from factorgraph_cal.paper.design_study import design_rows

    workspaces = (((0.3, 0.3, 0.3), 5.0),)
    here = design_rows(reelax8, [1], workspaces, candidates=300)
    there = design_rows(reelax8, [1], workspaces, candidates=300, scheduler=two_workers)
    assert there == here and len(here) == 1 and all(len(rows) == 1 for rows in here[0].values())


def test_plan_command_on_two_local_workers(tmp_path, reelax8):
    """`plan --jobs 2` starts its own local cluster of 2 workers: the plan is the one made in process."""
    import json

    from factorgraph_cal.design.plan import make_plan, plan_json

    run = run_cli(
        "plan",
        ROOT / "data" / "reelax8.toml",
        "--configs",
        6,
        "--candidates",
        300,
        "--quiet",
        "--out",
        tmp_path,
        "--jobs",
        2,
    )
    assert run.returncode == 0, run.stderr
    two = json.loads((tmp_path / "plan.json").read_text())
    one = json.loads(json.dumps(plan_json(make_plan(reelax8, 6, candidates=300))))
    assert one["random"] == two["random"] and one["designed"] == two["designed"]


def test_reproduce_paper_unreachable_scheduler_is_one_line(tmp_path):
    run = run_cli(
        "reproduce-paper",
        "--seeds",
        1,
        "--out",
        tmp_path / "out",
        "--scheduler",
        "tcp://127.0.0.1:9",
        "--scheduler-timeout",
        0.5,
    )
    assert (
        run.returncode == 2
        and "Traceback" not in run.stderr
        and "tcp://127.0.0.1:9 within 0.5 s" in run.stderr.strip().splitlines()[-1]
    )
    assert not (tmp_path / "out").exists()  # it fails before any work

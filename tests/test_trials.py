"""Monte Carlo on Dask: the same certificate in process, on a local cluster of 2 workers and on an
existing cluster reached by its scheduler address."""
import logging

import numpy as np
import pytest

from conftest import ROOT, run_cli
from factorgraph_cal.certify import certify

DATA = ROOT / "data" / "reelax8"
TRIALS = 10


@pytest.fixture(scope="module")
def odr_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("odr")
    assert run_cli("calibrate", DATA / "robot.toml", DATA / "measurements.csv", "--no-report", "--out", out).returncode == 0
    return out


@pytest.fixture(scope="module")
def in_process(odr_dir):
    return certify(odr_dir, trials=TRIALS, jobs=1, progress=False)


def nees(cert):
    return {group: np.array(v["values"]) for group, v in cert.nees.items()}


def test_local_cluster_of_two_workers_gives_the_same_certificate(odr_dir, in_process):
    on_cluster = certify(odr_dir, trials=TRIALS, jobs=2, progress=False)
    for group, values in nees(in_process).items():
        np.testing.assert_array_equal(nees(on_cluster)[group], values)  # same seeds, same order: bit-identical
    assert [c.passed for c in on_cluster.checks] == [c.passed for c in in_process.checks]


def test_existing_cluster_by_scheduler_address(odr_dir, in_process):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1",
                      silence_logs=logging.ERROR) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = certify(odr_dir, trials=TRIALS, progress=False, scheduler=cluster.scheduler_address)
    for group, values in nees(in_process).items():
        np.testing.assert_array_equal(nees(remote)[group], values)


def test_unreachable_scheduler_is_one_line(odr_dir):
    run = run_cli("certify", odr_dir, "--trials", TRIALS, "--quiet", "--scheduler", "tcp://127.0.0.1:9")
    assert run.returncode == 2 and "Traceback" not in run.stderr and "tcp://127.0.0.1:9" in run.stderr

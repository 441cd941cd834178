"""The numpy rotation conversions give scipy's values; fk and calibrate --no-report load neither pandas
nor matplotlib (nor fk GTSAM)."""

import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from conftest import ROOT
from factorgraph_cal.model import rotations
from factorgraph_cal.uncertainty.identifiability import pivot_order


@pytest.fixture(scope="module")
def random_rotations():
    return Rotation.random(500, random_state=3)


def test_matrix_quaternion_and_rotation_vector_match_scipy(random_rotations):
    R = random_rotations.as_matrix()
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    assert np.abs(rotations.matrix_to_quaternion(R) - q).max() < 1e-14  # the same sign too
    assert np.abs(rotations.quaternion_to_matrix(3 * q) - R).max() < 1e-14  # normalised first
    v = random_rotations.as_rotvec()
    assert np.abs(rotations.matrix_to_rotvec(R) - v).max() < 1e-13
    assert np.abs(rotations.rotvec_to_matrix(v) - R).max() < 1e-14
    small = np.random.default_rng(0).normal(size=(50, 3)) * 1e-5  # the series branch
    assert np.abs(rotations.rotvec_to_matrix(small) - Rotation.from_rotvec(small).as_matrix()).max() < 1e-15
    assert np.abs(rotations.matrix_to_rotvec(Rotation.from_rotvec(small).as_matrix()) - small).max() < 1e-17
    assert rotations.rotvec_to_matrix(np.zeros(3)).shape == (3, 3)
    assert np.array_equal(rotations.matrix_to_rotvec(np.eye(3)), np.zeros(3))


def test_align_vectors_is_kabsch_as_scipy(random_rotations):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 3))
    for R in random_rotations.as_matrix()[:20]:
        b = a @ R.T + rng.normal(size=a.shape) * 0.01
        assert (
            np.abs(rotations.align_vectors(b, a) - Rotation.align_vectors(b, a)[0].as_matrix()).max() < 1e-12
        )


def test_pivot_order_chooses_as_pivoted_qr():
    rng = np.random.default_rng(0)
    for _ in range(100):
        n = int(rng.integers(3, 40))
        A = rng.normal(size=(int(rng.integers(n // 2 + 1, 2 * n)), n)) * np.exp(rng.normal(size=n) * 2)
        rank = np.linalg.matrix_rank(A)
        _, _, piv = scipy.linalg.qr(A, pivoting=True)
        assert list(pivot_order(A.T @ A)[:rank]) == list(piv[:rank])


HEAVY = {"fk": ("pandas", "matplotlib", "gtsam"), "calibrate": ("pandas", "matplotlib")}
"""What a command must not import: fk needs numpy alone, calibrate --no-report numpy and GTSAM."""


@pytest.mark.parametrize("command", ["fk", "calibrate"])
def test_fk_and_calibrate_without_report_load_no_heavy_module(command, tmp_path):
    data = ROOT / "data" / "reelax8"
    argv = [command, str(data / "robot.toml"), str(data / "measurements.csv"), "--out"]
    argv += [str(tmp_path / "poses.csv")] if command == "fk" else [str(tmp_path / "out"), "--no-report"]
    code = (
        "import sys, runpy; sys.argv = ['factorgraph-cal', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('factorgraph_cal.cli', run_name='__main__')\n"
        "except SystemExit as exc:\n    assert exc.code == 0, exc.code\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY[command]!r}))"
    )
    run = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]", run.stdout.splitlines()[-1]

import numpy as np
import pytest

from conftest import ring_robot
from factorgraph_cal.files.simulate import random_poses
from factorgraph_cal.model.kinematics import JACOBIANS, forward_kinematics, forward_kinematics_nr
from factorgraph_cal.model.robot import unwound_lengths


@pytest.fixture(scope="module")
def poses(reelax8):
    return random_poses(reelax8, 200, np.random.default_rng(7))


@pytest.mark.parametrize("jacobian", JACOBIANS)
def test_fk_recovers_poses_from_exact_lengths(reelax8, poses, jacobian):
    P, R = poses
    fk = forward_kinematics(reelax8, unwound_lengths(reelax8, P, R), jacobian=jacobian)
    assert fk.converged.all()
    assert np.abs(fk.positions - P).max() < 1e-9
    assert np.abs(fk.rotations - R).max() < 1e-9
    assert fk.residual_rms.max() < 1e-9


def test_iterations_follow_the_papers_ordering(reelax8, poses):
    """Figure 2: the second-order Jacobian (eq 5) needs fewer iterations than the first-order one."""
    P, R = poses
    rho = unwound_lengths(reelax8, P, R)
    it = {
        j: np.median(forward_kinematics(reelax8, rho, jacobian=j, tolerance=1e-10).iterations)
        for j in JACOBIANS
    }
    assert it["exact"] <= it["second-order"] < it["first-order"]


def test_fk_reports_the_residual_of_noisy_lengths(reelax8, poses):
    P, R = poses
    sigma = 1e-3
    rho = unwound_lengths(reelax8, P, R) + np.random.default_rng(0).normal(0, sigma, (len(P), reelax8.m))
    fk = forward_kinematics(reelax8, rho)
    # least squares over 8 lengths with 6 unknowns leaves 2 degrees of freedom: E[rms²] = σ² (m − 6) / m
    expected = sigma * np.sqrt((reelax8.m - 6) / reelax8.m)
    assert fk.converged.all()
    assert 0.8 * expected < np.sqrt(np.mean(fk.residual_rms**2)) < 1.2 * expected
    assert np.abs(fk.positions - P).max() < 20 * sigma


def test_fk_nr_on_six_cables_ignores_the_others(reelax8, poses):
    P, R = poses
    rho = unwound_lengths(reelax8, P, R)
    rho[:, 6:] += 0.05  # garbage on the cables FK_NR does not use
    fk = forward_kinematics_nr(reelax8, rho, cables=[0, 1, 2, 3, 4, 5])
    assert fk.converged.all() and np.abs(fk.positions - P).max() < 1e-9


@pytest.mark.parametrize("cables", [[0, 1, 2, 3, 4], [0, 0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 9]])
def test_fk_nr_refuses_a_bad_subset(reelax8, cables):
    with pytest.raises(ValueError, match="FK_NR needs 6 distinct cables"):
        forward_kinematics_nr(reelax8, np.ones((1, 8)), cables=cables)


@pytest.mark.parametrize("m", [6, 7, 12])
def test_fk_works_for_any_cable_count(m):
    robot = ring_robot(m)
    P, R = random_poses(robot, 30, np.random.default_rng(m), workspace=(0.2, 0.2, 0.2))
    fk = forward_kinematics(robot, unwound_lengths(robot, P, R))
    assert fk.converged.all() and np.abs(fk.positions - P).max() < 1e-9

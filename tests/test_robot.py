import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import random_pose, ring_robot
from factorgraph_cal.model.robot import (
    NotWrenchFeasible,
    cable_lengths,
    jacobian_classical,
    jacobian_pose3,
    jacobian_rotation_vector,
    tension_distribution,
    weight_wrench,
    wrench_matrix,
)


def brute_force_lengths(robot, P, R):
    out = np.empty(robot.m)
    for i in range(robot.m):
        x, y, z = P + R @ robot.attachments[i] - robot.anchors[i]
        out[i] = (x * x + y * y + z * z) ** 0.5
    return out


@pytest.mark.parametrize("m", [6, 7, 8, 12])
def test_inverse_kinematics_matches_brute_force_formula(m):
    robot = ring_robot(m)
    rng = np.random.default_rng(m)
    poses = [random_pose(rng, robot.home_position()) for _ in range(20)]
    P = np.array([p for p, _ in poses])
    R = np.array([r for _, r in poses])
    L = cable_lengths(robot, P, R)
    assert L.shape == (20, m)
    for k in range(20):
        np.testing.assert_allclose(L[k], brute_force_lengths(robot, P[k], R[k]), rtol=0, atol=1e-14)
    np.testing.assert_allclose(cable_lengths(robot, P[3], R[3]), L[3])


def central_difference(f, x, h=1e-6):
    cols = []
    for k in range(len(x)):
        dx = np.zeros(len(x))
        dx[k] = h
        cols.append((f(x + dx) - f(x - dx)) / (2 * h))
    return np.array(cols).T


@pytest.mark.parametrize("seed", range(5))
def test_classical_jacobian_maps_twist_to_length_rates(reelax8, seed):
    P, R = random_pose(np.random.default_rng(seed), reelax8.home_position())

    def lengths(twist):  # spatial twist: translate C by v, rotate about C by ω in the base frame
        return cable_lengths(reelax8, P + twist[:3], Rotation.from_rotvec(twist[3:]).as_matrix() @ R)

    np.testing.assert_allclose(
        jacobian_classical(reelax8, P, R), central_difference(lengths, np.zeros(6)), atol=1e-8
    )


@pytest.mark.parametrize("seed", range(5))
def test_pose3_jacobian_matches_gtsam_retract(reelax8, seed):
    P, R = random_pose(np.random.default_rng(seed), reelax8.home_position())
    T = gtsam.Pose3(gtsam.Rot3(R), P)

    def lengths(xi):
        Tx = T.retract(xi)
        return cable_lengths(reelax8, Tx.translation(), Tx.rotation().matrix())

    np.testing.assert_allclose(
        jacobian_pose3(reelax8, P, R), central_difference(lengths, np.zeros(6)), atol=1e-8
    )


@pytest.mark.parametrize("seed", range(5))
def test_exact_rotation_vector_jacobian_matches_central_differences(reelax8, seed):
    P, R = random_pose(np.random.default_rng(seed), reelax8.home_position(), deg=40)
    X = np.concatenate([P, Rotation.from_matrix(R).as_rotvec()])

    def lengths(x):
        return cable_lengths(reelax8, x[:3], Rotation.from_rotvec(x[3:]).as_matrix())

    np.testing.assert_allclose(
        jacobian_rotation_vector(reelax8, X[:3], X[3:], "exact"), central_difference(lengths, X), atol=1e-8
    )


def test_first_and_second_order_jacobians_err_as_alpha_and_alpha_squared(reelax8):
    """eq 4 drops O(α) terms of eq 3, eq 5 only O(α²): halving α halves / quarters their error."""
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    P = reelax8.home_position() + 0.1
    errors = {"first-order": [], "second-order": []}
    for alpha in (0.2, 0.1, 0.05):
        exact = jacobian_rotation_vector(reelax8, P, alpha * axis, "exact")
        for order in errors:
            errors[order].append(
                np.abs(jacobian_rotation_vector(reelax8, P, alpha * axis, order) - exact).max()
            )
    first, second = np.array(errors["first-order"]), np.array(errors["second-order"])
    np.testing.assert_allclose(first[:-1] / first[1:], 2.0, rtol=0.05)
    np.testing.assert_allclose(second[:-1] / second[1:], 4.0, rtol=0.05)
    assert (second < first).all()


def test_second_order_jacobian_is_eq6_form(reelax8):
    P, delta = reelax8.home_position(), np.array([0.05, -0.02, 0.04])
    R = Rotation.from_rotvec(delta).as_matrix()
    J = jacobian_classical(reelax8, P, R)
    M = np.array([[0, -delta[2], delta[1]], [delta[2], 0, -delta[0]], [-delta[1], delta[0], 0]]) / 2
    eq6 = J @ np.block([[np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), np.eye(3) + M]])
    np.testing.assert_allclose(jacobian_rotation_vector(reelax8, P, delta, "second-order"), eq6, atol=1e-15)


def test_unknown_jacobian_order_is_refused(reelax8):
    with pytest.raises(ValueError, match="unknown Jacobian order 'third'"):
        jacobian_rotation_vector(reelax8, np.zeros(3), np.zeros(3), "third")


@pytest.mark.parametrize("m", [6, 7, 12])
def test_tension_distribution_balances_the_weight(m):
    robot = ring_robot(m)
    P, R = robot.home_position(), np.eye(3)
    t = tension_distribution(robot, P, R)
    W = wrench_matrix(robot, P, R)
    np.testing.assert_allclose(W @ t.tensions + weight_wrench(robot), 0, atol=1e-7)
    assert (t.tensions >= robot.tension_min - 1e-9).all() and (t.tensions <= robot.tension_max + 1e-9).all()
    np.testing.assert_allclose(W, -jacobian_classical(robot, P, R).T)


def test_tension_distribution_balances_an_arbitrary_wrench(reelax8):
    P, R = random_pose(np.random.default_rng(0), reelax8.home_position(), dx=0.2, deg=4)
    F = np.array([5.0, -3.0, -80.0, 1.0, -2.0, 0.5])
    t = tension_distribution(reelax8, P, R, external_wrench=F)
    np.testing.assert_allclose(wrench_matrix(reelax8, P, R) @ t.tensions + F, 0, atol=1e-7)


def test_not_wrench_feasible_is_said_clearly(reelax8):
    with pytest.raises(NotWrenchFeasible, match="not wrench-feasible at this pose"):
        tension_distribution(
            reelax8, reelax8.home_position(), np.eye(3), external_wrench=[0, 0, -1e5, 0, 0, 0]
        )
    six = ring_robot(6)  # 6 cables: a unique τ, here negative for a sideways push
    with pytest.raises(NotWrenchFeasible):
        tension_distribution(six, six.home_position(), np.eye(3), external_wrench=[300.0, 0, 0, 0, 0, 0])
